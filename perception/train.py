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
  ``best.pt`` keeps the best such epoch (with ``best_by: recall_at_threshold``, the epoch finding most of the
  validation objects at the presence threshold chosen there, as below); ``last.pt`` the latest (for
  ``resume``); with ``keep_epochs``, ``epoch<N>.pt`` each epoch's weights.
* A non-finite loss stops training with PerceptionError; checkpoints are only written at the end
  of an epoch whose weights are finite, so ``last.pt`` stays the last good one.
* At the end, the detection presence threshold of ``best.pt`` is chosen on the validation set
  (`perception.calibrate`: at most 1 false detection per 100 images of classes an image does not hold)
  and stored in it, so that the detector reports no class absent from the image. Without masks in the
  validation data (nothing to count false detections against) best.pt is left without one, saying so.
"""

from __future__ import annotations

import json
import logging
import math
import os
import random
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, Dataset, DistributedSampler, RandomSampler, SequentialSampler
from tqdm import tqdm

from cell.core.errors import PerceptionError
from cell.core.provenance import versions
from cell.core.validate import to_data
from perception.augment import crop, random_augment
from perception.checkpoint import (
    check_compatible,
    load_checkpoint,
    load_state,
    model_from_checkpoint,
    recorded_training_objects,
    save_checkpoint,
    store_detection,
)
from perception.config import TrainConfig
from perception.evaluate import as_detector, collect, summarise
from perception.loss import IGNORE_INDEX, grasp_net_loss
from perception.model import PARTS, AttentionGraspNet, build_model, resolve_config
from perception.targets import class_grasps, encode_grasps

__all__ = ["GraspTrainingSet", "check_start", "compute_loss", "lr_factor", "train"]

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
    (h, w) float, ``offsets`` (4, h, w) float, ``angle`` (h, w) long; S = ``input_size``; for an RGB-D
    model (``input: rgbd``) also ``depth`` (S, S) float metres, NaN where unknown.
    Randomness is a function of (seed, epoch, index), so a resumed run sees the same views.
    """

    def __init__(
        self,
        samples: Any,
        *,
        input_size: int,
        model_config: dict[str, Any],
        augment: bool = True,
        sensor_effects: bool = False,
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
        self.needs_depth = cfg["input"] == "rgbd"
        self.augment = augment
        self.sensor_effects = bool(sensor_effects)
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
        s = (
            random_augment(s, self.input_size, rng, sensor=self.sensor_effects)
            if self.augment
            else crop(s, self.input_size, "center")
        )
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
        extra = {}
        if self.needs_depth:
            if s.depth_m is None:
                raise PerceptionError(_no_depth(s.key))
            extra["depth"] = torch.from_numpy(np.ascontiguousarray(s.depth_m, dtype=np.float32))
        return {
            **extra,
            "image": image,
            "mask": torch.from_numpy(mask),
            "target_class": torch.tensor(target, dtype=torch.long),
            "attention_mask": torch.from_numpy(att),
            "score": torch.from_numpy(enc["score"]),
            "offsets": torch.from_numpy(enc["offsets"]),
            "angle": torch.from_numpy(enc["angle"]),
        }


def _no_depth(key: str) -> str:
    return (
        f"the model takes RGB-D input (model.input: rgbd) but sample {key!r} has no depth; give every image "
        "its depth (Cornell layout: pcdNNNNd.tiff or the pcdNNNN.txt point cloud, as `cell dataset synth` "
        "writes; OCID_grasp: depth/) or train with model.input: rgb"
    )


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


def _all_finite(model: torch.nn.Module) -> bool:
    return all(bool(torch.isfinite(p).all()) for p in model.parameters())


def train(
    cfg: TrainConfig,
    train_set: Any,
    val_set: Any,
    out_dir: str | Path,
    *,
    resume: bool = False,
    init_checkpoint: str | Path | None = None,
    init_part: str | None = None,
    device: str | torch.device = "cpu",
    command: str = "",
    progress: bool = True,
    preprocess: dict[str, Any] | None = None,
    training_objects: Sequence[str] | None = None,
) -> dict[str, Any]:
    """Train with the settings of `cfg`, validate each epoch, write ``last.pt``/``best.pt`` and ``run.json``
    into out_dir.

    cfg.model: see `perception.model.resolve_config`; ``n_classes`` defaults to the number of
    ``train_set.class_names``. train_set / val_set: datasets of `Sample` with ``class_names``
    (val_set may be None: best.pt then follows the lowest training loss). Under torchrun
    (``WORLD_SIZE`` > 1) the data is sharded with a DistributedSampler and the model wrapped in
    DistributedDataParallel; rank 0 validates and writes. AMP (float16) is used on CUDA.
    ``resume``: continue from out_dir/last.pt when it exists. ``init_checkpoint``: start from that
    checkpoint's weights (same architecture and classes) with a fresh optimizer, e.g. to fine-tune at a
    lower learning rate; ignored when resuming. ``init_part`` ("backbone" or "segmentation", see
    `perception.model.PARTS`): take only that part's weights from it, the rest starting fresh (only the
    keys shaping that part must match), as the paper starts every Table I row from one pretrained
    backbone; ``cfg.freeze`` may then keep that part as loaded. ``command``: the command line, recorded in the
    checkpoints and run.json. ``preprocess`` (e.g. ``{"input_width_px": 320}``) and ``training_objects``
    (the object ids of the training data; with ``init_checkpoint`` or ``resume`` together with those the
    earlier checkpoint records) are recorded in the checkpoints for the detector and `cell eval`.
    ``cfg.split_negatives`` applies only with attention, where the two kinds of negatives differ.
    Returns ``{"history": [per-epoch dicts], "best": metric, "best_path", "last_path", "epochs_run"}``.
    """
    if not isinstance(cfg, TrainConfig):
        raise PerceptionError(
            f"train() takes a perception.config.TrainConfig, got {type(cfg).__name__}; build one with "
            "TrainConfig(model={...}, epochs=..., ...)"
        )
    model_cfg, class_names = _check_data(cfg, train_set, val_set)
    check_start(cfg, init_checkpoint, init_part, resumed=resume and (Path(out_dir) / LAST).is_file())
    distributed, rank, world, device = _dist_setup(device)
    run = _Run(
        cfg=cfg, model_cfg=model_cfg, class_names=class_names, out_dir=Path(out_dir), device=device,
        distributed=distributed, rank=rank, world=world, command=command, progress=progress,
        preprocess=preprocess, training_objects=training_objects,
        loss_options={
            "split_negatives": bool(cfg.split_negatives and model_cfg["attention"]),
            "seg_object_weight": cfg.seg_object_weight,
            "seg_hard_fraction": cfg.seg_hard_fraction,
        },
    )
    try:
        return _train(
            run, train_set, val_set, resume=resume, init_checkpoint=init_checkpoint,
            init_part=init_part,
        )
    finally:
        if distributed and dist.is_initialized():
            dist.destroy_process_group()


@dataclass(frozen=True)
class _Run:
    """What one training run is given and where it writes; fixed for the whole run."""

    cfg: TrainConfig
    model_cfg: dict[str, Any]  # resolved (`resolve_config`), n_classes from the data
    class_names: list[str]
    out_dir: Path
    device: torch.device
    distributed: bool
    rank: int
    world: int
    command: str
    progress: bool
    preprocess: dict[str, Any] | None
    training_objects: Sequence[str] | None
    loss_options: dict[str, Any]

    @property
    def last_path(self) -> Path:
        return self.out_dir / LAST

    @property
    def best_path(self) -> Path:
        return self.out_dir / BEST

    @property
    def use_amp(self) -> bool:
        return self.device.type == "cuda"


@dataclass
class _Optimisation:
    """The bare model (evaluated and saved) and what updates it."""

    net: AttentionGraspNet
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LambdaLR
    scaler: torch.amp.GradScaler

    def state(self, use_amp: bool) -> dict[str, Any]:
        """What resuming needs besides the weights."""
        return {
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "scaler": self.scaler.state_dict() if use_amp else None,
        }


@dataclass
class _Progress:
    """Where the run stands: the first epoch still to run, the best metric so far, one record per epoch."""

    start_epoch: int = 0
    best: float = -math.inf
    history: list[dict[str, Any]] = field(default_factory=list)


def _train(
    run: _Run, train_set: Any, val_set: Any, *, resume: bool, init_checkpoint: str | Path | None,
    init_part: str | None,
) -> dict:
    _seed_everything(run.cfg.seed + run.rank)
    opt = _build_optimisation(run)
    progress, earlier = _resume(run, opt) if resume else (_Progress(), None)
    if init_checkpoint is not None and progress.start_epoch == 0:
        earlier = _start_from(run, opt, init_checkpoint, part=init_part)
    if earlier is not None:
        run = replace(run, training_objects=_objects_seen(run.training_objects, earlier))
    if run.rank == 0:
        _write_run_info(run, train_set, val_set, progress.start_epoch)
    model = _distributed(run, opt.net)
    views, sampler = _training_views(run, train_set)
    for epoch in range(progress.start_epoch, run.cfg.epochs):
        loader = _epoch_loader(run, views, sampler, epoch)
        train_loss = _train_epoch(run, opt, model, loader, epoch)
        if run.rank == 0:
            _end_epoch(run, opt, progress, val_set, epoch, train_loss)
        if run.distributed:
            dist.barrier()
    detection = _calibrate_best(run, val_set) if run.rank == 0 else None
    return {
        "history": progress.history,
        "best": progress.best,
        "best_path": run.best_path,
        "last_path": run.last_path,
        "epochs_run": run.cfg.epochs - progress.start_epoch,
        "detection": detection,
    }


def _calibrate_best(run: _Run, val_set: Any) -> dict[str, Any] | None:
    """Choose best.pt's presence threshold on the validation set and store it there; None (logged) when the
    validation data cannot tell false detections (no set, no masks, or every image holds every class)."""
    from perception.calibrate import calibrate_scores  # it builds on evaluate, as this module does

    if val_set is None or len(val_set) == 0 or not run.best_path.is_file():
        log.warning("no validation set: %s gets no presence threshold and reports every detection", run.best_path)
        return None
    net, _ = model_from_checkpoint(run.best_path, device=run.device)
    try:
        cal = calibrate_scores(net, val_set, class_names=run.class_names, device=run.device,
                               data="the validation split of the training data")
    except PerceptionError as exc:
        log.warning("%s gets no presence threshold and reports every detection: %s", run.best_path, exc)
        return None
    store_detection(run.best_path, cal.to_dict())
    log.info("%s: %s", run.best_path, cal.describe())
    return cal.to_dict()


# --- set-up ---------------------------------------------------------------------------------------


def _check_data(cfg: TrainConfig, train_set: Any, val_set: Any) -> tuple[dict[str, Any], list[str]]:
    """The resolved model config and the class names, after checking that the data fits them."""
    class_names = [str(n) for n in getattr(train_set, "class_names", [])]
    if not class_names:
        raise PerceptionError("train_set needs class_names (index 0 = background)")
    if val_set is not None and list(getattr(val_set, "class_names", class_names)) != class_names:
        raise PerceptionError(
            f"train and validation class lists differ: {class_names} vs {list(val_set.class_names)}"
        )
    if len(train_set) == 0:
        raise PerceptionError("train_set is empty")
    model_cfg = resolve_config({"n_classes": len(class_names), **cfg.model})
    if model_cfg["input"] == "rgbd":
        # One clear line before any training, not a failure deep inside the first epoch.
        for data in (train_set, val_set):
            if data is not None and len(data) and data[0].depth_m is None:
                raise PerceptionError(_no_depth(data[0].key))
    if model_cfg["n_classes"] != len(class_names):
        raise PerceptionError(
            f"model n_classes={model_cfg['n_classes']} but the dataset has {len(class_names)}: {class_names}"
        )
    return model_cfg, class_names


def _build_optimisation(run: _Run) -> _Optimisation:
    """A freshly initialised model on the run's device, Adam with the per-epoch lr decay, the AMP scaler.
    The parameters of the ``freeze`` part take no gradient and are left out of the optimiser."""
    net = build_model(run.model_cfg).to(run.device)
    for module in _frozen_modules(net, run.cfg.freeze):
        module.requires_grad_(False)
    optimizer = torch.optim.Adam([p for p in net.parameters() if p.requires_grad], lr=run.cfg.lr)
    decay = run.cfg.lr_decay_per_epoch
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda e: lr_factor(e, decay))
    scaler = torch.amp.GradScaler("cuda", enabled=run.use_amp)
    return _Optimisation(net, optimizer, scheduler, scaler)


def _objects_seen(own: Sequence[str] | None, earlier: Sequence[str]) -> list[str]:
    """The object instances weights continued from an earlier checkpoint have been trained on: this run's
    and the earlier ones'. An empty list means not known (`cell eval` then gives no object-wise figure), so
    when either side does not know, neither does the union."""
    own = list(own or ())
    if own and earlier:
        return sorted({*own, *earlier})
    if own or earlier:
        log.warning(
            "the %s records no training objects: this run's checkpoints record none either, and `cell eval` gives "
            "no object-wise figure for them", "data of this run" if not own else "checkpoint it continues"
        )
    return []


def _resume(run: _Run, opt: _Optimisation) -> tuple[_Progress, list[str] | None]:
    """Weights, optimiser state and history from last.pt, or a fresh start when there is none (None for its
    training objects); with the training objects last.pt records."""
    if not run.last_path.is_file():
        log.info("resume asked but %s does not exist; starting from scratch", run.last_path)
        return _Progress(), None
    ckpt = load_checkpoint(
        run.last_path, expected_config=run.model_cfg, expected_class_names=run.class_names, map_location=run.device
    )
    load_state(opt.net, ckpt["state_dict"], where=str(run.last_path))
    if "optimizer" in ckpt:
        stored = sum(len(g["params"]) for g in ckpt["optimizer"]["param_groups"])
        if stored != sum(len(g["params"]) for g in opt.optimizer.param_groups):
            # Only a frozen part's parameters are left out of the optimiser.
            raise PerceptionError(
                f"{run.last_path} was written with another freeze setting than this config's "
                f"freeze: {run.cfg.freeze}; resume with the config it was started with, or train into a new --out"
            )
        opt.optimizer.load_state_dict(ckpt["optimizer"])
    if "scheduler" in ckpt:
        opt.scheduler.load_state_dict(ckpt["scheduler"])
    if "scaler" in ckpt and run.use_amp:
        opt.scaler.load_state_dict(ckpt["scaler"])
    best = float(ckpt["metrics"].get("best", -math.inf))
    if ckpt["metrics"].get("best_by", "image_accuracy") != run.cfg.best_by:
        log.info("best_by is now %s: the epochs before it do not count against the next best.pt", run.cfg.best_by)
        best = -math.inf
    progress = _Progress(
        start_epoch=int(ckpt["epoch"]),
        best=best,
        history=list(ckpt["metrics"].get("history", [])),
    )
    log.info("resuming from %s at epoch %d", run.last_path, progress.start_epoch)
    return progress, recorded_training_objects(ckpt)


def check_start(cfg: TrainConfig, init_checkpoint: str | Path | None, init_part: str | None, *, resumed: bool) -> None:
    """PerceptionError (one line) for a start that cannot work: a part named without a checkpoint, or a
    frozen part that would stay at random (`resumed`: the run continues its own last.pt)."""
    if init_part is not None and init_part not in PARTS:
        raise PerceptionError(f"init_part must be one of {', '.join(PARTS)}; got {init_part!r}")
    if init_part is not None and init_checkpoint is None:
        raise PerceptionError(f"init_part {init_part!r} needs init_checkpoint: the checkpoint it is taken from")
    if cfg.freeze == "none" or resumed:
        return
    loaded = set(PARTS[init_part][0]) if init_part is not None else set(PARTS[cfg.freeze][0])
    if init_checkpoint is None or not set(PARTS[cfg.freeze][0]) <= loaded:
        raise PerceptionError(
            f"freeze: {cfg.freeze} keeps that part as the run starts it, and this run starts (some of) it at "
            "random: start it from trained weights (cell train --init CKPT; cell ablation --init CKPT --init-part "
            f"{cfg.freeze}) or set freeze: none"
        )


def _frozen_modules(net: AttentionGraspNet, freeze: str) -> list[torch.nn.Module]:
    """The modules of the part `freeze` names (none for "none")."""
    return [] if freeze == "none" else [getattr(net, name) for name in PARTS[freeze][0]]


def _start_from(run: _Run, opt: _Optimisation, init_checkpoint: str | Path, *, part: str | None = None) -> list[str]:
    """Load another run's weights (same architecture and classes) into the fresh model; returns the object
    instances that checkpoint was trained on.

    An RGB checkpoint may start an RGB-D model of the same architecture: the first convolution keeps
    its colour filters and its depth inputs start at zero, so the model begins as the RGB one and learns
    what depth adds. With `part` (`perception.model.PARTS`) only that part must match and only it is
    loaded; the classes must match only where the part holds the seg head. The checkpoint's training
    objects still count as seen, since the part's features were learnt on them."""
    modules, keys = PARTS[part] if part is not None else ((), ())
    init = load_checkpoint(
        init_checkpoint, expected_class_names=None if part == "backbone" else run.class_names,
        map_location=run.device,
    )
    stored = resolve_config(init["model_config"])
    state = init["state_dict"]
    net = getattr(opt.net, "module", opt.net)
    expected = dict(run.model_cfg)
    if part is not None:  # the other keys (variant, heads) read as the checkpoint's own
        expected = {**stored, **{k: run.model_cfg[k] for k in keys}}
    if stored.get("input") == "rgb" and run.model_cfg.get("input") == "rgbd":
        if run.cfg.freeze != "none":
            raise PerceptionError(
                f"{init_checkpoint} is an RGB checkpoint: it starts this RGB-D model with the depth filters at "
                f"zero, and freeze: {run.cfg.freeze} would keep them there (depth never used); start from an "
                "RGB-D checkpoint or set freeze: none"
            )
        check_compatible(init, expected_config={**expected, "input": "rgb"}, where=str(init_checkpoint))
        state = inflate_input_channels(state, net.state_dict())
        log.info("RGB weights of %s start this RGB-D model (depth filters at zero)", init_checkpoint)
    else:
        check_compatible(init, expected_config=expected, where=str(init_checkpoint))
    if part is not None:
        for name in modules:
            prefix = f"{name}."
            load_state(getattr(net, name), {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)},
                       where=f"{init_checkpoint} ({name})")
        log.info("starting the %s (%s) from %s (epoch %s); the rest starts fresh", part, ", ".join(modules),
                 init_checkpoint, init["epoch"])
    else:
        load_state(opt.net, state, where=str(init_checkpoint))
        log.info("starting from the weights of %s (epoch %s)", init_checkpoint, init["epoch"])
    return recorded_training_objects(init)


def inflate_input_channels(
    state: dict[str, torch.Tensor], target: dict[str, torch.Tensor]
) -> dict[str, torch.Tensor]:
    """`state` with each convolution weight that has fewer input channels than `target`'s widened:
    the stored channels first, the added ones at zero. Other tensors are left as they are."""
    out = dict(state)
    for key, want in target.items():
        have = state.get(key)
        if (
            have is not None
            and have.ndim == 4
            and want.ndim == 4
            and have.shape[0] == want.shape[0]
            and have.shape[2:] == want.shape[2:]
            and have.shape[1] < want.shape[1]
        ):
            wide = torch.zeros(want.shape, dtype=have.dtype, device=have.device)
            wide[:, : have.shape[1]] = have
            out[key] = wide
    return out


def _write_run_info(run: _Run, train_set: Any, val_set: Any, start_epoch: int) -> None:
    """run.json: the command, the resolved model config, the training settings, sizes and versions."""
    info = {
        "command": run.command,
        "model_config": run.model_cfg,
        "class_names": run.class_names,
        **{k: v for k, v in to_data(run.cfg).items() if k != "model"},
        "world_size": run.world,
        "device": str(run.device),
        "train_size": len(train_set),
        "val_size": None if val_set is None else len(val_set),
        "resumed_at_epoch": start_epoch,
        "versions": versions(),
    }
    run.out_dir.mkdir(parents=True, exist_ok=True)
    tmp = run.out_dir / ".run.json.tmp"
    tmp.write_text(json.dumps(info, indent=2, default=str))
    os.replace(tmp, run.out_dir / "run.json")


def _distributed(run: _Run, net: AttentionGraspNet) -> torch.nn.Module:
    """What the training steps run: the model itself, or under torchrun the model in DDP."""
    if not run.distributed:
        return net
    return torch.nn.parallel.DistributedDataParallel(
        net, device_ids=[run.device.index] if run.device.type == "cuda" else None
    )


# --- data -----------------------------------------------------------------------------------------


def _training_views(run: _Run, train_set: Any) -> tuple[GraspTrainingSet, DistributedSampler | None]:
    """The augmented training views of `train_set`, and under torchrun the sampler that shards them."""
    cfg = run.cfg
    views = GraspTrainingSet(
        train_set, input_size=cfg.input_size, model_config=run.model_cfg, augment=cfg.augment,
        sensor_effects=cfg.sensor_effects, seed=cfg.seed
    )
    sampler = (
        DistributedSampler(views, num_replicas=run.world, rank=run.rank, shuffle=True, seed=cfg.seed)
        if run.distributed
        else None
    )
    return views, sampler


def _epoch_loader(
    run: _Run, views: GraspTrainingSet, sampler: DistributedSampler | None, epoch: int
) -> DataLoader:
    """The batches of one epoch: that epoch's augmentation draw, in an order seeded by (seed, epoch)."""
    views.set_epoch(epoch)
    if sampler is not None:
        sampler.set_epoch(epoch)
        epoch_sampler = sampler
    elif len(views) > 1:
        epoch_sampler = RandomSampler(views, generator=torch.Generator().manual_seed(run.cfg.seed * 100003 + epoch))
    else:
        epoch_sampler = SequentialSampler(views)
    return DataLoader(
        views,
        batch_size=run.cfg.batch_size,
        sampler=epoch_sampler,
        num_workers=run.cfg.num_workers,
        pin_memory=run.device.type == "cuda",
        drop_last=False,
    )


# --- one epoch ------------------------------------------------------------------------------------


def _train_epoch(
    run: _Run, opt: _Optimisation, model: torch.nn.Module, loader: DataLoader, epoch: int
) -> dict[str, float]:
    """One pass over `loader` with an optimiser step per batch, then the lr decay; the mean loss parts."""
    model.train()
    for module in _frozen_modules(getattr(model, "module", model), run.cfg.freeze):
        module.eval()  # its batch-norm statistics stay the loaded ones too
    sums: dict[str, float] = {}
    n_steps = 0
    bar = tqdm(
        loader,
        desc=f"epoch {epoch + 1}/{run.cfg.epochs}",
        disable=not run.progress or run.rank != 0,
        leave=False,
        dynamic_ncols=True,
    )
    for step, batch in enumerate(bar):
        batch = {k: v.to(run.device, non_blocking=True) for k, v in batch.items()}
        with torch.autocast(device_type=run.device.type, dtype=torch.float16, enabled=run.use_amp):
            outputs = model(
                batch["image"], batch["target_class"], batch["attention_mask"] if opt.net.attention else None,
                batch.get("depth"),
            )
        loss, parts = compute_loss(outputs, batch, **run.loss_options)
        _stop_unless_finite(run, loss, parts, epoch, step)
        opt.optimizer.zero_grad(set_to_none=True)
        opt.scaler.scale(loss).backward()
        opt.scaler.step(opt.optimizer)
        opt.scaler.update()
        n_steps += 1
        for k, v in parts.items():
            sums[k] = sums.get(k, 0.0) + v
        bar.set_postfix(loss=f"{parts['total']:.4f}", lr=f"{opt.optimizer.param_groups[0]['lr']:.2e}")
    bar.close()
    opt.scheduler.step()
    if not _all_finite(opt.net):
        raise PerceptionError(
            f"weights became non-finite in epoch {epoch + 1}; stopped without saving. The last good "
            f"checkpoint is kept at {run.last_path}"
        )
    return {k: v / max(n_steps, 1) for k, v in sums.items()}


def _stop_unless_finite(run: _Run, loss: torch.Tensor, parts: dict, epoch: int, step: int) -> None:
    """PerceptionError when the loss (on any rank) is not finite: before the step that would spoil the weights."""
    check = loss.detach().float().reshape(1).clone()
    if run.distributed:
        dist.all_reduce(check)
    if not bool(torch.isfinite(check).all()):
        raise PerceptionError(
            f"training loss became {float(check[0])} at epoch {epoch + 1}, step {step + 1} "
            f"(parts {parts}); stopped. The last good checkpoint is kept at {run.last_path} "
            f"(if an epoch finished); lower lr={run.cfg.lr} or check the data"
        )


# --- validation and checkpoints (rank 0) ----------------------------------------------------------


def _end_epoch(
    run: _Run, opt: _Optimisation, progress: _Progress, val_set: Any, epoch: int, train_loss: dict[str, float]
) -> None:
    """Validate, record the epoch, write last.pt (and best.pt when it improved), log one line."""
    record: dict[str, Any] = {
        "epoch": epoch + 1,
        "train_loss": train_loss,
        "lr": opt.optimizer.param_groups[0]["lr"],
    }
    metric, val = _validate(run, opt.net, val_set, train_loss)
    if val is not None:
        record["val"] = {k: val[k] for k in ("image_accuracy", "accuracy", "miou")}
    improved = metric > progress.best
    progress.best = max(progress.best, metric)
    progress.history.append(record)
    metrics = {"best": progress.best, "best_by": run.cfg.best_by, "current": metric, "history": progress.history}
    if val is not None:
        metrics["val"] = val  # the full table of this epoch (thresholds, per class, mIoU)
    _save_checkpoints(run, opt, metrics, epoch + 1, improved)
    log.info(
        "epoch %d/%d: loss %.4f, val metric %.4f (best %.4f)",
        epoch + 1,
        run.cfg.epochs,
        train_loss.get("total", math.nan),
        metric,
        progress.best,
    )


def _validate(
    run: _Run, net: AttentionGraspNet, val_set: Any, train_loss: dict[str, float]
) -> tuple[float, dict[str, Any] | None]:
    """The epoch's metric (higher is better) and the full validation table: on `val_set`, image-wise
    accuracy or (``best_by: recall_at_threshold``) the recall at the presence threshold chosen there; without
    validation data the negated training loss (and no table)."""
    from perception.calibrate import choose_threshold  # it builds on evaluate, as this module does

    if val_set is None or len(val_set) == 0:
        return -float(train_loss.get("total", math.inf)), None
    det = as_detector(net, val_set, run.class_names, run.device)
    collected = collect(det, val_set, measure_latency=False)
    val = summarise(collected, None)
    if not val["n_pairs"]:
        raise PerceptionError(
            f"the validation images ({len(val_set)}) hold no class object with a grasp, so no epoch can be judged; "
            "train on folders with objects (scenes without any are for `cell eval`'s false detections)"
        )
    if run.cfg.best_by == "recall_at_threshold":
        try:
            cal = choose_threshold(collected)
        except PerceptionError as exc:
            log.warning("best_by recall_at_threshold: %s; judging the epoch by image accuracy instead", exc)
        else:
            val["recall_at_threshold"] = cal.recall
            val["threshold"] = cal.presence_threshold
            return float(cal.recall), val
    return float(val["image_accuracy"]), val


def _save_checkpoints(run: _Run, opt: _Optimisation, metrics: dict[str, Any], epoch: int, improved: bool) -> None:
    """last.pt with what resuming needs; best.pt (weights only) when the epoch improved the metric; with
    ``keep_epochs`` epoch<N>.pt (weights only) every epoch."""
    common = {
        "model": opt.net,
        "class_names": run.class_names,
        "metrics": metrics,
        "command": run.command,
        "seed": run.cfg.seed,
        "epoch": epoch,
        "preprocess": run.preprocess,
        "training_objects": run.training_objects,
    }
    save_checkpoint(run.last_path, **common, **opt.state(run.use_amp))
    if improved:
        save_checkpoint(run.best_path, **common)
    if run.cfg.keep_epochs:
        save_checkpoint(run.last_path.with_name(f"epoch{epoch}.pt"), **common)
