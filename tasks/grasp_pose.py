"""From a detection to a grasp the arm can execute: `T_base_grasp`, the opening, the width to expect.

The camera looks down at the table at about 80 deg, not straight down, so a rectangle's centre pixel is
where the grasp point *projects*, not a surface point: a depth read at the centre of a cup lands on its
inside bottom, 15 mm off the axis. Instead:

1. the object's top is a high percentile of the heights of its mask's depth points inside the rectangle
   (NaN-robust);
2. the grasp point lies `grasp_depth_m` below the top, never lower than the table plus the fingers'
   clearance;
3. the centre pixel's ray is intersected with that horizontal plane, and so are the rectangle's two ends
   along its closing direction: the closing direction and the opening come from those two points, not
   from the pixel angle;
4. the opening is clamped to the stroke and checked against the depth along the closing line, so that
   a pad does not land on the object;
5. the approach is straight down the table normal;
6. the gripper body's underside must clear the target's own top under its footprint (the obstacles leave the
   target out): where a top read too low would bring it down onto a rim, the grasp is raised until it clears,
   if the jaws still close on the object there.

`obstacles_from_depth` turns the rest of the capture (everything but the target) into boxes the planner
avoids, since scenes keep 20 mm between objects: room for a finger, not for the gripper body.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from cell.core.errors import PlanningError
from cell.core.validate import ConfigSection
from cell.robot.description import GripperGeometry
from cell.robot.model import HeightMap
from drivers.base import Intrinsics

__all__ = [
    "GraspGeometryConfig", "GraspPose", "grasp_outline_px", "grasp_pose", "heights_in_base", "obstacles_from_depth",
    "points_in_base", "project_to_image",
]


@dataclass(frozen=True)
class GraspGeometryConfig(ConfigSection):
    """How a detection becomes a grasp (`task.grasp` in a cell config)."""

    SECTION: ClassVar[str] = "task.grasp"

    # Grasp point this far below the object's top (the pads' centre line).
    grasp_depth_m: float = field(default=0.02, metadata={"min": 0.0, "max": 0.2})
    # The fingertips stay this far above the table.
    table_clearance_m: float = field(default=0.004, metadata={"min": 0.0, "max": 0.05})
    # Percentile of the mask's heights inside the rectangle taken as the object's top.
    top_percentile: float = field(default=90.0, metadata={"min": 50.0, "max": 100.0})
    # Added to the measured width before closing, each side gets half.
    opening_margin_m: float = field(default=0.02, metadata={"min": 0.0, "max": 0.1})
    # A pad footprint may hold surface points at most this far above the fingertip (depth noise).
    pad_tolerance_m: float = field(default=0.004, metadata={"min": 0.0, "max": 0.05})
    # Widen the opening in these steps (up to the stroke) while a pad would land on the object.
    widen_step_m: float = field(default=0.005, metadata={"gt": 0.0, "max": 0.05})
    # Closed on an object, the jaws should read at least this share of the expected width, minus
    # `width_tolerance_m`; below that the gripper holds nothing or a sliver.
    min_width_ratio: float = field(default=0.5, metadata={"min": 0.0, "max": 1.0})
    width_tolerance_m: float = field(default=0.006, metadata={"min": 0.0, "max": 0.05})
    # Obstacles: height-map cell size, the target mask's dilation, heights below this are the table.
    obstacle_cell_m: float = field(default=0.006, metadata={"gt": 0.002, "max": 0.1})
    obstacle_min_height_m: float = field(default=0.008, metadata={"min": 0.0, "max": 0.1})
    target_dilate_px: int = field(default=4, metadata={"min": 0, "max": 50})
    # The gripper body's underside stays this far above the target's top under its footprint (raising the grasp
    # where needed), and the footprint is grown by as much each side.
    body_clearance_m: float = field(default=0.005, metadata={"min": 0.0, "max": 0.05})


@dataclass(frozen=True)
class GraspPose:
    """A grasp in the robot base frame."""

    T_base_grasp: np.ndarray  # (4, 4) TCP pose: z = approach (down), y = closing direction
    opening_m: float  # jaw opening to pre-open to
    expected_width_m: float  # object width along the closing direction at the grasp height (or above the tips)
    top_z_m: float  # the object's top, base frame (where the grasp was raised to clear the body: the top under it)
    centre_m: np.ndarray  # (3,) grasp point, base frame
    ends_m: np.ndarray  # (2, 3) the rectangle's ends mapped onto the grasp plane


def _rays_base(u: np.ndarray, v: np.ndarray, K: Intrinsics, T_base_camera: np.ndarray) -> np.ndarray:
    """Unit-less ray directions (camera z = 1) of pixels, rotated into the base frame; pixels of a lens
    with distortion (`K.distortion`, OpenCV's k1 k2 p1 p2 k3) are undistorted first. # (N, 3)"""
    x, y = (u - K.cx_px) / K.fx_px, (v - K.cy_px) / K.fy_px
    if any(K.distortion):
        import cv2

        uv = np.stack([u, v], axis=-1).reshape(-1, 1, 2).astype(np.float64)
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-9)  # to ~1e-6 px
        xy = cv2.undistortPoints(uv, K.K, np.asarray(K.distortion, float), criteria=criteria)
        x, y = xy[:, 0, 0].reshape(np.shape(u)), xy[:, 0, 1].reshape(np.shape(u))
    d = np.stack([x, y, np.ones_like(x, dtype=float)], axis=-1)
    return d @ T_base_camera[:3, :3].T


_RAYS: dict[tuple, np.ndarray] = {}


def _rays(depth_m: np.ndarray, K: Intrinsics, T_base_camera: np.ndarray) -> np.ndarray:
    h, w = depth_m.shape
    # The camera stands still between captures: its rays are computed once per intrinsics and pose.
    key = (h, w, K.fx_px, K.fy_px, K.cx_px, K.cy_px, tuple(K.distortion), np.asarray(T_base_camera, float).tobytes())
    rays = _RAYS.get(key)
    if rays is None:
        v, u = np.mgrid[0:h, 0:w].astype(np.float32)
        rays = _rays_base(u, v, K, T_base_camera).astype(np.float32)  # (H, W, 3)
        _RAYS.clear()
        _RAYS[key] = rays
    return rays


def points_in_base(depth_m: np.ndarray, K: Intrinsics, T_base_camera: np.ndarray) -> np.ndarray:
    """Every pixel's 3D point in the base frame (NaN where depth is missing). # (H, W, 3)"""
    rays = _rays(depth_m, K, T_base_camera)
    return rays * depth_m[..., None].astype(np.float32) + T_base_camera[:3, 3].astype(np.float32)


def heights_in_base(depth_m: np.ndarray, K: Intrinsics, T_base_camera: np.ndarray) -> np.ndarray:
    """Every pixel's height (base z) alone, a third of `points_in_base`'s work. # (H, W)"""
    rays = _rays(depth_m, K, T_base_camera)
    return rays[..., 2] * depth_m.astype(np.float32) + np.float32(T_base_camera[2, 3])


def _on_plane(u: float, v: float, z_m: float, K: Intrinsics, T_base_camera: np.ndarray) -> np.ndarray:
    """Where pixel (u, v)'s ray meets the horizontal plane z = z_m in the base frame. # (3,)"""
    d = _rays_base(np.array([u]), np.array([v]), K, T_base_camera)[0]
    o = T_base_camera[:3, 3]
    if abs(d[2]) < 1e-9:
        raise PlanningError("the camera ray runs parallel to the table; the grasp cannot be placed")
    s = (z_m - o[2]) / d[2]
    if s <= 0:
        raise PlanningError("the grasp plane lies behind the camera; check T_base_camera in the calibration")
    return o + s * d


def project_to_image(points_base_m: np.ndarray, K: Intrinsics, T_base_camera: np.ndarray) -> np.ndarray:
    """Pixels (column u, row v) where base-frame points appear in the image, lens distortion
    (`K.distortion`) applied, so that they sit on the captured image as the network saw it. # (N, 2)"""
    p = np.asarray(points_base_m, float).reshape(-1, 3)
    T_camera_base = np.linalg.inv(np.asarray(T_base_camera, float))
    p_cam = p @ T_camera_base[:3, :3].T + T_camera_base[:3, 3]  # (N, 3)
    if np.any(p_cam[:, 2] <= 0):
        raise PlanningError("a point to project lies behind the camera; check T_base_camera in the calibration")
    if any(K.distortion):
        import cv2

        uv, _ = cv2.projectPoints(p_cam.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K.K,
                                  np.asarray(K.distortion, float))
        return uv.reshape(-1, 2)
    x, y = p_cam[:, 0] / p_cam[:, 2], p_cam[:, 1] / p_cam[:, 2]
    return np.stack([K.fx_px * x + K.cx_px, K.fy_px * y + K.cy_px], axis=-1)


def grasp_outline_px(T_base_grasp: np.ndarray, opening_m: float, jaw_m: float, K: Intrinsics,
                     T_base_camera: np.ndarray) -> np.ndarray:
    """The executed grasp as a closed rectangle in the image: `opening_m` long along the closing direction
    (TCP y) and `jaw_m` (the pads' width) across it (TCP x), in the TCP's horizontal plane, projected
    with the intrinsics and `T_base_camera`. # (5, 2)"""
    T = np.asarray(T_base_grasp, float)
    o, x, y = T[:3, 3], T[:3, 0], T[:3, 1]
    corners = [o + sy * opening_m / 2 * y + sx * jaw_m / 2 * x
               for sy, sx in ((-1, -1), (1, -1), (1, 1), (-1, 1), (-1, -1))]
    return project_to_image(np.array(corners), K, T_base_camera)


def _rect_mask(shape: tuple[int, int], x: float, y: float, angle_rad: float, length_px: float,
               width_px: float) -> np.ndarray:
    """Pixels inside a rotated rectangle (length along the closing direction). # (H, W) bool"""
    h, w = shape
    c = np.array([math.cos(angle_rad), -math.sin(angle_rad)])  # closing direction in pixels
    p = np.array([-c[1], c[0]])
    v, u = np.mgrid[0:h, 0:w]
    du, dv = u - x, v - y
    a = du * c[0] + dv * c[1]
    b = du * p[0] + dv * p[1]
    return (np.abs(a) <= length_px / 2) & (np.abs(b) <= width_px / 2)


def _mask_holes(mask: np.ndarray) -> np.ndarray:
    """(H, W) bool: the pixels outside `mask` that it encloses (a ring's hole), those that no path of non-mask
    pixels joins to the image's border."""
    import cv2

    h, w = mask.shape
    free = np.ones((h + 2, w + 2), np.uint8)
    free[1:-1, 1:-1] = ~np.asarray(mask, bool)
    cv2.floodFill(free, np.zeros((h + 4, w + 4), np.uint8), (0, 0), 2)
    return free[1:-1, 1:-1] == 1


def _run_at(values: np.ndarray, at: float, *, gap_m: float) -> tuple[float, float, list[tuple[float, float]]] | None:
    """The run of `values` (positions along a line, metres) that holds `at` or lies nearest it, runs being split
    where consecutive positions are more than `gap_m` apart: (its low end, its high end, the gaps either side of
    it as (start, end)); None when there is one run only (no gap)."""
    v = np.sort(np.asarray(values, float))
    cuts = np.flatnonzero(np.diff(v) > gap_m)
    if len(cuts) == 0:
        return None
    starts = np.r_[0, cuts + 1]
    ends = np.r_[cuts, len(v) - 1]
    lo, hi = v[starts], v[ends]
    k = int(np.argmin(np.maximum(lo - at, 0.0) + np.maximum(at - hi, 0.0)))
    gaps = ([(float(hi[k - 1]), float(lo[k]))] if k > 0 else []) + (
        [(float(hi[k]), float(lo[k + 1]))] if k + 1 < len(lo) else [])
    return float(lo[k]), float(hi[k]), gaps


def _hole_seen(
    a_m: float, b_m: float, centre: np.ndarray, closing: np.ndarray, plate: np.ndarray, finger_width_m: float,
    holes: np.ndarray, pts: np.ndarray, origin_px: tuple[int, int], K: Intrinsics, T_base_camera: np.ndarray,
    *, below_z_m: float, share: float = 0.8,
) -> bool:
    """Whether the stretch from `a_m` to `b_m` along the closing line (a finger's width across it) is a hole of
    the target: at `share` of the points sampled over it the image shows a pixel the mask encloses but does not
    cover (`holes`, `_mask_holes`: not the gap between the target and a neighbour taken for it) with depth, below
    `below_z_m` (the floor seen through the hole; a patch with no depth on a solid object is no hole). `holes` and
    `pts` are the window at `origin_px` (row, column) of the image."""
    s, t = np.meshgrid(np.linspace(a_m, b_m, 17)[1:-1], np.array([-0.25, 0.0, 0.25]) * finger_width_m)
    p = centre + closing * s.reshape(-1, 1) + plate * t.reshape(-1, 1)
    uv = np.rint(project_to_image(p, K, T_base_camera)).astype(int) - np.array([origin_px[1], origin_px[0]])
    h, w = holes.shape
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    if not inside.all():
        return False
    col, row = uv[:, 0], uv[:, 1]
    z = pts[row, col, 2]
    seen = holes[row, col] & np.isfinite(z) & (z < below_z_m)
    return float(seen.mean()) >= share


def _body_reach(
    pts: np.ndarray, mask: np.ndarray, centre: np.ndarray, closing: np.ndarray, plate: np.ndarray,
    body_size_m: tuple[float, float], *, margin_m: float, cell_m: float, above_z_m: float,
) -> float | None:
    """The height of the target's top under the gripper body's footprint (`body_size_m`: across and along the
    closing direction, centred on the TCP, grown by `margin_m` each side) where it is above `above_z_m`: the highest
    second-highest reading of the mask's in a square cell of `cell_m` (a grid on the base frame's origin), so that a
    lone reading is noise, as in the obstacle map; None where no cell under the footprint holds two readings above
    `above_z_m`."""
    z = pts[..., 2]
    high = mask & (z > above_z_m)  # NaN compares False
    if int(high.sum()) < 2:
        return None
    p = pts[high].astype(np.float64)
    rel = p[:, :2] - centre[:2]
    under = ((np.abs(rel @ plate[:2]) <= body_size_m[0] / 2 + margin_m)
             & (np.abs(rel @ closing[:2]) <= body_size_m[1] / 2 + margin_m))
    p = p[under]
    if len(p) < 2:
        return None
    ij = np.floor(p[:, :2] / cell_m).astype(np.int64)
    ij -= ij.min(axis=0)
    cell = ij[:, 0] * (int(ij[:, 1].max()) + 1) + ij[:, 1]
    order = np.lexsort((p[:, 2], cell))  # by cell, then height
    cell, zs = cell[order], p[order, 2]
    last = np.flatnonzero(np.r_[cell[1:] != cell[:-1], True])  # each cell's highest reading
    second = last[(last > 0) & (cell[np.maximum(last - 1, 0)] == cell[last])] - 1
    return float(zs[second].max()) if len(second) else None


def grasp_pose(
    rect,
    mask: np.ndarray,
    depth_m: np.ndarray,
    K: Intrinsics,
    T_base_camera: np.ndarray,
    *,
    table_z_m: float,
    gripper: GripperGeometry,
    cfg: GraspGeometryConfig | None = None,
    points_m: np.ndarray | None = None,
) -> GraspPose:
    """The grasp in the base frame for grasp rectangle `rect` (a `perception.GraspRect` in the pixels of
    `depth_m`) on the object of `mask` (H, W bool), for `gripper` (its stroke, finger and body sizes). Raises
    `PlanningError` when no grasp can be placed (no depth on the object, an opening beyond the stroke, pads that
    would land on the object, a gripper body that would strike its top).

    `points_m` (H, W, 3), the capture's points in the base frame, may be passed when already computed.
    """
    cfg = cfg or GraspGeometryConfig()
    g = gripper
    if depth_m.shape != mask.shape:
        raise PlanningError(f"mask {mask.shape} and depth {depth_m.shape} differ in size")
    pts = points_in_base(depth_m, K, T_base_camera) if points_m is None else points_m
    # The jaws' work happens within their reach: a window around the rectangle, sized for the full stroke seen
    # from as close as the camera can measure (0.25 m). The body's check takes every point of the target.
    reach_px = K.fx_px * (g.stroke_m / 2 + g.finger_thickness_m + 0.02) / 0.25 + max(rect.opening_px, rect.jaw_px)
    h, w = mask.shape
    r0, r1 = max(0, int(rect.y - reach_px)), min(h, int(rect.y + reach_px) + 1)
    c0, c1 = max(0, int(rect.x - reach_px)), min(w, int(rect.x + reach_px) + 1)
    full_mask, full_pts = mask, pts
    pts, mask = pts[r0:r1, c0:c1], mask[r0:r1, c0:c1]
    z = pts[..., 2]
    # The rectangle grown by half its size: the object's top may show beyond the rectangle's ends.
    inside = _rect_mask(mask.shape, rect.x - c0, rect.y - r0, rect.angle_rad, rect.opening_px * 1.5,
                        max(rect.jaw_px * 1.5, 4))
    on = mask & inside & np.isfinite(z)
    if on.sum() < 5:
        on = mask & np.isfinite(z)
    if on.sum() < 5:
        raise PlanningError(
            f"no depth on the target near the grasp ({int(full_mask.sum())} mask pixels in all, "
            f"{int((mask & np.isfinite(z)).sum())} with depth within reach)"
        )
    top = float(np.percentile(z[on], cfg.top_percentile))
    floor = table_z_m + g.tcp_inset_m + cfg.table_clearance_m  # TCP height with the fingertips just clear
    z_grasp = max(top - cfg.grasp_depth_m, floor)
    place = _Placing(rect, mask, pts, (r0, c0), K, T_base_camera, g, cfg)
    pose = place.at(z_grasp, top)
    # The body's underside (the finger roots) must clear the target too: the planner leaves the target (its mask
    # grown by `target_dilate_px`) out of its obstacles, and the pads are all `place` checks. A top read too low (a
    # rectangle that saw only a cup's inside bottom) would send the body into the rim, so the grasp is raised until
    # the body clears what lies under it, where the jaws still close on the object at that height (on what it shows
    # along the same closing line there, a part of what they would have closed on lower down).
    roots = g.finger_length_m - g.tcp_inset_m  # TCP to the body's underside
    body_pts, body_mask = _left_out(full_pts, full_mask, cfg.target_dilate_px)
    for raises in range(_MAX_RAISES + 1):
        reach = _body_reach(body_pts, body_mask, pose.centre_m, pose.T_base_grasp[:3, 1], pose.T_base_grasp[:3, 0],
                            g.body_size_m, margin_m=cfg.body_clearance_m, cell_m=cfg.obstacle_cell_m,
                            above_z_m=pose.centre_m[2] + roots - cfg.body_clearance_m + 1e-4)
        if reach is None:
            return pose
        why = (f"the gripper body would strike the target's top ({reach * 1000:.0f} mm high) over a grasp at "
               f"{pose.centre_m[2] * 1000:.0f} mm")
        if raises == _MAX_RAISES:
            break
        raised = reach + cfg.body_clearance_m - roots
        try:
            pose = place.at(raised, max(top, reach), need_band=True)
        except PlanningError as e:
            raise PlanningError(f"{why}, and raised to {raised * 1000:.0f} mm to clear it: {e}") from None
    raise PlanningError(f"{why}, after raising it {_MAX_RAISES} times")


_MAX_RAISES = 3  # the grasp's centre moves with its height (the camera looks at 80 deg), and the footprint with it


def _left_out(pts: np.ndarray, mask: np.ndarray, dilate_px: int) -> tuple[np.ndarray, np.ndarray]:
    """The points and mask of the target's bounding box, its mask grown by `dilate_px` (the pixels the obstacle map
    leaves out, `obstacles_from_depth`): ((h, w, 3), (h, w) bool)."""
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    h, w = mask.shape
    r0, r1 = max(0, rows[0] - dilate_px), min(h, rows[-1] + dilate_px + 1)
    c0, c1 = max(0, cols[0] - dilate_px), min(w, cols[-1] + dilate_px + 1)
    return pts[r0:r1, c0:c1], _dilated(mask[r0:r1, c0:c1], dilate_px)


def _dilated(mask: np.ndarray, px: int) -> np.ndarray:
    """`mask` (H, W bool) grown by `px` pixels each way (a square of 2 px + 1)."""
    if not px:
        return np.asarray(mask, bool)
    import cv2

    k = 2 * px + 1
    return cv2.dilate(np.asarray(mask, np.uint8), np.ones((k, k), np.uint8)).astype(bool)


class _Placing:
    """A grasp rectangle placed at a given TCP height: the closing line, the object's width along it, the jaws
    centred on it and an opening whose pads land clear of the object and its neighbours."""

    def __init__(self, rect, mask: np.ndarray, pts: np.ndarray, origin_px: tuple[int, int], K: Intrinsics,
                 T_base_camera: np.ndarray, gripper: GripperGeometry, cfg: GraspGeometryConfig):
        self.rect, self.mask, self.pts, self.origin_px = rect, mask, pts, origin_px
        self.K, self.T_base_camera, self.g, self.cfg = K, T_base_camera, gripper, cfg
        self.holes: np.ndarray | None = None

    def at(self, z_grasp: float, top: float, *, need_band: bool = False) -> GraspPose:
        """The grasp with its TCP at height `z_grasp` (base z) on an object whose top is `top`; `need_band`: refuse
        (PlanningError) unless the object shows points along the closing line at the pads' centre line (the TCP's
        height) or above, instead of taking the rectangle's opening for its width where it shows none."""
        rect, mask, pts, K, T_base_camera, g, cfg = (self.rect, self.mask, self.pts, self.K, self.T_base_camera,
                                                     self.g, self.cfg)
        stroke_m, finger_thickness_m, finger_width_m = g.stroke_m, g.finger_thickness_m, g.finger_width_m
        z = pts[..., 2]
        centre = _on_plane(rect.x, rect.y, z_grasp, K, T_base_camera)
        c_px = np.array([math.cos(rect.angle_rad), -math.sin(rect.angle_rad)])
        half = rect.opening_px / 2
        a = _on_plane(rect.x - c_px[0] * half, rect.y - c_px[1] * half, z_grasp, K, T_base_camera)
        b = _on_plane(rect.x + c_px[0] * half, rect.y + c_px[1] * half, z_grasp, K, T_base_camera)
        closing = b - a
        closing[2] = 0.0
        n = np.linalg.norm(closing)
        if n < 1e-6:
            raise PlanningError("the grasp rectangle has no opening")
        closing /= n
        # The object's width along the closing line, from its own points near the line and above the plane (5 mm
        # below it, for the depth noise); where it shows fewer than three there (an object lower than the grasp
        # plane: a toothbrush under a grasp held up by the table clearance), from those above the fingertips.
        tip_z = z_grasp - g.tcp_inset_m
        rel = pts - centre
        along = rel[..., 0] * closing[0] + rel[..., 1] * closing[1]
        plate = np.array([-closing[1], closing[0], 0.0])
        across = rel[..., 0] * plate[0] + rel[..., 1] * plate[1]
        line = mask & np.isfinite(z) & (np.abs(across) <= finger_width_m / 2)
        band = line & (z >= z_grasp - 0.005)
        if band.sum() < 3:
            band = line & (z >= tip_z)  # everything the closing fingers can meet (the pads' check allows for noise)
        if need_band and int((band & (z >= z_grasp)).sum()) < 3:
            raise PlanningError(
                f"the target does not reach the pads' centre line ({z_grasp * 1000:.0f} mm) along the closing line"
            )
        wall = None
        if band.sum() >= 3:
            lo, hi = np.percentile(along[band], [2, 98])
            if hi - lo > stroke_m:
                # Wider than the stroke along this line, but a ring (a tape roll) can still be gripped by its wall
                # with one jaw in the hole: the run of the target's points at the grasp point, where a finger fits
                # into a gap beside it that is seen to be a hole (`_hole_seen`; the pads are then checked as for
                # any grasp).
                run = _run_at(along[band], 0.0, gap_m=finger_thickness_m + cfg.opening_margin_m)
                if run is not None and self.holes is None:
                    self.holes = _mask_holes(mask)
                if run is not None and any(
                    _hole_seen(a, b, centre, closing, plate, finger_width_m, self.holes, pts, self.origin_px, K,
                               T_base_camera, below_z_m=tip_z + cfg.pad_tolerance_m)
                    for a, b in run[2]
                ):
                    wall = run[:2]
                    lo, hi = wall
            centre = centre + closing * (lo + hi) / 2  # centre the jaws on what is there
            width = float(hi - lo)
        else:
            width = float(n)
        if wall is None:
            width = max(width, float(n) * 0.5)
        if width > stroke_m:
            raise PlanningError(
                f"the target is {width * 1000:.0f} mm wide here, more than the {stroke_m * 1000:.0f} mm stroke"
            )
        # Pads must not land on the object or a neighbour: try the planned opening, then narrower ones down
        # to a few millimetres of play (neighbours stand 20 mm off), then wider ones up to the stroke, and
        # keep the first whose two pad footprints hold no point above the fingertips.
        rel = pts - centre
        along = rel[..., 0] * closing[0] + rel[..., 1] * closing[1]
        across = rel[..., 0] * plate[0] + rel[..., 1] * plate[1]
        near = np.isfinite(z) & (np.abs(across) <= finger_width_m / 2) & (z > tip_z + cfg.pad_tolerance_m)
        a_near = np.abs(along[near])
        planned = min(width + cfg.opening_margin_m, stroke_m)
        least = min(width + min(cfg.opening_margin_m, 0.006), stroke_m)
        candidates = list(np.arange(planned, least - 1e-9, -cfg.widen_step_m / 2))
        candidates += list(np.arange(planned + cfg.widen_step_m, stroke_m + 1e-9, cfg.widen_step_m)) + [stroke_m]
        opening = None
        for o in candidates:
            if not np.any((a_near >= o / 2) & (a_near <= o / 2 + finger_thickness_m)):
                opening = float(o)
                break
        if opening is None:
            raise PlanningError(
                "a finger pad would land on the object or a neighbour at every opening up to the "
                f"{stroke_m * 1000:.0f} mm stroke"
            )
        approach = np.array([0.0, 0.0, -1.0])
        x_axis = np.cross(closing, approach)
        T = np.eye(4)
        T[:3, 0], T[:3, 1], T[:3, 2] = x_axis, closing, approach
        T[:3, 3] = centre
        return GraspPose(T, float(opening), width, top, centre, np.stack([a, b]))


def obstacles_from_depth(
    points_m: np.ndarray,
    exclude: np.ndarray,
    *,
    table_z_m: float,
    region_min_m: tuple[float, float],
    region_max_m: tuple[float, float],
    cfg: GraspGeometryConfig | None = None,
) -> HeightMap:
    """A height map of everything the capture sees above the table inside the region (base frame x, y),
    except the pixels of `exclude` (H, W bool: the target, dilated by `cfg.target_dilate_px`)."""
    cfg = cfg or GraspGeometryConfig()
    keep = ~_dilated(exclude, cfg.target_dilate_px)
    # Every other row and column: at about 1.3 mm a pixel there are still several points per cell.
    p = points_m[::2, ::2][keep[::2, ::2]]
    p = p[np.all(np.isfinite(p), axis=1)]
    (x0, y0), (x1, y1) = region_min_m, region_max_m
    cell = cfg.obstacle_cell_m
    nx, ny = max(1, math.ceil((x1 - x0) / cell)), max(1, math.ceil((y1 - y0) / cell))
    p = p[(p[:, 0] >= x0) & (p[:, 0] < x1) & (p[:, 1] >= y0) & (p[:, 1] < y1)]
    h = p[:, 2] - table_z_m
    p, h = p[h > cfg.obstacle_min_height_m], h[h > cfg.obstacle_min_height_m]
    grid = np.zeros((ny, nx))
    if len(p):
        ix = np.clip(((p[:, 0] - x0) / cell).astype(int), 0, nx - 1)
        iy = np.clip(((p[:, 1] - y0) / cell).astype(int), 0, ny - 1)
        lin = iy * nx + ix
        order = np.lexsort((h, lin))  # by cell, then height: a cell's last entry is its highest point
        lin, h = lin[order], h[order]
        last = np.r_[lin[1:] != lin[:-1], True]
        grid.flat[lin[last]] = h[last]
        count = np.bincount(lin, minlength=nx * ny).reshape(ny, nx)
        grid[count < 2] = 0.0  # a lone point is noise
    return HeightMap((float(x0), float(y0)), float(cell), grid, float(table_z_m))
