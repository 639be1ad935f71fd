"""Ground geometry helpers: Hermite interpolation, look-at, rotations and SE3 conversion."""

import numpy as np
import pinocchio as pin
import pytest

from cell.core.geometry import (
    hermite_segment,
    hermite_spline,
    look_at,
    matrix_from_se3,
    rpy_matrix,
    se3_from_matrix,
)


def test_hermite_segment_meets_its_ends_and_derivatives_match_finite_differences():
    """Values and slopes at both ends are the given ones; derivatives agree with finite differences."""
    rng = np.random.default_rng(0)
    q0, q1, v0, v1 = (rng.normal(size=6) for _ in range(4))
    h = 0.7
    s = np.linspace(0, 1, 201)
    q, qd, qdd = hermite_segment(q0, v0, q1, v1, h, s)
    assert np.allclose(q[0], q0) and np.allclose(q[-1], q1)
    assert np.allclose(qd[0], v0) and np.allclose(qd[-1], v1)
    dt = h / 200
    assert np.allclose(np.gradient(q, dt, axis=0)[2:-2], qd[2:-2], atol=1e-3)
    assert np.allclose(np.gradient(qd, dt, axis=0)[2:-2], qdd[2:-2], atol=1e-2)


def test_hermite_spline_passes_through_its_knots():
    """A spline through several knots reproduces each knot value and tangent."""
    u_k = np.array([0.0, 0.3, 1.0, 1.4])
    q_k = np.array([[0.0, 1.0], [1.0, 0.0], [0.5, 2.0], [2.0, 2.0]])
    dq_k = np.array([[1.0, 0.0], [0.0, -1.0], [1.0, 1.0], [0.0, 0.0]])
    q, qu, _ = hermite_spline(u_k, q_k, dq_k, u_k)
    assert np.allclose(q, q_k) and np.allclose(qu, dq_k)


def test_look_at_points_z_at_the_target_with_a_horizontal_x_axis():
    """The optical axis points at the target, x stays horizontal, and the frame is right-handed."""
    T = look_at((0.5, 0.0, 0.6), (0.4, 0.05, 0.0))
    z = T[:3, 2]
    d = np.array([-0.1, 0.05, -0.6])
    assert np.allclose(z, d / np.linalg.norm(d))
    assert abs(T[2, 0]) < 1e-12
    assert np.isclose(np.linalg.det(T[:3, :3]), 1.0)
    straight_down = look_at((0.0, 0.0, 1.0), (0.0, 0.0, 0.0))  # along "up": still defined
    assert np.isclose(np.linalg.det(straight_down[:3, :3]), 1.0)
    with pytest.raises(ValueError):
        look_at((0, 0, 0), (0, 0, 0))


def test_rpy_and_se3_round_trip():
    """rpy_matrix matches Pinocchio's, and SE3 <-> 4x4 conversion round-trips."""
    rpy = np.array([0.3, -0.7, 2.1])
    assert np.allclose(rpy_matrix(rpy), pin.rpy.rpyToMatrix(*rpy))
    T = np.eye(4)
    T[:3, :3] = rpy_matrix(rpy)
    T[:3, 3] = (0.1, -0.2, 0.3)
    assert np.allclose(matrix_from_se3(se3_from_matrix(T)), T)
