"""Tests of the 4x4 rigid-transform helpers."""

import numpy as np
import pytest

from calibration.transforms import (
    check_rigid,
    invert,
    make_pose,
    mean_pose,
    rotation_angle_deg,
    so3_exp,
    so3_log,
)
from cell.core.errors import CalibrationError


def test_so3_log_inverts_exp_over_all_angles():
    """log(exp(w)) == w for random axes and angles from 1e-9 rad up to just below pi."""
    rng = np.random.default_rng(0)
    axes = rng.normal(size=(500, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([[1e-9, 1e-5, np.pi - 1e-6], rng.uniform(0.0, np.pi - 1e-3, size=497)])
    rotvecs = axes * angles[:, None]
    np.testing.assert_allclose(so3_log(so3_exp(rotvecs)), rotvecs, atol=1e-9)


def test_so3_exp_gives_rotations():
    """exp of any rotation vector is orthonormal with determinant +1."""
    R = so3_exp(np.random.default_rng(1).normal(size=(100, 3)) * 2.0)
    np.testing.assert_allclose(np.swapaxes(R, 1, 2) @ R, np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)


def test_rotation_angle_of_half_turn_is_180():
    """A rotation by pi about any axis measures 180 degrees."""
    assert rotation_angle_deg(so3_exp(np.array([0.0, np.pi, 0.0]))) == pytest.approx(180.0)


def test_invert_composes_to_identity():
    """T @ invert(T) is the identity for a stack of random transforms."""
    rng = np.random.default_rng(2)
    T = make_pose(so3_exp(rng.normal(size=(10, 3))), rng.normal(size=(10, 3)))
    np.testing.assert_allclose(T @ invert(T), np.broadcast_to(np.eye(4), T.shape), atol=1e-12)


def test_mean_pose_of_small_perturbations_is_close_to_centre():
    """The mean of poses scattered symmetrically about T is T."""
    T = make_pose(so3_exp(np.array([0.3, -0.2, 0.1])), [0.1, 0.2, 0.3])
    d = np.array([[0.01, 0, 0], [-0.01, 0, 0], [0, 0.02, 0], [0, -0.02, 0]])
    stack = make_pose(so3_exp(d) @ T[:3, :3], T[:3, 3] + d)
    np.testing.assert_allclose(mean_pose(stack), T, atol=1e-4)


@pytest.mark.parametrize(
    ("matrix", "message"),
    [
        (np.diag([1.0, 1.0, 2.0, 1.0]), "not orthonormal"),
        (np.diag([1.0, 1.0, -1.0, 1.0]), "reflection"),
        (np.array([[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0.5, 1]]), "bottom row"),
        (np.eye(3), "4x4"),
        (np.full((4, 4), np.nan), "NaN"),
    ],
)
def test_check_rigid_names_the_defect(matrix, message):
    """check_rigid rejects scaled, reflected, projective, wrongly shaped and NaN matrices, saying which."""
    with pytest.raises(CalibrationError, match=message):
        check_rigid(matrix, "T_test")


def test_check_rigid_reorthonormalises_rounded_input():
    """A rotation rounded to 6 decimals is accepted and returned exactly orthonormal."""
    T = np.round(make_pose(so3_exp(np.array([0.4, 0.5, -0.6])), [0.1, 0.2, 0.3]), 6)
    R = check_rigid(T, "T")[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-14)
