"""The eye-to-hand calibration procedure: a ChArUco board on the flange, the camera on its tripod.

Stages (a `transitions` machine): plan -> visit -> solve -> store, with `failed` reachable from each.
Plan draws candidate board poses in front of the roughly known camera (tilted about two axes, spun
about the board normal), keeps those that are reachable, collision-free and fully in view, and picks
the most diverse N. Visit moves to each, lets the arm settle, captures, detects the board and records
the measured flange pose. Solve runs every hand-eye method and keeps the most consistent. Store writes
the calibration file atomically, unless the stored one is better.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from transitions import Machine

from calibration import (
    BoardObservation,
    CalibrationRecord,
    CharucoBoardSpec,
    HandEyeResult,
    check_motion_diversity,
    detect_board,
    is_better,
    load_calibration,
    save_calibration,
    solve_eye_to_hand,
)
from calibration.config import CalibrationConfig
from calibration.transforms import invert, rotation_angle_deg
from cell.core.errors import CalibrationError, CellError, PlanningError
from cell.core.geometry import rpy_matrix
from cell.robot.model import RobotModel
from cell.robot.motion import MotionPlanner
from cell.robot.trajectory import JointTrajectory
from drivers.base import Arm, Camera, Intrinsics

__all__ = [
    "CalibrationProcedure",
    "PlannedView",
    "Sample",
    "board_spec",
    "check_calibration",
    "look_at",
    "plan_views",
    "solve_samples",
]

log = logging.getLogger(__name__)


def board_spec(cfg: CalibrationConfig) -> CharucoBoardSpec:
    b = cfg.board
    return CharucoBoardSpec(b.squares_x, b.squares_y, b.square_m, b.marker_m, b.dictionary)


def nominal_T_flange_board(cfg: CalibrationConfig) -> np.ndarray:
    """Board frame (a corner, as OpenCV defines it) in the flange frame, from the configured centre pose."""
    spec = board_spec(cfg)
    T_center = np.eye(4)
    T_center[:3, :3] = rpy_matrix(np.radians(cfg.board_center_on_flange_rpy_deg))
    T_center[:3, 3] = cfg.board_center_on_flange_xyz_m
    T_corner = np.eye(4)
    T_corner[:3, 3] = (-spec.width_m / 2, -spec.height_m / 2, 0.0)
    return T_center @ T_corner


def look_at(position_m, target_m) -> np.ndarray:
    """Camera pose (OpenCV axes: x right, y down, z forward) at `position_m` looking at `target_m`. # (4, 4)"""
    p, t = np.asarray(position_m, float), np.asarray(target_m, float)
    z = t - p
    z /= np.linalg.norm(z)
    up = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.999 else np.array([1.0, 0.0, 0.0])
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, y, z])
    T[:3, 3] = p
    return T


def _rot(axis: np.ndarray, angle: float) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(axis, float) * angle)[0]


def _rotation_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    return float(rotation_angle_deg(Ra.T @ Rb))


@dataclass(frozen=True, eq=False)
class PlannedView:
    q_rad: np.ndarray  # (6,) joint target
    T_base_flange: np.ndarray  # (4, 4) planned flange pose


@dataclass(eq=False)
class Sample:
    """One visited pose: what the robot measured and what the camera saw."""

    index: int
    q_rad: np.ndarray
    T_base_flange: np.ndarray
    image_file: str
    T_camera_board: np.ndarray | None = None
    corners: int = 0
    reprojection_rms_px: float = float("nan")
    reason: str = ""  # why the view was skipped; empty when the board was found

    def to_json(self) -> dict:
        return {
            "index": self.index,
            "q_rad": self.q_rad.tolist(),
            "T_base_flange": self.T_base_flange.tolist(),
            "image_file": self.image_file,
            "T_camera_board": None if self.T_camera_board is None else self.T_camera_board.tolist(),
            "corners": self.corners,
            "reprojection_rms_px": self.reprojection_rms_px,
            "reason": self.reason,
        }


def _board_in_view(T_camera_board: np.ndarray, spec: CharucoBoardSpec, K: Intrinsics, margin_px: float) -> bool:
    corners = np.array(
        [[0, 0, 0], [spec.width_m, 0, 0], [spec.width_m, spec.height_m, 0], [0, spec.height_m, 0]], float
    )
    pc = corners @ T_camera_board[:3, :3].T + T_camera_board[:3, 3]
    if np.any(pc[:, 2] <= 0.05):
        return False
    u = K.fx_px * pc[:, 0] / pc[:, 2] + K.cx_px
    v = K.fy_px * pc[:, 1] / pc[:, 2] + K.cy_px
    return bool(
        np.all(u > margin_px) and np.all(u < K.width_px - margin_px)
        and np.all(v > margin_px) and np.all(v < K.height_px - margin_px)
    )


def plan_views(
    cfg: CalibrationConfig,
    planner: MotionPlanner,
    intrinsics: Intrinsics,
    q_start: np.ndarray,
    n: int,
    seed: int,
) -> list[PlannedView]:
    """N reachable, collision-free, in-view and mutually diverse board poses, in visiting order."""
    rng = np.random.default_rng(seed)
    spec = board_spec(cfg)
    model = planner.robot
    T_base_cam_guess = look_at(cfg.camera_guess_position_m, cfg.camera_guess_look_at_m)
    T_flange_board = nominal_T_flange_board(cfg)
    T_board_flange = invert(T_flange_board)
    T_flange_tcp = model.T_flange_tcp.homogeneous
    center_in_board = np.array([spec.width_m / 2, spec.height_m / 2, 0.0])
    max_tilt = math.radians(cfg.max_tilt_deg)
    K = intrinsics
    found: list[PlannedView] = []
    reasons = {"unreachable or colliding": 0, "out of view": 0}
    for _ in range(cfg.candidates):
        # A point in the central part of the image at a working distance, in camera coordinates.
        u = rng.uniform(0.3, 0.7) * K.width_px
        v = rng.uniform(0.3, 0.7) * K.height_px
        d = rng.uniform(*cfg.view_distance_m)
        ray = np.array([(u - K.cx_px) / K.fx_px, (v - K.cy_px) / K.fy_px, 1.0])
        p_cam = ray / np.linalg.norm(ray) * d
        # Board z (into the board) along the ray, then tilted about two axes and spun about its normal.
        z = p_cam / np.linalg.norm(p_cam)
        x = np.cross([0.0, 1.0, 0.0], z)
        x /= np.linalg.norm(x)
        R = np.column_stack([x, np.cross(z, x), z])
        tilt_axis_angle = rng.uniform(0, 2 * math.pi)
        tilt = rng.uniform(0.35, 1.0) * max_tilt
        R = _rot(R @ np.array([math.cos(tilt_axis_angle), math.sin(tilt_axis_angle), 0.0]), tilt) @ R
        R = R @ _rot(np.array([0.0, 0.0, 1.0]), rng.uniform(-math.pi / 3, math.pi / 3))
        T_cam_board = np.eye(4)
        T_cam_board[:3, :3] = R
        T_cam_board[:3, 3] = p_cam - R @ center_in_board
        if not _board_in_view(T_cam_board, spec, K, margin_px=25.0):
            reasons["out of view"] += 1
            continue
        T_base_flange = T_base_cam_guess @ T_cam_board @ T_board_flange
        try:
            q = planner.ik.solve(T_base_flange @ T_flange_tcp, q_start)
        except PlanningError:
            reasons["unreachable or colliding"] += 1
            continue
        found.append(PlannedView(q, T_base_flange))
    if len(found) < n:
        raise CalibrationError(
            f"only {len(found)} of {cfg.candidates} candidate board poses are usable "
            f"({', '.join(f'{v} {k}' for k, v in reasons.items())}); check calibration.camera_guess_position_m "
            "and camera_guess_look_at_m, the board mount (board_center_on_flange_*) and view_distance_m"
        )
    # Greedy farthest-point selection over orientation (plus a little position) for diversity; each pick
    # must be reachable by a planned motion from the previous one (collision-free, inside the safety
    # box), solved from the previous configuration so that the arm keeps its branch.
    def spread(c: PlannedView, chosen: list[PlannedView]) -> float:
        if not chosen:
            return float(-np.abs(c.q_rad - q_start).max())
        return min(
            _rotation_angle_deg(c.T_base_flange[:3, :3], s.T_base_flange[:3, :3])
            + 100.0 * float(np.linalg.norm(c.T_base_flange[:3, 3] - s.T_base_flange[:3, 3]))
            for s in chosen
        )

    chosen: list[PlannedView] = []
    q = np.asarray(q_start, float)
    rest = list(found)
    while len(chosen) < n and rest:
        rest.sort(key=lambda c: spread(c, chosen), reverse=True)
        for c in list(rest[:20]):
            rest.remove(c)
            try:
                qc = planner.ik.solve(c.T_base_flange @ T_flange_tcp, q)
                planner.joint_segment(q, qc, "calibration view")
            except PlanningError:
                continue
            chosen.append(PlannedView(qc, c.T_base_flange))
            q = qc
            break
    if len(chosen) < n:
        raise CalibrationError(
            f"only {len(chosen)} of the {n} calibration poses can be chained by collision-free motions; "
            "lower calibration.poses or check the camera guess and the workspace"
        )
    check_motion_diversity([c.T_base_flange for c in chosen])
    return chosen


def solve_samples(samples: list[Sample], min_views: int) -> HandEyeResult:
    """Hand-eye solve from the samples where the board was found; clear errors when too few."""
    good = [s for s in samples if s.T_camera_board is not None]
    if len(good) < min_views:
        reasons: dict[str, int] = {}
        for s in samples:
            if s.reason:
                reasons[s.reason] = reasons.get(s.reason, 0) + 1
        detail = "; ".join(f"{v}x {k}" for k, v in reasons.items()) or "no view failed"
        hint = (
            " The board was never found: check that it is mounted, lit and in the camera's view, and that "
            "calibration.board matches the printed board." if not good else ""
        )
        raise CalibrationError(
            f"only {len(good)} of {len(samples)} views found the board, need calibration.min_views = "
            f"{min_views} ({detail}).{hint}"
        )
    return solve_eye_to_hand([s.T_base_flange for s in good], [s.T_camera_board for s in good])


def _hold(q: np.ndarray, duration_s: float, period_s: float) -> JointTrajectory:
    n = max(2, round(duration_s / period_s) + 1)
    q_rep = np.repeat(np.asarray(q, float)[None], n, axis=0)
    zeros = np.zeros_like(q_rep)
    return JointTrajectory(np.arange(n) * period_s, q_rep, zeros, zeros.copy(), period_s, "settle")


def visit(arm: Arm, camera: Camera, planner: MotionPlanner, q_rad: np.ndarray, settle_s: float, label: str):
    """Move to `q_rad`, hold it for `settle_s`, then read the joints and capture: (measured q (6,), frame)."""
    arm.execute(planner.joint_segment(arm.joint_positions(), q_rad, label))
    arm.execute(_hold(q_rad, settle_s, planner.limits.period_s))
    return arm.joint_positions(), camera.capture()


def go_home(arm: Arm, planner: MotionPlanner, after: str) -> None:
    """Return to the home pose; a failure is logged, not raised, so it never hides the original error."""
    try:
        arm.execute(planner.joint_segment(arm.joint_positions(), planner.home_rad, "home"))
    except CellError as e:
        log.warning("could not return home after %s: %s", after, e)


@dataclass
class CalibrationProcedure:
    """Moves the board through planned views and solves T_base_camera (eye-to-hand)."""

    cfg: CalibrationConfig
    arm: Arm
    camera: Camera
    planner: MotionPlanner
    run_dir: Path
    robot_id: str = "robot"
    camera_id: str = "camera"
    command: str = ""
    samples: list[Sample] = field(default_factory=list)
    result: HandEyeResult | None = None
    state: str = "idle"

    STATES = ("idle", "planning", "visiting", "solving", "storing", "done", "failed")

    def __post_init__(self) -> None:
        self.machine = Machine(
            model=self, states=list(self.STATES), initial="idle", auto_transitions=False,
            transitions=[
                ["plan", "idle", "planning"],
                ["visit", "planning", "visiting"],
                ["solve", "visiting", "solving"],
                ["store", "solving", "storing"],
                ["finish", "storing", "done"],
                ["fail", "*", "failed"],
            ],
        )
        self.model: RobotModel = self.planner.robot
        self.spec = board_spec(self.cfg)

    # ------------------------------------------------------------------------------------------ run
    def run(self, calibration_file: Path, seed: int | None = None) -> CalibrationRecord:
        """The whole procedure; returns the record written (or kept) and raises `CellError` on failure."""
        try:
            self.plan()
            views = plan_views(
                self.cfg, self.planner, self.camera.intrinsics, self.arm.joint_positions(), self.cfg.poses,
                self.cfg.seed if seed is None else seed,
            )
            self.visit()
            for i, view in enumerate(views):
                self._visit_one(i, view)
            self._write_samples()
            self.solve()
            self.result = solve_samples(self.samples, self.cfg.min_views)
            log.info("hand-eye methods:\n%s", self.result.table())
            self.store()
            record = self._store(calibration_file)
            self.finish()
            return record
        except CellError:
            self.fail()
            raise
        finally:
            go_home(self.arm, self.planner, "calibration")

    def _visit_one(self, i: int, view: PlannedView) -> None:
        q_now = self.arm.joint_positions()
        try:
            q, frame = visit(
                self.arm, self.camera, self.planner, view.q_rad, self.cfg.settle_s, f"calibration pose {i}"
            )
        except PlanningError as e:
            log.warning("skipping calibration pose %d: %s", i, e)
            self.samples.append(Sample(i, q_now, self.model.fk(q_now, "flange").homogeneous, "", reason=str(e)))
            return
        T_base_flange = self.model.fk(q, "flange").homogeneous
        name = f"samples/{i:02d}.png"
        (self.run_dir / "samples").mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(self.run_dir / name), cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR))
        sample = Sample(i, q, T_base_flange, name)
        _detect_into(sample, frame.rgb, self.spec, frame.intrinsics)
        self.samples.append(sample)
        log.info(
            "pose %d/%d: %s", i + 1, self.cfg.poses,
            f"{sample.corners} corners, {sample.reprojection_rms_px:.2f} px" if not sample.reason else sample.reason,
        )

    def _write_samples(self) -> None:
        intr = self.camera.intrinsics
        data = {
            "board": {"squares_x": self.spec.squares_x, "squares_y": self.spec.squares_y,
                      "square_m": self.spec.square_m, "marker_m": self.spec.marker_m,
                      "dictionary": self.spec.dictionary},
            "intrinsics": {"width_px": intr.width_px, "height_px": intr.height_px, "fx_px": intr.fx_px,
                           "fy_px": intr.fy_px, "cx_px": intr.cx_px, "cy_px": intr.cy_px,
                           "distortion": list(intr.distortion)},
            "robot_id": self.robot_id,
            "camera_id": self.camera_id,
            "samples": [s.to_json() for s in self.samples],
        }
        (self.run_dir / "samples.json").write_text(json.dumps(data, indent=1))

    def _store(self, calibration_file: Path) -> CalibrationRecord:
        assert self.result is not None
        good = [s for s in self.samples if s.T_camera_board is not None]
        record = CalibrationRecord.from_result(
            self.result, robot_id=self.robot_id, camera_id=self.camera_id, command=self.command,
            reprojection_rms_px=float(np.mean([s.reprojection_rms_px for s in good])),
            run_dir=str(self.run_dir),
        )
        save_calibration(self.run_dir / "calibration.yaml", record)
        return store_if_better(record, calibration_file)


def _detect_into(sample: Sample, rgb: np.ndarray, spec: CharucoBoardSpec, intr: Intrinsics) -> None:
    obs = detect_board(rgb, spec, intr.K, np.asarray(intr.distortion, float))
    if isinstance(obs, BoardObservation):
        sample.T_camera_board = obs.T_camera_board
        sample.corners = obs.corner_count
        sample.reprojection_rms_px = obs.reprojection_rms_px
    else:
        sample.reason = obs.reason
        sample.corners = obs.corner_count


def store_if_better(record: CalibrationRecord, calibration_file: Path) -> CalibrationRecord:
    """Write `record` to the calibration file unless the stored calibration is better; return what is stored."""
    try:
        old = load_calibration(calibration_file)
    except CalibrationError:
        old = None  # missing or unreadable: anything valid replaces it
    if is_better(record, old):
        save_calibration(calibration_file, record)
        return record
    log.warning(
        "the new calibration (%.3f mm rms) is worse than the stored one (%.3f mm rms): kept %s",
        record.residual_position_mm_rms, old.residual_position_mm_rms, calibration_file,
    )
    return old


def resolve_from_dir(run_dir: Path, min_views: int) -> tuple[HandEyeResult, list[Sample], dict]:
    """Re-detect and re-solve the samples saved by a previous calibration run (`cell calibrate --from`)."""
    path = run_dir / "samples.json"
    if not path.is_file():
        raise CalibrationError(f"{path} not found: --from needs the run folder of a `cell calibrate` run")
    try:
        data = json.loads(path.read_text())
        spec = CharucoBoardSpec(**data["board"])
        intr = Intrinsics(**{**data["intrinsics"], "distortion": tuple(data["intrinsics"]["distortion"])})
        raw = data["samples"]
    except (ValueError, KeyError, TypeError) as e:
        raise CalibrationError(f"{path} is malformed ({e}); it must be written by `cell calibrate`") from None
    samples = []
    for s in raw:
        sample = Sample(s["index"], np.asarray(s["q_rad"]), np.asarray(s["T_base_flange"]), s["image_file"])
        img_path = run_dir / s["image_file"] if s["image_file"] else None
        if img_path is None or not img_path.is_file():
            sample.reason = s.get("reason") or f"image {s['image_file']!r} missing"
        else:
            bgr = cv2.imread(str(img_path), cv2.IMREAD_COLOR)
            if bgr is None:
                sample.reason = f"image {s['image_file']!r} unreadable"
            else:
                _detect_into(sample, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), spec, intr)
        samples.append(sample)
    return solve_samples(samples, min_views), samples, data


@dataclass(frozen=True)
class CheckResult:
    position_errors_mm: list[float]
    rotation_errors_deg: list[float]
    skipped: list[str]

    def within(self, tol_mm: float, tol_deg: float) -> bool:
        return bool(self.position_errors_mm) and max(self.position_errors_mm) <= tol_mm and max(
            self.rotation_errors_deg
        ) <= tol_deg


def check_calibration(
    cfg: CalibrationConfig,
    record: CalibrationRecord,
    arm: Arm,
    camera: Camera,
    planner: MotionPlanner,
) -> CheckResult:
    """Visit new poses, predict the board pose from the calibration and compare with what the camera sees."""
    if record.T_flange_board is None:
        raise CalibrationError(
            "the calibration file has no T_flange_board to predict the board from; rerun `cell calibrate`"
        )
    spec = board_spec(cfg)
    views = plan_views(cfg, planner, camera.intrinsics, arm.joint_positions(), cfg.check_poses, cfg.seed + 1000)
    pos, rot, skipped = [], [], []
    T_camera_base = invert(record.T_base_camera)
    try:
        for i, view in enumerate(views):
            q, frame = visit(arm, camera, planner, view.q_rad, cfg.settle_s, f"check pose {i}")
            T_base_flange = planner.robot.fk(q, "flange").homogeneous
            obs = detect_board(frame.rgb, spec, frame.intrinsics.K, np.asarray(frame.intrinsics.distortion, float))
            if not isinstance(obs, BoardObservation):
                skipped.append(f"pose {i}: {obs.reason}")
                continue
            predicted = T_camera_base @ T_base_flange @ record.T_flange_board
            pos.append(float(np.linalg.norm(predicted[:3, 3] - obs.T_camera_board[:3, 3])) * 1000)
            rot.append(_rotation_angle_deg(predicted[:3, :3], obs.T_camera_board[:3, :3]))
    finally:
        go_home(arm, planner, "the check")
    if not pos:
        raise CalibrationError(f"the board was not found in any check pose ({'; '.join(skipped)})")
    return CheckResult(pos, rot, skipped)
