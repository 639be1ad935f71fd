"""Tests of the eye-to-hand solve: synthetic pose pairs with a known answer, noise, rendered views, degeneracy."""

import numpy as np
import pytest

from calibration.board import CharucoBoardSpec, detect_board
from calibration.handeye import CLOSED_FORM_METHODS, check_motion_diversity, loop_residuals, solve_eye_to_hand
from calibration.transforms import invert, make_pose, so3_exp
from cell.core.errors import CalibrationError
from tests.calibration.synthetic import (
    EyeToHandCell,
    camera_matrix,
    perturb,
    pose_error,
    render_board_view,
)

POSES = 15


def _errors(result, cell):
    return pose_error(result.T_base_camera, cell.T_base_camera), pose_error(result.T_flange_board, cell.T_flange_board)


def test_noiseless_pairs_recover_both_unknowns():
    """Exact pose pairs give T_base_camera and T_flange_board to well under 1 mm / 0.1 deg."""
    cell = EyeToHandCell(seed=0)
    result = solve_eye_to_hand(*cell.pairs(cell.sample_board_poses(POSES)))
    (camera_mm, camera_deg), (board_mm, board_deg) = _errors(result, cell)
    assert camera_mm < 1.0 and camera_deg < 0.1
    assert board_mm < 1.0 and board_deg < 0.1
    assert result.residual_position_mm_max < 1e-3
    assert result.samples == POSES


@pytest.mark.parametrize("method", CLOSED_FORM_METHODS)
def test_each_closed_form_method_solves_eye_to_hand(method):
    """Every OpenCV solver, with its eye-to-hand input mapping, recovers the exact answer on its own."""
    cell = EyeToHandCell(seed=1)
    result = solve_eye_to_hand(*cell.pairs(cell.sample_board_poses(POSES)), methods=[method], refine=False)
    (camera_mm, camera_deg), (board_mm, board_deg) = _errors(result, cell)
    assert result.method == method
    assert camera_mm < 1.0 and camera_deg < 0.1
    assert board_mm < 1.0 and board_deg < 0.1


@pytest.mark.parametrize("seed", range(5))
def test_noisy_pairs_stay_within_3mm_and_0p3deg(seed):
    """Board poses off by 0.5 mm / 0.05 deg and robot poses by 0.2 mm / 0.02 deg keep both unknowns < 3 mm / 0.3 deg."""
    cell = EyeToHandCell(seed=seed)
    T_base_flange, T_camera_board = cell.pairs(cell.sample_board_poses(POSES))
    rng = np.random.default_rng(100 + seed)
    result = solve_eye_to_hand(
        perturb(T_base_flange, rng, position_mm=0.2, rotation_deg=0.02),
        perturb(T_camera_board, rng, position_mm=0.5, rotation_deg=0.05),
    )
    (camera_mm, camera_deg), (board_mm, board_deg) = _errors(result, cell)
    assert camera_mm < 3.0 and camera_deg < 0.3
    assert board_mm < 3.0 and board_deg < 0.3
    assert 0.2 < result.residual_position_mm_rms < 3.0


def test_rendered_views_give_millimetre_calibration():
    """Board poses detected in rendered, noisy camera images calibrate the cell to < 3 mm / 0.3 deg."""
    spec, K = CharucoBoardSpec(), camera_matrix()
    cell = EyeToHandCell(seed=3)
    rng = np.random.default_rng(3)
    T_base_flange, T_camera_board_true = cell.pairs(cell.sample_board_poses(POSES))
    observed = []
    for T in T_camera_board_true:
        observation = detect_board(render_board_view(spec, K, None, T, rng=rng), spec, K)
        assert observation, observation.reason
        observed.append(observation.T_camera_board)
    result = solve_eye_to_hand(T_base_flange, np.array(observed))
    (camera_mm, camera_deg), (board_mm, board_deg) = _errors(result, cell)
    assert camera_mm < 3.0 and camera_deg < 0.3
    assert board_mm < 3.0 and board_deg < 0.3


def test_result_reports_every_method_and_the_refinement():
    """The per-method table lists all closed-form solvers plus the refined winner, which is chosen."""
    cell = EyeToHandCell(seed=4)
    T_base_flange, T_camera_board = cell.pairs(cell.sample_board_poses(POSES))
    rng = np.random.default_rng(4)
    result = solve_eye_to_hand(T_base_flange, perturb(T_camera_board, rng, 0.5, 0.05))
    names = [score.method for score in result.methods]
    assert names[: len(CLOSED_FORM_METHODS)] == list(CLOSED_FORM_METHODS)
    assert result.method.endswith("+refine") and result.method == names[-1]
    assert all(name in result.table() for name in names)
    assert result.residual_position_mm.shape == (POSES,)


def test_outlier_sample_shows_as_worst_residual():
    """A sample whose board pose is 2 cm off stands out in the per-sample residuals."""
    cell = EyeToHandCell(seed=5)
    T_base_flange, T_camera_board = cell.pairs(cell.sample_board_poses(POSES))
    T_camera_board[6, :3, 3] += [0.02, 0.0, 0.0]
    result = solve_eye_to_hand(T_base_flange, T_camera_board)
    assert int(np.argmax(result.residual_position_mm)) == 6


def test_loop_residuals_measure_a_known_camera_offset():
    """Shifting T_base_camera by 5 mm shows as a 5 mm board-position residual in every sample."""
    cell = EyeToHandCell(seed=6)
    T_base_flange, T_camera_board = cell.pairs(cell.sample_board_poses(POSES))
    shifted = cell.T_base_camera.copy()
    shifted[:3, 3] += [0.003, 0.0, 0.004]
    position_mm, rotation_deg = loop_residuals(shifted, cell.T_flange_board, T_base_flange, T_camera_board)
    np.testing.assert_allclose(position_mm, 5.0, atol=1e-9)
    np.testing.assert_allclose(rotation_deg, 0.0, atol=1e-6)


def _board_poses_rotating_about(cell, axis_base, count=POSES):
    rng = np.random.default_rng(8)
    poses = []
    for _ in range(count):
        R = so3_exp(np.asarray(axis_base) * np.radians(rng.uniform(-40.0, 40.0))) @ cell.T_base_camera[:3, :3]
        poses.append(make_pose(R, cell.workspace_centre_m + rng.uniform(-0.08, 0.08, size=3)))
    return np.array(poses)


def test_rotation_about_one_base_axis_is_refused():
    """Poses that only turn about one base axis (e.g. joint 1 alone) raise CalibrationError naming the fix."""
    cell = EyeToHandCell(seed=7)
    T_base_flange, T_camera_board = cell.pairs(_board_poses_rotating_about(cell, [0.0, 0.0, 1.0]))
    with pytest.raises(CalibrationError, match=r"one axis.*at least two different axes"):
        solve_eye_to_hand(T_base_flange, T_camera_board)


def test_rotation_about_one_flange_axis_is_refused():
    """Poses that only spin the wrist about the flange axis raise CalibrationError."""
    cell = EyeToHandCell(seed=7)
    rng = np.random.default_rng(9)
    T_base_flange0 = cell.pairs(cell.sample_board_poses(1))[0][0]
    spins = make_pose(so3_exp(np.outer(np.radians(rng.uniform(-90, 90, POSES)), [0.0, 0.0, 1.0])), np.zeros(3))
    T_base_flange = T_base_flange0 @ spins
    T_base_flange[:, :3, 3] += rng.uniform(-0.05, 0.05, size=(POSES, 3))
    T_camera_board = invert(cell.T_base_camera) @ T_base_flange @ cell.T_flange_board
    with pytest.raises(CalibrationError, match="one axis"):
        solve_eye_to_hand(T_base_flange, T_camera_board)


def test_translation_only_is_refused():
    """Poses that never change the board's orientation raise CalibrationError asking for tilts."""
    cell = EyeToHandCell(seed=7)
    board = np.repeat(cell.sample_board_poses(1), POSES, axis=0)
    board[:, :3, 3] += np.random.default_rng(10).uniform(-0.1, 0.1, size=(POSES, 3))
    with pytest.raises(CalibrationError, match="tilt the board"):
        solve_eye_to_hand(*cell.pairs(board))


def test_too_few_samples_is_refused():
    """Two samples are not enough: CalibrationError says at least 3 are needed."""
    cell = EyeToHandCell(seed=7)
    with pytest.raises(CalibrationError, match="at least 3"):
        solve_eye_to_hand(*cell.pairs(cell.sample_board_poses(2)))


def test_motion_diversity_passes_for_varied_tilts():
    """Board tilts about random axes span well over the minimum axis spread."""
    cell = EyeToHandCell(seed=11)
    T_base_flange, _ = cell.pairs(cell.sample_board_poses(POSES))
    assert check_motion_diversity(T_base_flange) > 30.0


def test_mismatched_pair_counts_are_refused():
    """A different number of robot and board poses is a CalibrationError stating both counts."""
    cell = EyeToHandCell(seed=12)
    T_base_flange, T_camera_board = cell.pairs(cell.sample_board_poses(POSES))
    with pytest.raises(CalibrationError, match="15 robot poses and 14 board poses"):
        solve_eye_to_hand(T_base_flange, T_camera_board[:-1])


def test_non_rigid_input_is_refused():
    """A scaled board pose is named by index in the CalibrationError."""
    cell = EyeToHandCell(seed=12)
    T_base_flange, T_camera_board = cell.pairs(cell.sample_board_poses(POSES))
    T_camera_board[3, :3, :3] *= 1.01
    with pytest.raises(CalibrationError, match=r"T_camera_board\[3\] is not a rigid transform"):
        solve_eye_to_hand(T_base_flange, T_camera_board)


def test_unknown_method_is_refused():
    """An unknown solver name is a CalibrationError listing the valid ones."""
    cell = EyeToHandCell(seed=12)
    with pytest.raises(CalibrationError, match="DANIILIDIS"):
        solve_eye_to_hand(*cell.pairs(cell.sample_board_poses(POSES)), methods=["KABSCH"])
