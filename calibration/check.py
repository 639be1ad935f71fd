"""Checking a stored calibration against fresh views: the board the calibration predicts at a flange
pose against the board the camera sees there."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calibration.store import CalibrationRecord
from calibration.transforms import invert, rotation_angle_deg
from cell.core.errors import CalibrationError

__all__ = ["CheckResult", "board_prediction_error", "require_board_mount"]


def require_board_mount(record: CalibrationRecord) -> np.ndarray:
    """The record's T_flange_board (4, 4), without which no board can be predicted."""
    if record.T_flange_board is None:
        raise CalibrationError(
            "the calibration file has no T_flange_board to predict the board from; rerun `cell calibrate`"
        )
    return record.T_flange_board


def board_prediction_error(
    record: CalibrationRecord, T_base_flange: np.ndarray, T_camera_board: np.ndarray
) -> tuple[float, float]:
    """(position error mm, rotation error deg) between the board pose `record` predicts in the camera at
    flange pose `T_base_flange` (4, 4) and the observed `T_camera_board` (4, 4)."""
    predicted = invert(record.T_base_camera) @ T_base_flange @ require_board_mount(record)
    position_mm = float(np.linalg.norm(predicted[:3, 3] - T_camera_board[:3, 3])) * 1000
    rotation_deg = float(rotation_angle_deg(predicted[:3, :3].T @ T_camera_board[:3, :3]))
    return position_mm, rotation_deg


@dataclass(frozen=True)
class CheckResult:
    """Per checked view: the board's position and rotation errors; the views skipped and why."""

    position_errors_mm: list[float]
    rotation_errors_deg: list[float]
    skipped: list[str]

    def within(self, tol_mm: float, tol_deg: float) -> bool:
        return bool(self.position_errors_mm) and max(self.position_errors_mm) <= tol_mm and max(
            self.rotation_errors_deg
        ) <= tol_deg
