"""The simulated cell: kinematics against Pinocchio, servo tracking, rendering, masks, grasp physics,
the scene sampler and fault injection."""

from __future__ import annotations

import dataclasses
import os
import tempfile

_tmp = tempfile.mkdtemp(prefix="cell-test-sim-")
os.environ.setdefault("XDG_CACHE_HOME", os.path.join(_tmp, "cache"))
os.environ.setdefault("XDG_CONFIG_HOME", os.path.join(_tmp, "config"))
os.environ.setdefault("MUJOCO_GL", "egl")

import math  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import pinocchio as pin  # noqa: E402
import pytest  # noqa: E402

from cell.core.errors import ConfigError, DeviceError, DeviceNotConnectedError, SafetyError  # noqa: E402
from cell.core.validate import from_data  # noqa: E402
from cell.robot.config import BoxConfig  # noqa: E402
from cell.robot.description import aubo_i5  # noqa: E402
from cell.robot.trajectory import JointTrajectory  # noqa: E402
from cell.robot.urdf import to_urdf  # noqa: E402
from drivers import registry  # noqa: E402
from drivers.base import SafetyMode  # noqa: E402
from drivers.context import DriverContext  # noqa: E402
from drivers.sim import (  # noqa: E402
    OBJECT_CLASSES,
    OBJECT_NAMES,
    OBJECTS,
    Scene,
    SimArmConfig,
    SimCameraConfig,
    SimGripperConfig,
    SimWorld,
    SimWorldSpec,
    camera_pose,
    depression_angle_deg,
    sample_scene,
)
from drivers.sim.arm import SimArm  # noqa: E402
from drivers.sim.camera import SimCamera  # noqa: E402
from drivers.sim.config import tray_fixtures  # noqa: E402
from drivers.sim.gripper import SimGripper  # noqa: E402
from drivers.sim.scene import fixture_outline, footprint_corners  # noqa: E402

PERIOD_S = 0.008
DESC = aubo_i5()


# ------------------------------------------------------------------------------------------ helpers


def _pin_arm() -> tuple[pin.Model, pin.Data, int]:
    full = pin.buildModelFromXML(to_urdf(DESC))
    fingers = [full.getJointId(n) for n in ("finger_left_joint", "finger_right_joint")]
    model = pin.buildReducedModel(full, fingers, pin.neutral(full))
    return model, model.createData(), model.getFrameId(DESC.tcp_link)


PIN_MODEL, PIN_DATA, TCP_FRAME = _pin_arm()


def _fk(q: np.ndarray) -> np.ndarray:
    pin.framesForwardKinematics(PIN_MODEL, PIN_DATA, q)
    return PIN_DATA.oMf[TCP_FRAME].homogeneous


def _ik(T_target: np.ndarray, q_seed: np.ndarray) -> np.ndarray:
    """Damped least squares on the TCP pose, steps capped so that it stays on the seed's branch."""
    target = pin.SE3(T_target[:3, :3], T_target[:3, 3])
    q = q_seed.copy()
    for _ in range(500):
        pin.framesForwardKinematics(PIN_MODEL, PIN_DATA, q)
        cur = PIN_DATA.oMf[TCP_FRAME]
        err = pin.log6(cur.actInv(target)).vector
        if np.linalg.norm(err) < 1e-10:
            break
        J = pin.Jlog6(cur.actInv(target)) @ pin.computeFrameJacobian(PIN_MODEL, PIN_DATA, q, TCP_FRAME, pin.LOCAL)
        dq = J.T @ np.linalg.solve(J @ J.T + 1e-8 * np.eye(6), err)
        q = q + dq * min(1.0, 0.2 / max(np.linalg.norm(dq), 1e-12))
    assert np.linalg.norm(err) < 1e-8, "test IK did not converge"
    return (q + np.pi) % (2 * np.pi) - np.pi


def _quintic(q0: np.ndarray, q1: np.ndarray, duration_s: float) -> JointTrajectory:
    """Rest-to-rest minimum-jerk joint motion sampled at PERIOD_S."""
    t = np.arange(0.0, duration_s + 1e-9, PERIOD_S)
    s = t / duration_s
    p = 10 * s**3 - 15 * s**4 + 6 * s**5
    pd = (30 * s**2 - 60 * s**3 + 30 * s**4) / duration_s
    pdd = (60 * s - 180 * s**2 + 120 * s**3) / duration_s**2
    dq = q1 - q0
    return JointTrajectory(t, q0 + p[:, None] * dq, pd[:, None] * dq, pdd[:, None] * dq, PERIOD_S, "test")


# A configuration above the workspace centre, elbow up, gripper down: the seed for every IK here.
Q_ABOVE = np.array([0.27, -0.15, 2.19, 0.78, 1.571, 0.27])


@pytest.fixture(scope="module")
def world() -> SimWorld:
    w = SimWorld(DESC, SimWorldSpec())
    yield w
    w.close()


def _render_or_skip(fn):
    try:
        return fn()
    except DeviceError as e:
        if "OpenGL" in str(e):
            pytest.skip(f"no offscreen OpenGL here: {e}")
        raise


def _devices(world: SimWorld, arm: SimArmConfig | None = None, gripper: SimGripperConfig | None = None):
    a = SimArm(arm or SimArmConfig(), world)
    g = SimGripper(gripper or SimGripperConfig(), world)
    a.connect()
    g.connect()
    return a, g


def _lift_trial(world: SimWorld, name: str, grasp_index: int, offset_x_m: float = 0.0, force_frac: float = 0.5):
    """Pre-grasp above a grasp label, descend, close, lift 0.15 m, hold 3 s of sim time. Returns the
    object's rise after the lift and after the hold, the gripper states then, and the object's drift
    relative to the TCP during the hold."""
    world.reset(Scene.single(name, 0.45, 0.05, 0.3), arm_q_rad=Q_ABOVE)
    arm, grip = _devices(world)
    label = OBJECTS[name].grasps[grasp_index]
    T_grasp = world.object_poses()[name] @ label.T_object_grasp
    T_grasp[:3, 3] += offset_x_m * T_grasp[:3, 0]
    T_pre, T_lift = T_grasp.copy(), T_grasp.copy()
    T_pre[:3, 3] -= 0.10 * T_grasp[:3, 2]
    T_lift[:3, 3] += (0.0, 0.0, 0.15)
    q_pre = _ik(T_pre, Q_ABOVE)
    q_grasp = _ik(T_grasp, q_pre)
    q_lift = _ik(T_lift, q_grasp)
    world.set_arm_configuration(q_pre)
    grip.open(min(label.width_m + 0.02, grip.stroke_m))
    assert arm.execute(_quintic(q_pre, q_grasp, 1.0)).completed
    z0 = world.object_poses()[name][2, 3]
    grip.close(force_frac)
    assert arm.execute(_quintic(q_grasp, q_lift, 1.5)).completed
    after_lift = grip.state()
    T_tcp_obj = np.linalg.inv(world.tcp_pose()) @ world.object_poses()[name]
    rise_lift = world.object_poses()[name][2, 3] - z0
    assert arm.execute(_quintic(q_lift, q_lift, 3.0)).completed
    after_hold = grip.state()
    drift = np.linalg.norm((np.linalg.inv(world.tcp_pose()) @ world.object_poses()[name])[:3, 3] - T_tcp_obj[:3, 3])
    rise_hold = world.object_poses()[name][2, 3] - z0
    return rise_lift, rise_hold, after_lift, after_hold, drift


# --------------------------------------------------------------------------------------- kinematics


def test_tcp_matches_pinocchio_fk(world: SimWorld) -> None:
    """The simulator's TCP equals Pinocchio's FK of the same description at random configurations."""
    rng = np.random.default_rng(3)
    for _ in range(25):
        q = rng.uniform(-math.pi, math.pi, 6)
        world.set_arm_configuration(q)
        T_sim, T_pin = world.tcp_pose(), _fk(q)
        # Measured: 5.5e-16 m and 2.1e-15 (rotation matrix norm) over these 25: the MJCF carries the
        # description's numbers exactly, so a nanometre already means a rounded or misplaced origin.
        assert np.linalg.norm(T_sim[:3, 3] - T_pin[:3, 3]) < 1e-9
        assert np.linalg.norm(T_sim[:3, :3] - T_pin[:3, :3]) < 1e-9


def test_camera_pose_is_the_papers_tripod() -> None:
    """The default camera looks down at 80 deg from 0.6 m, opposite the arm, OpenCV axes, x horizontal."""
    spec = SimWorldSpec()
    T = camera_pose(spec)
    R = T[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(R), 1.0)
    assert abs(depression_angle_deg(spec) - 80.0) < 1e-9
    assert abs(T[2, 3] - spec.table_top_z_m - 0.6) < 1e-9
    assert T[0, 3] > spec.camera_look_at_m[0]  # beyond the workspace, on the far side from the base
    assert abs(R[2, 0]) < 1e-12  # image rows are level
    assert R[0, 1] > 0  # image down = towards the camera's side, so the robot enters from the top


def test_scene_region_is_in_view_and_reach(world: SimWorld) -> None:
    """Every corner of the scene region projects inside the image and is reachable top-down."""
    spec, cam = world.spec, SimCameraConfig()
    with SimCamera(cam, world) as camera:
        K = camera.intrinsics
    T_cw = np.linalg.inv(camera_pose(spec))
    x0, y0, x1, y1 = spec.scene_region_m
    down = np.diag([1.0, -1.0, -1.0])
    for x, y in ((x0, y0), (x0, y1), (x1, y0), (x1, y1)):
        p = T_cw @ (x, y, spec.table_top_z_m, 1.0)
        u, v = K.fx_px * p[0] / p[2] + K.cx_px, K.fy_px * p[1] / p[2] + K.cy_px
        assert 0 <= u < cam.width_px and 0 <= v < cam.height_px
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = down, (x, y, spec.table_top_z_m + 0.02)
        q = _ik(T, Q_ABOVE)
        assert np.all(np.abs(q) < math.radians(175))


# ---------------------------------------------------------------------------------------------- arm


def test_arm_tracks_a_trajectory(world: SimWorld) -> None:
    """execute() plays every sample in sim time and tracks within 1 mrad (sub-millimetre at the TCP)."""
    world.reset(Scene((), None), arm_q_rad=world.spec.initial_arm_q_rad)
    arm, _ = _devices(world)
    q_goal = Q_ABOVE
    traj = _quintic(arm.joint_positions(), q_goal, 1.5)
    t0 = world.time_s
    res = arm.execute(traj)
    assert res.completed and res.samples_sent == len(traj) and res.reason == ""
    assert abs(res.duration_s - traj.duration_s) < 0.25 and abs((world.time_s - t0) - res.duration_s) < 1e-9
    assert arm.last_max_tracking_error_rad < 1e-3
    assert np.linalg.norm(world.tcp_pose()[:3, 3] - _fk(q_goal)[:3, 3]) < 1e-3
    assert np.allclose(arm.joint_positions(), res.final_q_rad)
    assert arm.safety_mode() is SafetyMode.NORMAL


def test_arm_refuses_unsafe_trajectories(world: SimWorld) -> None:
    """A trajectory that starts away from the arm or leaves the joint limits never moves it."""
    world.set_arm_configuration(Q_ABOVE)
    arm, _ = _devices(world)
    with pytest.raises(SafetyError, match="starts"):
        arm.execute(_quintic(Q_ABOVE + 0.1, Q_ABOVE, 0.5))
    beyond = Q_ABOVE.copy()
    beyond[0] = math.radians(179)
    with pytest.raises(SafetyError, match="limits"):
        arm.execute(_quintic(Q_ABOVE, beyond, 0.5))
    assert np.allclose(world.arm_q(), Q_ABOVE, atol=1e-4)  # the body never moved


def test_arm_abort_ends_execution_early(world: SimWorld) -> None:
    """abort() from another thread stops a running execute() with completed=False."""
    world.set_arm_configuration(Q_ABOVE)
    arm, _ = _devices(world, SimArmConfig(pace_realtime=True))
    traj = _quintic(Q_ABOVE, Q_ABOVE + (0.3, 0.0, 0.0, 0.0, 0.0, 0.0), 2.0)
    timer = threading.Timer(0.2, arm.abort)
    timer.start()
    t = time.perf_counter()
    res = arm.execute(traj)
    timer.join()
    assert not res.completed and res.reason == "aborted"
    assert 0 < res.samples_sent < len(traj) and time.perf_counter() - t < 1.5
    assert np.abs(world.arm_qd()).max() < 0.05


def test_collision_with_the_table_is_a_protective_stop(world: SimWorld) -> None:
    """Driving the gripper into the table ends in ProtectiveStop instead of passing through it."""
    world.reset(Scene((), None), arm_q_rad=Q_ABOVE)
    arm, _ = _devices(world)
    T = _fk(Q_ABOVE)
    T[2, 3] = -0.05
    q_low = _ik(T, Q_ABOVE)
    with pytest.raises(DeviceError, match="ProtectiveStop") as info:
        arm.execute(_quintic(Q_ABOVE, q_low, 1.5))
    assert not info.value.result.completed
    assert arm.safety_mode() is SafetyMode.PROTECTIVE_STOP
    assert world.tcp_pose()[2, 3] > -0.01
    with pytest.raises(DeviceError, match="ProtectiveStop"):
        arm.execute(_quintic(arm.joint_positions(), Q_ABOVE, 0.5))
    arm.disconnect()
    arm.connect()
    assert arm.safety_mode() is SafetyMode.NORMAL


# ------------------------------------------------------------------------------------------- camera


def test_capture_gives_rgbd_with_holes(world: SimWorld) -> None:
    """capture() returns uint8 RGB and float32 metric depth of the configured size, with NaN holes."""
    world.reset(sample_scene(world.spec, "multi", target="cup", seed=2), arm_q_rad=world.spec.initial_arm_q_rad)
    cam = SimCamera(SimCameraConfig(hole_fraction=0.02), world)
    cam.connect()
    frame = _render_or_skip(cam.capture)
    assert frame.rgb.shape == (480, 640, 3) and frame.rgb.dtype == np.uint8
    assert frame.depth_m.shape == (480, 640) and frame.depth_m.dtype == np.float32
    holes = np.isnan(frame.depth_m).mean()
    assert 0.015 < holes < 0.1
    valid = frame.depth_m[np.isfinite(frame.depth_m)]
    assert valid.min() >= cam.config.min_range_m and valid.max() <= cam.config.max_range_m
    # The optical axis meets the bare table at the look-at point, 0.6 / sin(80 deg) away.
    centre = frame.depth_m[230:250, 310:330]
    assert abs(np.nanmedian(centre) - 0.6 / math.sin(math.radians(80))) < 0.005
    assert frame.intrinsics.fx_px == frame.intrinsics.fy_px and frame.intrinsics.width_px == 640
    assert frame.timestamp_s == world.time_s
    assert frame.rgb.std() > 10  # not a blank image


def test_masks_identify_each_object(world: SimWorld) -> None:
    """render_masks() labels every object with its instance and class id, where the camera model says."""
    scene = sample_scene(world.spec, "multi", target="tape", n_distractors=(4, 4), seed=5)
    world.reset(scene, arm_q_rad=world.spec.initial_arm_q_rad)
    masks = _render_or_skip(world.render_masks)
    assert masks.instance_id.shape == (480, 640) and masks.class_id.dtype == np.uint8
    assert masks.instance_names == ("background", *scene.names)
    with SimCamera(SimCameraConfig(), world) as camera:
        K = camera.intrinsics
    T_cw = np.linalg.inv(world.camera_pose())
    for k, (name, T) in enumerate(world.object_poses().items(), start=1):
        pixels = masks.instance_id == k
        assert pixels.sum() > 100, name
        assert np.all(masks.class_id[pixels] == OBJECT_CLASSES.index(name))
        # The mask lies within the projection of the object's bounding box and spans most of it.
        lo, hi = OBJECTS[name].bounds_m()
        corners = np.array([[x, y, z, 1.0] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        p = (T_cw @ T @ corners.T)[:3]
        u, v = K.fx_px * p[0] / p[2] + K.cx_px, K.fy_px * p[1] / p[2] + K.cy_px
        rows, cols = np.nonzero(pixels)
        assert cols.min() >= u.min() - 3 and cols.max() <= u.max() + 3, name
        assert rows.min() >= v.min() - 3 and rows.max() <= v.max() + 3, name
        assert np.ptp(cols) > 0.5 * np.ptp(u) and np.ptp(rows) > 0.5 * np.ptp(v), name
    assert np.all(masks.class_id[masks.instance_id == 0] == 0)


# ------------------------------------------------------------------------------------------ grasps


def test_good_grasp_holds_through_lift_and_carry(world: SimWorld) -> None:
    """A grasp at a label frame lifts the tape 0.15 m and holds it, without creeping, for 3 s."""
    rise_lift, rise_hold, after_lift, after_hold, drift = _lift_trial(world, "tape", 0)
    assert after_lift.holding and after_hold.holding
    assert abs(rise_lift - 0.15) < 0.01 and abs(rise_hold - 0.15) < 0.01
    assert drift < 0.002
    assert abs(after_hold.width_m - OBJECTS["tape"].grasps[0].width_m) < 0.004


def test_rim_grasp_of_the_cup_holds(world: SimWorld) -> None:
    """The cup lifted by its rim (one finger inside) stays in the fingers for the whole hold."""
    rim = next(i for i, g in enumerate(OBJECTS["cup"].grasps) if g.width_m < 0.01)
    _, rise_hold, _, after_hold, drift = _lift_trial(world, "cup", rim)
    assert after_hold.holding and abs(rise_hold - 0.15) < 0.015 and drift < 0.005


def test_offset_grasp_misses(world: SimWorld) -> None:
    """A grasp 45 mm to the side of the tape closes on nothing and leaves it on the table."""
    _, rise_hold, after_lift, after_hold, _ = _lift_trial(world, "tape", 0, offset_x_m=0.045)
    assert not after_lift.holding and not after_hold.holding
    assert abs(rise_hold) < 0.01 and after_hold.width_m < 0.002


def test_weak_squeeze_drops_a_heavy_can(world: SimWorld) -> None:
    """1 N per jaw cannot carry a full can: physics lets it slip out during the lift."""
    _, rise_hold, _, after_hold, _ = _lift_trial(world, "ring-pull-can", 0, force_frac=0.01)
    assert not after_hold.holding and rise_hold < 0.05


# ------------------------------------------------------------------------------------------- scenes


def test_scene_sampler_is_deterministic_and_non_overlapping() -> None:
    """Same seed, same scene; objects are distinct, inside the region and apart from each other."""
    spec = SimWorldSpec()
    a = sample_scene(spec, "multi", target="mouse", seed=11)
    b = sample_scene(spec, "multi", target="mouse", seed=11)
    c = sample_scene(spec, "multi", target="mouse", seed=12)
    assert a.names == b.names
    assert all(np.array_equal(p.T_world_object, q.T_world_object) for p, q in zip(a.objects, b.objects, strict=True))
    assert a.names != c.names or not np.allclose(a.objects[0].T_world_object, c.objects[0].T_world_object)
    x0, y0, x1, y1 = spec.scene_region_m
    for seed in range(15):
        s = sample_scene(spec, "multi", seed=seed)
        assert s.target == s.names[0] and 3 <= len(s.names) <= 6 and len(set(s.names)) == len(s.names)
        outlines = [footprint_corners(p.name, p.T_world_object) for p in s.objects]
        for o in outlines:
            assert o[:, 0].min() >= x0 and o[:, 0].max() <= x1 and o[:, 1].min() >= y0 and o[:, 1].max() <= y1
        for i in range(len(outlines)):
            for j in range(i + 1, len(outlines)):
                assert not _inside_any(_fill(outlines[i]), outlines[j]), (s.names[i], s.names[j])
    single = sample_scene(spec, "single", seed=4)
    assert len(single.objects) == 1 and single.target in OBJECT_NAMES
    with pytest.raises(ConfigError, match="one of"):
        sample_scene(spec, target="banana")


def test_a_crowded_region_keeps_fewer_distractors_instead_of_failing() -> None:
    """Distractors drawn that do not fit beside the others are left out, the last drawn first, down to
    n_distractors[0]; only when that many cannot be placed is it a ConfigError naming the bound."""
    spec = SimWorldSpec()
    x0, y0, x1, y1 = spec.scene_region_m
    cx, cy, half = (x0 + x1) / 2, (y0 + y1) / 2, 0.15
    region = (cx - half, cy - half, cx + half, cy + half)
    lo, hi = 2, 6
    small = dataclasses.replace(spec, scene_region_m=region)
    others = [n for n in OBJECT_NAMES if n != "cup"]
    dropped = 0
    for seed in range(5):
        rng = np.random.default_rng(seed)  # the sampler's first draws: how many distractors, which ones
        k = int(rng.integers(lo, hi + 1))
        drawn = ["cup", *(str(n) for n in rng.choice(others, size=k, replace=False))]
        s = sample_scene(small, "multi", target="cup", n_distractors=(lo, hi), seed=seed)
        assert s.names == sample_scene(small, "multi", target="cup", n_distractors=(lo, hi), seed=seed).names
        assert len(s.names) - 1 >= lo and list(s.names) == drawn[: len(s.names)]
        dropped += k - (len(s.names) - 1)
        outlines = [footprint_corners(p.name, p.T_world_object) for p in s.objects]
        for o in outlines:
            assert o[:, 0].min() >= region[0] and o[:, 0].max() <= region[2]
            assert o[:, 1].min() >= region[1] and o[:, 1].max() <= region[3]
        for i in range(len(outlines)):
            for j in range(i + 1, len(outlines)):
                assert not _inside_any(_fill(outlines[i]), outlines[j]), (s.names[i], s.names[j])
    assert dropped > 0
    with pytest.raises(ConfigError, match=r"lower n_distractors\[0\] \(6\)"):
        sample_scene(small, "multi", target="cup", n_distractors=(6, 6), seed=0)


def _fill(rect: np.ndarray, n: int = 12) -> np.ndarray:
    """A grid of n x n points spanning the parallelogram `rect` (4, 2), edges included. # (n * n, 2)"""
    a, b = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    return rect[0] + a.reshape(-1, 1) * (rect[1] - rect[0]) + b.reshape(-1, 1) * (rect[3] - rect[0])


def _inside_any(points: np.ndarray, rect: np.ndarray) -> bool:
    """True when any of `points` (N, 2) lies inside convex polygon `rect` (4, 2, counter-clockwise)."""
    edges = np.roll(rect, -1, axis=0) - rect
    rel = points[:, None, :] - rect[None, :, :]
    cross = edges[None, :, 0] * rel[..., 1] - edges[None, :, 1] * rel[..., 0]
    return bool(np.any(np.all(cross > 0, axis=1)))


def test_sampled_scene_settles_on_the_table(world: SimWorld) -> None:
    """A sampled multi-object scene rests where it was placed after physics settles it."""
    scene = sample_scene(world.spec, "multi", target="lipstick", n_distractors=(5, 5), seed=7)
    world.reset(scene, arm_q_rad=world.spec.initial_arm_q_rad, settle_s=1.0)
    poses = world.object_poses()
    for p in scene.objects:
        assert np.linalg.norm(poses[p.name][:2, 3] - p.T_world_object[:2, 3]) < 0.005, p.name
        assert poses[p.name][2, 2] > 0.99, p.name  # still upright


def test_objects_fit_the_gripper() -> None:
    """Ten Table V objects, class ids 1..10 in order, each with grasps a 0.085 m stroke can open."""
    assert OBJECT_CLASSES[0] == "background" and len(OBJECT_CLASSES) == 11
    for i, name in enumerate(OBJECT_NAMES, start=1):
        obj = OBJECTS[name]
        assert obj.class_id == i and obj.grasps and 0.01 < obj.mass_kg < 0.5
        for g in obj.grasps:
            assert 0.003 < g.width_m <= 0.085 - 0.01
            R = g.T_object_grasp[:3, :3]
            assert np.allclose(R.T @ R, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)


# ------------------------------------------------------------------------------------------- faults


def test_camera_fault_injection() -> None:
    """Injected capture timeouts and dropped frames raise DeviceError; other captures succeed."""
    ctx = DriverContext(description=DESC, sim_world=SimWorld(DESC, SimWorldSpec()))
    cfg = SimCameraConfig(fail_on_capture=(1,), drop_every=3, width_px=64, height_px=48)
    cam = registry.build("camera", "sim", cfg, ctx)
    with pytest.raises(DeviceNotConnectedError, match="connect"):
        cam.capture()
    with cam:
        assert _render_or_skip(cam.capture).rgb.shape == (48, 64, 3)
        with pytest.raises(DeviceError, match="timed out"):
            cam.capture(timeout_s=0.5)
        with pytest.raises(DeviceError, match="dropped"):
            cam.capture()
        assert cam.capture().depth_m.shape == (48, 64)
    ctx.sim_world.close()


def test_protective_stop_and_connection_loss_raise(world: SimWorld) -> None:
    """Injected faults raise DeviceError naming ProtectiveStop / connection loss mid-trajectory."""
    world.set_arm_configuration(Q_ABOVE)
    arm, _ = _devices(world, SimArmConfig(protective_stop_at_s=world.time_s + 0.3))
    traj = _quintic(Q_ABOVE, Q_ABOVE + (0.2, 0.0, 0.0, 0.0, 0.0, 0.0), 1.0)
    with pytest.raises(DeviceError, match="ProtectiveStop") as info:
        arm.execute(traj)
    assert 0 < info.value.result.samples_sent < len(traj)
    assert arm.safety_mode() is SafetyMode.PROTECTIVE_STOP
    arm.disconnect()
    arm.connect()
    arm, _ = _devices(world, SimArmConfig(lose_connection_at_s=world.time_s + 0.2))
    with pytest.raises(DeviceError, match="connection lost"):
        arm.execute(_quintic(arm.joint_positions(), Q_ABOVE, 1.0))
    with pytest.raises(DeviceNotConnectedError):
        arm.joint_positions()


def test_gripper_fault_and_disconnected_calls(world: SimWorld) -> None:
    """An injected close fault latches until reconnect; calls before connect() raise."""
    grip = SimGripper(SimGripperConfig(fault_on_close=(0,)), world)
    with pytest.raises(DeviceNotConnectedError):
        grip.close()
    grip.connect()
    with pytest.raises(DeviceError, match="fault"):
        grip.close(0.5)
    assert grip.state().fault
    with pytest.raises(DeviceError, match="faulted"):
        grip.open()
    grip.disconnect()
    grip.connect()
    assert grip.state().fault == "" and grip.open().width_m > 0.08
    with pytest.raises(DeviceError, match="force_frac"):
        grip.close(1.5)


def test_registry_builds_devices_sharing_one_world() -> None:
    """The three sim factories build their devices on the one SimWorld of the build context, and refuse
    a context without one."""
    ctx = DriverContext(description=DESC, sim_world=SimWorld(DESC, SimWorldSpec()))
    cam = registry.build("camera", "sim", SimCameraConfig(), ctx)
    arm = registry.build("arm", "sim", SimArmConfig(), ctx)
    grip = registry.build("gripper", "sim", SimGripperConfig(), ctx)
    assert cam.world is arm.world is grip.world is ctx.sim_world
    for context in (None, DriverContext(description=DESC)):
        with pytest.raises(ConfigError, match=r"DriverContext\.sim_world"):
            registry.build("arm", "sim", SimArmConfig(), context)


def test_world_spec_loads_through_the_config_schema() -> None:
    """The cell's config loader builds a SimWorldSpec with fixtures from YAML-like data and checks ranges."""
    data = {
        "timestep_s": 0.001,
        "fixtures": [
            {"name": "block", "size_m": [0.1, 0.1, 0.05], "position_m": [0.2, 0.4, 0.025], "rpy_deg": [0, 0, 30]}
        ],
    }
    spec = from_data(SimWorldSpec, data, "test.yaml", "sim")
    assert spec.timestep_s == 0.001 and isinstance(spec.fixtures[0], BoxConfig)
    world = SimWorld(DESC, spec)
    assert world.model.opt.timestep == 0.001
    np.testing.assert_allclose(world.model.geom("fixture/block").rgba, spec.fixture_rgba)


_BAD_FIXTURE = {"fixtures": [{"name": "a", "size_m": [0, 1, 1], "position_m": [0, 0, 0]}]}
_BAD_SIM_SETTINGS = [
    (lambda: SimCameraConfig(width_px=0), "devices.camera.width_px: expected a value >= 16 and <= 2048, found 0"),
    (
        lambda: SimCameraConfig(min_range_m=4.0),
        "devices.camera.min_range_m: expected a value below max_range_m = 3.0, found 4.0",
    ),
    (
        lambda: SimCameraConfig(fail_on_capture=(-1,)),
        "devices.camera.fail_on_capture: expected a value >= 0, found [-1]",
    ),
    (
        lambda: SimArmConfig(kp_nm_per_rad=(1.0, 2.0)),
        "devices.arm.kp_nm_per_rad: expected a list of 6 values, found [1.0, 2.0]",
    ),
    (lambda: SimGripperConfig(speed_m_s="fast"), "devices.gripper.speed_m_s: expected a number, found 'fast'"),
    (lambda: SimWorldSpec(cone="round"), "sim.cone: expected one of 'elliptic', 'pyramidal', found 'round'"),
    (
        lambda: SimWorldSpec(scene_region_m=(0.6, -0.2, 0.3, 0.2)),
        "sim.scene_region_m: expected (x_min, y_min, x_max, y_max) with x_min < x_max",
    ),
    (
        lambda: SimWorldSpec(scene_region_m=(0.3, -0.2, 1.5, 0.2)),
        "sim.scene_region_m: expected a region on the table [-0.45, -0.6, 1.15, 0.6], found [0.3, -0.2, 1.5, 0.2]",
    ),
    (
        lambda: SimWorldSpec(camera_look_at_m=(0.6, 0.0, 0.0), camera_position_m=(0.6, 0.0, 0.6)),
        "sim.camera_look_at_m: expected a point away from camera_position_m",
    ),
    (
        lambda: from_data(SimWorldSpec, {"timestep_s": 1.0}, "test.yaml", "sim"),
        "test.yaml: sim.timestep_s: expected a value >= 0.0001 and <= 0.01, found 1.0",
    ),
    (
        lambda: from_data(SimWorldSpec, _BAD_FIXTURE, "test.yaml", "sim"),
        "test.yaml: sim.fixtures[0].size_m: expected a value > 0.0, found [0.0, 1.0, 1.0]",
    ),
    (
        lambda: from_data(SimCameraConfig, {"fps": 30}, "test.yaml", "devices.camera"),
        "test.yaml: devices.camera.fps: unknown key",
    ),
]


@pytest.mark.parametrize(("build", "message"), _BAD_SIM_SETTINGS)
def test_sim_config_errors_name_the_key_expected_and_found(build, message: str) -> None:
    """A bad sim setting, from code or from YAML, is one ConfigError naming the key as written in a cell
    config, what was expected and what was found."""
    with pytest.raises(ConfigError) as info:
        build()
    assert message in str(info.value)


def test_scenes_keep_clear_of_fixtures() -> None:
    """With a tray in a corner of the scene region, sampled objects never overlap it."""
    spec = SimWorldSpec(fixtures=tray_fixtures((0.55, 0.17)))
    tray = [fixture_outline(fx) for fx in spec.fixtures]
    world = SimWorld(DESC, spec)
    assert all(world.model.geom(f"fixture/{fx.name}").id >= 0 for fx in spec.fixtures)
    for seed in range(8):
        scene = sample_scene(spec, "multi", n_distractors=(2, 3), seed=seed)
        for p in scene.objects:
            pts = _fill(footprint_corners(p.name, p.T_world_object))
            assert not any(_inside_any(pts, t) for t in tray), (seed, p.name)


def test_capture_while_the_arm_moves_in_another_thread(world: SimWorld) -> None:
    """Rendering from one thread while another executes a trajectory works and sees time advance."""
    world.reset(Scene.single("cup", 0.45, 0.0), arm_q_rad=Q_ABOVE)
    arm, _ = _devices(world, SimArmConfig(pace_realtime=True))
    cam = SimCamera(SimCameraConfig(width_px=160, height_px=120), world)
    cam.connect()
    _render_or_skip(cam.capture)
    errors: list[BaseException] = []

    def run() -> None:
        try:
            arm.execute(_quintic(Q_ABOVE, Q_ABOVE + (0.2, 0.0, 0.0, 0.0, 0.0, 0.0), 0.5))
        except BaseException as e:  # handed to the main thread
            errors.append(e)

    worker = threading.Thread(target=run)
    worker.start()
    stamps = []
    while worker.is_alive():
        stamps.append(cam.capture().timestamp_s)
        time.sleep(0.02)  # a camera's frame period; a tight loop would hog the world's lock
    worker.join()
    assert not errors and len(stamps) >= 2 and stamps[-1] > stamps[0]
