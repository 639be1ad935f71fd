"""`cell ablation`: rerun the paper's Table I (attention and feature fusion switches)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import shlex
from collections.abc import Sequence
from pathlib import Path

from perception.config import TrainConfig

HELP = "rerun the Table I ablation: train each variant with one config, evaluate all on the same test sets"
EXAMPLE = (
    "cell ablation --config cell/configs/train-light.yaml --data data/synth-train-multi "
    "--test data/synth-test-multi --out runs/ablation --epochs 4"
)

# The rows of the paper's Table I, in its order, with the accuracy it reports on Cornell.
ROWS = (
    ("baseline_f3", "baseline (F3)", 94.5),
    ("attention_f3", "+ attention (F3)", 95.41),
    ("fusion_c3", "+ fusion (C3)", 97.15),
    ("both_c4", "attention + fusion (C4)", 95.76),
    ("both_c3", "attention + fusion (C3)", 98.38),
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, metavar="FILE", help="training config YAML shared by every variant")
    p.add_argument("--data", required=True, action="append", metavar="DIR", help="training dataset (repeatable)")
    p.add_argument("--test", required=True, action="append", metavar="DIR",
                   help="held-out dataset every variant is evaluated on (repeatable: e.g. single-object and "
                        "multi-object scenes; image-wise, per-pair and mIoU columns for each)")
    p.add_argument("--out", required=True, metavar="DIR", help="one sub-folder per variant, plus table.json")
    p.add_argument("--epochs", type=int, help="override the config's epochs for every variant")
    p.add_argument("--variants", nargs="+", choices=[r[0] for r in ROWS], help="a subset of rows (default: all)")
    p.add_argument("--device", default="auto", help="cpu, cuda, cuda:N or auto (default)")
    p.add_argument("--resume", action="store_true", help="continue each variant from its last.pt")
    p.add_argument("--init", metavar="CKPT",
                   help="start every variant's --init-part from this checkpoint's (the rest starts fresh), as the "
                        "paper starts every row from one pretrained backbone; the config's `freeze` may keep it")
    p.add_argument("--init-part", choices=("backbone", "segmentation"), default="backbone",
                   help="with --init: the backbone (default), or the whole segmentation branch (backbone, fusion, "
                        "seg head), which every row shares: then only the attention and grasp head differ")


def main(args: argparse.Namespace) -> int:
    from cell.args import command_line
    from cell.commands.train import load_train_config

    cfg = load_train_config(args.config, args.epochs)
    return run(cfg, args.data, args.test, args.out, variants=args.variants, device=args.device, resume=args.resume,
               init=args.init, init_part=args.init_part, command=command_line(args))


def row_config(cfg: TrainConfig, variant: str) -> TrainConfig:
    """`cfg` with the model switched to one Table I row (the row's attention and fusion settings)."""
    return dataclasses.replace(cfg, model={**cfg.model, "variant": variant})


def run(
    cfg: TrainConfig,
    data: Sequence[str],
    tests: Sequence[str],
    out: str | Path,
    *,
    variants: Sequence[str] | None = None,
    device: str = "auto",
    resume: bool = False,
    init: str | None = None,
    init_part: str = "backbone",
    command: str = "",
) -> int:
    """Train every Table I row (or `variants`) with `cfg` on `data` into `out/<variant>`, evaluate each
    best.pt on every set of `tests` (every object it finds counts, whatever its presence: the paper's
    figure has no threshold), write out/table.json and print the table beside the paper's figures.
    `init`: a checkpoint whose `init_part` starts every row."""
    from perception.datasets import open_dataset, open_training_data
    from perception.detector import GraspDetector
    from perception.device import resolve_device
    from perception.evaluate import evaluate
    from perception.model import resolve_config
    from perception.train import LAST, check_start, train

    logging.getLogger("perception.train").setLevel(logging.INFO)  # a line per epoch while a row trains
    out = Path(out)
    wanted = set(variants or [r[0] for r in ROWS])
    device = resolve_device(device)
    part = None if init is None else init_part
    for variant in wanted:  # a start that cannot work is refused before any row trains, not at its own row
        check_start(cfg, init, part, resumed=resume and (out / variant / LAST).is_file())
    rgbd = resolve_config({"n_classes": 2, **cfg.model})["input"] == "rgbd"
    names = list(dict.fromkeys(str(Path(t)) for t in tests))  # a folder named twice is one column set
    test_sets = {name: open_dataset(name, "all", load_depth=rgbd) for name in names}
    # Every row trains and validates on the same lists: the data is read once.
    sets = open_training_data(data, "image", val_max_images=cfg.val_max_images, seed=cfg.seed, load_depth=rgbd)
    table = []
    for variant, label, paper in ROWS:
        if variant not in wanted:
            continue
        res = train(
            row_config(cfg, variant), sets.train_set, sets.val_set, out / variant, resume=resume, device=device,
            init_checkpoint=init, init_part=part,
            command=f"{command} {shlex.join(['#', variant])}", preprocess={"input_width_px": sets.input_width_px},
            training_objects=sets.training_objects,
        )
        det = GraspDetector.from_checkpoint(res["best_path"], device=device).without_threshold()
        row = {"variant": variant, "row": label, "paper_cornell_percent": paper, "init": init,
               "init_part": part, "freeze": cfg.freeze, "presence_threshold": None,
               "tests": {}}
        for name, test_set in test_sets.items():
            scores = evaluate(det, test_set, device=device, measure_latency=True)
            row["tests"][name] = {
                "image_accuracy_percent": scores["image_accuracy"] * 100,
                "pair_accuracy_percent": scores["accuracy"] * 100,
                "miou_percent": scores["miou"] * 100,
                "latency_ms_median": scores.get("latency_ms_median"),
                "n_images": scores["n_images"],
            }
        table.append(row)
    out.mkdir(parents=True, exist_ok=True)
    (out / "table.json").write_text(json.dumps(table, indent=1))
    _print_table(table, list(test_sets))
    return 0


def _print_table(table: list[dict], tests: list[str]) -> None:
    """One line per row: the paper's Cornell figure, then image-wise and per-pair accuracy and mIoU per test set."""
    for i, name in enumerate(tests):
        print(f"test {chr(ord('A') + i)}: {name}")
    head = f"{'Table I row':<26} {'paper':>7}" + "".join(
        f" | {chr(ord('A') + i) + ' image':>7} {'pairs':>7} {'mIoU':>6}" for i in range(len(tests)))
    print(head)
    for r in table:
        cells = "".join(
            f" | {t['image_accuracy_percent']:6.2f}% {t['pair_accuracy_percent']:6.2f}% {t['miou_percent']:6.2f}"
            for t in (r["tests"][n] for n in tests))
        print(f"{r['row']:<26} {r['paper_cornell_percent']:6.2f}%{cells}")
