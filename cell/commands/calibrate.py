"""`cell calibrate`: camera-to-base (eye-to-hand) calibration with a ChArUco board on the flange."""

from __future__ import annotations

import argparse
import logging
import math
import sys
from pathlib import Path

import numpy as np

HELP = "hand-eye calibration: find T_base_camera with a ChArUco board on the flange"
EXAMPLE = (
    "cell calibrate --sim\n"
    "cell calibrate --config my-cell.yaml --check\n"
    "cell calibrate --sim --from logs/calibrate-20261213-101500"
)

log = logging.getLogger(__name__)


def add_arguments(p: argparse.ArgumentParser) -> None:
    from cell.args import add_config_args

    add_config_args(p)
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--check", action="store_true",
                      help="visit new poses and compare the board seen with the one the calibration predicts")
    mode.add_argument("--from", dest="from_dir", metavar="DIR",
                      help="re-solve offline from the samples of an earlier calibration run folder")
    mode.add_argument("--intrinsics", action="store_true",
                      help="estimate camera intrinsics from board views (for a camera without factory intrinsics)")
    p.add_argument("--poses", type=int, help="number of poses to visit (default: calibration.poses)")


def main(args: argparse.Namespace) -> int:
    from cell.args import command_line, config_from_args

    cfg = config_from_args(args)
    if args.poses is not None:
        from cell.config import load_config

        cfg = load_config(cfg.source, [*cfg.overrides, f"calibration.poses={args.poses}",
                                       f"calibration.min_views={min(args.poses, cfg.calibration.min_views)}"])
    if args.from_dir:
        return _from_dir(cfg, Path(args.from_dir), command_line(args))
    if args.check:
        return _check(cfg)
    if args.intrinsics:
        return _intrinsics(cfg, args.argv)
    return _calibrate(cfg, command_line(args), args.argv)


def _ids(cfg) -> tuple[str, str]:
    arm, cam = cfg.devices["arm"], cfg.devices["camera"]
    robot_id = f"{cfg.robot.model}/{arm.type}" + (f"@{arm.settings.host}" if getattr(arm.settings, "host", "") else "")
    camera_id = f"{cam.type}" + (f"#{cam.settings.serial}" if getattr(cam.settings, "serial", "") else "")
    return robot_id, camera_id


def _print_result(cfg, record, result=None) -> None:
    from calibration.transforms import rotation_angle_deg

    md = record.metadata
    print(f"calibration   {cfg.calibration_path}")
    print(f"method        {md.get('method')}, {md.get('samples')} samples")
    print(f"residuals     board position {md.get('residual_position_mm_rms'):.3f} mm rms "
          f"(max {md.get('residual_position_mm_max'):.3f}), "
          f"rotation {md.get('residual_rotation_deg_rms'):.4f} deg rms, "
          f"reprojection {md.get('reprojection_rms_px'):.3f} px")
    t = record.T_base_camera[:3, 3]
    print(f"T_base_camera translation ({t[0]:.4f}, {t[1]:.4f}, {t[2]:.4f}) m")
    if result is not None:
        print(result.table())
    if cfg.is_sim:
        from drivers.sim.config import camera_pose

        truth = camera_pose(cfg.sim)
        err_mm = float(np.linalg.norm(truth[:3, 3] - record.T_base_camera[:3, 3])) * 1000
        err_deg = float(rotation_angle_deg(truth[:3, :3].T @ record.T_base_camera[:3, :3]))
        print(f"vs simulator ground truth: {err_mm:.3f} mm, {err_deg:.4f} deg")


def _devices(cfg, attach_board: bool):
    from cell.wiring import build_devices

    return build_devices(cfg, attach_board=attach_board)


def _calibrate(cfg, command: str, argv: list[str]) -> int:
    from cell.rundir import new_run_dir
    from cell.wiring import build_planner
    from tasks.calibration import CalibrationProcedure

    planner = build_planner(cfg)
    run_dir = new_run_dir(cfg, "calibrate", argv)
    robot_id, camera_id = _ids(cfg)
    devices = _devices(cfg, attach_board=True)
    try:
        devices.arm.connect()
        devices.camera.connect()
        proc = CalibrationProcedure(cfg.calibration, devices.arm, devices.camera, planner, run_dir,
                                    robot_id=robot_id, camera_id=camera_id, command=command)
        record = proc.run(cfg.calibration_path)
    finally:
        devices.disconnect()
    found = sum(s.T_camera_board is not None for s in proc.samples)
    print(f"run folder    {run_dir}")
    print(f"views         board found in {found} of {len(proc.samples)}")
    for s in proc.samples:
        if s.reason:
            print(f"  pose {s.index}: skipped: {s.reason}")
    if record.metadata.get("run_dir") != str(run_dir):
        print("the stored calibration is better than this run's: kept it (this run's is in the run folder)")
    _print_result(cfg, record, proc.result)
    return 0


def _from_dir(cfg, run_dir: Path, command: str) -> int:
    from calibration import CalibrationRecord, save_calibration
    from tasks.calibration import resolve_from_dir, store_if_better

    result, samples, data = resolve_from_dir(run_dir, cfg.calibration.min_views)
    good = [s for s in samples if s.T_camera_board is not None]
    record = CalibrationRecord.from_result(
        result, robot_id=data.get("robot_id", "robot"), camera_id=data.get("camera_id", "camera"),
        command=command, reprojection_rms_px=float(np.mean([s.reprojection_rms_px for s in good])),
        run_dir=str(run_dir),
    )
    save_calibration(run_dir / "calibration-resolved.yaml", record)
    stored = store_if_better(record, cfg.calibration_path)
    print(f"re-solved {len(good)} of {len(samples)} views from {run_dir}")
    if stored is not record:
        print("the stored calibration is better: kept it")
    _print_result(cfg, stored, result)
    return 0


def _check(cfg) -> int:
    from calibration import load_calibration
    from cell.wiring import build_planner
    from tasks.calibration import check_calibration

    record = load_calibration(cfg.calibration_path)
    planner = build_planner(cfg)
    devices = _devices(cfg, attach_board=True)
    try:
        devices.arm.connect()
        devices.camera.connect()
        res = check_calibration(cfg.calibration, record, devices.arm, devices.camera, planner)
    finally:
        devices.disconnect()
    tol_mm, tol_deg = cfg.calibration.check_tolerance_mm, cfg.calibration.check_tolerance_deg
    for i, (p, r) in enumerate(zip(res.position_errors_mm, res.rotation_errors_deg, strict=True)):
        print(f"check pose {i}: board position error {p:.2f} mm, rotation error {r:.3f} deg")
    for s in res.skipped:
        print(f"  skipped {s}")
    worst_mm, worst_deg = max(res.position_errors_mm), max(res.rotation_errors_deg)
    ok = res.within(tol_mm, tol_deg)
    print(f"{'ok' if ok else 'FAIL'}: worst {worst_mm:.2f} mm / {worst_deg:.3f} deg "
          f"(tolerance {tol_mm} mm / {tol_deg} deg)")
    if not ok:
        print("the calibration no longer matches the cell: run `cell calibrate` again", file=sys.stderr)
    return 0 if ok else 1


def _intrinsics(cfg, argv: list[str]) -> int:
    import cv2

    from calibration import calibrate_intrinsics
    from cell.rundir import new_run_dir
    from cell.wiring import build_planner
    from tasks.calibration import board_spec, go_home, plan_views, visit

    planner = build_planner(cfg)
    run_dir = new_run_dir(cfg, "intrinsics", argv)
    devices = _devices(cfg, attach_board=True)
    images = []
    try:
        devices.arm.connect()
        devices.camera.connect()
        views = plan_views(cfg.calibration, planner, devices.camera.intrinsics, devices.arm.joint_positions(),
                           cfg.calibration.poses, cfg.calibration.seed + 2000)
        for i, v in enumerate(views):
            _, frame = visit(devices.arm, devices.camera, planner, v.q_rad, cfg.calibration.settle_s, f"view {i}")
            cv2.imwrite(str(run_dir / f"view-{i:02d}.png"), cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR))
            images.append(frame.rgb)
        go_home(devices.arm, planner, "the intrinsics views")
        true = devices.camera.intrinsics
    finally:
        devices.disconnect()
    res = calibrate_intrinsics(images, board_spec(cfg.calibration))
    out = run_dir / "intrinsics.yaml"
    K = res.K
    out.write_text(
        f"width_px: {res.image_size_px[0]}\nheight_px: {res.image_size_px[1]}\n"
        f"fx_px: {K[0, 0]:.6f}\nfy_px: {K[1, 1]:.6f}\ncx_px: {K[0, 2]:.6f}\ncy_px: {K[1, 2]:.6f}\n"
        f"distortion: [{', '.join(f'{d:.8f}' for d in np.ravel(res.dist))}]\nrms_px: {res.rms_px:.5f}\n"
        f"views_used: {res.views_used}\n"
    )
    print(f"intrinsics from {res.views_used} views, RMS {res.rms_px:.3f} px -> {out}")
    print(f"fx {K[0, 0]:.2f} fy {K[1, 1]:.2f} cx {K[0, 2]:.2f} cy {K[1, 2]:.2f} px; "
          f"distortion {np.round(np.ravel(res.dist), 5).tolist()}")
    if cfg.is_sim:
        print(f"simulator truth: fx {true.fx_px:.2f} fy {true.fy_px:.2f} cx {true.cx_px:.2f} cy {true.cy_px:.2f}"
              f" ({math.fabs(K[0, 0] - true.fx_px) / true.fx_px * 100:.2f}% focal error)")
    return 0
