"""The ChArUco calibration board: its specification, its texture, and its detection in an image.

Board frame (OpenCV's convention, checked against opencv 5.1): the origin is the outer corner of the
board at the top-left of `texture()`, x runs along the `squares_x` squares (texture columns), y along the
`squares_y` squares (texture rows), z = x cross y points *into* the board, away from a viewer looking at
the printed face. A camera facing the board therefore sees the board's z axis roughly parallel to its own.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

from cell.core.errors import CalibrationError

__all__ = [
    "BoardMiss",
    "BoardObservation",
    "CharucoBoardSpec",
    "CharucoCorners",
    "detect_board",
    "detect_charuco_corners",
]

log = logging.getLogger(__name__)

# Fewer than this and a planar PnP is poorly conditioned (4 is the algebraic minimum, but 4 noisy
# corners give a pose that is off by centimetres in depth).
DEFAULT_MIN_CORNERS = 6
# A clean ChArUco view reprojects to well under a pixel; above this the view is blurred, the intrinsics
# are wrong, or a corner was mismatched.
DEFAULT_MAX_REPROJECTION_PX = 2.0


@dataclass(frozen=True)
class CharucoBoardSpec:
    """A ChArUco board: `squares_x` x `squares_y` chessboard squares with ArUco markers in the white ones.

    Defaults are the cell's printed board: 7 x 5 squares of 30 mm, 22 mm DICT_5X5_100 markers, which has
    (7 - 1) * (5 - 1) = 24 inner corners.
    """

    squares_x: int = 7
    squares_y: int = 5
    square_m: float = 0.03
    marker_m: float = 0.022
    dictionary: str = "DICT_5X5_100"

    def __post_init__(self) -> None:
        if self.squares_x < 2 or self.squares_y < 2:
            raise CalibrationError(
                f"ChArUco board needs at least 2 x 2 squares, got {self.squares_x} x {self.squares_y}"
            )
        if not 0.0 < self.marker_m < self.square_m:
            raise CalibrationError(
                f"marker_m must lie in (0, square_m = {self.square_m}), got {self.marker_m}: "
                "the marker is printed inside a white square"
            )
        if not self.dictionary.startswith("DICT_") or not hasattr(cv2.aruco, self.dictionary):
            valid = sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_"))
            raise CalibrationError(f"unknown ArUco dictionary {self.dictionary!r}; valid: {', '.join(valid)}")

    @property
    def width_m(self) -> float:
        """Board extent along its x axis."""
        return self.squares_x * self.square_m

    @property
    def height_m(self) -> float:
        """Board extent along its y axis."""
        return self.squares_y * self.square_m

    @property
    def corner_count(self) -> int:
        """Number of inner chessboard corners (ChArUco corners)."""
        return (self.squares_x - 1) * (self.squares_y - 1)

    def cv_board(self) -> cv2.aruco.CharucoBoard:
        """A fresh `cv2.aruco.CharucoBoard` for this spec (OpenCV >= 4.6 pattern, not the legacy one)."""
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_m, self.marker_m, dictionary)

    def texture(self, px_per_m: float = 4000.0, margin_m: float = 0.0) -> np.ndarray:
        """Grey uint8 image of the printed board, `(H, W)`, covering the board plus a white `margin_m`.

        Sizes snap to whole pixels: a square spans s = round(square_m * px_per_m) pixels, giving the exact
        scale p = s / square_m, and the margin m = round(margin_m * p) pixels. Pixel (u, v) (centres at
        integers) shows board point x_m = (u + 0.5 - m) / p, y_m = (v + 0.5 - m) / p. A simulator stretching
        this image over a plate of texture-size / p metres reproduces the board frame above.
        """
        if px_per_m <= 0.0 or margin_m < 0.0:
            raise CalibrationError(f"texture needs px_per_m > 0 and margin_m >= 0, got {px_per_m}, {margin_m}")
        board = self.cv_board()
        # The marker bits must stay resolvable: the bits plus a 1-bit border, at least 3 px per bit.
        marker_bits = board.getDictionary().markerSize + 2
        if self.marker_m * px_per_m < 3 * marker_bits:
            raise CalibrationError(
                f"px_per_m = {px_per_m} draws each {self.marker_m * 1000:.0f} mm marker with "
                f"{self.marker_m * px_per_m:.1f} px; use at least "
                f"{3 * marker_bits / self.marker_m:.0f} px_per_m"
            )
        square_px = round(self.square_m * px_per_m)
        size_px = (self.squares_x * square_px, self.squares_y * square_px)  # (W, H)
        board_img = board.generateImage(size_px, marginSize=0, borderBits=1)
        margin_px = round(margin_m * square_px / self.square_m)  # m in the docstring
        if margin_px == 0:
            return board_img
        return cv2.copyMakeBorder(board_img, margin_px, margin_px, margin_px, margin_px, cv2.BORDER_CONSTANT, value=255)

    def object_points(self) -> np.ndarray:
        """Inner corners in the board frame, `(corner_count, 3)` float64 metres, indexed by ChArUco id."""
        return np.asarray(self.cv_board().getChessboardCorners(), dtype=np.float64).reshape(-1, 3)


@dataclass(frozen=True)
class BoardMiss:
    """A view where the board could not be used; falsy, so `if not obs:` reads like a None check."""

    reason: str
    corner_count: int = 0

    def __bool__(self) -> bool:
        return False


@dataclass(frozen=True)
class CharucoCorners:
    """ChArUco corners found in one image, matched to the board."""

    ids: np.ndarray  # (N,) int32 ChArUco corner ids
    image_points_px: np.ndarray  # (N, 2) float64
    object_points_m: np.ndarray  # (N, 3) float64, board frame
    image_size_px: tuple[int, int]  # (width, height)

    @property
    def corner_count(self) -> int:
        """Number of matched corners."""
        return int(self.ids.shape[0])


@dataclass(frozen=True)
class BoardObservation:
    """The board's pose in one image."""

    T_camera_board: np.ndarray  # (4, 4) float64, maps board coordinates to camera coordinates
    corner_count: int
    reprojection_rms_px: float
    corners: CharucoCorners

    def __bool__(self) -> bool:
        return True


def _to_gray(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim == 3 and image.shape[2] in (3, 4):
        code = cv2.COLOR_RGB2GRAY if image.shape[2] == 3 else cv2.COLOR_RGBA2GRAY
        image = cv2.cvtColor(np.ascontiguousarray(image), code)
    if image.ndim != 2:
        raise CalibrationError(f"expected an (H, W) grey or (H, W, 3) RGB image, got shape {image.shape}")
    if image.dtype != np.uint8:
        if np.issubdtype(image.dtype, np.floating) and np.nanmax(image) <= 1.0:
            image = image * 255.0
        image = np.clip(np.nan_to_num(image), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(image)


def _camera_arrays(K: np.ndarray | None, dist: np.ndarray | None) -> tuple[np.ndarray | None, np.ndarray]:
    if K is None:
        return None, np.zeros(5)
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise CalibrationError(f"camera matrix K must be 3x3, got shape {K.shape}")
    dist = np.zeros(5) if dist is None else np.asarray(dist, dtype=np.float64).ravel()
    return K, dist


def detect_charuco_corners(
    image: np.ndarray,
    spec: CharucoBoardSpec,
    K: np.ndarray | None = None,
    dist: np.ndarray | None = None,
    *,
    min_corners: int = DEFAULT_MIN_CORNERS,
) -> CharucoCorners | BoardMiss:
    """Find and match the board's ChArUco corners in an RGB `(H, W, 3)` or grey `(H, W)` image.

    With `K` (and `dist`) the corners are interpolated through an approximate pose; without, through local
    homographies (what intrinsic calibration needs). Returns a `BoardMiss` saying why when fewer than
    `min_corners` corners are found or they lie on one line.
    """
    gray = _to_gray(image)
    K, dist = _camera_arrays(K, dist)
    board = spec.cv_board()
    detector = cv2.aruco.CharucoDetector(board)
    if K is not None:
        params = detector.getCharucoParameters()
        params.cameraMatrix = K
        params.distCoeffs = dist
        detector.setCharucoParameters(params)
    charuco_px, charuco_ids, _marker_px, marker_ids = detector.detectBoard(gray)
    marker_count = 0 if marker_ids is None else len(marker_ids)
    corner_count = 0 if charuco_ids is None else len(charuco_ids)
    if corner_count < min_corners:
        if marker_count == 0:
            reason = "no ArUco marker of the board found (board out of view, too small, blurred or over-exposed)"
        else:
            reason = (
                f"only {corner_count} ChArUco corners from {marker_count} markers, need {min_corners} "
                "(board partly hidden, too oblique or wrong board spec)"
            )
        return BoardMiss(reason=reason, corner_count=corner_count)
    if board.checkCharucoCornersCollinear(charuco_ids):
        return BoardMiss(reason=f"the {corner_count} ChArUco corners found lie on one line", corner_count=corner_count)
    object_points, image_points = board.matchImagePoints(charuco_px, charuco_ids)
    height, width = gray.shape
    return CharucoCorners(
        ids=np.asarray(charuco_ids, dtype=np.int32).ravel(),
        image_points_px=np.asarray(image_points, dtype=np.float64).reshape(-1, 2),
        object_points_m=np.asarray(object_points, dtype=np.float64).reshape(-1, 3),
        image_size_px=(int(width), int(height)),
    )


def _pose_matrix(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3))[0]
    T[:3, 3] = np.asarray(tvec, dtype=np.float64).reshape(3)
    return T


def detect_board(
    image: np.ndarray,
    spec: CharucoBoardSpec,
    K: np.ndarray,
    dist: np.ndarray | None = None,
    *,
    min_corners: int = DEFAULT_MIN_CORNERS,
    max_reprojection_px: float = DEFAULT_MAX_REPROJECTION_PX,
) -> BoardObservation | BoardMiss:
    """Board pose `T_camera_board` in an RGB `(H, W, 3)` or grey `(H, W)` image with intrinsics `K`, `dist`.

    ChArUco corners -> planar PnP (IPPE) -> Levenberg-Marquardt refinement. Returns a falsy `BoardMiss`
    whose `reason` says why the view is unusable (too few corners, collinear corners, pose behind the
    camera, reprojection RMS above `max_reprojection_px`).
    """
    if K is None:
        raise CalibrationError("detect_board needs the camera matrix K; calibrate intrinsics first")
    K, dist = _camera_arrays(K, dist)
    corners = detect_charuco_corners(image, spec, K, dist, min_corners=min_corners)
    if not corners:
        return corners
    obj = corners.object_points_m
    img = corners.image_points_px
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        return BoardMiss(reason="solvePnP found no board pose", corner_count=corners.corner_count)
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, dist, rvec, tvec)
    T_camera_board = _pose_matrix(rvec, tvec)
    if T_camera_board[2, 3] <= 0.0:
        return BoardMiss(reason="board pose lies behind the camera", corner_count=corners.corner_count)
    projected, _ = cv2.projectPoints(obj, rvec, tvec, K, dist)
    rms_px = float(np.sqrt(np.mean(np.sum((projected.reshape(-1, 2) - img) ** 2, axis=1))))
    if rms_px > max_reprojection_px:
        return BoardMiss(
            reason=(
                f"reprojection RMS {rms_px:.2f} px exceeds {max_reprojection_px:.2f} px "
                "(motion blur, wrong intrinsics or a mismatched corner)"
            ),
            corner_count=corners.corner_count,
        )
    log.debug("board found: %d corners, %.3f px RMS, z %.3f m", corners.corner_count, rms_px, tvec.ravel()[2])
    return BoardObservation(
        T_camera_board=T_camera_board,
        corner_count=corners.corner_count,
        reprojection_rms_px=rms_px,
        corners=corners,
    )
