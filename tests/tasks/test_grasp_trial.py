"""The grasp trial on the simulated cell: detection-to-pose against the simulator's truth, end-to-end
runs recorded to rerun, faults ending in the right reason, bad input, resume."""

from __future__ import annotations

import numpy as np
import pytest

from cell.cli import main
from cell.config import load_config, shipped_config_path
from cell.core.errors import PlanningError
from drivers.base import Intrinsics
from tasks.grasp_pose import GraspGeometryConfig, grasp_pose, obstacles_from_depth, points_in_base

pytest.importorskip("mujoco")


def _outcome(path):
    import rerun as rr

    for chunk in rr.chunk.RrdReader(str(path)).store().stream():
        if chunk.entity_path == "/trial/outcome":
            b = chunk.to_record_batch()
            return {n: b.column(n).to_pylist()[0][0] for n in b.schema.names
                    if n not in ("log_time", "trial_time", "rerun.controls.RowId")}
    return None


@pytest.fixture(scope="module")
def world():
    from cell.wiring import build_sim_world

    cfg = load_config(shipped_config_path("sim.yaml"))
    w = build_sim_world(cfg)
    yield cfg, w
    w.close()


@pytest.mark.parametrize("name", ["cup", "mouse", "ring-pull-can", "stapler", "tape"])
def test_grasp_point_from_detection_lies_within_5mm_of_the_truth(world, name):
    """For an object at a known pose, a true grasp rectangle and mask give a grasp point within 5 mm
    (horizontally) of the true grasp frame, approaching straight down."""
    from calibration import load_calibration
    from cell.sim_truth import SimTruth
    from drivers.sim import Scene, object_model

    cfg, w = world
    w.reset(Scene.single(name, 0.45, 0.05, yaw_rad=0.4))
    K = w.intrinsics(640, 480)
    r = w.render(640, 480, rgb=False, depth=True, masks=True)
    truth = SimTruth(w, 640, 480, 0.085)
    truth.new_scene()
    rects = truth.true_grasps(name)
    assert rects, "the object should show some true grasps"
    T_base_camera = load_calibration(cfg.calibration_path).T_base_camera
    mask = r.masks.instance_id == r.masks.instance_names.index(name)
    T_obj = w.object_poses()[name]
    true_points = [(T_obj @ g.T_object_grasp)[:3, 3] for g in object_model(name).grasps]
    gg = cfg.robot.gripper
    errors = []
    for rect in rects[:: max(1, len(rects) // 6)]:
        try:
            pose = grasp_pose(rect, mask, r.depth_m, K, T_base_camera, table_z_m=0.0, stroke_m=gg.stroke_m,
                              finger_thickness_m=gg.finger_thickness_m, finger_width_m=gg.finger_width_m,
                              tcp_inset_m=gg.tcp_inset_m)
        except PlanningError:
            continue
        p = pose.T_base_grasp[:3, 3]
        errors.append(min(np.linalg.norm(p[:2] - t[:2]) for t in true_points))
        assert pose.T_base_grasp[2, 2] == pytest.approx(-1.0)
        assert pose.opening_m <= gg.stroke_m + 1e-9
    assert errors, "no rectangle gave a grasp"
    assert float(np.median(errors)) < 0.005, errors


def test_grasp_pose_refuses_a_mask_without_depth():
    """No depth on the target is a PlanningError, not a silent default."""
    from perception.grasp import GraspRect

    K = Intrinsics(64, 48, 50.0, 50.0, 32.0, 24.0)
    depth = np.full((48, 64), np.nan, np.float32)
    mask = np.zeros((48, 64), bool)
    mask[20:28, 28:36] = True
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[2, 3] = 0.6
    with pytest.raises(PlanningError, match="no depth"):
        grasp_pose(GraspRect(32, 24, 0.0, 10, 5), mask, depth, K, T, table_z_m=0.0, stroke_m=0.085,
                   finger_thickness_m=0.012, finger_width_m=0.022, tcp_inset_m=0.012)


def test_obstacles_leave_out_the_target():
    """The height map holds the neighbours but not the excluded target."""
    K = Intrinsics(64, 48, 400.0, 400.0, 32.0, 24.0)  # about 1.4 mm a pixel on the table
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = (0.0, 0.0, 0.6)
    depth = np.full((48, 64), 0.6, np.float32)
    depth[10:20, 10:20] = 0.55  # a neighbour 5 cm tall
    depth[30:40, 40:50] = 0.50  # the target, 10 cm tall
    target = np.zeros((48, 64), bool)
    target[30:40, 40:50] = True
    pts = points_in_base(depth, K, T)
    hm = obstacles_from_depth(pts, target, table_z_m=0.0, region_min_m=(-0.4, -0.4), region_max_m=(0.4, 0.4),
                              cfg=GraspGeometryConfig(target_dilate_px=1))
    assert hm.heights_m.max() == pytest.approx(0.05, abs=2e-3)
    assert not np.any(hm.heights_m > 0.07)


def test_two_simulated_trials_end_to_end_are_recorded(tmp_path, monkeypatch, capsys):
    """`cell run --sim` runs two trials, prints one line each and a summary, and writes run.yaml and one
    rerun recording per trial whose outcome rerun's own reader finds."""
    monkeypatch.chdir(tmp_path)
    rc = main(["run", "--sim", "--target", "cup", "--trials", "2", "--seed", "3", "--json"])
    out = capsys.readouterr().out
    assert rc == 0, out
    import json

    summary = json.loads(out)
    assert summary["trials"] == 2 and summary["target"] == "cup"
    runs = list((tmp_path / "logs").glob("run-*"))
    assert len(runs) == 1 and (runs[0] / "run.yaml").is_file()
    files = sorted(runs[0].glob("trial-*.rrd"))
    assert [f.name for f in files] == ["trial-001.rrd", "trial-002.rrd"]
    outcomes = [_outcome(f) for f in files]
    assert [o["trial"] for o in outcomes] == [1, 2]
    assert all(o["target"] == "cup" and o["scene"] == "single" for o in outcomes)
    assert summary["physical_success"] == sum(o["lifted"] for o in outcomes) / 2
    assert all(o["reason"] == "none" or o["reason"] in (
        "camera_error", "target_not_found", "no_grasp", "unreachable", "collision", "grasp_missed", "lift_failed",
        "timeout", "device_fault", "safety_refused") for o in outcomes)
    # --resume continues the numbering without touching what is there.
    before = files[0].read_bytes()
    rc = main(["run", "--sim", "--target", "cup", "--trials", "1", "--resume", str(runs[0]), "--json"])
    capsys.readouterr()
    assert rc == 0
    assert (runs[0] / "trial-003.rrd").is_file() and files[0].read_bytes() == before


@pytest.mark.parametrize(
    ("fault", "reason", "state"),
    [
        ("devices.camera.fail_on_capture=[0,1,2,3]", "camera_error", "capture"),
        ("devices.camera.drop_every=1", "camera_error", "capture"),
        ("devices.arm.protective_stop_at_s=0.3", "device_fault", "grasp"),
        ("devices.arm.lose_connection_at_s=0.3", "device_fault", "grasp"),
        ("devices.gripper.fault_on_close=[0]", "device_fault", "grasp"),
    ],
)
def test_injected_fault_ends_the_trial_with_its_reason(tmp_path, monkeypatch, capsys, fault, reason, state):
    """An injected fault leaves the cell in a safe stop and records the trial failed with that reason;
    the run goes on with the next trial (task.on_failure: continue), which starts from a known state."""
    monkeypatch.chdir(tmp_path)
    rc = main(["run", "--sim", "--target", "cup", "--trials", "2", "--set", fault, "--json"])
    err = capsys.readouterr().err
    assert rc == 0, err
    files = sorted((tmp_path / "logs").glob("run-*/trial-*.rrd"))
    assert [f.name for f in files] == ["trial-001.rrd", "trial-002.rrd"]
    o = _outcome(files[0])
    assert o["reason"] == reason and o["reason_state"] == state and o["final_state"] == "failed"
    assert _outcome(files[1])["trial"] == 2


def test_on_failure_stop_ends_the_run_after_a_failed_trial(tmp_path, monkeypatch, capsys):
    """With task.on_failure: stop, the first failed trial is the last one."""
    monkeypatch.chdir(tmp_path)
    rc = main(["run", "--sim", "--target", "cup", "--trials", "3", "--set", "devices.camera.drop_every=1",
               "--set", "task.on_failure=stop", "--json"])
    capsys.readouterr()
    assert rc == 0
    assert [f.name for f in (tmp_path / "logs").glob("run-*/trial-*.rrd")] == ["trial-001.rrd"]


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--target", "cupp"], "valid targets"),
        (["--trials", "0"], "--trials"),
        (["--resume", "/nonexistent/run"], "no such folder"),
        (["--set", "task.bogus=1"], "unknown key"),
    ],
)
def test_bad_input_gets_one_line_and_exit_2(tmp_path, monkeypatch, capsys, argv, needle):
    """Unknown target, non-positive trials, a --resume that is not a run, an unknown key: one line, exit 2."""
    monkeypatch.chdir(tmp_path)
    rc = main(["run", "--sim", *argv])
    err = capsys.readouterr().err
    assert rc == 2 and needle in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "logs").exists() or not list((tmp_path / "logs").glob("run-*/trial-*.rrd"))



def test_ctrl_c_during_motion_records_an_aborted_trial_and_exits_130(tmp_path, monkeypatch, capsys):
    """SIGINT while the arm moves: the trial is recorded as aborted (operator_abort) in a closed
    recording, the arm is stopped, and the run exits 130."""
    import os
    import signal
    import threading

    from drivers.sim.arm import SimArm

    original = SimArm.execute
    calls = {"execute": 0, "stop": 0}
    original_stop = SimArm.stop

    def execute(self, trajectory):
        calls["execute"] += 1
        if calls["execute"] == 1:  # the first motion of the trial: interrupt it while it runs
            threading.Timer(0.05, os.kill, args=(os.getpid(), signal.SIGINT)).start()
        return original(self, trajectory)

    def stop(self):
        calls["stop"] += 1
        return original_stop(self)

    monkeypatch.setattr(SimArm, "execute", execute)
    monkeypatch.setattr(SimArm, "stop", stop)
    monkeypatch.chdir(tmp_path)
    # As in a fresh `cell` process: Ctrl-C raises KeyboardInterrupt (an earlier test in this process,
    # e.g. one driving a browser, may have left its own handler behind).
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        rc = main(["run", "--sim", "--target", "cup", "--trials", "3"])
    finally:
        signal.signal(signal.SIGINT, previous)
    err = capsys.readouterr().err
    assert rc == 130 and "interrupted" in err
    files = sorted((tmp_path / "logs").glob("run-*/trial-*.rrd"))
    assert [f.name for f in files] == ["trial-001.rrd"]
    o = _outcome(files[0])
    assert o["final_state"] == "aborted" and o["reason"] == "operator_abort" and o["reason_state"] == "grasp"
    assert calls["stop"] >= 1


def test_a_trajectory_the_safety_envelope_refuses_never_reaches_the_arm(tmp_path, monkeypatch, capsys):
    """A streamed step above safety.max_step_rad is refused before the arm sees it: safety_refused."""
    from drivers.sim.arm import SimArm

    calls = []
    original = SimArm.execute
    monkeypatch.setattr(SimArm, "execute", lambda self, traj: calls.append(traj.label) or original(self, traj))
    monkeypatch.chdir(tmp_path)
    rc = main(["run", "--sim", "--target", "cup", "--trials", "1", "--set", "safety.max_step_rad=0.0005", "--json"])
    capsys.readouterr()
    assert rc == 0
    (f,) = (tmp_path / "logs").glob("run-*/trial-001.rrd")
    o = _outcome(f)
    assert o["reason"] == "safety_refused" and o["reason_state"] == "grasp"
    assert "to_pregrasp" not in calls


@pytest.fixture(scope="module")
def trial_rig():
    """The simulated cell's trial devices, built once: arm, gripper, camera, detector, planner."""
    import dataclasses

    from calibration import load_calibration
    from cell.wiring import build_devices, build_planner, build_robot_model
    from drivers.sim import sample_scene
    from perception.detector import GraspDetector
    from tasks.grasp import TrialDevices

    cfg = load_config(shipped_config_path("sim.yaml"))
    model = build_robot_model(cfg)
    planner = build_planner(cfg, model)
    devices = build_devices(cfg, model)
    for d in (devices.arm, devices.gripper, devices.camera):
        d.connect()
    world = devices.context.sim_world
    x0, y0, x1, y1 = cfg.sim.scene_region_m
    detector = GraspDetector.from_checkpoint(cfg.checkpoint_path)
    T_base_camera = load_calibration(cfg.calibration_path).T_base_camera
    tdev = TrialDevices(devices.arm, devices.gripper, devices.camera, detector, planner, T_base_camera, 0.0,
                        (x0 - 0.1, y0 - 0.1), (x1 + 0.1, y1 + 0.1))

    def reset(seed: int) -> None:
        devices.gripper.open()
        world.reset(sample_scene(world.spec, mode="single", target="cup", seed=seed),
                    arm_q_rad=np.asarray(planner.home_rad))

    yield dataclasses.replace(cfg.task, target="cup"), tdev, reset
    devices.disconnect()
    world.close()


@pytest.mark.parametrize("state", ["capture", "segment", "select_target", "plan", "grasp", "verify_lift", "place"])
def test_every_grasp_trial_state_reaches_failed_and_aborted(trial_rig, state):
    """A failure in any state ends the trial in failed with that state, Ctrl-C there in aborted with
    operator_abort; both leave the arm able to move and the recorded reason names the state."""
    from tasks.grasp import GraspTrial
    from tasks.machine import TaskFailedError

    task, tdev, reset = trial_rig
    for how in ("fail", "abort"):
        reset(11)
        trial = GraspTrial(tdev, task)
        original = getattr(trial, f"work_{state}")

        def broken(original=original, how=how):
            original()
            if how == "fail":
                raise TaskFailedError("device_fault", f"injected in {state}")
            raise KeyboardInterrupt

        setattr(trial, f"work_{state}", broken)
        if how == "fail":
            o = trial.run_trial()
            assert o.final_state == "failed" and o.reason == "device_fault"
        else:
            with pytest.raises(KeyboardInterrupt):
                trial.run_trial()
            o = trial.outcome
            assert o.final_state == "aborted" and o.reason == "operator_abort"
        assert o.reason_state == state and not o.lifted
        assert tdev.arm.safety_mode().can_move
