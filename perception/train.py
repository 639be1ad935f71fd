"""Training of the attention grasp network (the paper's recipe, single process or torchrun DDP).

Choices, with the reasons:

* Attention at train time uses the ground-truth mask of the class that owns the grasps (teacher
  forcing): the grasp head learns from clean masks from the first step instead of from the
  random segmentation of an untrained head, and the segmentation head is trained by its own loss.
  The binarised mask carries no gradient either way (argmax), so nothing is lost. At inference
  the predicted mask takes its place. Each training view picks one target class at random among
  the classes owning a grasp; only that class's grasps are targets. Without attention every
  grasp of the image is a target (the head cannot know which object is asked for).
* Learning-rate decay: the paper gives "Adam, lr 1e-4, decay 8e-5 per epoch". We read it as the
  Keras-style time-based decay applied once per epoch: ``lr_e = lr_0 / (1 + d * e)`` with e the
  number of completed epochs, so lr falls by < 1 % over 100 epochs, i.e. a near-constant schedule.
  (Keras applies that formula per iteration; pass a larger ``lr_decay_per_epoch`` to approximate it.)
* Samples without a mask (``has_mask=False``): no segmentation loss (labels set to the ignore
  index), the attention mask is the whole image, and with a two-class list every grasp belongs to
  class 1.
* Validation accuracy is image-wise (`perception.evaluate`): an image counts when the top grasp for
  each class present in it matches a ground truth of that class (Jaccard > 0.25, angle < 30 deg).
  ``best.pt`` keeps the best such epoch; ``last.pt`` the latest (for ``resume``).
* A non-finite loss stops training with PerceptionError; checkpoints are only written at the end
  of an epoch whose weights are finite, so ``last.pt`` stays the last good one.
"""

from __future__ import annotations

import json
import logging
import math
import os
import platform
import random
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, Dataset, DistributedSampler, RandomSampler, SequentialSampler
from tqdm import tqdm

from cell.core.errors import PerceptionError
from perception.augment import crop, random_augment
from perception.checkpoint import load_checkpoint, load_state, save_checkpoint
from perception.evaluate import evaluate
from perception.loss import IGNORE_INDEX, grasp_net_loss
from perception.model import AttentionGraspNet, build_model, resolve_config
from perception.targets import class_grasps, encode_grasps

__all__ = ["GraspTrainingSet", "compute_loss", "lr_factor", "train"]

log = logging.getLogger(__name__)

LAST = "last.pt"
BEST = "best.pt"


def lr_factor(epoch: int, decay_per_epoch: float) -> float:
    """Multiplier of the base lr after ``epoch`` completed epochs: 1 / (1 + decay * epoch)."""
    return 1.0 / (1.0 + decay_per_epoch * epoch)


class GraspTrainingSet(Dataset):
    """Torch dataset over `Sample`s: augmentation, target-class choice and per-cell grasp targets.

    Items are dicts of tensors: ``image`` (3, S, S) float in [0, 1], ``mask`` (S, S) long
    (255 = ignore), ``target_class`` () long, ``attention_mask`` (S, S) float {0, 1}, ``score``
    (h, w) float, ``offsets`` (4, h, w) float, ``angle`` (h, w) long; S = ``input_size``.
    Randomness is a function of (seed, epoch, index), so a resumed run sees the same views.
    """

    def __init__(
        self,
        samples: Any,
        *,
        input_size: int,
        model_config: dict[str, Any],
        augment: bool = True,
        seed: int = 0,
    ) -> None:
        cfg = resolve_config(model_config)
        self.samples = samples
        self.input_size = int(input_size)
        self.n_classes = cfg["n_classes"]
        self.attention = cfg["attention"]
        self.stride = {"F3": 8, "C3": 8, "C4": 16}[cfg["grasp_level"]]
        self.size_ref_px = cfg["size_ref_px"]
        self.n_angle_classes = cfg["n_angle_classes"]
        self.augment = augment
        self.seed = int(seed)
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """Select the augmentation draw of an epoch."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        rng = np.random.default_rng([self.seed, self.epoch, int(i)])
        s = self.samples[i]
        s = random_augment(s, self.input_size, rng) if self.augment else crop(s, self.input_size, "center")
        by_class = class_grasps(s, self.n_classes)
        mask = s.mask.astype(np.int64)
        if int(mask.max(initial=0)) >= self.n_classes:
            raise PerceptionError(
                f"sample {s.key!r} has mask id {int(mask.max())} but the model has n_classes={self.n_classes}"
            )
        if self.attention:
            owners = sorted(by_class)
            present = [int(c) for c in np.unique(mask) if c != 0]
            if owners:
                target = int(owners[int(rng.integers(len(owners)))])
            elif present:
                target = int(present[int(rng.integers(len(present)))])
            else:
                target = 0
            grasps = by_class.get(target, [])
            if not s.has_mask:
                att = np.ones(mask.shape, np.float32)
            else:
                att = ((mask == target) & (target > 0)).astype(np.float32)
        else:
            target = 0
            grasps = list(s.grasps)
            att = np.ones(mask.shape, np.float32)
        if not s.has_mask:
            mask[:] = IGNORE_INDEX
        H, W = mask.shape
        enc = encode_grasps(
            grasps,
            height=H,
            width=W,
            stride=self.stride,
            size_ref_px=self.size_ref_px,
            n_angle_classes=self.n_angle_classes,
        )
        image = torch.from_numpy(np.ascontiguousarray(s.image)).permute(2, 0, 1).float().div_(255.0)
        return {
            "image": image,
            "mask": torch.from_numpy(mask),
            "target_class": torch.tensor(target, dtype=torch.long),
            "attention_mask": torch.from_numpy(att),
            "score": torch.from_numpy(enc["score"]),
            "offsets": torch.from_numpy(enc["offsets"]),
            "angle": torch.from_numpy(enc["angle"]),
        }


def compute_loss(
    outputs: dict[str, torch.Tensor], batch: dict[str, torch.Tensor], **options: Any
) -> tuple[torch.Tensor, dict]:
    """The training loss of one batch (module-level so tests can wrap it); ``options`` go to
    `grasp_net_loss` (``split_negatives``)."""
    return grasp_net_loss(outputs, batch, **options)


def _seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _dist_setup(device: str | torch.device) -> tuple[bool, int, int, torch.device]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    device = torch.device(device)
    if world <= 1:
        return False, 0, 1, device
    if not dist.is_initialized():
        backend = "nccl" if device.type == "cuda" else "gloo"
        dist.init_process_group(backend=backend)
    rank = dist.get_rank()
    if device.type == "cuda":
        local = int(os.environ.get("LOCAL_RANK", "0"))
        torch.cuda.set_device(local)
        device = torch.device("cuda", local)
    return True, rank, dist.get_world_size(), device


def _write_run_info(out_dir: Path, info: dict[str, Any]) -> None:
    info = dict(info)
    info["versions"] = {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "numpy": np.__version__,
    }
    tmp = out_dir / ".run.json.tmp"
    tmp.write_text(json.dumps(info, indent=2, default=str))
    os.replace(tmp, out_dir / "run.json")


def _all_finite(model: torch.nn.Module) -> bool:
    return all(bool(torch.isfinite(p).all()) for p in model.parameters())


def train(
    model_cfg: dict[str, Any],
    train_set: Any,
    val_set: Any,
    out_dir: str | Path,
    *,
    epochs: int,
    lr: float = 1e-4,
    lr_decay_per_epoch: float = 8e-5,
    batch_size: int = 1,
    seed: int = 0,
    resume: bool = False,
    device: str | torch.device = "cpu",
    command: str = "",
    progress: bool = True,
    input_size: int = 480,
    augment: bool = True,
    num_workers: int = 0,
    preprocess: dict[str, Any] | None = None,
    init_checkpoint: str | Path | None = None,
    training_objects: Sequence[str] | None = None,
    split_negatives: bool = False,
) -> dict[str, Any]:
    """Train, validate each epoch, write ``last.pt``/``best.pt`` and ``run.json`` into out_dir.

    model_cfg: see `perception.model.resolve_config`; ``n_classes`` defaults to the number of
    ``train_set.class_names``. train_set / val_set: datasets of `Sample` with ``class_names``
    (val_set may be None: best.pt then follows the lowest training loss). Under torchrun
    (``WORLD_SIZE`` > 1) the data is sharded with a DistributedSampler and the model wrapped in
    DistributedDataParallel; rank 0 validates and writes. AMP (float16) is used on CUDA.
    ``init_checkpoint``: start from that checkpoint's weights (same architecture and classes) with a
    fresh optimizer, e.g. to fine-tune at a lower learning rate; ignored when resuming.
    ``training_objects``: object ids of the training data, recorded in the checkpoints.
    ``split_negatives``: weigh the negatives on the target object apart from the rest in the score
    loss (see `perception.loss`); only with attention, where the two differ.
    Returns ``{"history": [per-epoch dicts], "best": metric, "best_path", "last_path", "epochs_run"}``.
    """
    if epochs < 1:
        raise PerceptionError(f"epochs must be >= 1, got {epochs}")
    if batch_size < 1:
        raise PerceptionError(f"batch_size must be >= 1, got {batch_size}")
    class_names = [str(n) for n in getattr(train_set, "class_names", [])]
    if not class_names:
        raise PerceptionError("train_set needs class_names (index 0 = background)")
    if val_set is not None and list(getattr(val_set, "class_names", class_names)) != class_names:
        raise PerceptionError(
            f"train and validation class lists differ: {class_names} vs {list(val_set.class_names)}"
        )
    if len(train_set) == 0:
        raise PerceptionError("train_set is empty")
    cfg = dict(model_cfg)
    cfg.setdefault("n_classes", len(class_names))
    cfg = resolve_config(cfg)
    if cfg["n_classes"] != len(class_names):
        raise PerceptionError(
            f"model_cfg n_classes={cfg['n_classes']} but the dataset has {len(class_names)}: {class_names}"
        )

    distributed, rank, world, device = _dist_setup(device)
    out_dir = Path(out_dir)
    last_path, best_path = out_dir / LAST, out_dir / BEST
    try:
        return _train(
            cfg,
            class_names,
            train_set,
            val_set,
            out_dir,
            last_path,
            best_path,
            epochs=epochs,
            lr=lr,
            decay=lr_decay_per_epoch,
            batch_size=batch_size,
            seed=seed,
            resume=resume,
            device=device,
            command=command,
            progress=progress,
            input_size=input_size,
            augment=augment,
            num_workers=num_workers,
            preprocess=preprocess,
            init_checkpoint=init_checkpoint,
            training_objects=training_objects,
            loss_options={"split_negatives": bool(split_negatives and cfg["attention"])},
            distributed=distributed,
            rank=rank,
            world=world,
        )
    finally:
        if distributed and dist.is_initialized():
            dist.destroy_process_group()


def _train(
    cfg: dict[str, Any],
    class_names: Sequence[str],
    train_set: Any,
    val_set: Any,
    out_dir: Path,
    last_path: Path,
    best_path: Path,
    *,
    epochs: int,
    lr: float,
    decay: float,
    batch_size: int,
    seed: int,
    resume: bool,
    device: torch.device,
    command: str,
    progress: bool,
    input_size: int,
    augment: bool,
    num_workers: int,
    preprocess: dict[str, Any] | None,
    init_checkpoint: str | Path | None,
    training_objects: Sequence[str] | None,
    loss_options: dict[str, Any],
    distributed: bool,
    rank: int,
    world: int,
) -> dict[str, Any]:
    _seed_everything(seed + rank)
    model: torch.nn.Module = build_model(cfg).to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=lr)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda e: lr_factor(e, decay))
    use_amp = device.type == "cuda"
    scaler = torch.amp.GradScaler("cuda", enabled=use_amp)

    start_epoch, best, history = 0, -math.inf, []
    if resume and last_path.is_file():
        ckpt = load_checkpoint(
            last_path, expected_config=cfg, expected_class_names=class_names, map_location=device
        )
        load_state(model, ckpt["state_dict"], where=str(last_path))
        if "optimizer" in ckpt:
            optimizer.load_state_dict(ckpt["optimizer"])
        if "scheduler" in ckpt:
            scheduler.load_state_dict(ckpt["scheduler"])
        if "scaler" in ckpt and use_amp:
            scaler.load_state_dict(ckpt["scaler"])
        start_epoch = int(ckpt["epoch"])
        best = float(ckpt["metrics"].get("best", -math.inf))
        history = list(ckpt["metrics"].get("history", []))
        log.info("resuming from %s at epoch %d", last_path, start_epoch)
    elif resume:
        log.info("resume asked but %s does not exist; starting from scratch", last_path)
    if init_checkpoint is not None and start_epoch == 0:
        init = load_checkpoint(
            init_checkpoint, expected_config=cfg, expected_class_names=class_names, map_location=device
        )
        load_state(model, init["state_dict"], where=str(init_checkpoint))
        log.info("starting from the weights of %s (epoch %s)", init_checkpoint, init["epoch"])

    if rank == 0:
        out_dir.mkdir(parents=True, exist_ok=True)
        _write_run_info(
            out_dir,
            {
                "command": command,
                "model_config": cfg,
                "class_names": list(class_names),
                "seed": seed,
                "epochs": epochs,
                "lr": lr,
                "lr_decay_per_epoch": decay,
                "batch_size": batch_size,
                "input_size": input_size,
                "augment": augment,
                "world_size": world,
                "device": str(device),
                "train_size": len(train_set),
                "val_size": None if val_set is None else len(val_set),
                "resumed_at_epoch": start_epoch,
            },
        )

    net: AttentionGraspNet = model  # the bare module, for evaluation and saving
    if distributed:
        model = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None
        )

    ds = GraspTrainingSet(train_set, input_size=input_size, model_config=cfg, augment=augment, seed=seed)
    sampler = (
        DistributedSampler(ds, num_replicas=world, rank=rank, shuffle=True, seed=seed)
        if distributed
        else None
    )

    for epoch in range(start_epoch, epochs):
        ds.set_epoch(epoch)
        if sampler is not None:
            sampler.set_epoch(epoch)
            epoch_sampler = sampler
        elif len(ds) > 1:
            epoch_sampler = RandomSampler(ds, generator=torch.Generator().manual_seed(seed * 100003 + epoch))
        else:
            epoch_sampler = SequentialSampler(ds)
        loader = DataLoader(
            ds,
            batch_size=batch_size,
            sampler=epoch_sampler,
            num_workers=num_workers,
            pin_memory=device.type == "cuda",
            drop_last=False,
        )
        model.train()
        sums: dict[str, float] = {}
        n_steps = 0
        bar = tqdm(
            loader,
            desc=f"epoch {epoch + 1}/{epochs}",
            disable=not progress or rank != 0,
            leave=False,
            dynamic_ncols=True,
        )
        for step, batch in enumerate(bar):
            batch = {k: v.to(device, non_blocking=True) for k, v in batch.items()}
            with torch.autocast(device_type=device.type, dtype=torch.float16, enabled=use_amp):
                outputs = model(
                    batch["image"], batch["target_class"], batch["attention_mask"] if net.attention else None
                )
            loss, parts = compute_loss(outputs, batch, **loss_options)
            check = loss.detach().float().reshape(1).clone()
            if distributed:
                dist.all_reduce(check)
            if not bool(torch.isfinite(check).all()):
                raise PerceptionError(
                    f"training loss became {float(check[0])} at epoch {epoch + 1}, step {step + 1} "
                    f"(parts {parts}); stopped. The last good checkpoint is kept at {last_path} "
                    f"(if an epoch finished); lower lr={lr} or check the data"
                )
            optimizer.zero_grad(set_to_none=True)
            scaler.scale(loss).backward()
            scaler.step(optimizer)
            scaler.update()
            n_steps += 1
            for k, v in parts.items():
                sums[k] = sums.get(k, 0.0) + v
            bar.set_postfix(loss=f"{parts['total']:.4f}", lr=f"{optimizer.param_groups[0]['lr']:.2e}")
        bar.close()
        scheduler.step()
        train_loss = {k: v / max(n_steps, 1) for k, v in sums.items()}
        if not _all_finite(net):
            raise PerceptionError(
                f"weights became non-finite in epoch {epoch + 1}; stopped without saving. The last good "
                f"checkpoint is kept at {last_path}"
            )

        record: dict[str, Any] = {
            "epoch": epoch + 1,
            "train_loss": train_loss,
            "lr": optimizer.param_groups[0]["lr"],
        }
        if rank == 0:
            if val_set is not None and len(val_set) > 0:
                val = evaluate(
                    net,
                    val_set,
                    class_names=class_names,
                    device=device,
                    progress=False,
                    measure_latency=False,
                )
                record["val"] = {k: val[k] for k in ("image_accuracy", "accuracy", "miou")}
                metric = float(val["image_accuracy"])
            else:
                metric = -float(train_loss.get("total", math.inf))
            improved = metric > best
            best = max(best, metric)
            history.append(record)
            metrics = {"best": best, "current": metric, "history": history}
            if "val" in record:
                metrics["val"] = val  # the full table of this epoch (thresholds, per class, mIoU)
            state = {
                "optimizer": optimizer.state_dict(),
                "scheduler": scheduler.state_dict(),
                "scaler": scaler.state_dict() if use_amp else None,
            }
            common = {"model": net, "class_names": class_names, "metrics": metrics, "command": command,
                      "seed": seed, "epoch": epoch + 1, "preprocess": preprocess,
                      "training_objects": training_objects}
            save_checkpoint(last_path, **common, **state)  # last.pt also holds what resuming needs
            if improved:
                save_checkpoint(best_path, **common)
            log.info(
                "epoch %d/%d: loss %.4f, val metric %.4f (best %.4f)",
                epoch + 1,
                epochs,
                train_loss.get("total", math.nan),
                metric,
                best,
            )
        if distributed:
            dist.barrier()
    return {
        "history": history,
        "best": best,
        "best_path": best_path,
        "last_path": last_path,
        "epochs_run": epochs - start_epoch,
    }
