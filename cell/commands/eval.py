"""`cell eval`: the rectangle metric (the paper's Tables III and IV), mIoU, per-class accuracy, latency."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

HELP = "evaluate a checkpoint: accuracy at Jaccard 0.20-0.35 and angle 10-30 deg, mIoU, per class, latency"
EXAMPLE = (
    "cell eval --checkpoint runs/light/best.pt --data data/synth-test-single\n"
    "cell eval --data data/cornell --split object --json   # the shipped checkpoint"
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", metavar="CKPT", help="checkpoint file (default: the shipped one)")
    p.add_argument("--data", required=True, metavar="DIR", help="dataset folder (Cornell or OCID_grasp layout)")
    p.add_argument("--split", choices=("all", "image", "object"), default="all",
                   help="evaluate every image (default) or the test list of the image-/object-wise split")
    p.add_argument("--max-images", type=int, help="evaluate at most this many images")
    p.add_argument("--device", default="cpu", help="cpu (default), cuda or cuda:N")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def main(args: argparse.Namespace) -> int:
    return run(args.checkpoint, args.data, split=args.split, max_images=args.max_images, device=args.device,
               as_json=args.json)


def run(
    checkpoint: str | Path | None,
    data: str,
    *,
    split: str = "all",
    max_images: int | None = None,
    device: str = "cpu",
    as_json: bool = False,
) -> int:
    """Evaluate `checkpoint` (None: the shipped one) on the dataset folder `data` and print the tables
    (or one JSON object)."""
    from cell.config import shipped_checkpoint_path
    from perception.datasets import open_dataset
    from perception.detector import GraspDetector
    from perception.device import resolve_device
    from perception.evaluate import evaluate

    ckpt = Path(checkpoint) if checkpoint else shipped_checkpoint_path()
    device = resolve_device(device)
    det = GraspDetector.from_checkpoint(ckpt, device=device)
    ds = open_dataset(data, split)
    res = evaluate(det, ds, device=device, progress=not as_json, max_images=max_images)
    res["checkpoint"] = str(ckpt)
    res["data"] = str(data)
    res["split"] = split
    if as_json:
        print(json.dumps(res, default=float))
        return 0
    print(f"checkpoint {ckpt} ({det.describe()})")
    print(f"data       {data} ({split}), {res['n_images']} images, {res['n_pairs']} (image, class) pairs")
    print(f"image-wise accuracy (J 0.25, 30 deg): {res['image_accuracy'] * 100:.2f}%")
    inst = res.get("by_instance")
    if inst:
        seen, unseen = inst["seen"], inst["unseen"]
        print(f"  instances seen in training:   {_pct(seen['image_accuracy'])} of {seen['images']} images")
        print(f"  unseen (object-wise):         {_pct(unseen['image_accuracy'])} of {unseen['images']} images")
    print("accuracy at Jaccard (angle 30 deg):  " + "  ".join(
        f"{k}: {v * 100:.2f}%" for k, v in res["accuracy_jaccard"].items()))
    print("accuracy at angle (Jaccard 0.25):    " + "  ".join(
        f"{k} deg: {v * 100:.2f}%" for k, v in res["accuracy_angle"].items()))
    print(f"segmentation mIoU: {res['miou'] * 100:.2f} (objects only {res['miou_objects'] * 100:.2f})")
    print("per class:")
    for name, acc in res["per_class_accuracy"].items():
        print(f"  {name:<16} {acc * 100:6.2f}%")
    if res.get("latency_ms_median") is not None:
        print(f"latency median {res['latency_ms_median']:.1f} ms per image on {device}")
    return 0


def _pct(x: float) -> str:
    return "n/a" if x != x else f"{x * 100:.2f}%"
