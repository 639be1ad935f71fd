"""calibration room: camera intrinsics, ChArUco detection, eye-to-hand solve, storing T_base_camera.

Poses are 4x4 float64 numpy arrays named by frames: `T_base_camera` maps camera coordinates to base
coordinates. This room imports numpy, cv2, the ground (`cell.core`) and, for view planning, `cell.robot`.
The submodules `views` (view planning), `samples` (a run's samples, re-solving them) and `check`
(comparing a calibration with fresh views) are imported on their own.
"""

from calibration.board import (
    BoardMiss,
    BoardObservation,
    CharucoBoardSpec,
    CharucoCorners,
    detect_board,
    detect_charuco_corners,
)
from calibration.handeye import (
    CLOSED_FORM_METHODS,
    HandEyeResult,
    MethodScore,
    check_motion_diversity,
    loop_residuals,
    solve_eye_to_hand,
)
from calibration.intrinsics import IntrinsicsResult, calibrate_intrinsics, calibrate_intrinsics_from_corners
from calibration.store import (
    REQUIRED_METADATA,
    CalibrationInUse,
    CalibrationRecord,
    backup_path,
    is_better,
    load_calibration,
    resolve_calibration,
    save_calibration,
    store_if_better,
    user_calibration_path,
)

__all__ = [
    "CLOSED_FORM_METHODS",
    "REQUIRED_METADATA",
    "BoardMiss",
    "BoardObservation",
    "CalibrationInUse",
    "CalibrationRecord",
    "CharucoBoardSpec",
    "CharucoCorners",
    "HandEyeResult",
    "IntrinsicsResult",
    "MethodScore",
    "backup_path",
    "calibrate_intrinsics",
    "calibrate_intrinsics_from_corners",
    "check_motion_diversity",
    "detect_board",
    "detect_charuco_corners",
    "is_better",
    "load_calibration",
    "loop_residuals",
    "resolve_calibration",
    "save_calibration",
    "solve_eye_to_hand",
    "store_if_better",
    "user_calibration_path",
]
