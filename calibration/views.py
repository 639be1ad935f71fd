"""View planning for the eye-to-hand calibration: which board poses to visit, and in which order.

Candidates are board poses in front of the roughly known camera: the board centre on a ray through the
central part of the image at a working distance, its face tilted about two axes and spun about its
normal. A candidate is kept when the whole board projects inside the image (lens distortion included)
and the arm reaches it without collision. From those, a greedy farthest-point pass picks the N most
diverse in orientation (and a little in position), each reachable by a planned motion from the previous
one, so that the views chain into one collision-free tour.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import cv2
import numpy as np

from calibration.board import CharucoBoardSpec
from calibration.config import CalibrationConfig, board_spec, nominal_T_flange_board
from calibration.handeye import check_motion_diversity
from calibration.transforms import invert, rotation_angle_deg, so3_exp
from cell.core.errors import CalibrationError, PlanningError
from cell.core.geometry import look_at, pose_matrix

if TYPE_CHECKING:  # the planner comes from the caller: importing it here would load pinocchio with the config
    from cell.robot.motion import MotionPlanner

__all__ = ["CameraModel", "PlannedView", "board_in_view", "plan_views"]

log = logging.getLogger(__name__)

# Keep the board's outer corners this far inside the image: a corner at the very edge is cut off by
# the first pixel of arm jitter, and edge pixels carry the most distortion.
IN_VIEW_MARGIN_PX = 25.0
# Only the central part of the image (fractions of width and height) holds candidate board centres.
CENTRE_BAND = (0.3, 0.7)
# Tilt of a candidate's face, as fractions of calibration.max_tilt_deg: below 0.35 a view adds too
# little rotation to the solve.
TILT_BAND = (0.35, 1.0)
MAX_SPIN_RAD = math.pi / 3  # spin about the board normal, either way
# Diversity score: degrees of orientation difference plus this many degrees per metre of position.
POSITION_WEIGHT_DEG_PER_M = 100.0
# Chaining tries the most diverse few candidates before settling for a less diverse one.
CHAIN_TRIES = 20


class CameraModel(Protocol):
    """What view planning needs of the camera (drivers.base.Intrinsics satisfies it)."""

    width_px: int
    height_px: int
    distortion: tuple[float, ...]

    @property
    def K(self) -> np.ndarray: ...  # (3, 3)


@dataclass(frozen=True, eq=False)
class PlannedView:
    q_rad: np.ndarray  # (6,) joint target
    T_base_flange: np.ndarray  # (4, 4) planned flange pose


def _dist(camera: CameraModel) -> np.ndarray:
    return np.asarray(camera.distortion, float)


def board_in_view(
    T_camera_board: np.ndarray, spec: CharucoBoardSpec, camera: CameraModel, margin_px: float = IN_VIEW_MARGIN_PX
) -> bool:
    """Whether the board's four outer corners lie in front of the camera and project at least
    `margin_px` inside the image, through the camera's lens distortion."""
    corners = np.array(
        [[0, 0, 0], [spec.width_m, 0, 0], [spec.width_m, spec.height_m, 0], [0, spec.height_m, 0]], float
    )  # (4, 3)
    pc = corners @ T_camera_board[:3, :3].T + T_camera_board[:3, 3]
    if np.any(pc[:, 2] <= 0.05):
        return False
    uv, _ = cv2.projectPoints(pc, np.zeros(3), np.zeros(3), camera.K, _dist(camera))
    u, v = uv.reshape(-1, 2).T
    return bool(
        np.all(u > margin_px) and np.all(u < camera.width_px - margin_px)
        and np.all(v > margin_px) and np.all(v < camera.height_px - margin_px)
    )


def _candidate_T_camera_board(
    rng: np.random.Generator, cfg: CalibrationConfig, spec: CharucoBoardSpec, camera: CameraModel
) -> np.ndarray:
    """One random board pose in camera coordinates: centre on a ray through the central image, face
    towards the camera, tilted and spun. # (4, 4)"""
    pixel = np.array([[[rng.uniform(*CENTRE_BAND) * camera.width_px, rng.uniform(*CENTRE_BAND) * camera.height_px]]])
    x_n, y_n = cv2.undistortPoints(pixel, camera.K, _dist(camera)).ravel()
    ray = np.array([x_n, y_n, 1.0])
    p_cam = ray / np.linalg.norm(ray) * rng.uniform(*cfg.view_distance_m)
    # Board z (into the board) along the ray, then tilted about an axis in its plane, spun about its normal.
    z = p_cam / np.linalg.norm(p_cam)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    R = np.column_stack([x, np.cross(z, x), z])
    tilt_axis_rad = rng.uniform(0, 2 * math.pi)
    tilt_rad = rng.uniform(*TILT_BAND) * math.radians(cfg.max_tilt_deg)
    R = so3_exp(R @ np.array([math.cos(tilt_axis_rad), math.sin(tilt_axis_rad), 0.0]) * tilt_rad) @ R
    R = R @ so3_exp(np.array([0.0, 0.0, rng.uniform(-MAX_SPIN_RAD, MAX_SPIN_RAD)]))
    centre_in_board = np.array([spec.width_m / 2, spec.height_m / 2, 0.0])
    return pose_matrix(R, p_cam - R @ centre_in_board)


def _candidates(
    cfg: CalibrationConfig, planner: MotionPlanner, camera: CameraModel, q_start: np.ndarray, rng: np.random.Generator
) -> tuple[list[PlannedView], str]:
    """The candidates that are in view and reachable, and a note counting the ones that were not."""
    spec = board_spec(cfg)
    T_base_cam_guess = look_at(cfg.camera_guess_position_m, cfg.camera_guess_look_at_m)
    T_board_flange = invert(nominal_T_flange_board(cfg))
    T_flange_tcp = planner.robot.T_flange_tcp.homogeneous
    found: list[PlannedView] = []
    out_of_view = unreachable = 0
    for _ in range(cfg.candidates):
        T_cam_board = _candidate_T_camera_board(rng, cfg, spec, camera)
        if not board_in_view(T_cam_board, spec, camera):
            out_of_view += 1
            continue
        T_base_flange = T_base_cam_guess @ T_cam_board @ T_board_flange
        try:
            q = planner.ik.solve(T_base_flange @ T_flange_tcp, q_start)
        except PlanningError:
            unreachable += 1
            continue
        found.append(PlannedView(q, T_base_flange))
    note = f"{out_of_view} out of view, {unreachable} unreachable or colliding"
    log.debug("%d candidate board poses usable (%s)", len(found), note)
    return found, note


def _spread(c: PlannedView, chosen: list[PlannedView], q_start: np.ndarray) -> float:
    """How different `c` is from every view already chosen (the first pick: the one nearest the start)."""
    if not chosen:
        return float(-np.abs(c.q_rad - q_start).max())
    return min(
        float(rotation_angle_deg(c.T_base_flange[:3, :3].T @ s.T_base_flange[:3, :3]))
        + POSITION_WEIGHT_DEG_PER_M * float(np.linalg.norm(c.T_base_flange[:3, 3] - s.T_base_flange[:3, 3]))
        for s in chosen
    )


def _chain_diverse(
    found: list[PlannedView], planner: MotionPlanner, q_start: np.ndarray, n: int
) -> list[PlannedView]:
    """Greedy farthest-point selection; each pick is solved from the previous configuration (so the arm
    keeps its branch) and must be reachable by a planned motion (collision-free, inside the safety box)."""
    T_flange_tcp = planner.robot.T_flange_tcp.homogeneous
    chosen: list[PlannedView] = []
    q = np.asarray(q_start, float)
    rest = list(found)
    while len(chosen) < n and rest:
        rest.sort(key=lambda c: _spread(c, chosen, q_start), reverse=True)
        for c in list(rest[:CHAIN_TRIES]):
            rest.remove(c)
            try:
                qc = planner.ik.solve(c.T_base_flange @ T_flange_tcp, q)
                planner.joint_segment(q, qc, "calibration view")
            except PlanningError:
                continue
            chosen.append(PlannedView(qc, c.T_base_flange))
            q = qc
            break
    return chosen


def plan_views(
    cfg: CalibrationConfig,
    planner: MotionPlanner,
    camera: CameraModel,
    q_start: np.ndarray,
    n: int,
    seed: int,
) -> list[PlannedView]:
    """N reachable, collision-free, in-view and mutually diverse board poses, in visiting order.

    Raises `CalibrationError` naming the config keys to check when too few candidates are usable or
    too few can be chained, and when the chosen views do not rotate about enough axes."""
    rng = np.random.default_rng(seed)
    found, note = _candidates(cfg, planner, camera, np.asarray(q_start, float), rng)
    if len(found) < n:
        raise CalibrationError(
            f"only {len(found)} of {cfg.candidates} candidate board poses are usable ({note}); check "
            "calibration.camera_guess_position_m and camera_guess_look_at_m, the board mount "
            "(board_center_on_flange_*) and view_distance_m"
        )
    chosen = _chain_diverse(found, planner, np.asarray(q_start, float), n)
    if len(chosen) < n:
        raise CalibrationError(
            f"only {len(chosen)} of the {n} calibration poses can be chained by collision-free motions; "
            "lower calibration.poses or check the camera guess and the workspace"
        )
    check_motion_diversity([c.T_base_flange for c in chosen])
    return chosen
