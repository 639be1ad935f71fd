"""Perception benchmark: grasp-network latency per backbone, the shipped detector on a rendered frame, and
training steps.

    python tests/bench/bench_perception.py [--json] [--quick] [--runs N] [--threads N] [--checkpoint CKPT]

Architecture rows: models from the shipped training configs (`cell/configs/train-light.yaml`: ResNet-18 at
width 0.5; `train-vgg16.yaml`: the paper's VGG16) plus MobileNetV2, all with fusion + attention at C3,
random weights and 11 classes (background + the simulator's 10 objects): forward passes in eval mode at
480x480. Detector rows: the default shipped checkpoint (`cell/checkpoints/families-rgbd.pt`; another with
`--checkpoint`) through `GraspDetector`, as the grasp trial runs it (`detect_with_labels(rgb, None, top_k)`,
BatchNorm folded, the 640x480 frame resized to the width it was trained at and the results mapped back), on a
frame of a multi-object scene from the simulated cell's camera (a target among distractors; its depth with
the camera's noise and holes), and on a 480x480 crop of it (the latency budget's size), there also with the checkpoint's
other `seg_flip` setting (the mirror image segmented too, see `AttentionGraspNet.encode`) and, for a checkpoint with
a crop verifier, its other presence rule (`perception.detector.PRESENCE_RULES`). All on the CPU with
`torch.set_num_threads(2)`, medians over N runs after warm-up.

Baseline measured in the same run: a plain VGG16 conv stack (`perception.backbones.build_backbone
("vgg16")`, no fusion, no heads) at 480x480, so the ratios compare across machines. `--quick` (fewer
runs) skips the two VGG16 rows, the slowest by far, and takes the light model's forward pass as the
baseline instead. With CUDA the forward latencies are measured on the GPU too (skipped otherwise). The
header and the JSON carry the 1-minute load average: with another CPU job running, torch's threads
contend for the cores and the times inflate many-fold, so compare only runs on an otherwise idle machine.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

os.environ.setdefault("MUJOCO_GL", "egl")  # before MuJoCo is imported: the frame is rendered headless
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from cell.commands.train import load_train_config
from cell.config import load_config, resolve_checkpoint, shipped_config_path
from drivers.sim import OBJECT_CLASSES
from perception.backbones import build_backbone
from perception.detector import PRESENCE_RULES, GraspDetector
from perception.grasp import GraspRect
from perception.model import AttentionGraspNet, build_model, depth_channels
from perception.targets import encode_grasps
from perception.train import compute_loss
from tasks.config import RetryConfig

ROOT = Path(__file__).resolve().parents[2]
CLASS_NAMES = list(OBJECT_CLASSES)  # background + the simulator's 10 objects
N_CLASSES = len(CLASS_NAMES)
TARGET = "cup"
TARGET_CLASS = CLASS_NAMES.index(TARGET)
LATENCY_SIZE_PX = 480
DETECT_SIZE_PX = (640, 480)  # width, height: a camera frame
SCENE_SEED = 5  # the rendered scene: the cup among 2-5 distractors
TOP_K = RetryConfig().grasp_candidates  # grasp candidates per object, as the trial asks for
CONFIGS = ROOT / "cell" / "configs"


def _ms(samples: list[float]) -> float:
    return 1e3 * statistics.median(samples)


def _timed(fn: Callable[[], object], runs: int, warmup: int, sync: Callable[[], None] = lambda: None) -> list[float]:
    for _ in range(warmup):  # first calls pick kernels and allocate buffers
        fn()
    sync()
    out = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        sync()
        out.append(time.perf_counter() - t0)
    return out


def _model_configs() -> dict[str, dict[str, Any]]:
    light = load_train_config(str(CONFIGS / "train-light.yaml")).model
    vgg16 = load_train_config(str(CONFIGS / "train-vgg16.yaml")).model
    return {
        "light": {**light, "n_classes": N_CLASSES},
        "vgg16": {**vgg16, "n_classes": N_CLASSES},
        "mobilenet_v2": {"backbone": "mobilenet_v2", "variant": "both_c3", "n_classes": N_CLASSES},
    }


def _n_params(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def _forward_latency(model: torch.nn.Module, size_px: int, runs: int, warmup: int, device: torch.device,
                     target: bool) -> list[float]:
    model = model.to(device).eval()
    x = torch.rand(1, 3, size_px, size_px, generator=torch.Generator().manual_seed(0)).to(device)
    tc = torch.tensor([TARGET_CLASS], device=device)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)

    def step() -> None:
        with torch.inference_mode():
            if target:
                model(x, tc)
            else:
                model(x)

    return _timed(step, runs, warmup, sync)


def _train_batch(
    model: AttentionGraspNet, batch: int, size_px: int, rng: np.random.Generator
) -> dict[str, torch.Tensor]:
    """A synthetic training batch in the layout `GraspTrainingSet` produces: a few objects per image,
    the target's ground-truth mask as the attention mask, grasps on the target encoded per cell."""
    images, masks, targets, atts, scores, offsets, angles = [], [], [], [], [], [], []
    for _ in range(batch):
        mask = np.zeros((size_px, size_px), np.int64)
        boxes = []
        for _ in range(3):
            w, h = rng.integers(size_px // 8, size_px // 3, size=2)
            x0, y0 = rng.integers(0, size_px - w), rng.integers(0, size_px - h)
            cls = int(rng.integers(1, N_CLASSES))
            mask[y0 : y0 + h, x0 : x0 + w] = cls
            boxes.append((cls, x0, y0, w, h))
        cls, x0, y0, w, h = boxes[-1]  # drawn last: fully visible
        grasps = [
            GraspRect(x0 + w * f, y0 + h / 2, float(rng.uniform(-1.5, 1.5)), 0.6 * w, 0.3 * h)
            for f in (0.3, 0.5, 0.7)
        ]
        enc = encode_grasps(grasps, height=size_px, width=size_px, stride=model.grasp_stride,
                            size_ref_px=model.size_ref_px, n_angle_classes=model.n_angle_classes)
        images.append(torch.from_numpy(rng.random((3, size_px, size_px), dtype=np.float32)))
        masks.append(torch.from_numpy(mask))
        targets.append(cls)
        atts.append(torch.from_numpy((mask == cls).astype(np.float32)))
        scores.append(torch.from_numpy(enc["score"]))
        offsets.append(torch.from_numpy(enc["offsets"]))
        angles.append(torch.from_numpy(enc["angle"]))
    return {
        "image": torch.stack(images),
        "mask": torch.stack(masks),
        "target_class": torch.tensor(targets, dtype=torch.long),
        "attention_mask": torch.stack(atts),
        "score": torch.stack(scores),
        "offsets": torch.stack(offsets),
        "angle": torch.stack(angles),
    }


def _train_step_time(cfg: dict[str, Any], lr: float, batch: int, size_px: int, runs: int, warmup: int) -> list[float]:
    """One optimiser step as `perception.train` takes it: teacher-forced forward, loss, backward, Adam."""
    torch.manual_seed(0)
    model = build_model(cfg).train()
    optimizer = torch.optim.Adam(model.parameters(), lr=lr)
    data = _train_batch(model, batch, size_px, np.random.default_rng(0))

    def step() -> None:
        outputs = model(data["image"], data["target_class"], data["attention_mask"])
        loss, _ = compute_loss(outputs, data)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    return _timed(step, runs, warmup)


def camera_frame() -> tuple[np.ndarray, np.ndarray]:
    """A 640x480 RGB frame of a multi-object scene and its depth (m), as the simulated cell's camera gives the
    trial (lens, colour noise, the depth's noise and holes)."""
    from cell.wiring import build_devices
    from drivers.sim import sample_scene

    cfg = load_config(shipped_config_path("sim.yaml"))
    devices = build_devices(cfg)
    with devices.camera:
        world = devices.context.sim_world
        world.reset(sample_scene(world.spec, mode="multi", target=TARGET, seed=SCENE_SEED),
                    arm_q_rad=cfg.robot.home_rad)
        frame = devices.camera.capture()
    if frame.rgb.shape[:2][::-1] != DETECT_SIZE_PX:
        raise SystemExit(f"the simulated camera gives {frame.rgb.shape[1]}x{frame.rgb.shape[0]}, the benchmark "
                         f"expects {DETECT_SIZE_PX[0]}x{DETECT_SIZE_PX[1]}")
    return frame.rgb, frame.depth_m


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    ap.add_argument("--quick", action="store_true",
                    help="2 runs after 1 warm-up each and no VGG16 rows (the light model is the baseline)")
    ap.add_argument("--runs", type=int, default=10, help="timed runs per forward-latency measurement")
    ap.add_argument("--train-runs", type=int, default=5, help="timed training steps per measurement")
    ap.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    ap.add_argument("--checkpoint", type=Path,
                    help="time this checkpoint in the detector rows instead of the shipped one (e.g. "
                         "cell/checkpoints/families-rgbd.pt)")
    args = ap.parse_args()
    runs, train_runs, warmup = (2, 2, 1) if args.quick else (args.runs, args.train_runs, 2)
    torch.set_num_threads(args.threads)
    cpu = torch.device("cpu")
    configs = _model_configs()
    light_train = load_train_config(str(CONFIGS / "train-light.yaml"))

    r: dict[str, Any] = {"quick": bool(args.quick)}
    baseline = None
    if not args.quick:
        torch.manual_seed(0)
        baseline = build_backbone("vgg16")
        r["vgg16_backbone_median_ms"] = _ms(_forward_latency(baseline, LATENCY_SIZE_PX, runs, warmup, cpu, False))
        r["vgg16_backbone_params_m"] = _n_params(baseline) / 1e6
    models = {}
    for name, cfg in configs.items():
        if args.quick and name == "vgg16":
            continue
        torch.manual_seed(0)
        models[name] = build_model(cfg)
        r[f"{name}_latency_median_ms"] = _ms(_forward_latency(models[name], LATENCY_SIZE_PX, runs, warmup, cpu, True))
        r[f"{name}_params_m"] = _n_params(models[name]) / 1e6

    ckpt = resolve_checkpoint(args.checkpoint)  # a file, or a shipped checkpoint's name; None: the default
    detector = GraspDetector.from_checkpoint(ckpt)
    r["detector_checkpoint"] = str(ckpt)
    r["detector_input_width_px"] = detector.input_width_px
    r["detector_input"] = "rgbd" if detector.needs_depth else "rgb"
    rgb, depth = camera_frame()  # the depth goes in as the trial passes it (an RGB checkpoint ignores it)
    left = (rgb.shape[1] - LATENCY_SIZE_PX) // 2
    crop = rgb[:, left : left + LATENCY_SIZE_PX]  # (480, 480, 3)
    crop_depth = depth[:, left : left + LATENCY_SIZE_PX]
    r["detector_detect_median_ms"] = _ms(_timed(lambda: detector.detect_with_labels(rgb, None, TOP_K, depth_m=depth),
                                                runs, warmup))
    r["detector_detect_target_median_ms"] = _ms(_timed(lambda: detector.detect(rgb, depth, target=TARGET), runs,
                                                       warmup))
    r["detector_detect_480_median_ms"] = _ms(_timed(
        lambda: detector.detect_with_labels(crop, None, TOP_K, depth_m=crop_depth), runs, warmup))
    # The other seg_flip setting (the mirror image segmented too and averaged in), on the same crop.
    other = copy.copy(detector)
    other.seg_flip = not detector.seg_flip
    r["detector_seg_flip"] = detector.seg_flip
    r["detector_detect_480_other_flip_median_ms"] = _ms(_timed(
        lambda: other.detect_with_labels(crop, None, TOP_K, depth_m=crop_depth), runs, warmup))
    # The other presence rule, where there is a verifier to combine (the threshold stays: the timing is the point).
    r["detector_presence_rule"] = detector.presence_rule if detector.verifier is not None else None
    if detector.verifier is not None:
        rule = copy.copy(detector)
        rule.presence_rule = next(p for p in PRESENCE_RULES if p != detector.presence_rule)
        r["detector_detect_480_other_rule_median_ms"] = _ms(_timed(
            lambda: rule.detect_with_labels(crop, None, TOP_K, depth_m=crop_depth), runs, warmup))
    r["detector_detections"] = sorted(d.class_name for d in detector.detect(rgb, depth))
    if detector.needs_depth:  # each RGB-D frame pays it once (the network and the verifier share the result)
        _, net_depth = detector.at_input_size(rgb, depth.astype(np.float32))
        planes_in = torch.from_numpy(np.ascontiguousarray(net_depth))[None]
        r["detector_depth_channels_median_ms"] = _ms(_timed(lambda: depth_channels(planes_in), runs, warmup))

    r["light_train_step_b1_480_median_ms"] = _ms(_train_step_time(configs["light"], light_train.lr, 1, 480,
                                                                   train_runs, warmup))
    r["light_train_step_b8_240_median_ms"] = _ms(_train_step_time(configs["light"], light_train.lr, 8, 240,
                                                                   train_runs, warmup))
    # The headline training number is the shipped light config's own batch and crop (8 at 240x240).
    shipped = (light_train.batch_size, light_train.input_size)
    r["light_train_step_median_ms"] = (
        r["light_train_step_b8_240_median_ms"] if shipped == (8, 240)
        else _ms(_train_step_time(configs["light"], light_train.lr, *shipped, train_runs, warmup))
    )
    r["light_train_step_batch_size"], r["light_train_step_input_px"] = shipped

    base_key = "light_latency" if args.quick else "vgg16_backbone"
    r["baseline"] = base_key
    base = r[f"{base_key}_median_ms"]
    for key in ("light_latency", "vgg16_latency", "mobilenet_v2_latency", "detector_detect", "detector_detect_target",
                "detector_detect_480", "detector_detect_480_other_flip", "detector_detect_480_other_rule",
                "detector_depth_channels", "light_train_step_b1_480", "light_train_step_b8_240"):
        if f"{key}_median_ms" in r:
            r[f"{key}_vs_baseline"] = r[f"{key}_median_ms"] / base

    if torch.cuda.is_available():
        gpu = torch.device("cuda")
        r["gpu_name"] = torch.cuda.get_device_name(gpu)
        gpu_runs = max(runs, 20) if not args.quick else runs
        gpu_base = baseline if baseline is not None else models["light"]
        r["gpu_baseline_median_ms"] = _ms(_forward_latency(gpu_base, LATENCY_SIZE_PX, gpu_runs, 3, gpu,
                                                           baseline is None))
        for name, model in models.items():
            r[f"gpu_{name}_latency_median_ms"] = _ms(
                _forward_latency(model, LATENCY_SIZE_PX, gpu_runs, 3, gpu, True)
            )
            r[f"gpu_{name}_latency_vs_baseline"] = r[f"gpu_{name}_latency_median_ms"] / r["gpu_baseline_median_ms"]
    else:
        r["gpu_name"] = None

    r.update(threads=torch.get_num_threads(), cpu_count=os.cpu_count(), load_average_1min=os.getloadavg()[0],
             runs=runs, train_runs=train_runs, warmup=warmup,
             latency_size_px=[LATENCY_SIZE_PX, LATENCY_SIZE_PX], detect_size_px=list(DETECT_SIZE_PX),
             n_classes=N_CLASSES, torch_version=torch.__version__)
    if args.json:
        print(json.dumps(r))
        return 0

    def row(label: str, key: str, note: str = "") -> tuple[str, str, str]:
        ratio_key = f"{key.removesuffix('_median_ms')}_vs_baseline"
        ratio = f"{r[ratio_key]:.2f}x" if ratio_key in r else "1.00x"
        return label, f"{r[key]:.1f} ms", f"{ratio} {note}".strip()

    rows = []
    if not args.quick:
        rows.append(row("VGG16 conv stack alone (baseline)", "vgg16_backbone_median_ms"))
    rows += [
        row("light model (resnet18 x0.5), random weights" + (" (baseline)" if args.quick else ""),
            "light_latency_median_ms", f"{r['light_params_m']:.2f} M params"),
        row("mobilenet_v2 model, random weights", "mobilenet_v2_latency_median_ms",
            f"{r['mobilenet_v2_params_m']:.2f} M params"),
    ]
    if not args.quick:
        rows.append(row("vgg16 model (paper), random weights", "vgg16_latency_median_ms",
                        f"{r['vgg16_params_m']:.2f} M params"))
    seen = ", ".join(r["detector_detections"]) or "nothing"
    w, h = DETECT_SIZE_PX
    which = "shipped" if args.checkpoint is None else str(args.checkpoint)
    rows += [
        row(f"{which} detector, rendered {w}x{h} frame, all classes, top {TOP_K}", "detector_detect_median_ms",
            f"finds {seen}; net at {r['detector_input_width_px']} px wide, {r['detector_input']} input"),
        row(f"{which} detector, rendered {w}x{h} frame, target {TARGET}", "detector_detect_target_median_ms"),
        row(f"{which} detector, {LATENCY_SIZE_PX}x{LATENCY_SIZE_PX} crop of it, all classes",
            "detector_detect_480_median_ms", f"budget 100 ms; seg flip {'on' if r['detector_seg_flip'] else 'off'}"),
        row(f"{which} detector, the same crop, seg flip {'off' if r['detector_seg_flip'] else 'on'}",
            "detector_detect_480_other_flip_median_ms"),
    ]
    if r["detector_presence_rule"] is not None:
        rows[-2] = (rows[-2][0], rows[-2][1], rows[-2][2] + f"; presence rule {r['detector_presence_rule']}")
        other_rule = next(p for p in PRESENCE_RULES if p != r["detector_presence_rule"])
        rows.append(row(f"{which} detector, the same crop, presence rule {other_rule}",
                        "detector_detect_480_other_rule_median_ms"))
    if "detector_depth_channels_median_ms" in r:
        rows.append(row(f"depth channels of the {w}x{h} frame at the network's size, once a frame",
                        "detector_depth_channels_median_ms", f"{net_depth.shape[1]}x{net_depth.shape[0]}"))
    rows += [
        row("light train step, batch 1 at 480x480", "light_train_step_b1_480_median_ms"),
        row("light train step, batch 8 at 240x240", "light_train_step_b8_240_median_ms"),
    ]
    if r["gpu_name"]:
        rows.append(("GPU: " + ("light model (baseline)" if args.quick else "VGG16 conv stack (baseline)"),
                     f"{r['gpu_baseline_median_ms']:.1f} ms", "1.00x"))
        for name in models:
            rows.append((f"GPU: {name} model", f"{r[f'gpu_{name}_latency_median_ms']:.1f} ms",
                         f"{r[f'gpu_{name}_latency_vs_baseline']:.2f}x"))
    print(f"perception benchmark: forward at {LATENCY_SIZE_PX}x{LATENCY_SIZE_PX}, {r['threads']} CPU threads, "
          f"median of {runs} runs ({train_runs} training steps) after {warmup} warm-up, torch {torch.__version__}, "
          f"GPU: {r['gpu_name'] or 'none (skipped)'}; load average {r['load_average_1min']:.2f} "
          f"on {r['cpu_count']} cores")
    width = max(len(x[0]) for x in rows)
    for label, value, ratio in rows:
        print(f"  {label:<{width}}  {value:>10}  {ratio}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
