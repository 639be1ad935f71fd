"""Calibration benchmark: `cell calibrate --sim`'s procedure against the simulator's ground truth.

    python tests/bench/bench_calibration.py [--json] [--quick] [--seeds N] [--jitter]

Runs the `tasks.calibration.CalibrationProcedure` task exactly as `cell calibrate` does (devices from the
shipped sim config with the board on the flange, the configured planner), each run in a fresh simulated
cell with a temporary run folder and calibration file, and compares T_base_camera with the simulator's
camera mount. Every point is the median over N seeds (view plans and noise draws); the simulated sensors
are as shipped unless the row says otherwise (colour noise of 1 DN read + shot noise, a D435-sized lens
distortion, 1e-5 rad encoder noise, joint zero offsets of 2-4e-4 rad):

* number of poses visited: 6, 10, 15, 20;
* colour noise at 15 poses: the camera's own read noise `devices.camera.rgb_read_noise_dn` at 0 (no
  shot noise either), the default, 4, 8 and 16 DN;
* where the error comes from, at 15 poses: ideal sensors (the pinhole camera without noise and the
  arm's encoders exact), an ideal camera with the default arm, an ideal arm with the default camera;
* `--jitter`: geometric image noise on top of the default sensors, every captured image resampled
  through a random displacement field of sigma 0.5 and 1.0 px per axis, smooth over 10 px (each board
  corner moves by about sigma px, nearly independently of its neighbours).

For each run the seven OpenCV methods are also solved alone (closed form, no refinement) from the same
samples and compared with the truth, to say which wins and by how much. The baseline measured in the
same run is the default procedure (15 poses, the sensors as shipped): errors are also given as ratios
against it.
"""

from __future__ import annotations

import argparse
import json
import logging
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

from calibration.handeye import CLOSED_FORM_METHODS, solve_eye_to_hand
from calibration.transforms import rotation_angle_deg
from cell.config import load_config, shipped_config_path
from cell.core.errors import CellError
from cell.wiring import build_devices, build_planner, sim_world_spec
from drivers.base import Camera, Frame, Intrinsics
from drivers.sim import camera_pose
from tasks.calibration import CalibrationProcedure

DEFAULT_POSES = 15
POSE_COUNTS = (6, 10, 15, 20)
READ_NOISE_DN = (0.0, 4.0, 8.0, 16.0)  # besides the default
JITTER_PX = (0.5, 1.0)
# Smoothing of the displacement field: a third of a board square (~33 px at the view distance), so
# neighbouring corners move nearly independently while the 3-4 px marker bits stay decodable.
NOISE_CORRELATION_PX = 10.0
IDEAL_CAMERA = ("devices.camera.rgb_read_noise_dn=0", "devices.camera.rgb_shot_noise_gain_dn=0",
                "devices.camera.distortion=[0, 0, 0, 0, 0]")
IDEAL_ARM = ("devices.arm.encoder_noise_std_rad=0", "devices.arm.joint_zero_offset_rad=[0, 0, 0, 0, 0, 0]")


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


def _error(T: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    return (float(np.linalg.norm(T[:3, 3] - truth[:3, 3])) * 1e3,
            float(rotation_angle_deg(truth[:3, :3].T @ T[:3, :3])))


def _each_method(samples, truth: np.ndarray) -> dict[str, list[float]]:
    """Each OpenCV method alone (closed form) on the run's samples: {method: [mm, deg]} vs the truth."""
    good = [s for s in samples if s.found]
    flange = [s.T_base_flange for s in good]
    board = [s.T_camera_board for s in good]
    out: dict[str, list[float]] = {}
    # A method alone may fit badly (LI under image noise): its residual warnings are expected here.
    handeye_log = logging.getLogger("calibration.handeye")
    level = handeye_log.level
    handeye_log.setLevel(logging.ERROR)
    try:
        for m in CLOSED_FORM_METHODS:
            try:
                res = solve_eye_to_hand(flange, board, methods=[m], refine=False)
            except CellError:
                continue
            out[m] = list(_error(res.T_base_camera, truth))
    finally:
        handeye_log.setLevel(level)
    return out


def calibrate_once(row: str, poses: int, overrides: tuple[str, ...], jitter_px: float, seed: int,
                   workdir: Path) -> dict[str, Any]:
    """One full calibration in a fresh simulated cell; errors against the simulator's camera mount."""
    base = load_config(shipped_config_path("sim.yaml"))
    cfg = load_config(base.source, [
        f"calibration.poses={poses}",
        f"calibration.min_views={min(poses, base.calibration.min_views)}",
        f"calibration.seed={base.calibration.seed + seed}",
        f"devices.camera.seed={seed}",
        f"devices.arm.seed={seed}",
        *overrides,
    ])
    tag = f"{row.replace(' ', '_')}-seed{seed}"
    run_dir = workdir / tag
    run_dir.mkdir(parents=True)
    calibration_file = workdir / f"{tag}-calibration.yaml"  # never the shipped sim-calibration.yaml
    planner = build_planner(cfg)
    devices = build_devices(cfg, attach_board=True)
    camera = JitteredCamera(devices.camera, jitter_px, seed=1000 + seed)
    out: dict[str, Any] = {"row": row, "poses": poses, "seed": seed}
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
    mm, deg = _error(record.T_base_camera, truth)
    md = record.metadata
    out.update(
        translation_error_mm=mm,
        rotation_error_deg=deg,
        views_used=sum(s.found for s in proc.samples),
        method=md.get("method"),
        residual_position_mm_rms=md.get("residual_position_mm_rms"),
        reprojection_rms_px=md.get("reprojection_rms_px"),
        methods=_each_method(proc.samples, truth),
        wall_s=time.perf_counter() - t0,
    )
    return out


def _summary(runs: list[dict[str, Any]]) -> dict[str, Any]:
    ok = [r for r in runs if "error" not in r]
    s: dict[str, Any] = {"row": runs[0]["row"], "poses": runs[0]["poses"], "runs": len(runs),
                         "failed": len(runs) - len(ok)}
    for key in ("translation_error_mm", "rotation_error_deg", "views_used", "reprojection_rms_px", "wall_s"):
        s[f"{key}_median"] = statistics.median(r[key] for r in ok) if ok else float("nan")
    s["translation_error_mm_max"] = max((r["translation_error_mm"] for r in ok), default=float("nan"))
    s["rotation_error_deg_max"] = max((r["rotation_error_deg"] for r in ok), default=float("nan"))
    s["chosen"] = sorted({r["method"] for r in ok})
    return s


def _method_table(runs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per OpenCV method over the given runs: median errors vs the truth and how often it was the
    closest of the seven (by position)."""
    ok = [r for r in runs if "error" not in r and r["methods"]]
    rows = []
    for m in CLOSED_FORM_METHODS:
        got = [r["methods"][m] for r in ok if m in r["methods"]]
        wins = sum(1 for r in ok if min(r["methods"], key=lambda k: r["methods"][k][0]) == m)
        rows.append({"method": m, "runs": len(got), "wins": wins,
                     "translation_error_mm_median": statistics.median(g[0] for g in got) if got else float("nan"),
                     "rotation_error_deg_median": statistics.median(g[1] for g in got) if got else float("nan")})
    return rows


def _points(args: argparse.Namespace) -> list[tuple[str, int, tuple[str, ...], float]]:
    """(row name, poses, config overrides, jitter px) of every sweep point."""
    default = ("default", DEFAULT_POSES, (), 0.0)
    if args.quick:
        return [default, ("read noise 8 DN", DEFAULT_POSES, ("devices.camera.rgb_read_noise_dn=8",), 0.0)]
    points = [(f"{n} poses" if n != DEFAULT_POSES else "default", n, (), 0.0) for n in POSE_COUNTS]
    for dn in READ_NOISE_DN:
        extra = ("devices.camera.rgb_shot_noise_gain_dn=0",) if dn == 0 else ()
        setting = (f"devices.camera.rgb_read_noise_dn={dn:g}", *extra)
        points.append((f"read noise {dn:g} DN", DEFAULT_POSES, setting, 0.0))
    points += [
        ("ideal sensors", DEFAULT_POSES, IDEAL_CAMERA + IDEAL_ARM, 0.0),
        ("ideal camera", DEFAULT_POSES, IDEAL_CAMERA, 0.0),
        ("ideal arm", DEFAULT_POSES, IDEAL_ARM, 0.0),
    ]
    if args.jitter:
        points += [(f"jitter {s:g} px", DEFAULT_POSES, (), s) for s in JITTER_PX]
    return points


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    ap.add_argument("--quick", action="store_true",
                    help="one seed; only the default procedure and 8 DN of read noise: checks that it works")
    ap.add_argument("--seeds", type=int, default=3, help="runs (view plans and noise draws) per sweep point")
    ap.add_argument("--jitter", action="store_true", help="add the geometric image-noise rows")
    args = ap.parse_args()

    points = _points(args)
    seeds = [0] if args.quick else list(range(max(1, args.seeds)))
    runs: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="bench-calibration-") as tmp:
        for row, poses, overrides, jitter in points:
            for seed in seeds:
                runs.append(calibrate_once(row, poses, overrides, jitter, seed, Path(tmp)))
                if not args.json:
                    r = runs[-1]
                    state = r.get("error") or f"{r['translation_error_mm']:.3f} mm, {r['rotation_error_deg']:.4f} deg"
                    print(f"  run {len(runs)}: {row} ({poses} poses), seed {seed}: {state} ({r['wall_s']:.1f} s)",
                          file=sys.stderr)

    sweep = [_summary([r for r in runs if r["row"] == p[0]]) for p in points]
    default = next(s for s in sweep if s["row"] == "default")
    base_mm, base_deg = default["translation_error_mm_median"], default["rotation_error_deg_median"]
    for s in sweep:
        s["translation_vs_default"] = s["translation_error_mm_median"] / base_mm if base_mm > 0 else float("nan")
        s["rotation_vs_default"] = s["rotation_error_deg_median"] / base_deg if base_deg > 0 else float("nan")
    methods_default = _method_table([r for r in runs if r["row"] == "default"])
    methods_all = _method_table(runs)
    cfg = load_config(shipped_config_path("sim.yaml"))
    cam = cfg.devices["camera"].settings
    result = {
        "sim_translation_error_mm": base_mm,
        "sim_rotation_error_deg": base_deg,
        "default_poses": DEFAULT_POSES,
        "seeds": len(seeds),
        "noise_correlation_px": NOISE_CORRELATION_PX,
        "image_size_px": [cam.width_px, cam.height_px],
        "camera_read_noise_dn": cam.rgb_read_noise_dn,
        "camera_shot_noise_gain_dn": cam.rgb_shot_noise_gain_dn,
        "camera_distortion": list(cam.distortion),
        "arm_encoder_noise_std_rad": cfg.devices["arm"].settings.encoder_noise_std_rad,
        "arm_joint_zero_offset_rad": list(cfg.devices["arm"].settings.joint_zero_offset_rad),
        "sweep": sweep,
        "methods_default": methods_default,
        "methods_all_runs": methods_all,
        "runs": runs,
    }
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"calibration benchmark: simulated cell, median over {len(seeds)} seed(s) per row; baseline = "
          f"the default procedure ({DEFAULT_POSES} poses, sensors as shipped)")
    print(f"  {'row':<20} {'poses':>5} {'views':>5} {'trans mm':>9} {'(max)':>7} {'rot deg':>8} {'(max)':>7} "
          f"{'reproj px':>9} {'vs default':>15} {'failed':>6} {'wall s':>6}  chosen")
    for s in sweep:
        ratio = f"{s['translation_vs_default']:.2f}x / {s['rotation_vs_default']:.2f}x"
        print(f"  {s['row']:<20} {s['poses']:>5} {s['views_used_median']:>5g} "
              f"{s['translation_error_mm_median']:>9.3f} {s['translation_error_mm_max']:>7.3f} "
              f"{s['rotation_error_deg_median']:>8.4f} {s['rotation_error_deg_max']:>7.4f} "
              f"{s['reprojection_rms_px_median']:>9.3f} {ratio:>15} {s['failed']:>6} {s['wall_s_median']:>6.1f}  "
              f"{', '.join(s['chosen'])}")
    for title, table in (("default rows", methods_default), ("all rows", methods_all)):
        print(f"each OpenCV method alone (closed form, no refinement), {title}: median error vs truth, wins")
        for m in table:
            print(f"  {m['method']:<11} {m['translation_error_mm_median']:>8.3f} mm "
                  f"{m['rotation_error_deg_median']:>8.4f} deg  closest in {m['wins']} of {m['runs']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
