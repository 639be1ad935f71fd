"""The eye-to-hand procedure in the simulated cell, its offline re-solve, its check and its refusals."""

import json
import os

import numpy as np
import pytest

from calibration import load_calibration
from calibration.transforms import rotation_angle_deg
from cell.cli import main
from cell.config import load_config, shipped_config_path
from cell.core.errors import CalibrationError
from cell.wiring import build_devices, build_planner
from drivers.sim import camera_pose
from tasks.calibration import (
    CalibrationProcedure,
    check_calibration,
    plan_views,
    resolve_from_dir,
)

SIM = shipped_config_path("sim.yaml")
FAST = ["calibration.poses=8", "calibration.min_views=6", "calibration.settle_s=0.1"]


def _cfg(tmp_path, extra=()):
    return load_config(SIM, [*FAST, f"paths.calibration_file={tmp_path / 'cal.yaml'}",
                             f"paths.logs_dir={tmp_path / 'logs'}", *extra])


def _run(cfg, run_dir, camera_wrapper=None):
    planner = build_planner(cfg)
    devices = build_devices(cfg, attach_board=True)
    camera = camera_wrapper(devices.camera) if camera_wrapper else devices.camera
    try:
        devices.arm.connect()
        camera.connect()
        proc = CalibrationProcedure(cfg.calibration, devices.arm, camera, planner, run_dir,
                                    robot_id="sim", camera_id="sim", command="test")
        record = proc.run(cfg.calibration_path)
    finally:
        devices.disconnect()
    return proc, record


def test_simulated_calibration_recovers_the_true_camera(tmp_path):
    """A short simulated calibration finds T_base_camera within 2 mm and 0.2 deg of the simulator's truth."""
    cfg = _cfg(tmp_path)
    proc, record = _run(cfg, tmp_path / "run")
    truth = camera_pose(cfg.sim)
    err_mm = np.linalg.norm(truth[:3, 3] - record.T_base_camera[:3, 3]) * 1000
    err_deg = float(rotation_angle_deg(truth[:3, :3].T @ record.T_base_camera[:3, :3]))
    assert err_mm < 2.0 and err_deg < 0.2
    assert proc.state == "done"
    stored = load_calibration(cfg.calibration_path)
    assert np.allclose(stored.T_base_camera, record.T_base_camera)
    assert stored.metadata["samples"] >= 6
    data = json.loads((tmp_path / "run" / "samples.json").read_text())
    assert len(data["samples"]) == 8
    assert all((tmp_path / "run" / s["image_file"]).is_file() for s in data["samples"] if s["image_file"])

    # Offline re-solve from the saved samples gives the same answer.
    result, _, _ = resolve_from_dir(tmp_path / "run", cfg.calibration.min_views)
    assert np.linalg.norm(result.T_base_camera[:3, 3] - record.T_base_camera[:3, 3]) < 1e-4

    # The check visits new poses and agrees within tolerance.
    planner = build_planner(cfg)
    devices = build_devices(cfg, attach_board=True)
    try:
        devices.arm.connect()
        devices.camera.connect()
        res = check_calibration(cfg.calibration, stored, devices.arm, devices.camera, planner)
    finally:
        devices.disconnect()
    assert res.within(cfg.calibration.check_tolerance_mm, cfg.calibration.check_tolerance_deg)


def test_worse_run_never_replaces_a_better_calibration(tmp_path):
    """A second run with noisy joint readings (worse residuals) keeps the stored calibration."""
    cfg = _cfg(tmp_path)
    _, first = _run(cfg, tmp_path / "run1")
    planner = build_planner(cfg)
    devices = build_devices(cfg, attach_board=True)
    rng = np.random.default_rng(0)
    inner = devices.arm.inner.joint_positions
    devices.arm.inner.joint_positions = lambda: inner() + rng.normal(0.0, 0.002, 6)
    try:
        devices.arm.connect()
        devices.camera.connect()
        proc = CalibrationProcedure(cfg.calibration, devices.arm, devices.camera, planner, tmp_path / "run2")
        kept = proc.run(cfg.calibration_path)
    finally:
        devices.disconnect()
    assert proc.result.residual_position_mm_rms > first.residual_position_mm_rms
    assert np.array_equal(kept.T_base_camera, first.T_base_camera)
    assert np.array_equal(load_calibration(cfg.calibration_path).T_base_camera, first.T_base_camera)
    assert (tmp_path / "run2" / "calibration.yaml").is_file()  # the worse result is kept in its run folder


def test_board_never_visible_says_what_to_check(tmp_path):
    """With the camera blinded, the procedure fails naming the views and what to check."""
    cfg = _cfg(tmp_path)

    class Blind:
        def __init__(self, cam):
            self.cam = cam

        def __getattr__(self, name):
            return getattr(self.cam, name)

        def capture(self, timeout_s=None):
            import dataclasses

            f = self.cam.capture(timeout_s)
            return dataclasses.replace(f, rgb=np.zeros_like(f.rgb))

    with pytest.raises(CalibrationError, match=r"only 0 of 8 views found the board.*never found"):
        _run(cfg, tmp_path / "run", Blind)
    assert not os.path.exists(cfg.calibration_path)


def test_views_rotate_about_several_axes(tmp_path):
    """Planned views are reachable, in view and rotate the board about more than one axis."""
    cfg = _cfg(tmp_path)
    planner = build_planner(cfg)
    devices = build_devices(cfg, attach_board=True)
    devices.camera.connect()
    views = plan_views(cfg.calibration, planner, devices.camera.intrinsics, planner.home_rad, 8, seed=3)
    assert len(views) == 8
    R = np.array([v.T_base_flange[:3, :3] for v in views])
    axes = []
    for i in range(1, len(R)):
        w = np.array(rotation_angle_deg(R[0].T @ R[i]))
        assert w > 1.0
        from calibration.transforms import so3_log

        axes.append(so3_log(R[0].T @ R[i]) / np.radians(w))
    assert np.linalg.matrix_rank(np.array(axes), tol=0.2) >= 2


def test_bad_camera_guess_is_refused_with_the_keys_to_fix(tmp_path):
    """A camera guess pointing away from the workspace yields no usable views and names the config keys."""
    cfg = _cfg(tmp_path, ["calibration.camera_guess_look_at_m=[0.56, 0.0, 2.0]"])
    planner = build_planner(cfg)
    devices = build_devices(cfg, attach_board=True)
    devices.camera.connect()
    with pytest.raises(CalibrationError, match="camera_guess_position_m"):
        plan_views(cfg.calibration, planner, devices.camera.intrinsics, planner.home_rad, 8, seed=0)


def test_cli_missing_calibration_for_check(tmp_path, capsys):
    """`cell calibrate --check` without a calibration file says to run `cell calibrate` first."""
    code = main(["calibrate", "--sim", "--check", "--set", f"paths.calibration_file={tmp_path / 'none.yaml'}"])
    err = capsys.readouterr().err
    assert code == 1 and "run `cell calibrate` first" in err and "Traceback" not in err


def test_cli_from_dir_without_samples(tmp_path, capsys):
    """`cell calibrate --from DIR` on a folder without samples.json names the file and what it needs."""
    code = main(["calibrate", "--sim", "--from", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 1 and "samples.json" in err


def test_cli_intrinsics_from_board_views(tmp_path, capsys):
    """`cell calibrate --intrinsics` estimates the simulated camera's focal length within 1 %."""
    code = main(["calibrate", "--sim", "--intrinsics", "--poses", "10", "--set", f"paths.logs_dir={tmp_path}",
                 "--set", "calibration.settle_s=0.1"])
    out = capsys.readouterr().out
    assert code == 0
    written = list(tmp_path.glob("intrinsics-*/intrinsics.yaml"))
    assert len(written) == 1
    import yaml

    data = yaml.safe_load(written[0].read_text())
    from drivers.sim import SimCameraConfig
    from drivers.sim.camera import intrinsics_from_fovy

    true = intrinsics_from_fovy(640, 480, SimCameraConfig().fovy_deg)
    assert abs(data["fx_px"] - true.fx_px) / true.fx_px < 0.01
    assert "focal error" in out
