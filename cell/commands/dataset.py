"""`cell dataset`: inspect grasp datasets (and render synthetic ones in the simulated cell)."""

from __future__ import annotations

import argparse
import json

HELP = "validate and count a grasp dataset (Cornell or OCID_grasp layout)"
EXAMPLE = "cell dataset inspect data/cornell --json"


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="dataset_command", metavar="ACTION", required=True)
    ins = sub.add_parser("inspect", help="validate a dataset folder and print its counts",
                         description="validate a dataset folder and print its counts")
    ins.add_argument("root", help="dataset folder")
    ins.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> int:
    return {"inspect": _inspect}[args.dataset_command](args)


def _inspect(args: argparse.Namespace) -> int:
    from perception.datasets import inspect_dataset

    info = inspect_dataset(args.root)
    problems = info.get("missing", [])
    if args.json:
        print(json.dumps(info, default=str))
        return 1 if problems else 0
    print(f"format      {info.get('format', '?')}")
    print(f"images      {info['images']}")
    print(f"rectangles  {info['rectangles']}")
    print(f"skipped NaN {info['skipped_nan']}")
    print(f"classes     {len(info['classes'])}")
    for name, count in sorted(info["classes"].items(), key=lambda kv: -kv[1]):
        print(f"  {name:<20} {count}")
    if problems:
        print(f"{len(problems)} problem(s):")
        for line in problems:
            print(f"  {line}")
        return 1
    return 0
