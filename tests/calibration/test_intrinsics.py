"""Tests of camera intrinsics from rendered ChArUco views with a known camera."""

import numpy as np
import pytest

from calibration.board import CharucoBoardSpec, detect_charuco_corners
from calibration.intrinsics import calibrate_intrinsics, calibrate_intrinsics_from_corners
from calibration.transforms import so3_log
from cell.core.errors import CalibrationError
from tests.calibration.synthetic import board_pose_facing_camera, camera_matrix, random_rotation, render_board_view

SPEC = CharucoBoardSpec()
K_TRUE = camera_matrix()
DIST_TRUE = np.array([-0.12, 0.06, 0.001, -0.0008, 0.0])
# Board centres spread over the image, as an operator would sweep the board.
OFFSETS_M = [(x, y) for x in (-0.11, 0.0, 0.11) for y in (-0.08, 0.0, 0.08)] + [(-0.05, -0.04), (0.05, 0.04)]


def _views(seed: int, count: int | None = None) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    views = []
    for offset in OFFSETS_M[:count]:
        tilt = so3_log(random_rotation(rng, max_deg=50.0, min_deg=25.0))
        T_camera_board = board_pose_facing_camera(rng.uniform(0.32, 0.45), tilt, offset)
        views.append(render_board_view(SPEC, K_TRUE, DIST_TRUE, T_camera_board, rng=rng))
    return views


def test_intrinsics_recovered_from_rendered_views():
    """Eleven tilted views of a distorted camera give focal lengths to 0.5 %, centre to 3 px, k1 to 0.02."""
    result = calibrate_intrinsics(_views(seed=1), SPEC)
    assert result.views_used == len(OFFSETS_M)
    assert result.rms_px < 0.2
    np.testing.assert_allclose(np.diag(result.K)[:2], np.diag(K_TRUE)[:2], rtol=0.005)
    np.testing.assert_allclose(result.K[:2, 2], K_TRUE[:2, 2], atol=3.0)
    assert result.dist[0] == pytest.approx(DIST_TRUE[0], abs=0.02)
    assert result.image_size_px == (640, 480)
    assert result.per_view_rms_px.shape == (len(OFFSETS_M),)


def test_too_few_views_is_refused():
    """Three views are not enough: CalibrationError asks for more."""
    corners = [detect_charuco_corners(view, SPEC) for view in _views(seed=2, count=3)]
    with pytest.raises(CalibrationError, match="at least 4 usable board views, got 3"):
        calibrate_intrinsics_from_corners(corners)


def test_views_without_board_are_skipped_and_reported():
    """Blank images do not count as views; the error lists why each was skipped."""
    blank = np.full((480, 640), 128, dtype=np.uint8)
    with pytest.raises(CalibrationError, match=r"found it in 2 of 5.*view 2: no ArUco marker"):
        calibrate_intrinsics([*_views(seed=3, count=2), blank, blank, blank], SPEC)
