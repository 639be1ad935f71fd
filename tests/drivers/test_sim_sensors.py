"""The simulated sensors are not ideal: colour noise and lens distortion in the camera, encoder noise and
zero offsets in the arm, each as configured, consistently (what is reported matches where things are)."""

from __future__ import annotations

import dataclasses
import os
import tempfile

_tmp = tempfile.mkdtemp(prefix="cell-test-sim-sensors-")
os.environ.setdefault("XDG_CACHE_HOME", os.path.join(_tmp, "cache"))
os.environ.setdefault("XDG_CONFIG_HOME", os.path.join(_tmp, "config"))
os.environ.setdefault("MUJOCO_GL", "egl")

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import pinocchio as pin  # noqa: E402
import pytest  # noqa: E402

from cell.core.errors import ConfigError, DeviceError  # noqa: E402
from cell.core.validate import from_data  # noqa: E402
from cell.robot.description import aubo_i5  # noqa: E402
from cell.robot.trajectory import JointTrajectory  # noqa: E402
from cell.robot.urdf import to_urdf  # noqa: E402
from drivers.base import Intrinsics  # noqa: E402
from drivers.sim import Scene, SimArmConfig, SimCameraConfig, SimWorld, SimWorldSpec, sample_scene  # noqa: E402
from drivers.sim.arm import SimArm  # noqa: E402
from drivers.sim.camera import SimCamera, apply_rgb_noise, intrinsics_from_fovy, lens_warp  # noqa: E402
from tasks.grasp_pose import points_in_base  # noqa: E402

DESC = aubo_i5()
PERIOD_S = 0.008
# Above the workspace centre, elbow up, gripper down; out of the camera's way at home.
Q_ABOVE = np.array([0.27, -0.15, 2.19, 0.78, 1.571, 0.27])
# A depth camera with no depth effects, so that depth shows the geometry alone.
EXACT_DEPTH = {"depth_noise_std_m": 0.0, "depth_unit_m": 0.0, "hole_fraction": 0.0, "edge_holes": False}
PINHOLE = (0.0, 0.0, 0.0, 0.0, 0.0)


@pytest.fixture(scope="module")
def world() -> SimWorld:
    w = SimWorld(DESC, SimWorldSpec())
    w.reset(Scene((), None), arm_q_rad=w.spec.initial_arm_q_rad)  # the bare table
    yield w
    w.close()


def _capture(world: SimWorld, **settings):
    try:
        with SimCamera(SimCameraConfig(**settings), world) as cam:
            return cam.capture()
    except DeviceError as e:
        if "OpenGL" in str(e):
            pytest.skip(f"no offscreen OpenGL here: {e}")
        raise


def _tcp_fk(q: np.ndarray) -> np.ndarray:
    full = pin.buildModelFromXML(to_urdf(DESC))
    fingers = [full.getJointId(n) for n in ("finger_left_joint", "finger_right_joint")]
    model = pin.buildReducedModel(full, fingers, pin.neutral(full))
    data = model.createData()
    pin.framesForwardKinematics(model, data, q)
    return data.oMf[model.getFrameId(DESC.tcp_link)].homogeneous


def _quintic(q0: np.ndarray, q1: np.ndarray, duration_s: float) -> JointTrajectory:
    t = np.arange(0.0, duration_s + 1e-9, PERIOD_S)
    s = t / duration_s
    p = 10 * s**3 - 15 * s**4 + 6 * s**5
    pd = (30 * s**2 - 60 * s**3 + 30 * s**4) / duration_s
    pdd = (60 * s - 180 * s**2 + 120 * s**3) / duration_s**2
    dq = q1 - q0
    return JointTrajectory(t, q0 + p[:, None] * dq, pd[:, None] * dq, pdd[:, None] * dq, PERIOD_S, "test")


# ------------------------------------------------------------------------------------ colour noise


def test_rgb_noise_has_the_configured_read_and_shot_noise():
    """Noise on a flat image has zero mean and the standard deviation sqrt(read^2 + gain * level)."""
    rng = np.random.default_rng(0)
    for level in (20, 128, 230):
        flat = np.full((200, 300, 3), level, np.uint8)
        cfg = SimCameraConfig(rgb_read_noise_dn=1.5, rgb_shot_noise_gain_dn=0.05)
        diff = apply_rgb_noise(flat, cfg, rng).astype(float) - level
        expected = np.sqrt(1.5**2 + 0.05 * level)
        assert abs(diff.mean()) < 0.05
        assert abs(diff.std() / expected - 1.0) < 0.05, (level, diff.std(), expected)
        for c in range(3):  # every channel, not the first alone
            assert abs(diff[..., c].std() / expected - 1.0) < 0.08


def test_rgb_noise_off_returns_the_image_and_a_seed_repeats():
    """With both noise terms 0 the image passes unchanged; the same seed gives the same noise."""
    img = np.random.default_rng(1).integers(0, 256, (48, 64, 3), dtype=np.uint8)
    off = SimCameraConfig(rgb_read_noise_dn=0.0, rgb_shot_noise_gain_dn=0.0)
    assert np.array_equal(apply_rgb_noise(img, off, np.random.default_rng(0)), img)
    cfg = SimCameraConfig()
    a = apply_rgb_noise(img, cfg, np.random.default_rng(5))
    b = apply_rgb_noise(img, cfg, np.random.default_rng(5))
    c = apply_rgb_noise(img, cfg, np.random.default_rng(6))
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_captures_carry_sensor_noise_by_default(world: SimWorld):
    """Two default captures of an unchanged scene differ by the sensor noise (about 1.9 DN each in
    mid-grey, so about 2.7 DN between two); a noise-free camera repeats its image exactly."""
    a, b = _capture(world, seed=1), _capture(world, seed=2)
    d = a.rgb.astype(float) - b.rgb.astype(float)
    assert 1.5 < d.std() < 4.0, d.std()
    clean = dict(rgb_read_noise_dn=0.0, rgb_shot_noise_gain_dn=0.0)
    assert np.array_equal(_capture(world, **clean).rgb, _capture(world, **clean).rgb)


# ----------------------------------------------------------------------------------------- the lens


def test_default_lens_is_reported_in_the_intrinsics(world: SimWorld):
    """The default camera has a small, non-zero distortion and reports exactly it."""
    cfg = SimCameraConfig()
    frame = _capture(world)
    assert frame.intrinsics.distortion == cfg.distortion and any(cfg.distortion)
    warp = lens_warp(intrinsics_from_fovy(cfg.width_px, cfg.height_px, cfg.fovy_deg), cfg.distortion)
    h, w = cfg.height_px, cfg.width_px
    v, u = np.mgrid[0:h, 0:w]
    shift = np.hypot(warp.map_u - warp.pad_px[0] - u, warp.map_v - warp.pad_px[1] - v)  # (H, W) px
    assert 2.0 < shift.max() < 15.0  # a few pixels in the corners: small, not zero
    assert shift[h // 4 : 3 * h // 4, w // 4 : 3 * w // 4].max() < 2.0


def _table_height_error_mm(frame, T_world_camera: np.ndarray, distortion) -> np.ndarray:
    """Heights above the table (mm) of the table pixels of `frame`, deprojected with `distortion`."""
    intr = frame.intrinsics
    h, w = frame.depth_m.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    uv = np.stack([u.ravel(), v.ravel()], axis=-1).reshape(-1, 1, 2)
    xy = cv2.undistortPoints(uv, intr.K, np.asarray(distortion, float),
                             criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-12)).reshape(h, w, 2)
    z = frame.depth_m.astype(np.float64)
    p_cam = np.stack([xy[..., 0] * z, xy[..., 1] * z, z], axis=-1)  # (H, W, 3)
    p_world = p_cam @ T_world_camera[:3, :3].T + T_world_camera[:3, 3]
    height = p_world[..., 2]
    on_table = np.isfinite(height) & (np.abs(height) < 0.02)
    return 1000.0 * height[on_table]


def test_distorted_image_and_depth_follow_the_reported_lens(world: SimWorld):
    """Depth through the default lens, deprojected with the reported distortion (by OpenCV, not the
    simulator's own inverse), puts the bare table at height 0 across the whole image within 0.3 mm;
    ignoring the distortion puts its corners about a millimetre off."""
    frame = _capture(world, **EXACT_DEPTH)
    T = world.camera_pose()
    right = _table_height_error_mm(frame, T, frame.intrinsics.distortion)
    wrong = _table_height_error_mm(frame, T, PINHOLE)
    assert right.size > 0.8 * frame.depth_m.size
    # Measured: 0.14 mm (depth resampled to the nearest source pixel) against 1.09 mm; the camera looks
    # down at 80 deg, so a ray error shows mostly along the table, little in height.
    assert np.abs(right).max() < 0.3, np.abs(right).max()
    assert np.abs(wrong).max() > 0.8, np.abs(wrong).max()


def test_colour_and_depth_pass_through_the_same_lens(world: SimWorld):
    """Colour and depth stay aligned through the lens: the pixels where the lens moved an object's
    edge in depth (against the pinhole image) are the pixels where it moved the edge in colour."""
    world.reset(sample_scene(world.spec, "multi", n_distractors=(4, 4), seed=2))
    try:
        clean = dict(rgb_read_noise_dn=0.0, rgb_shot_noise_gain_dn=0.0, **EXACT_DEPTH)
        lens, pinhole = _capture(world, **clean), _capture(world, **clean, distortion=PINHOLE)
    finally:
        world.reset(Scene((), None))
    depth_moved = np.abs(np.nan_to_num(lens.depth_m) - np.nan_to_num(pinhole.depth_m)) > 0.01
    colour_moved = np.abs(lens.rgb.astype(int) - pinhole.rgb.astype(int)).max(axis=-1) > 10
    near = cv2.dilate(colour_moved.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0  # an edge is 1-2 px wide
    assert depth_moved.sum() > 200, depth_moved.sum()
    assert (depth_moved & near).sum() > 0.9 * depth_moved.sum(), ((depth_moved & near).sum(), depth_moved.sum())


def test_grasp_geometry_deprojects_through_the_lens(world: SimWorld):
    """`points_in_base` (the grasp pose and obstacle code) uses the capture's distortion: the bare table
    comes out flat at height 0 within 0.3 mm (without the distortion: about 1 mm off)."""
    frame = _capture(world, **EXACT_DEPTH)
    pts = points_in_base(frame.depth_m, frame.intrinsics, world.camera_pose())
    z = pts[..., 2]
    table = np.isfinite(z) & (np.abs(z) < 0.02)
    assert table.sum() > 0.8 * z.size
    assert np.abs(z[table]).max() * 1000 < 0.3
    pinhole = Intrinsics(*[getattr(frame.intrinsics, f) for f in ("width_px", "height_px", "fx_px", "fy_px",
                                                                  "cx_px", "cy_px")])
    z_wrong = points_in_base(frame.depth_m, pinhole, world.camera_pose())[..., 2]
    assert np.nanmax(np.abs(z_wrong[table])) * 1000 > 0.8


def test_a_scenes_intrinsics_jitter_reaches_the_frames_through_the_lens():
    """With sim.randomise.intrinsics, each frame reports the scene's jittered focal lengths and principal
    point with the lens's distortion, and the image follows them: the bare table deprojects flat within
    0.3 mm through the reported intrinsics (before this, frames reported the nominal ones), while the
    nominal ones put it more than a millimetre off."""
    from drivers.sim.config import SimRandomisation

    spec = SimWorldSpec(randomise=SimRandomisation(intrinsics=True, principal_fraction=0.03))
    w = SimWorld(DESC, spec)
    try:
        nominal = intrinsics_from_fovy(640, 480, SimCameraConfig().fovy_deg)
        for seed in (1, 2):
            scene = sample_scene(spec, "single", seed=seed)
            w.reset(Scene((), looks=scene.looks), arm_q_rad=spec.initial_arm_q_rad)
            frame = _capture(w, **EXACT_DEPTH)
            k = frame.intrinsics
            fx, fy, px, py = scene.looks.intrinsics_jitter
            assert k.fx_px == pytest.approx(nominal.fx_px * fx) and k.fy_px == pytest.approx(nominal.fy_px * fy)
            assert k.cx_px == pytest.approx(nominal.cx_px + px * 640)
            assert k.cy_px == pytest.approx(nominal.cy_px + py * 480)
            assert k.distortion == SimCameraConfig().distortion
            assert abs(k.cx_px - nominal.cx_px) + abs(k.fx_px - nominal.fx_px) > 1.0, seed
            # The 99th percentile: the wider view of a shorter focal length takes in a fixture's edge.
            right = np.abs(_table_height_error_mm(frame, w.camera_pose(), k.distortion))
            assert right.size > 0.8 * frame.depth_m.size and np.percentile(right, 99) < 0.3, np.percentile(right, 99)
            stale = dataclasses.replace(frame, intrinsics=dataclasses.replace(nominal, distortion=k.distortion))
            wrong = np.abs(_table_height_error_mm(stale, w.camera_pose(), k.distortion))
            assert np.percentile(wrong, 99) > 1.0, (seed, np.percentile(wrong, 99))
    finally:
        w.close()


def test_a_lens_that_folds_the_image_is_refused():
    """A distortion whose radial mapping turns back inside the image is refused, naming the key."""
    with pytest.raises(ConfigError, match=r"devices\.camera\.distortion: expected a lens .* found \[0\.0, -1\.5"):
        from_data(SimCameraConfig, {"distortion": [0.0, -1.5, 0.0, 0.0, 0.0]}, "cell.yaml", "devices.camera")
    with pytest.raises(ConfigError, match=r"devices\.camera\.distortion: expected a list of 5 values"):
        from_data(SimCameraConfig, {"distortion": [0.1, 0.0]}, "cell.yaml", "devices.camera")


# ------------------------------------------------------------------------------------------ the arm


def _arm(world: SimWorld, **settings) -> SimArm:
    arm = SimArm(SimArmConfig(**settings), world)
    arm.connect()
    return arm


def test_arm_body_stands_at_the_command_plus_the_zero_offsets(world: SimWorld):
    """After a motion to q, the encoders read q (within noise and tracking) while the body stands at
    q + joint_zero_offset_rad: the TCP is where the URDF puts q + offset, not q."""
    cfg = SimArmConfig()
    offset = np.array(cfg.joint_zero_offset_rad)
    world.set_arm_configuration(Q_ABOVE + offset)
    arm = _arm(world)
    q_goal = Q_ABOVE + np.array([0.2, 0.0, 0.0, 0.0, 0.0, 0.3])
    assert arm.execute(_quintic(arm.joint_positions(), q_goal, 1.0)).completed
    assert np.abs(arm.joint_positions() - q_goal).max() < 2e-4
    assert np.abs(world.arm_q() - (q_goal + offset)).max() < 2e-4
    T_body, T_nominal = world.tcp_pose(), _tcp_fk(q_goal)
    err_mm = np.linalg.norm(T_body[:3, 3] - T_nominal[:3, 3]) * 1000
    assert 0.1 < err_mm < 2.0, err_mm  # what hand-eye calibration meets: the arm is not its URDF
    # The body is the URDF at its own angles (to 1e-5 m: MuJoCo's site pose is from the start of the last
    # step, its joint angles from the end).
    assert np.linalg.norm(T_body[:3, 3] - _tcp_fk(world.arm_q())[:3, 3]) < 1e-5


def test_encoder_noise_is_per_state_with_the_configured_spread(world: SimWorld):
    """Readings in one physical state repeat exactly; across states the reading minus the encoder angle
    is zero-mean noise of encoder_noise_std_rad."""
    world.set_arm_configuration(Q_ABOVE)
    arm = _arm(world, encoder_noise_std_rad=2e-5, seed=3)
    offset = np.array(arm.config.joint_zero_offset_rad)
    a, b = arm.joint_positions(), arm.joint_positions()
    assert np.array_equal(a, b)
    errors = []
    for _ in range(300):
        world.step(1)
        errors.append(arm.joint_positions() - (world.arm_q() - offset))
    e = np.array(errors)  # (300, 6)
    assert abs(e.mean()) < 3e-6 and abs(e.std() / 2e-5 - 1.0) < 0.1, (e.mean(), e.std())


def test_ideal_arm_reports_the_body(world: SimWorld):
    """With no noise and no offsets the arm reads exactly the simulated joints."""
    world.set_arm_configuration(Q_ABOVE)
    arm = _arm(world, encoder_noise_std_rad=0.0, joint_zero_offset_rad=(0.0,) * 6)
    assert np.array_equal(arm.joint_positions(), world.arm_q())
