"""Calibration benchmark: `cell calibrate --sim`'s procedure against the simulator's ground truth.

    python tests/bench/bench_calibration.py [--json] [--quick] [--seeds N] [--grid]

Runs the `tasks.calibration.CalibrationProcedure` task exactly as `cell calibrate` does (devices from the shipped
sim config with the board on the flange, the configured planner), each run in a fresh simulated cell
with a temporary run folder and calibration file, and compares T_base_camera with the simulator's
camera mount. Two sweeps, each point the median over N seeds (view plans and noise):

* number of poses visited: 6, 10, 15, 20 without added noise;
* image noise sigma 0, 0.5, 1.0 px at the default 15 poses.

Image noise is geometric: every captured image is resampled through a random displacement field whose
x and y components are Gaussian with standard deviation sigma px at each pixel, smooth over 10 px, so
each board corner moves by about sigma px per axis, nearly independently of its neighbours, while staying
a clean corner for the detector (intensity noise of a grey level or so would change nothing measurable).
`--grid` runs every pose count at every sigma. The baseline measured in the same run is the default
procedure (15 poses, no added noise): sweep errors are also given as ratios against it.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import cv2
import numpy as np

from calibration.transforms import rotation_angle_deg
from cell.config import load_config, shipped_config_path
from cell.core.errors import CellError
from cell.wiring import build_devices, build_planner, sim_world_spec
from drivers.base import Camera, Frame, Intrinsics
from drivers.sim import camera_pose
from tasks.calibration import CalibrationProcedure

DEFAULT_POSES = 15
POSE_COUNTS = (6, 10, 15, 20)
SIGMAS_PX = (0.0, 0.5, 1.0)
# Smoothing of the displacement field: a third of a board square (~33 px at the view distance), so
# neighbouring corners move nearly independently while the 3-4 px marker bits stay decodable (at
# 6 px the warp breaks the markers apart and detection fails at 1 px).
NOISE_CORRELATION_PX = 10.0


class JitteredCamera(Camera):
    """Wraps a camera so that `capture()` returns its image resampled through a random displacement
    field (Gaussian, standard deviation `sigma_px` per axis at every pixel); depth is left alone."""

    def __init__(self, inner: Camera, sigma_px: float, seed: int) -> None:
        self.inner = inner
        self.sigma_px = float(sigma_px)
        self.name = f"{inner.name} (jitter {sigma_px} px)"
        self._rng = np.random.default_rng(seed)

    def connect(self) -> None:
        self.inner.connect()

    def disconnect(self) -> None:
        self.inner.disconnect()

    @property
    def is_connected(self) -> bool:
        return self.inner.is_connected

    @property
    def intrinsics(self) -> Intrinsics:
        return self.inner.intrinsics

    def _field(self, shape: tuple[int, int]) -> np.ndarray:
        white = self._rng.standard_normal(shape).astype(np.float32)
        smooth = cv2.GaussianBlur(white, (0, 0), NOISE_CORRELATION_PX)
        return smooth * np.float32(self.sigma_px / max(float(smooth.std()), 1e-12))  # (H, W) px

    def capture(self, timeout_s: float | None = None) -> Frame:
        frame = self.inner.capture(timeout_s)
        if self.sigma_px <= 0:
            return frame
        h, w = frame.depth_m.shape
        v, u = np.mgrid[0:h, 0:w].astype(np.float32)
        map_u = u + self._field((h, w))
        map_v = v + self._field((h, w))
        rgb = cv2.remap(frame.rgb, map_u, map_v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return Frame(rgb, frame.depth_m, frame.intrinsics, frame.timestamp_s)


def calibrate_once(poses: int, sigma_px: float, seed: int, workdir: Path) -> dict[str, Any]:
    """One full calibration in a fresh simulated cell; errors against the simulator's camera mount."""
    base = load_config(shipped_config_path("sim.yaml"))
    cfg = load_config(base.source, [
        f"calibration.poses={poses}",
        f"calibration.min_views={min(poses, base.calibration.min_views)}",
        f"calibration.seed={base.calibration.seed + seed}",
    ])
    tag = f"poses{poses}-sigma{sigma_px:g}-seed{seed}"
    run_dir = workdir / tag
    run_dir.mkdir(parents=True)
    calibration_file = workdir / f"{tag}-calibration.yaml"  # never the shipped sim-calibration.yaml
    planner = build_planner(cfg)
    devices = build_devices(cfg, attach_board=True)
    camera = JitteredCamera(devices.camera, sigma_px, seed=1000 + seed)
    out: dict[str, Any] = {"poses": poses, "sigma_px": sigma_px, "seed": seed}
    t0 = time.perf_counter()
    try:
        devices.arm.connect()
        camera.connect()
        proc = CalibrationProcedure(cfg.calibration, devices.arm, camera, planner, run_dir, calibration_file,
                                    robot_id="aubo_i5/sim", camera_id="sim", command="bench_calibration")
        proc.run_or_raise()
        record = proc.record
    except CellError as e:
        out.update(error=str(e), wall_s=time.perf_counter() - t0)
        return out
    finally:
        devices.disconnect()
        world = devices.context.sim_world
        if world is not None:
            world.close()
    truth = camera_pose(sim_world_spec(cfg))  # T_base_camera of the tripod mount (base = world)
    T = record.T_base_camera
    md = record.metadata
    out.update(
        translation_error_mm=float(np.linalg.norm(T[:3, 3] - truth[:3, 3])) * 1e3,
        rotation_error_deg=float(rotation_angle_deg(truth[:3, :3].T @ T[:3, :3])),
        views_used=sum(s.found for s in proc.samples),
        method=md.get("method"),
        residual_position_mm_rms=md.get("residual_position_mm_rms"),
        reprojection_rms_px=md.get("reprojection_rms_px"),
        wall_s=time.perf_counter() - t0,
    )
    return out


def _summary(runs: list[dict[str, Any]]) -> dict[str, Any]:
    ok = [r for r in runs if "error" not in r]
    s: dict[str, Any] = {"poses": runs[0]["poses"], "sigma_px": runs[0]["sigma_px"], "runs": len(runs),
                         "failed": len(runs) - len(ok)}
    for key in ("translation_error_mm", "rotation_error_deg", "views_used", "reprojection_rms_px", "wall_s"):
        s[f"{key}_median"] = statistics.median(r[key] for r in ok) if ok else float("nan")
    s["translation_error_mm_max"] = max((r["translation_error_mm"] for r in ok), default=float("nan"))
    s["rotation_error_deg_max"] = max((r["rotation_error_deg"] for r in ok), default=float("nan"))
    return s


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    ap.add_argument("--quick", action="store_true",
                    help="one seed; only the default procedure and 6 poses at 1.0 px: checks that it works")
    ap.add_argument("--seeds", type=int, default=3, help="runs (view plans and noise draws) per sweep point")
    ap.add_argument("--grid", action="store_true", help="every pose count at every noise level")
    args = ap.parse_args()

    if args.quick:
        points, seeds = [(DEFAULT_POSES, 0.0), (6, 1.0)], [0]
    else:
        if args.grid:
            points = [(n, s) for s in SIGMAS_PX for n in POSE_COUNTS]
        else:
            points = [(n, 0.0) for n in POSE_COUNTS] + [(DEFAULT_POSES, s) for s in SIGMAS_PX if s > 0]
        seeds = list(range(max(1, args.seeds)))

    runs: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="bench-calibration-") as tmp:
        for poses, sigma in points:
            for seed in seeds:
                runs.append(calibrate_once(poses, sigma, seed, Path(tmp)))
                if not args.json:
                    r = runs[-1]
                    state = r.get("error") or f"{r['translation_error_mm']:.3f} mm, {r['rotation_error_deg']:.4f} deg"
                    print(f"  run {len(runs)}: {poses} poses, sigma {sigma:g} px, seed {seed}: {state} "
                          f"({r['wall_s']:.1f} s)", file=sys.stderr)

    sweep = [_summary([r for r in runs if (r["poses"], r["sigma_px"]) == p]) for p in points]
    default = next(s for s in sweep if (s["poses"], s["sigma_px"]) == (DEFAULT_POSES, 0.0))
    base_mm, base_deg = default["translation_error_mm_median"], default["rotation_error_deg_median"]
    for s in sweep:
        s["translation_vs_default"] = s["translation_error_mm_median"] / base_mm if base_mm > 0 else float("nan")
        s["rotation_vs_default"] = s["rotation_error_deg_median"] / base_deg if base_deg > 0 else float("nan")
    cfg = load_config(shipped_config_path("sim.yaml"))
    result = {
        "sim_translation_error_mm": base_mm,
        "sim_rotation_error_deg": base_deg,
        "default_poses": DEFAULT_POSES,
        "seeds": len(seeds),
        "noise_correlation_px": NOISE_CORRELATION_PX,
        "image_size_px": [cfg.devices["camera"].settings.width_px, cfg.devices["camera"].settings.height_px],
        "sweep": sweep,
        "runs": runs,
    }
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"calibration benchmark: simulated cell, median over {len(seeds)} seed(s) per point; baseline = "
          f"{DEFAULT_POSES} poses without added noise")
    print(f"  {'poses':>5} {'sigma px':>8} {'views':>5} {'trans mm':>9} {'(max)':>7} {'rot deg':>8} {'(max)':>7} "
          f"{'reproj px':>9} {'vs default':>15} {'failed':>6} {'wall s':>6}")
    for s in sweep:
        ratio = f"{s['translation_vs_default']:.2f}x / {s['rotation_vs_default']:.2f}x"
        print(f"  {s['poses']:>5} {s['sigma_px']:>8g} {s['views_used_median']:>5g} "
              f"{s['translation_error_mm_median']:>9.3f} {s['translation_error_mm_max']:>7.3f} "
              f"{s['rotation_error_deg_median']:>8.4f} {s['rotation_error_deg_max']:>7.4f} "
              f"{s['reprojection_rms_px_median']:>9.3f} {ratio:>15} {s['failed']:>6} {s['wall_s_median']:>6.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
