"""The calibration room's config section: the ChArUco board, its mount on the flange, the views."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

from cell.core.errors import ConfigError
from cell.core.validate import ConfigSection

__all__ = ["BoardConfig", "CalibrationConfig"]


@dataclass(frozen=True)
class BoardConfig(ConfigSection):
    """The ChArUco board of the hand-eye calibration."""

    SECTION: ClassVar[str] = "calibration.board"

    squares_x: int = field(default=7, metadata={"min": 3, "max": 30})
    squares_y: int = field(default=5, metadata={"min": 3, "max": 30})
    square_m: float = field(default=0.03, metadata={"gt": 0.0, "max": 0.2})
    marker_m: float = field(default=0.022, metadata={"gt": 0.0, "max": 0.2})
    dictionary: str = "DICT_5X5_100"

    def validate(self) -> None:
        if self.marker_m >= self.square_m:
            raise ConfigError(f"board.marker_m ({self.marker_m}) must be smaller than board.square_m ({self.square_m})")


@dataclass(frozen=True)
class CalibrationConfig(ConfigSection):
    """Eye-to-hand calibration: the board on the flange, the poses to visit, tolerances."""

    SECTION: ClassVar[str] = "calibration"

    board: BoardConfig = field(default_factory=BoardConfig)
    # Nominal pose of the board's centre on the flange (the solve finds the true one). The default plate
    # sits just beyond the fingertips, its printed face looking out along the flange z axis.
    board_center_on_flange_xyz_m: tuple[float, float, float] = (0.0, 0.0, 0.175)
    board_center_on_flange_rpy_deg: tuple[float, float, float] = (180.0, 0.0, 0.0)
    # Where the camera roughly is (a tape measure is enough): used only to choose poses that keep the
    # board in view; the calibration itself never uses it.
    camera_guess_position_m: tuple[float, float, float] = (0.56, 0.0, 0.60)
    camera_guess_look_at_m: tuple[float, float, float] = (0.45, 0.0, 0.0)
    poses: int = field(default=15, metadata={"min": 3, "max": 200})
    min_views: int = field(default=8, metadata={"min": 3, "max": 200})
    view_distance_m: tuple[float, float] = field(default=(0.26, 0.40), metadata={"gt": 0.05, "max": 3.0})
    max_tilt_deg: float = field(default=30.0, metadata={"gt": 0.0, "max": 60.0})
    settle_s: float = field(default=0.4, metadata={"min": 0.0, "max": 10.0})
    candidates: int = field(default=400, metadata={"min": 10, "max": 100000})
    check_poses: int = field(default=4, metadata={"min": 1, "max": 50})
    check_tolerance_mm: float = field(default=5.0, metadata={"gt": 0.0})
    check_tolerance_deg: float = field(default=1.0, metadata={"gt": 0.0})
    seed: int = 0

    def validate(self) -> None:
        lo, hi = self.view_distance_m
        if lo >= hi:
            raise ConfigError(f"calibration.view_distance_m must be (near, far) with near < far, found {lo}, {hi}")
        if self.min_views > self.poses:
            raise ConfigError(f"calibration.min_views ({self.min_views}) exceeds calibration.poses ({self.poses})")
