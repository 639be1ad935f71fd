"""Rigid transforms as 4x4 float64 numpy arrays, the pose type of the calibration room.

`T_a_b` maps coordinates in frame b to frame a: p_a = T_a_b @ p_b. Functions taking `(N, 4, 4)` or
`(N, 3, 3)` stacks are vectorised over the leading axis.
"""

from __future__ import annotations

import numpy as np

from cell.core.errors import CalibrationError

__all__ = [
    "RIGID_TOLERANCE",
    "check_rigid",
    "invert",
    "make_pose",
    "mean_pose",
    "project_to_so3",
    "rotation_angle_deg",
    "so3_exp",
    "so3_log",
]

# Largest |R^T R - I| entry (and bottom-row deviation) accepted as a rigid transform. Loose enough for
# poses printed with 6 decimals or passed through float32, tight enough to catch a scaled or sheared matrix.
RIGID_TOLERANCE = 1e-4


def project_to_so3(M: np.ndarray) -> np.ndarray:
    """Nearest rotation matrix (Frobenius norm) to each `(..., 3, 3)` matrix."""
    U, _, Vt = np.linalg.svd(M)
    det = np.linalg.det(U @ Vt)
    D = np.ones(U.shape[:-1])
    D[..., 2] = np.sign(det)
    return (U * D[..., None, :]) @ Vt


def check_rigid(T: np.ndarray, name: str, *, tolerance: float = RIGID_TOLERANCE) -> np.ndarray:
    """Validate a `(4, 4)` or `(N, 4, 4)` rigid transform and return it as float64, re-orthonormalised.

    Raises CalibrationError naming `name` and the defect (shape, non-finite, not a rotation, bottom row).
    """
    try:
        T = np.array(T, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise CalibrationError(f"{name} is not a numeric 4x4 matrix: {exc}") from exc
    if T.shape[-2:] != (4, 4) or T.ndim not in (2, 3):
        raise CalibrationError(f"{name} must be a 4x4 homogeneous transform (or a stack of them), got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise CalibrationError(f"{name} contains NaN or infinite entries")
    stack = T.reshape(-1, 4, 4)
    bottom_error = np.abs(stack[:, 3, :] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=1)
    R = stack[:, :3, :3]
    ortho_error = np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(R)
    bad = np.flatnonzero((bottom_error > tolerance) | (ortho_error > tolerance) | (det <= 0.0))
    if bad.size:
        k = int(bad[0])
        where = f"{name}[{k}]" if T.ndim == 3 else name
        if bottom_error[k] > tolerance:
            problem = f"bottom row is {stack[k, 3].tolist()}, expected [0, 0, 0, 1]"
        elif det[k] <= 0.0:
            problem = f"rotation part has determinant {det[k]:.4f} (a reflection), expected +1"
        else:
            problem = f"rotation part is not orthonormal (|R^T R - I| up to {ortho_error[k]:.2e})"
        raise CalibrationError(f"{where} is not a rigid transform: {problem}")
    out = stack.copy()
    # Only matrices that are measurably off get projected, so a stored pose loads back bit for bit.
    rounded = ortho_error > 1e-12
    if np.any(rounded):
        out[rounded, :3, :3] = project_to_so3(R[rounded])
    out[:, 3, :] = [0.0, 0.0, 0.0, 1.0]
    return out.reshape(T.shape)


def make_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 transform(s) from rotation(s) `(..., 3, 3)` and translation(s) `(..., 3)` (broadcast)."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    T = np.zeros((*R.shape[:-2], 4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t  # broadcasts one translation over a stack of rotations
    T[..., 3, 3] = 1.0
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid `(4, 4)` or `(N, 4, 4)` transform."""
    R = T[..., :3, :3]
    Rt = np.swapaxes(R, -1, -2)
    return make_pose(Rt, -(Rt @ T[..., :3, 3, None])[..., 0])


def _skew(w: np.ndarray) -> np.ndarray:
    S = np.zeros((*w.shape[:-1], 3, 3))
    S[..., 0, 1], S[..., 0, 2] = -w[..., 2], w[..., 1]
    S[..., 1, 0], S[..., 1, 2] = w[..., 2], -w[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -w[..., 1], w[..., 0]
    return S


def so3_exp(rotvec: np.ndarray) -> np.ndarray:
    """Rotation matrices `(..., 3, 3)` from rotation vectors `(..., 3)` (axis * angle_rad)."""
    w = np.asarray(rotvec, dtype=np.float64)
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    K = _skew(w)
    small = theta < 1e-8
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    return np.eye(3) + a * K + b * (K @ K)


def _quaternion_wxyz(R: np.ndarray) -> np.ndarray:
    # Bar-Itzhack: the quaternion is the dominant eigenvector of a symmetric 4x4 built from R; unlike
    # arccos of the trace it stays accurate near 0 and 180 degrees.
    R = np.asarray(R, dtype=np.float64)
    m = R.reshape(-1, 3, 3)
    xx, xy, xz = m[:, 0, 0], m[:, 0, 1], m[:, 0, 2]
    yx, yy, yz = m[:, 1, 0], m[:, 1, 1], m[:, 1, 2]
    zx, zy, zz = m[:, 2, 0], m[:, 2, 1], m[:, 2, 2]
    K = (
        np.stack(
            [
                np.stack([xx - yy - zz, yx + xy, zx + xz, zy - yz], axis=1),
                np.stack([yx + xy, yy - xx - zz, zy + yz, xz - zx], axis=1),
                np.stack([zx + xz, zy + yz, zz - xx - yy, yx - xy], axis=1),
                np.stack([zy - yz, xz - zx, yx - xy, xx + yy + zz], axis=1),
            ],
            axis=1,
        )
        / 3.0
    )
    _, vectors = np.linalg.eigh(K)
    xyzw = vectors[:, :, -1]
    q = np.concatenate([xyzw[:, 3:], xyzw[:, :3]], axis=1)
    q[q[:, 0] < 0.0] *= -1.0
    return q.reshape(*R.shape[:-2], 4)


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vectors `(..., 3)` (axis * angle_rad, angle in [0, pi]) of rotation matrices `(..., 3, 3)`."""
    q = _quaternion_wxyz(R)
    v = q[..., 1:]
    sin_half = np.linalg.norm(v, axis=-1)
    angle = 2.0 * np.arctan2(sin_half, q[..., 0])
    small = sin_half < 1e-12
    # Near identity angle / sin(angle / 2) -> 2.
    scale = np.where(small, 2.0, angle / np.where(small, 1.0, sin_half))
    return v * scale[..., None]


def rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Rotation angle in degrees, [0, 180], of each `(..., 3, 3)` rotation matrix."""
    return np.degrees(np.linalg.norm(so3_log(R), axis=-1))


def mean_pose(T: np.ndarray) -> np.ndarray:
    """Mean of `(N, 4, 4)` transforms: arithmetic mean translation, chordal L2 mean rotation."""
    T = np.asarray(T, dtype=np.float64)
    return make_pose(project_to_so3(T[:, :3, :3].sum(axis=0)), T[:, :3, 3].mean(axis=0))
