"""`cell ablation`: rerun the paper's Table I (attention and feature fusion switches)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

HELP = "rerun the Table I ablation: train each variant with one config, evaluate all on one test set"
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
    p.add_argument("--test", required=True, metavar="DIR", help="held-out dataset every variant is evaluated on")
    p.add_argument("--out", required=True, metavar="DIR", help="one sub-folder per variant, plus table.json")
    p.add_argument("--epochs", type=int, help="override the config's epochs for every variant")
    p.add_argument("--variants", nargs="+", choices=[r[0] for r in ROWS], help="a subset of rows (default: all)")
    p.add_argument("--device", default="auto", help="cpu, cuda, cuda:N or auto (default)")
    p.add_argument("--resume", action="store_true", help="continue each variant from its last.pt")


def run(args: argparse.Namespace) -> int:
    from cell.commands import train as train_cmd
    from cell.commands.eval import open_dataset
    from perception.detector import GraspDetector
    from perception.evaluate import evaluate

    out = Path(args.out)
    wanted = set(args.variants or [r[0] for r in ROWS])
    test_set = open_dataset(args.test, "all")
    device = train_cmd.resolve_device(args.device)
    table = []
    for variant, label, paper in ROWS:
        if variant not in wanted:
            continue
        targs = argparse.Namespace(
            config=args.config, data=args.data, out=str(out / variant), resume=args.resume, epochs=args.epochs,
            variant=variant, device=args.device, split="image", no_progress=False, init=None,
            argv=[*args.argv, "#", variant],
        )
        train_cmd.run(targs)
        det = GraspDetector.from_checkpoint(out / variant / "best.pt", device=device)
        res = evaluate(det, test_set, device=device, measure_latency=True)
        table.append({
            "variant": variant, "row": label, "paper_cornell_percent": paper,
            "image_accuracy_percent": res["image_accuracy"] * 100, "miou_percent": res["miou"] * 100,
            "latency_ms_median": res.get("latency_ms_median"),
        })
    out.mkdir(parents=True, exist_ok=True)
    (out / "table.json").write_text(json.dumps(table, indent=1))
    print(f"{'Table I row':<28} {'paper (Cornell)':>16} {'here':>8} {'mIoU':>7} {'latency ms':>11}")
    for r in table:
        lat = r["latency_ms_median"]
        print(f"{r['row']:<28} {r['paper_cornell_percent']:>15.2f}% {r['image_accuracy_percent']:>7.2f}% "
              f"{r['miou_percent']:>7.2f} {lat if lat is None else round(lat, 1)!s:>11}")
    return 0
