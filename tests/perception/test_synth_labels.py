"""The synthetic label generator (`perception.datasets.synth`): grasp frames projected into the image, the
visibility / occlusion / tilt filters, the finger-pad collision test, and the label density as rendered."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cell.core.errors import PerceptionError
from perception.datasets.synth import (
    MAX_APPROACH_TILT_DEG,
    OPENING_MARGIN_M,
    PLATE_WIDTH_M,
    _pads_free,
    camera_matrix,
    grasp_visible,
    label_grasps,
    project_grasp,
)
from perception.grasp import GraspRect
from perception.metrics import angle_diff_deg

W, H = 160, 120
HEIGHT_M = 0.5  # the camera looks straight down from this height onto the table plane z = 0


def _camera() -> tuple[np.ndarray, np.ndarray]:
    """A camera 0.5 m above the origin looking straight down: image x = world x, image y = -world y."""
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # camera z (optical axis) = world -z
    T[:3, 3] = (0.0, 0.0, HEIGHT_M)
    return T, camera_matrix(60.0, W, H)


def _top_down(x_m: float, y_m: float, closing_deg: float, z_m: float = 0.0, tilt_deg: float = 0.0) -> np.ndarray:
    """A TCP frame (z approach, y closing) above (x, y), approaching straight down, or tilted about the
    closing axis by tilt_deg."""
    c, s = math.cos(math.radians(closing_deg)), math.sin(math.radians(closing_deg))
    closing = np.array([c, s, 0.0])
    approach = np.array([0.0, 0.0, -1.0])
    t = math.radians(tilt_deg)
    plate = np.cross(closing, approach)
    approach = math.cos(t) * approach + math.sin(t) * plate
    plate = np.cross(closing, approach)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2] = plate, closing, approach
    T[:3, 3] = (x_m, y_m, z_m)
    return T


def test_projection_of_a_top_down_grasp() -> None:
    """A top-down grasp frame projects to its pinhole pixel; the closing angle follows the frame's y axis on
    screen; the opening is (width + margin) * f / depth, capped by the gripper; the plate is PLATE_WIDTH_M wide."""
    T_wc, K = _camera()
    f = K[0, 0]
    rect, tilt = project_grasp(_top_down(0.05, 0.02, 30.0), 0.04, T_wc, K, max_opening_m=0.085)
    assert (rect.x, rect.y) == pytest.approx((K[0, 2] + f * 0.05 / HEIGHT_M, K[1, 2] - f * 0.02 / HEIGHT_M))
    # World y is image -y, so a world angle of +30 deg is +30 deg counter-clockwise on screen.
    assert rect.angle_deg == pytest.approx(30.0)
    assert rect.opening_px == pytest.approx((0.04 + OPENING_MARGIN_M) * f / HEIGHT_M)
    assert rect.jaw_px == pytest.approx(PLATE_WIDTH_M * f / HEIGHT_M)
    assert tilt == pytest.approx(math.degrees(math.atan(math.hypot(0.05, 0.02) / HEIGHT_M)), abs=1e-6)
    capped, _ = project_grasp(_top_down(0.0, 0.0, 0.0), 0.08, T_wc, K, max_opening_m=0.085)
    assert capped.opening_px == pytest.approx(0.085 * f / HEIGHT_M)


def test_projection_tilt_and_behind_the_camera() -> None:
    """The tilt is the angle between the approach and the camera ray; a grasp behind the camera is refused."""
    T_wc, K = _camera()
    _, tilt = project_grasp(_top_down(0.0, 0.0, 0.0, tilt_deg=40.0), 0.03, T_wc, K, 0.085)
    assert tilt == pytest.approx(40.0)
    with pytest.raises(PerceptionError, match="behind the camera"):
        project_grasp(_top_down(0.0, 0.0, 0.0, z_m=1.0), 0.03, T_wc, K, 0.085)


def _instances() -> np.ndarray:
    """Instance image: object 1 a 40 x 20 px bar at the centre, object 2 a block to its right; a ring
    (object 3) at the top left around a hole of table."""
    inst = np.zeros((H, W), np.int32)
    inst[50:70, 60:100] = 1
    inst[50:70, 108:130] = 2
    yy, xx = np.mgrid[0:H, 0:W]
    r = np.hypot(xx - 30, yy - 30)
    inst[(r >= 8) & (r <= 16)] = 3
    return inst


def test_pads_free_only_when_no_other_object_lies_under_a_pad() -> None:
    """Pads beside the opening on table or on the object itself are free; one landing on a neighbour, or off
    the image, is not."""
    inst = _instances()
    across = GraspRect(80.0, 60.0, math.radians(90.0), 30.0, 8.0)  # closing vertically across the bar
    assert _pads_free(across, inst, 1, pad_px=6.0)
    along = GraspRect(80.0, 60.0, 0.0, 50.0, 8.0)  # closing along the bar: the right pad reaches object 2
    assert not _pads_free(along, inst, 1, pad_px=6.0)
    assert _pads_free(GraspRect(80.0, 60.0, 0.0, 40.0, 8.0), inst, 1, pad_px=6.0)  # pads end short of it
    assert not _pads_free(GraspRect(5.0, 100.0, 0.0, 20.0, 8.0), inst, 0, pad_px=6.0)  # a pad off the image


def _frame_at(px: float, py: float, closing_deg: float) -> np.ndarray:
    """The top-down frame whose centre projects to pixel (px, py) of `_camera`."""
    _, K = _camera()
    f = K[0, 0]
    return _top_down((px - K[0, 2]) * HEIGHT_M / f, -(py - K[1, 2]) * HEIGHT_M / f, closing_deg)


def test_visibility_on_the_object_through_a_hole_and_behind_another() -> None:
    """A grasp is visible when its centre shows its object, or shows the table through a hole while both jaw
    contacts land on the object's rim; a centre on another object, or a contact off the object, is hidden."""
    T_wc, K = _camera()
    inst = _instances()
    f = K[0, 0]
    width_px = 32.0  # the ring's outer diameter
    width_m = width_px * HEIGHT_M / f

    def visible(px, py, closing, own, w=width_m):
        T = _frame_at(px, py, closing)
        rect, _ = project_grasp(T, w, T_wc, K, 0.2)
        return grasp_visible(T, w, rect, inst, own, T_wc, K)

    assert visible(80, 60, 90.0, 1)  # on the bar
    assert not visible(124, 60, 90.0, 1)  # its centre shows object 2
    assert visible(30.5, 30.5, 0.0, 3) and visible(30.5, 30.5, 60.0, 3)  # across the ring's hole: rim contacts
    assert not visible(30.5, 30.5, 0.0, 3, w=4 * HEIGHT_M / f)  # too narrow: its contacts fall in the hole
    assert not visible(150, 110, 0.0, 1)  # the table, with no object under the contacts


def test_label_grasps_sorts_frames_into_positives_negatives_and_dropped() -> None:
    """Visible, upright frames with free pads are positives; one whose pad lands on a neighbour is a negative;
    a hidden one counts as occluded and one approached over MAX_APPROACH_TILT_DEG off the ray as tilted."""
    T_wc, K = _camera()
    inst = _instances()
    f = K[0, 0]
    m = HEIGHT_M / f  # metres per pixel on the table
    tilted = _frame_at(80, 60, 90.0)
    tilted[:3, :3] = _top_down(0, 0, 90.0, tilt_deg=MAX_APPROACH_TILT_DEG + 10)[:3, :3]
    frames = [
        (_frame_at(80, 60, 90.0), 20 * m),  # across the bar
        (_frame_at(90, 60, 0.0), 34 * m),  # along the bar, near its right end: a pad on object 2
        (_frame_at(124, 60, 90.0), 12 * m),  # centre on object 2
        (tilted, 20 * m),
    ]
    labels = label_grasps(frames, inst, 1, T_wc, K, max_opening_m=1.0, pad_px=6.0)
    assert len(labels.positives) == 1 and angle_diff_deg(labels.positives[0], 90.0) < 1e-6
    assert len(labels.negatives) == 1 and labels.occluded == 1 and labels.tilted == 1


# --- the density rule, as rendered -----------------------------------------------------------------------
@pytest.fixture(scope="module")
def world():
    from cell.config import load_config, shipped_config_path
    from cell.wiring import build_sim_world

    cfg = load_config(shipped_config_path("sim.yaml"))
    w = build_sim_world(cfg)
    yield w, cfg
    w.close()


def _view(world, name: str, yaw_deg: float = 20.0):
    from drivers.sim import Scene
    from perception.datasets.synth import render_labelled

    w, cfg = world
    x0, y0, x1, y1 = w.spec.scene_region_m
    w.reset(Scene.single(name, (x0 + x1) / 2, (y0 + y1) / 2, math.radians(yaw_deg), w.spec.table_top_z_m),
            arm_q_rad=cfg.robot.home_rad)
    view = render_labelled(w, 320, 240, cfg.robot.gripper.stroke_m)
    px_per_m = w.intrinsics(320, 240).K[0, 0] / float(np.nanmedian(view.depth_m))
    return view, px_per_m


def test_labels_run_along_a_body_every_10_mm(world) -> None:
    """A stapler's labels close across it, centred on a line along its body no more than ~10 mm apart in the
    image (the density rule), each positive and on the stapler."""
    view, px_per_m = _view(world, "stapler")
    g = view.positives
    assert len(g) >= 8 and view.occluded == 0 and not view.negatives
    angle = g[0].angle_deg
    assert all(angle_diff_deg(r, angle) < 3.0 for r in g)
    centres = np.array([[r.x, r.y] for r in g])
    axis = np.array([-math.sin(math.radians(angle)), -math.cos(math.radians(angle))])  # across the closing
    along = np.sort(centres @ axis)
    gaps_m = np.diff(along) / px_per_m
    assert np.all(gaps_m < 0.0125) and np.all(gaps_m > 0.005)
    assert all(view.class_id[round(r.y), round(r.x)] == 1 for r in g)  # the stapler's class id


def test_a_can_is_labelled_every_15_deg_about_its_axis(world) -> None:
    """A ring-pull can gets one label per 15 deg of closing direction, all at its centre: 12 over 180 deg."""
    view, _ = _view(world, "ring-pull-can")
    g = view.positives
    assert len(g) == 12
    angles = np.sort([r.angle_deg for r in g])
    assert np.allclose(np.diff(angles), 15.0, atol=2.0)
    assert np.ptp([r.x for r in g]) < 1.0 and np.ptp([r.y for r in g]) < 1.0


def test_a_tape_is_labelled_across_its_hole_and_every_30_deg_round_its_rim(world) -> None:
    """A tape roll keeps its 12 grasps across the diameter (judged on the rim, though the centre pixel shows
    the table through the hole) and 12 rim grasps every 30 deg round it."""
    view, _ = _view(world, "tape")
    g = view.positives
    assert view.occluded == 0 and len(g) == 24
    centre = np.mean([[r.x, r.y] for r in g], axis=0)
    radius = np.array([math.hypot(r.x - centre[0], r.y - centre[1]) for r in g])
    across = [r for r, d in zip(g, radius, strict=True) if d < 2.0]
    rim = [r for r, d in zip(g, radius, strict=True) if d >= 2.0]
    assert len(across) == 12 and len(rim) == 12
    assert view.class_id[round(centre[1]), round(centre[0])] == 0  # the hole shows the table
    bearings = np.sort([math.degrees(math.atan2(r.y - centre[1], r.x - centre[0])) % 360 for r in rim])
    assert np.allclose(np.diff(bearings), 30.0, atol=4.0)
