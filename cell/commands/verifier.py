"""`cell verifier`: train a detection checkpoint's crop verifier (`perception.verifier`) on its training folders,
write the checkpoint with it, and choose the presence threshold again on held-out data."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

HELP = ("train a crop verifier for a detection checkpoint (a second look at each detection's class), then choose "
        "its presence threshold on held-out data")
EXAMPLE = (
    "cell verifier --checkpoint runs/focus/epoch2.pt --data data/fam-train-single --data data/fam-train-multi "
    "--choose data/fam-val-mixed3 --out runs/verifier/families-rgbd.pt"
)

DEFAULT_EPOCHS = 8
DEFAULT_DETECTIONS = 600


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", required=True, metavar="CKPT", help="the detection checkpoint to verify")
    p.add_argument("--data", required=True, action="append", metavar="DIR",
                   help="a folder the checkpoint was trained on, with masks (and depth for RGB-D; repeatable)")
    p.add_argument("--out", required=True, metavar="FILE", help="the checkpoint to write, with the verifier")
    p.add_argument("--choose", metavar="DIR",
                   help="held-out images with masks to choose the presence threshold on (not a test set you report); "
                        "without it the written checkpoint has no threshold")
    p.add_argument("--epochs", type=int, default=DEFAULT_EPOCHS, help=f"training epochs (default {DEFAULT_EPOCHS})")
    p.add_argument("--detections", type=int, default=DEFAULT_DETECTIONS, metavar="N",
                   help=f"images per folder whose detections are cropped too (default {DEFAULT_DETECTIONS})")
    p.add_argument("--seed", type=int, default=0, help="seed of the crop sampling and training (default 0)")
    p.add_argument("--max-false-per-100", type=float, metavar="F",
                   help="with --choose: false detections allowed per 100 images (default 1)")
    p.add_argument("--resume", action="store_true", help="continue an interrupted run from OUT.partial")
    p.add_argument("--no-progress", action="store_true", help="no progress bar while choosing the threshold")


def main(args: argparse.Namespace) -> int:
    from cell.args import command_line

    return run(args.checkpoint, args.data, args.out, choose=args.choose, epochs=args.epochs,
               detections=args.detections, seed=args.seed, max_false_per_100=args.max_false_per_100,
               resume=args.resume, progress=not args.no_progress, command=command_line(args))


def run(
    checkpoint: str | Path,
    data: Sequence[str],
    out: str | Path,
    *,
    choose: str | None = None,
    epochs: int = DEFAULT_EPOCHS,
    detections: int = DEFAULT_DETECTIONS,
    seed: int = 0,
    max_false_per_100: float | None = None,
    resume: bool = False,
    progress: bool = True,
    command: str = "",
) -> int:
    """Gather crops of `data` with the detector of `checkpoint`, train a verifier, write `out` with it and (with
    `choose`) its presence threshold. The training state is kept in OUT.partial after every epoch."""
    import torch

    from cell.core.errors import PerceptionError
    from perception.calibrate import MAX_FALSE_PER_100_IMAGES, choose_threshold
    from perception.checkpoint import save_state, store_detection, with_verifier
    from perception.datasets import open_dataset
    from perception.detector import GraspDetector
    from perception.evaluate import collect
    from perception.verifier import CropVerifier, gather_crops, train_verifier

    if epochs < 1:
        raise PerceptionError(f"--epochs must be at least 1, got {epochs}")
    if detections < 0:
        raise PerceptionError(f"--detections must be 0 or more, got {detections}")
    out = Path(out)
    if out.resolve() == Path(checkpoint).resolve():
        raise PerceptionError("--out must differ from --checkpoint: the verifier is written to a new checkpoint")
    partial = out.with_name(out.name + ".partial")
    state = None
    if resume:
        if not partial.is_file():
            raise PerceptionError(f"nothing to resume: {str(partial)!r} does not exist; run without --resume")
        try:
            state = torch.load(partial, map_location="cpu", weights_only=True)
        except Exception as exc:  # a damaged file: torch raises many types
            raise PerceptionError(f"{str(partial)!r} is damaged ({type(exc).__name__}); run without --resume") from exc
        if state.get("seed") != seed or state.get("data") != [str(d) for d in data]:
            raise PerceptionError(
                f"{str(partial)!r} was run with --seed {state.get('seed')} on {state.get('data')}; give the same "
                "--data and --seed to resume, or run without --resume"
            )
    elif partial.exists():
        raise PerceptionError(
            f"{str(partial)!r} holds an interrupted run: continue it with --resume, or delete it to start afresh"
        )

    det = GraspDetector.from_checkpoint(checkpoint)
    det.verifier = None  # the crops are the segmentation's own detections
    rgbd = det.needs_depth
    sets = []
    for d in data:
        ds = open_dataset(d, "all", load_depth=rgbd)
        width = ds[0].image.shape[1] if len(ds) else None
        if det.input_width_px and width != det.input_width_px:
            raise PerceptionError(
                f"{d}: images are {width} px wide, the checkpoint's network input {det.input_width_px} px; give the "
                "folders it was trained on (the verifier crops in network-input pixels)"
            )
        sets.append(ds)
    print(f"cropping the objects of {len(sets)} folders (and the detections on up to {detections} images of each)")
    crops = gather_crops(det, sets, detections_per_dataset=detections, seed=seed, rgbd=rgbd, progress=print)
    print(f"{len(crops)} crops, per class {crops.counts(len(det.class_names))}")
    torch.manual_seed(seed)  # the verifier's first weights: the same command trains the same verifier
    verifier = CropVerifier(len(det.class_names), input="rgbd" if rgbd else "rgb")

    def on_epoch(epoch: int, metrics: dict, st: dict) -> None:
        save_state(partial, {**st, "seed": seed, "data": [str(d) for d in data]})
        print(f"epoch {epoch}/{epochs}: loss {metrics['loss']:.3f}, accuracy {metrics['train_accuracy'] * 100:.1f}% "
            f"on augmented crops ({metrics['seconds']:.0f} s)")

    logging.getLogger("perception.verifier").setLevel(logging.WARNING)
    try:
        metrics = train_verifier(crops, verifier, epochs=epochs, seed=seed, state=state, on_epoch=on_epoch)
    except KeyboardInterrupt:
        kept = "its finished epochs are kept in " + repr(str(partial)) if partial.exists() else "no epoch had finished"
        print(f"cell: interrupted; {kept}: run the same command with --resume", file=sys.stderr)
        return 130
    with_verifier(checkpoint, out, {"config": verifier.config, "state_dict": verifier.state_dict(),
                                    "metrics": {**metrics, "per_class_crops": crops.counts(len(det.class_names))},
                                    "command": command})
    partial.unlink(missing_ok=True)
    print(f"wrote {out} (the detector of {checkpoint} with its crop verifier)")
    if choose is None:
        print("no --choose: the checkpoint has no presence threshold and reports every detection; choose one with "
              f"`cell eval --checkpoint {out} --data HELD_OUT --set-threshold`")
        return 0
    verified = GraspDetector.from_checkpoint(out)
    ds = open_dataset(choose, "all", load_depth=rgbd)
    limit = MAX_FALSE_PER_100_IMAGES if max_false_per_100 is None else max_false_per_100
    cal = choose_threshold(collect(verified, ds, progress=progress), limit, data=f"{choose} (all)")
    store_detection(out, cal.to_dict())
    print(f"stored in {out}: {cal.describe()}")
    return 0
