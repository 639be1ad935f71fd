"""The calibration tasks in the simulated cell: the procedure's states, its offline re-solve, its check,
its refusals, its timeouts and safe stops, and where `cell calibrate` writes."""

import dataclasses
import json
import os
import stat

import numpy as np
import pytest

from calibration import load_calibration, resolve_calibration, user_calibration_path
from calibration.samples import resolve_run_dir
from calibration.store import CalibrationRecord
from calibration.transforms import rotation_angle_deg, so3_log
from calibration.views import plan_views
from cell.cli import main
from cell.config import load_config, shipped_config_path
from cell.core.errors import CalibrationError, DeviceError
from cell.wiring import build_devices, build_planner
from drivers.base import SafetyMode
from drivers.sim import camera_pose
from tasks.calibration import CalibrationCheck, CalibrationProcedure, check_calibration

SIM = shipped_config_path("sim.yaml")
FAST = ["calibration.poses=8", "calibration.min_views=6", "calibration.settle_s=0.1"]


@pytest.fixture(autouse=True)
def _user_config_dir(tmp_path, monkeypatch):
    """Each test has its own user calibration folder, so no run sees another's calibration."""
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "xdg"))


def _cfg(tmp_path, extra=()):
    return load_config(SIM, [*FAST, f"paths.logs_dir={tmp_path / 'logs'}", *extra])


class _Devices:
    """The simulated cell's devices with the board mounted, connected, disconnected on exit."""

    def __init__(self, cfg, camera_wrapper=None):
        self.cfg = cfg
        self.planner = build_planner(cfg)
        self.devices = build_devices(cfg, attach_board=True)
        self.arm = self.devices.arm
        self.camera = camera_wrapper(self.devices.camera) if camera_wrapper else self.devices.camera

    def __enter__(self):
        self.arm.connect()
        self.camera.connect()
        return self

    def __exit__(self, *exc):
        self.devices.disconnect()

    def procedure(self, run_dir, out_file, **kw):
        return CalibrationProcedure(self.cfg.calibration, self.arm, self.camera, self.planner, run_dir, out_file,
                                    robot_id="sim", camera_id="sim", command="test", **kw)


class _CameraWrapper:
    def __init__(self, cam):
        self.cam = cam
        self.captures = 0

    def __getattr__(self, name):
        return getattr(self.cam, name)

    def capture(self, timeout_s=None):
        self.captures += 1
        return self.cam.capture(timeout_s)


def _calibrate(cfg, run_dir, out_file, camera_wrapper=None):
    with _Devices(cfg, camera_wrapper) as d:
        proc = d.procedure(run_dir, out_file)
        proc.run_or_raise()
    return proc


def _error_to_truth(cfg, T_base_camera):
    truth = camera_pose(cfg.sim)
    err_mm = float(np.linalg.norm(truth[:3, 3] - T_base_camera[:3, 3])) * 1000
    err_deg = float(rotation_angle_deg(truth[:3, :3].T @ T_base_camera[:3, :3]))
    return err_mm, err_deg


def test_simulated_calibration_recovers_the_true_camera(tmp_path):
    """A short simulated calibration runs plan, a visit per view, home, solve, store, and finds
    T_base_camera within 0.8 mm and 0.1 deg of the simulator's truth (measured with its realistic
    sensors and these 8 views: 0.53 mm, 0.074 deg; 0.26-0.52 mm, 0.04-0.06 deg with other view seeds);
    the check agrees to 0.5 mm and 0.16 deg (measured 0.24 mm, 0.11 deg)."""
    cfg = _cfg(tmp_path)
    out = tmp_path / "cal.yaml"
    proc = _calibrate(cfg, tmp_path / "run", out)
    assert proc.state == "done" and proc.reason is None
    assert [r.state for r in proc.records] == ["plan", *["visit"] * 8, "home", "solve", "store"]
    err_mm, err_deg = _error_to_truth(cfg, proc.record.T_base_camera)
    assert err_mm < 0.8 and err_deg < 0.1, (err_mm, err_deg)
    stored = load_calibration(out)
    assert np.allclose(stored.T_base_camera, proc.record.T_base_camera)
    assert stored.metadata["samples"] >= 6
    data = json.loads((tmp_path / "run" / "samples.json").read_text())
    assert len(data["samples"]) == 8
    assert all((tmp_path / "run" / s["image_file"]).is_file() for s in data["samples"] if s["image_file"])

    # Offline re-solve from the saved samples gives the same answer.
    result, _, _ = resolve_run_dir(tmp_path / "run", cfg.calibration.min_views)
    assert np.linalg.norm(result.T_base_camera[:3, 3] - proc.record.T_base_camera[:3, 3]) < 1e-4

    # The check visits new poses and agrees within tolerance.
    with _Devices(cfg) as d:
        res = check_calibration(cfg.calibration, stored, d.arm, d.camera, d.planner)
    assert res.within(cfg.calibration.check_tolerance_mm, cfg.calibration.check_tolerance_deg)
    assert max(res.position_errors_mm) < 0.5 and max(res.rotation_errors_deg) < 0.16


def test_worse_run_never_replaces_a_better_calibration(tmp_path):
    """A second run with noisy joint readings (worse residuals) keeps the stored calibration."""
    cfg = _cfg(tmp_path)
    out = tmp_path / "cal.yaml"
    first = _calibrate(cfg, tmp_path / "run1", out).record
    rng = np.random.default_rng(0)
    with _Devices(cfg) as d:
        inner = d.arm.inner.joint_positions
        d.arm.inner.joint_positions = lambda: inner() + rng.normal(0.0, 0.002, 6)
        proc = d.procedure(tmp_path / "run2", out)
        proc.run_or_raise()
    assert proc.result.residual_position_mm_rms > first.residual_position_mm_rms
    assert proc.record is not proc.run_record
    assert np.array_equal(proc.record.T_base_camera, first.T_base_camera)
    assert np.array_equal(load_calibration(out).T_base_camera, first.T_base_camera)
    assert (tmp_path / "run2" / "calibration.yaml").is_file()  # the worse result is kept in its run folder


def test_board_never_visible_fails_in_solve_says_what_to_check_and_goes_home(tmp_path):
    """With the camera blinded, the procedure ends in failed/solve_failed, names the views and what to
    check, writes no calibration and leaves the arm at home."""
    cfg = _cfg(tmp_path)

    class Blind(_CameraWrapper):
        def capture(self, timeout_s=None):
            f = self.cam.capture(timeout_s)
            return dataclasses.replace(f, rgb=np.zeros_like(f.rgb))

    out = tmp_path / "cal.yaml"
    with _Devices(cfg, Blind) as d:
        proc = d.procedure(tmp_path / "run", out)
        with pytest.raises(CalibrationError, match=r"only 0 of 8 views found the board.*never found"):
            proc.run_or_raise()
        q_end = d.arm.joint_positions()
    assert proc.state == "failed" and (proc.reason.code, proc.reason.state) == ("solve_failed", "solve")
    assert not out.exists()
    assert np.abs(q_end - d.planner.home_rad).max() < 0.01
    assert len(json.loads((tmp_path / "run" / "samples.json").read_text())["samples"]) == 8


def test_overrunning_visit_aborts_the_motion_and_times_out(tmp_path):
    """A visit past calibration.visit_timeout_s aborts the running motion (Arm.abort) and the task fails
    with reason timeout in visit; the safe stop then takes the arm home."""
    cfg = _cfg(tmp_path, ["calibration.visit_timeout_s=0.02"])
    with _Devices(cfg) as d:
        aborts = []
        inner_abort = d.arm.inner.abort
        d.arm.inner.abort = lambda: (aborts.append(1), inner_abort())
        proc = d.procedure(tmp_path / "run", tmp_path / "cal.yaml")
        with pytest.raises(CalibrationError, match=r"timeout in visit.*0.02 s timeout"):
            proc.run_or_raise()
        q_end = d.arm.joint_positions()
    assert proc.state == "failed" and (proc.reason.code, proc.reason.state) == ("timeout", "visit")
    assert aborts
    assert np.abs(q_end - d.planner.home_rad).max() < 0.01


def test_protective_stop_is_a_device_fault_and_the_arm_is_not_moved_again(tmp_path):
    """A protective stop during a visit ends in failed/device_fault; the safe stop does not try to move an
    arm whose safety mode forbids motion."""
    cfg = _cfg(tmp_path, ["devices.arm.protective_stop_at_s=0.2"])
    with _Devices(cfg) as d:
        proc = d.procedure(tmp_path / "run", tmp_path / "cal.yaml")
        with pytest.raises(DeviceError, match=r"ProtectiveStop|protective"):
            proc.run_or_raise()
        mode = d.arm.safety_mode()
    assert proc.state == "failed" and (proc.reason.code, proc.reason.state) == ("device_fault", "visit")
    assert not mode.can_move and mode is not SafetyMode.NORMAL
    assert not proc.at_home


def test_ctrl_c_aborts_and_leaves_the_arm_where_it_stopped(tmp_path):
    """Ctrl-C during a visit ends in aborted/operator_abort, propagates, and the arm is not moved home."""
    cfg = _cfg(tmp_path)

    class Interrupting(_CameraWrapper):
        def capture(self, timeout_s=None):
            frame = super().capture(timeout_s)
            if self.captures == 2:
                raise KeyboardInterrupt
            return frame

    with _Devices(cfg, Interrupting) as d:
        proc = d.procedure(tmp_path / "run", tmp_path / "cal.yaml")
        with pytest.raises(KeyboardInterrupt):
            proc.run_or_raise()
        q_end = d.arm.joint_positions()
    assert proc.state == "aborted" and (proc.reason.code, proc.reason.state) == ("operator_abort", "visit")
    assert np.abs(q_end - proc.views[1].q_rad).max() < 0.01


def test_views_rotate_about_several_axes(tmp_path):
    """Planned views are reachable, in view and rotate the board about more than one axis."""
    cfg = _cfg(tmp_path)
    with _Devices(cfg) as d:
        views = plan_views(cfg.calibration, d.planner, d.camera.intrinsics, d.planner.home_rad, 8, seed=3)
    assert len(views) == 8
    R = np.array([v.T_base_flange[:3, :3] for v in views])
    axes = []
    for i in range(1, len(R)):
        w = np.array(rotation_angle_deg(R[0].T @ R[i]))
        assert w > 1.0
        axes.append(so3_log(R[0].T @ R[i]) / np.radians(w))
    assert np.linalg.matrix_rank(np.array(axes), tol=0.2) >= 2


def test_bad_camera_guess_fails_in_plan_with_the_keys_to_fix(tmp_path):
    """A camera guess pointing away from the workspace yields no usable views: failed/no_usable_views in
    plan, naming the config keys, before anything moves."""
    cfg = _cfg(tmp_path, ["calibration.camera_guess_look_at_m=[0.56, 0.0, 2.0]", "calibration.candidates=60"])
    with _Devices(cfg) as d:
        proc = d.procedure(tmp_path / "run", tmp_path / "cal.yaml")
        with pytest.raises(CalibrationError, match="camera_guess_position_m"):
            proc.run_or_raise()
    assert (proc.reason.code, proc.reason.state) == ("no_usable_views", "plan")
    assert [r.state for r in proc.records] == ["plan"]


def test_check_refuses_a_calibration_without_the_board_mount(tmp_path):
    """The check needs T_flange_board to predict the board, and says so before the arm moves."""
    cfg = _cfg(tmp_path)
    md = {k: 0 for k in ("samples", "residual_position_mm_rms", "residual_position_mm_max",
                         "residual_rotation_deg_rms", "reprojection_rms_px")}
    md.update(created_utc="x", method="x", robot_id="x", camera_id="x", command="x")
    record = CalibrationRecord(np.eye(4), md)
    with _Devices(cfg) as d, pytest.raises(CalibrationError, match="no T_flange_board"):
        CalibrationCheck(cfg.calibration, record, d.arm, d.camera, d.planner)


def test_cli_calibrate_writes_the_user_calibration_not_the_shipped_one(tmp_path, capsys):
    """`cell calibrate --sim` writes the run folder and $XDG_CONFIG_HOME/cell/calibration/<name>.yaml,
    leaves the shipped sim-calibration.yaml as it was (bytes, mode, no .bak), and later commands use the
    user's file: `--check` checks it."""
    cfg = load_config(SIM)
    shipped = cfg.calibration_path
    before = (shipped.read_bytes(), stat.S_IMODE(shipped.stat().st_mode))
    assert resolve_calibration(shipped, cfg.name).source == "shipped"
    fast = ["--set", "calibration.settle_s=0.1", "--set", f"paths.logs_dir={tmp_path / 'logs'}"]
    assert main(["calibrate", "--sim", "--poses", "6", *fast]) == 0
    user = user_calibration_path(cfg.name)
    assert user == tmp_path / "xdg" / "cell" / "calibration" / "sim-cell.yaml"
    assert str(user) in capsys.readouterr().out
    assert load_calibration(user).metadata["command"].startswith("cell calibrate --sim")
    assert (shipped.read_bytes(), stat.S_IMODE(shipped.stat().st_mode)) == before
    assert not shipped.with_name(shipped.name + ".bak").exists()
    assert stat.S_IMODE(user.stat().st_mode) == 0o666 & ~_umask()
    run_dirs = list((tmp_path / "logs").glob("calibrate-*"))
    assert len(run_dirs) == 1 and (run_dirs[0] / "calibration.yaml").is_file()
    assert resolve_calibration(shipped, cfg.name) == (user, "user")

    assert main(["calibrate", "--sim", "--check", *fast]) == 0
    out = capsys.readouterr().out
    assert f"checking {user} (user)" in out and "ok: worst" in out


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def test_cli_from_dir_writes_to_out_and_keeps_its_mode(tmp_path, capsys):
    """`cell calibrate --from DIR --out FILE` re-solves a run and stores into FILE, keeping FILE's mode
    and its previous version as FILE.bak."""
    cfg = _cfg(tmp_path)
    _calibrate(cfg, tmp_path / "run", tmp_path / "first.yaml")
    out = tmp_path / "mine.yaml"
    out.write_text("not a calibration yet\n")
    out.chmod(0o640)
    code = main(["calibrate", "--sim", "--from", str(tmp_path / "run"), "--out", str(out)])
    assert code == 0 and "re-solved 8 of 8 views" in capsys.readouterr().out
    assert stat.S_IMODE(out.stat().st_mode) == 0o640
    assert load_calibration(out).metadata["samples"] == 8
    assert out.with_name("mine.yaml.bak").read_text() == "not a calibration yet\n"
    assert not user_calibration_path(cfg.name).exists()


def test_cli_missing_calibration_for_check(tmp_path, capsys):
    """`cell calibrate --check` without any calibration (no user file, none where the config points)
    says to run `cell calibrate` first."""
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
    assert len(list(written[0].parent.glob("view-*.png"))) == 10
    import yaml

    data = yaml.safe_load(written[0].read_text())
    from drivers.sim import SimCameraConfig
    from drivers.sim.camera import intrinsics_from_fovy

    true = intrinsics_from_fovy(640, 480, SimCameraConfig().fovy_deg)
    assert abs(data["fx_px"] - true.fx_px) / true.fx_px < 0.01
    assert "focal error" in out
