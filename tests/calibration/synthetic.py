"""Synthetic data for the calibration tests: a known cell geometry and a renderer of the board texture.

The renderer traces every (supersampled) output pixel through the camera model, distortion included, onto
the board plane and samples the board texture there, so a rendered view has exactly known intrinsics and
board pose.
"""

from __future__ import annotations

import cv2
import numpy as np

from calibration.board import CharucoBoardSpec
from calibration.transforms import invert, make_pose, so3_exp
from cell.core.geometry import look_at

IMAGE_SIZE_PX = (640, 480)  # (width, height)
TEXTURE_PX_PER_M = 4000.0
TEXTURE_MARGIN_M = 0.01


def camera_matrix(fx: float = 610.0, fy: float = 608.0, cx: float = 322.5, cy: float = 241.0) -> np.ndarray:
    """A pinhole camera matrix, pixels."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def random_rotation(rng: np.random.Generator, max_deg: float, min_deg: float = 0.0) -> np.ndarray:
    """A rotation about a uniformly random axis by an angle uniform in [min_deg, max_deg]."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return so3_exp(axis * np.radians(rng.uniform(min_deg, max_deg)))


def perturb(T: np.ndarray, rng: np.random.Generator, position_mm: float, rotation_deg: float) -> np.ndarray:
    """`(N, 4, 4)` poses with Gaussian noise: `position_mm` and `rotation_deg` standard deviation per axis."""
    n = T.shape[0]
    dR = so3_exp(rng.normal(size=(n, 3)) * np.radians(rotation_deg))
    dt = rng.normal(size=(n, 3)) * position_mm / 1000.0
    return make_pose(dR @ T[:, :3, :3], T[:, :3, 3] + dt)


def pose_error(T_estimate: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(translation error in mm, rotation error in deg) between two 4x4 poses."""
    position_mm = 1000.0 * float(np.linalg.norm(T_estimate[:3, 3] - T_true[:3, 3]))
    R = T_estimate[:3, :3].T @ T_true[:3, :3]
    rotation_deg = float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))
    return position_mm, rotation_deg


class EyeToHandCell:
    """A known eye-to-hand geometry: a tripod camera looking at the table, the board on the flange."""

    def __init__(self, seed: int = 0) -> None:
        self.rng = np.random.default_rng(seed)
        # Tripod opposite the arm, about 60 cm above the table, looking steeply down at the workspace.
        self.T_base_camera = look_at(np.array([0.95, 0.08, 0.62]), np.array([0.42, 0.0, 0.08]))
        # Board on an adapter plate: offset from the flange and tilted, so no axis is trivially aligned.
        self.T_flange_board = make_pose(so3_exp(np.array([0.15, -0.35, 0.6])), np.array([0.012, -0.035, 0.055]))
        self.workspace_centre_m = np.array([0.55, 0.02, 0.22])

    def sample_board_poses(self, count: int, *, tilt_deg: float = 30.0, spread_m: float = 0.08) -> np.ndarray:
        """`(count, 4, 4)` T_base_board facing the camera, tilted up to `tilt_deg` about random axes."""
        poses = []
        R_camera = self.T_base_camera[:3, :3]
        for _ in range(count):
            position = self.workspace_centre_m + self.rng.uniform(-spread_m, spread_m, size=3)
            # Board axes close to the camera's: printed face towards the lens, a random tilt on top.
            R = R_camera @ random_rotation(self.rng, tilt_deg, min_deg=0.3 * tilt_deg)
            poses.append(make_pose(R, position))
        return np.array(poses)

    def pairs(self, T_base_board: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Exact (T_base_flange, T_camera_board) for board poses `(N, 4, 4)`."""
        T_base_flange = T_base_board @ invert(self.T_flange_board)
        T_camera_board = invert(self.T_base_camera) @ T_base_board
        return T_base_flange, T_camera_board


def render_board_view(
    spec: CharucoBoardSpec,
    K: np.ndarray,
    dist: np.ndarray | None,
    T_camera_board: np.ndarray,
    *,
    rng: np.random.Generator | None = None,
    size_px: tuple[int, int] = IMAGE_SIZE_PX,
    supersample: int = 2,
    background: int = 150,
    noise_std: float = 2.0,
) -> np.ndarray:
    """Grey `(H, W)` uint8 image of the board at `T_camera_board` seen by camera `K`, `dist`."""
    width, height = size_px
    s = supersample
    texture = spec.texture(TEXTURE_PX_PER_M, margin_m=TEXTURE_MARGIN_M)
    # Texture pixel -> board plane (metres), as documented by CharucoBoardSpec.texture.
    px_per_m = round(spec.square_m * TEXTURE_PX_PER_M) / spec.square_m
    margin_px = round(TEXTURE_MARGIN_M * px_per_m)
    offset_m = (0.5 - margin_px) / px_per_m
    A = np.array([[1.0 / px_per_m, 0.0, offset_m], [0.0, 1.0 / px_per_m, offset_m], [0.0, 0.0, 1.0]])
    # Board plane z = 0 -> normalised image coordinates: H = [r1 r2 t].
    H = np.column_stack([T_camera_board[:3, 0], T_camera_board[:3, 1], T_camera_board[:3, 3]])
    # Supersampled pixel U has its centre at low-resolution coordinate (U + 0.5) / s - 0.5.
    K_ss = K.copy()
    K_ss[:2, :2] *= s
    K_ss[:2, 2] = s * (K[:2, 2] + 0.5) - 0.5
    size_ss = (width * s, height * s)
    if dist is None or not np.any(dist):
        image = cv2.warpPerspective(
            texture,
            K_ss @ H @ A,
            size_ss,
            flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=background,
        )
    else:
        # Undistort a coarse grid of pixel centres (block centres of `step` x `step` blocks) and upsample:
        # the distortion field is smooth, and cv2.resize's centre alignment puts block centres back in place.
        step = 4
        u = np.arange(size_ss[0] // step) * step + (step - 1) / 2.0
        v = np.arange(size_ss[1] // step) * step + (step - 1) / 2.0
        uu, vv = np.meshgrid(u, v)
        grid = np.stack([uu, vv], axis=-1).reshape(-1, 1, 2)
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-12)
        normalised = cv2.undistortPoints(grid, K_ss, np.asarray(dist, dtype=np.float64), criteria=criteria)
        normalised = normalised.reshape(len(v), len(u), 2).astype(np.float32)
        normalised = cv2.resize(normalised, size_ss, interpolation=cv2.INTER_LINEAR)
        M = np.linalg.inv(H @ A).astype(np.float32)  # normalised coordinates -> texture pixels
        x, y = normalised[..., 0], normalised[..., 1]
        w = M[2, 0] * x + M[2, 1] * y + M[2, 2]
        w = np.where(w > 1e-6, w, np.float32(np.nan))  # behind the camera: sample nothing
        map_x = (M[0, 0] * x + M[0, 1] * y + M[0, 2]) / w
        map_y = (M[1, 0] * x + M[1, 1] * y + M[1, 2]) / w
        map_x = np.nan_to_num(map_x, nan=-1e6).astype(np.float32)
        map_y = np.nan_to_num(map_y, nan=-1e6).astype(np.float32)
        image = cv2.remap(
            texture, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=background
        )
    image = cv2.resize(image, size_px, interpolation=cv2.INTER_AREA).astype(np.float64)
    if rng is not None and noise_std > 0.0:
        image += rng.normal(scale=noise_std, size=image.shape)
    return np.clip(np.round(image), 0, 255).astype(np.uint8)


def board_pose_facing_camera(
    distance_m: float, tilt_rotvec: np.ndarray, offset_m: tuple[float, float] = (0.0, 0.0), spec=None
) -> np.ndarray:
    """T_camera_board with the board centre `distance_m` ahead (shifted by `offset_m`), tilted by a rotvec."""
    spec = spec or CharucoBoardSpec()
    R = so3_exp(np.asarray(tilt_rotvec, dtype=np.float64))
    centre_board = np.array([spec.width_m / 2.0, spec.height_m / 2.0, 0.0])
    centre_camera = np.array([offset_m[0], offset_m[1], distance_m])
    return make_pose(R, centre_camera - R @ centre_board)
