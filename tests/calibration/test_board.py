"""Tests of the ChArUco board spec, its texture and its detection in rendered views."""

import cv2
import numpy as np
import pytest

from calibration.board import BoardMiss, CharucoBoardSpec, detect_board, detect_charuco_corners
from cell.core.errors import CalibrationError
from tests.calibration.synthetic import board_pose_facing_camera, camera_matrix, pose_error, render_board_view

SPEC = CharucoBoardSpec()
DISTORTION = np.array([-0.12, 0.06, 0.001, -0.0008, 0.0])


def test_default_spec_is_the_cell_board():
    """The default board is 7 x 5 squares of 30 mm with 22 mm DICT_5X5_100 markers and 24 inner corners."""
    assert (SPEC.squares_x, SPEC.squares_y, SPEC.square_m, SPEC.marker_m) == (7, 5, 0.03, 0.022)
    assert SPEC.dictionary == "DICT_5X5_100"
    assert SPEC.object_points().shape == (24, 3)
    assert SPEC.object_points().dtype == np.float64


def test_texture_maps_pixels_to_board_frame_as_documented():
    """Corners detected in the texture sit where the texture docstring's pixel <-> metre formula puts them."""
    px_per_m, margin_m = 4000.0, 0.01
    texture = SPEC.texture(px_per_m, margin_m=margin_m)
    p = round(SPEC.square_m * px_per_m) / SPEC.square_m
    m = round(margin_m * p)
    assert texture.dtype == np.uint8
    assert texture.shape == (round(SPEC.height_m * p) + 2 * m, round(SPEC.width_m * p) + 2 * m)
    corners = detect_charuco_corners(texture, SPEC)
    assert corners.corner_count == 24
    expected_px = corners.object_points_m[:, :2] * p + m - 0.5
    np.testing.assert_allclose(corners.image_points_px, expected_px, atol=0.1)


def test_texture_refuses_unreadable_resolution():
    """A texture too coarse to resolve the marker bits is refused with the minimum px_per_m."""
    with pytest.raises(CalibrationError, match="use at least"):
        SPEC.texture(px_per_m=300.0)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [({"marker_m": 0.04}, "marker_m"), ({"dictionary": "DICT_9X9_1"}, "DICT_5X5_100"), ({"squares_x": 1}, "2 x 2")],
)
def test_spec_rejects_bad_values(kwargs, message):
    """A marker larger than its square, an unknown dictionary or a 1-square board is a CalibrationError."""
    with pytest.raises(CalibrationError, match=message):
        CharucoBoardSpec(**kwargs)


@pytest.mark.parametrize(
    ("distance_m", "tilt_rotvec", "offset_m", "dist"),
    [
        (0.50, (0.35, 0.0, 0.0), (0.03, -0.02), None),
        (0.45, (0.2, -0.4, 0.3), (-0.05, 0.03), None),
        (0.60, (0.0, 0.6, 0.2), (0.0, 0.0), DISTORTION),
        (0.40, (-0.3, 0.3, -1.2), (0.06, 0.05), DISTORTION),
    ],
)
def test_detect_board_recovers_rendered_pose(distance_m, tilt_rotvec, offset_m, dist):
    """The pose from a rendered, noisy, possibly distorted view matches the rendering pose to ~1 mm."""
    K = camera_matrix()
    T_camera_board = board_pose_facing_camera(distance_m, tilt_rotvec, offset_m)
    image = render_board_view(SPEC, K, dist, T_camera_board, rng=np.random.default_rng(7))
    observation = detect_board(image, SPEC, K, dist)
    assert observation, getattr(observation, "reason", "")
    position_mm, rotation_deg = pose_error(observation.T_camera_board, T_camera_board)
    assert observation.corner_count >= 20
    assert observation.reprojection_rms_px < 0.3
    assert position_mm < 1.5
    assert rotation_deg < 0.5


def test_detect_board_accepts_rgb():
    """An RGB image gives the same pose as its grey version."""
    K = camera_matrix()
    gray = render_board_view(SPEC, K, None, board_pose_facing_camera(0.5, (0.3, 0.2, 0.0)))
    from_gray = detect_board(gray, SPEC, K)
    from_rgb = detect_board(cv2.cvtColor(gray, cv2.COLOR_GRAY2RGB), SPEC, K)
    np.testing.assert_allclose(from_rgb.T_camera_board, from_gray.T_camera_board, atol=1e-9)


def test_detect_board_misses_empty_view_with_reason():
    """A view without the board returns a falsy BoardMiss saying no marker was found."""
    result = detect_board(np.full((480, 640), 128, dtype=np.uint8), SPEC, camera_matrix())
    assert isinstance(result, BoardMiss)
    assert not result
    assert "no ArUco marker" in result.reason


def test_detect_board_misses_mostly_hidden_board():
    """A board mostly covered (a few markers visible) is skipped because too few corners remain."""
    K = camera_matrix()
    image = render_board_view(SPEC, K, None, board_pose_facing_camera(0.45, (0.2, 0.1, 0.0)))
    corners = detect_charuco_corners(image, SPEC)
    u_max = np.sort(corners.image_points_px[:, 0])[2] + 3.0  # keep about two corners' worth of board
    image[:, int(u_max) :] = 150
    result = detect_board(image, SPEC, K, min_corners=6)
    assert not result
    assert "need 6" in result.reason or "no ArUco marker" in result.reason


def test_detect_board_rejects_wrong_intrinsics():
    """With a badly wrong camera matrix the reprojection check skips the view and says why."""
    K = camera_matrix()
    dist = np.array([-0.4, 0.2, 0.0, 0.0, 0.0])
    image = render_board_view(SPEC, K, dist, board_pose_facing_camera(0.35, (0.5, -0.4, 0.1), (0.04, 0.03)))
    result = detect_board(image, SPEC, K, None, max_reprojection_px=0.5)
    assert not result
    assert "reprojection RMS" in result.reason
