"""Geometry helpers every floor shares: rotations, SE3 <-> 4x4, look-at, cubic Hermite interpolation.

Poses cross device and file boundaries as 4x4 homogeneous arrays; inside `cell.robot` they are
`pinocchio.SE3`. `se3_from_matrix` / `matrix_from_se3` are the one place that converts.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "convex_hull_2d",
    "hermite_segment",
    "hermite_spline",
    "look_at",
    "matrix_from_se3",
    "pose_matrix",
    "rpy_matrix",
    "se3_from_matrix",
]


def rpy_matrix(rpy_rad: tuple[float, float, float] | np.ndarray) -> np.ndarray:
    """URDF roll-pitch-yaw (rotations about fixed x, then y, then z) -> rotation matrix. # (3, 3)"""
    r, p, y = (float(v) for v in rpy_rad)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def pose_matrix(rotation: np.ndarray | None = None, translation_m=(0.0, 0.0, 0.0)) -> np.ndarray:
    """A 4x4 homogeneous transform from a (3, 3) rotation and a (3,) translation. # (4, 4)"""
    T = np.eye(4)
    if rotation is not None:
        T[:3, :3] = rotation
    T[:3, 3] = translation_m
    return T


def se3_from_matrix(T: np.ndarray):
    """A 4x4 homogeneous array -> `pinocchio.SE3` (the robot floor's pose type)."""
    import pinocchio as pin

    T = np.asarray(T, float)
    return pin.SE3(T[:3, :3].copy(), T[:3, 3].copy())


def matrix_from_se3(pose) -> np.ndarray:
    """`pinocchio.SE3` -> a 4x4 homogeneous array (the device and file boundary's pose type). # (4, 4)"""
    return np.asarray(pose.homogeneous, float).copy()


def look_at(eye_m, target_m, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Camera pose in OpenCV axes (x right, y down, z forward) at `eye_m` looking at `target_m`. # (4, 4)

    The image's x axis is kept horizontal (perpendicular to `up`); when the view runs along `up`, the
    world x axis stands in for it so the pose stays defined.
    """
    p, t = np.asarray(eye_m, float), np.asarray(target_m, float)
    z = t - p
    n = np.linalg.norm(z)
    if n == 0.0:
        raise ValueError("look_at: eye and target coincide")
    z /= n
    up_v = np.asarray(up, float)
    if abs(float(z @ up_v)) > 0.999 * np.linalg.norm(up_v):
        up_v = np.array([1.0, 0.0, 0.0])
    x = np.cross(z, up_v)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return pose_matrix(np.column_stack([x, y, z]), p)


def hermite_segment(
    q0: np.ndarray, v0: np.ndarray, q1: np.ndarray, v1: np.ndarray, h: float, s: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cubic Hermite between (q0, v0) and (q1, v1) lasting `h` (time or path units), at fractions
    `s` (n,) in [0, 1]: value, first and second derivative per unit. # each (n, dof)"""
    knots = np.array([0.0, float(h)])
    return hermite_spline(knots, np.stack([q0, q1]), np.stack([v0, v1]), np.asarray(s, float) * h)


def hermite_spline(u_k: np.ndarray, q_k: np.ndarray, dq_k: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, ...]:
    """Cubic Hermite spline through knots (u_k, q_k) with tangents dq_k: value, first and second
    derivative with respect to u at `u`. # each (N, dof)"""
    u = np.asarray(u, float)
    i = np.clip(np.searchsorted(u_k, u, side="right") - 1, 0, len(u_k) - 2)
    h = (u_k[i + 1] - u_k[i])[:, None]
    s = (u[:, None] - u_k[i][:, None]) / h
    p0, p1, m0, m1 = q_k[i], q_k[i + 1], dq_k[i] * h, dq_k[i + 1] * h
    s2, s3 = s * s, s * s * s
    q = (2 * s3 - 3 * s2 + 1) * p0 + (s3 - 2 * s2 + s) * m0 + (-2 * s3 + 3 * s2) * p1 + (s3 - s2) * m1
    qs = (6 * s2 - 6 * s) * p0 + (3 * s2 - 4 * s + 1) * m0 + (-6 * s2 + 6 * s) * p1 + (3 * s2 - 2 * s) * m1
    qss = (12 * s - 6) * p0 + (6 * s - 4) * m0 + (-12 * s + 6) * p1 + (6 * s - 2) * m1
    return q, qs / h, qss / h**2


def convex_hull_2d(points: np.ndarray) -> np.ndarray:
    """Counter-clockwise convex hull of (N, 2) points (Andrew's monotone chain). # (M, 2)"""
    pts = sorted(map(tuple, np.asarray(points, float)))
    if len(pts) <= 2:
        return np.array(pts)

    def cross(o: tuple, a: tuple, b: tuple) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list[tuple] = []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    upper: list[tuple] = []
    for p in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return np.array(lower[:-1] + upper[:-1])
