"""`cell train`: train the attention grasp network on Cornell-layout datasets."""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

HELP = "train the attention grasp network (checkpoints: state_dict + config + classes + metrics)"
EXAMPLE = (
    "cell train --config cell/configs/train-light.yaml --data data/synth-train-multi "
    "--data data/synth-train-single --out runs/light\n"
    "torchrun --nproc_per_node=4 -m cell.cli train --config cell/configs/train-vgg16.yaml "
    "--data data/cornell --out runs/vgg16 --device cuda"
)


@dataclass(frozen=True)
class TrainConfig:
    """A training configuration file (see cell/configs/train-*.yaml)."""

    model: dict[str, Any] = field(default_factory=lambda: {"backbone": "resnet18", "width": 0.5})
    epochs: int = field(default=10, metadata={"min": 1, "max": 10000})
    lr: float = field(default=1e-4, metadata={"gt": 0.0, "max": 1.0})
    lr_decay_per_epoch: float = field(default=8e-5, metadata={"min": 0.0, "max": 1.0})
    batch_size: int = field(default=1, metadata={"min": 1, "max": 4096})
    seed: int = 0
    input_size: int = field(default=480, metadata={"min": 32, "max": 4096})
    augment: bool = True
    num_workers: int = field(default=0, metadata={"min": 0, "max": 64})
    val_max_images: int = field(default=500, metadata={"min": 1})
    # Score loss: average the negatives on the target object apart from those off it (perception.loss).
    split_negatives: bool = False


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, metavar="FILE", help="training config YAML (cell/configs/train-*.yaml)")
    p.add_argument("--data", required=True, action="append", metavar="DIR",
                   help="dataset folder in the Cornell layout with splits/ (repeatable)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder for last.pt, best.pt, run.json")
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    p.add_argument("--init", metavar="CKPT", help="start from this checkpoint's weights with a fresh optimizer "
                                                  "(fine-tuning, e.g. at a lower lr)")
    p.add_argument("--epochs", type=int, help="override the config's epochs")
    p.add_argument("--variant", help="override model.variant (a Table I row: baseline_f3, attention_f3, "
                                     "fusion_c3, both_c4, both_c3)")
    p.add_argument("--device", default="auto", help="cpu, cuda, cuda:N or auto (default)")
    p.add_argument("--split", choices=("image", "object"), default="image",
                   help="which split lists of the datasets to train and validate on")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def load_train_config(path: str, epochs: int | None = None, variant: str | None = None) -> TrainConfig:
    import dataclasses

    from cell.config import read_yaml
    from cell.core.errors import ConfigError
    from cell.core.validate import from_data

    p = Path(path)
    data = read_yaml(p, "training config")
    cfg = from_data(TrainConfig, data, str(p))
    if epochs is not None:
        if epochs < 1:
            raise ConfigError(f"--epochs must be at least 1, got {epochs}")
        cfg = dataclasses.replace(cfg, epochs=epochs)
    if variant is not None:
        cfg = dataclasses.replace(cfg, model={**cfg.model, "variant": variant})
    return cfg


def resolve_device(name: str) -> str:
    import torch

    from cell.core.errors import ConfigError

    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"--device {name}: CUDA is not available on this machine; use --device cpu")
    if not (name == "cpu" or name.startswith("cuda")):
        raise ConfigError(f"--device {name!r}: expected cpu, cuda, cuda:N or auto")
    return name


def run(args: argparse.Namespace) -> int:
    import logging

    import numpy as np

    from cell.core.errors import PerceptionError
    from perception.datasets import CornellDataset
    from perception.datasets.concat import ConcatSamples
    from perception.model import resolve_config
    from perception.train import train

    # Per-epoch validation lines are part of what this command shows.
    logging.getLogger("perception.train").setLevel(logging.INFO)
    cfg = load_train_config(args.config, args.epochs, args.variant)
    resolve_config({**cfg.model, "n_classes": 2})  # a bad model section fails before any data is read
    device = resolve_device(args.device)
    train_parts, val_parts = [], []
    for d in args.data:
        if not (Path(d) / "splits" / f"{args.split}_train.txt").is_file():
            raise PerceptionError(
                f"{d}: no splits/{args.split}_train.txt; write the split lists with `cell dataset synth` "
                "or perception.datasets.make_splits"
            )
        train_parts.append(CornellDataset(d, split="train", split_kind=args.split))
        val_parts.append(CornellDataset(d, split="test", split_kind=args.split))
    train_set = ConcatSamples(train_parts)
    val_set = ConcatSamples(val_parts, limit=cfg.val_max_images, seed=cfg.seed)
    width = int(np.asarray(train_set[0].image).shape[1])
    # The object instances trained on: `cell eval` reports images of any other instance object-wise.
    training_objects = sorted(set().union(*(p.object_ids() for p in train_parts)))
    from cell.args import command_line

    command = command_line(args)
    res = train(
        cfg.model, train_set, val_set, args.out,
        epochs=cfg.epochs, lr=cfg.lr, lr_decay_per_epoch=cfg.lr_decay_per_epoch, batch_size=cfg.batch_size,
        seed=cfg.seed, resume=args.resume, device=device, command=command, progress=not args.no_progress,
        input_size=cfg.input_size, augment=cfg.augment, num_workers=cfg.num_workers,
        preprocess={"input_width_px": width}, init_checkpoint=args.init, training_objects=training_objects,
        split_negatives=cfg.split_negatives,
    )
    for rec in res["history"]:
        val = rec.get("val", {})
        print(f"epoch {rec['epoch']:>3}: loss {rec['train_loss'].get('total', float('nan')):.4f}, "
              f"validation image-wise {val.get('image_accuracy', float('nan')) * 100:.2f}%, "
              f"mIoU {val.get('miou', float('nan')) * 100:.1f}")
    print(f"checkpoints: {res['best_path']} (best), {res['last_path']} (last)")
    return 0
