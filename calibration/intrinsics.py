"""Camera intrinsics from several views of the ChArUco board (OpenCV's pinhole + radial-tangential model)."""

from __future__ import annotations

import logging
from collections.abc import Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from calibration.board import DEFAULT_MIN_CORNERS, CharucoBoardSpec, CharucoCorners, detect_charuco_corners
from cell.core.errors import CalibrationError

__all__ = [
    "MIN_VIEWS",
    "IntrinsicsResult",
    "calibrate_intrinsics",
    "calibrate_intrinsics_from_corners",
    "save_intrinsics",
]

log = logging.getLogger(__name__)

# A planar target fixes focal length and principal point only from several differently tilted views;
# fewer than this leaves them coupled to the board's distance.
MIN_VIEWS = 4


@dataclass(frozen=True)
class IntrinsicsResult:
    """Intrinsics and how well they explain the views they were fitted to."""

    K: np.ndarray  # (3, 3) camera matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], pixels
    dist: np.ndarray  # (5,) k1, k2, p1, p2, k3
    rms_px: float  # overall reprojection RMS
    image_size_px: tuple[int, int]  # (width, height)
    views_used: int
    per_view_rms_px: np.ndarray = field(repr=False)  # (views_used,)
    skipped: tuple[str, ...] = ()  # "view k: reason" for every view that could not be used


def calibrate_intrinsics_from_corners(
    views: Iterable[CharucoCorners],
    *,
    flags: int = 0,
    min_views: int = MIN_VIEWS,
) -> IntrinsicsResult:
    """Fit K and dist to ChArUco corners from `min_views` or more views of one camera.

    `flags` are `cv2.calibrateCamera` flags (e.g. `cv2.CALIB_FIX_K3`). Raises CalibrationError with too
    few views or views of differing image sizes.
    """
    views = list(views)
    if len(views) < min_views:
        raise CalibrationError(
            f"intrinsic calibration needs at least {min_views} usable board views, got {len(views)}; "
            "capture 10-20 views with the board tilted 20-45 deg in different directions, filling the image"
        )
    sizes = {v.image_size_px for v in views}
    if len(sizes) != 1:
        raise CalibrationError(f"all views must come from one image size, got {sorted(sizes)}")
    image_size_px = sizes.pop()
    object_points = [v.object_points_m.astype(np.float32).reshape(-1, 1, 3) for v in views]
    image_points = [v.image_points_px.astype(np.float32).reshape(-1, 1, 2) for v in views]
    try:
        rms_px, K, dist, rvecs, tvecs = cv2.calibrateCamera(
            object_points, image_points, image_size_px, None, None, flags=flags
        )
    except cv2.error as exc:
        raise CalibrationError(f"cv2.calibrateCamera failed: {str(exc).strip().splitlines()[-1]}") from exc
    K = np.asarray(K, dtype=np.float64)
    dist = np.asarray(dist, dtype=np.float64).ravel()
    if not (np.all(np.isfinite(K)) and np.all(np.isfinite(dist))) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise CalibrationError(
            "intrinsic calibration diverged (non-finite or negative focal length); "
            "use more views with the board tilted in different directions"
        )
    per_view = []
    for obj, img, rvec, tvec in zip(object_points, image_points, rvecs, tvecs, strict=True):
        projected, _ = cv2.projectPoints(obj, rvec, tvec, K, dist)
        per_view.append(float(np.sqrt(np.mean(np.sum((projected - img).reshape(-1, 2) ** 2, axis=1)))))
    log.info(
        "intrinsics from %d views: fx %.1f fy %.1f cx %.1f cy %.1f px, reprojection %.3f px rms",
        len(views),
        K[0, 0],
        K[1, 1],
        K[0, 2],
        K[1, 2],
        rms_px,
    )
    return IntrinsicsResult(
        K=K,
        dist=dist,
        rms_px=float(rms_px),
        image_size_px=image_size_px,
        views_used=len(views),
        per_view_rms_px=np.array(per_view),
    )


def calibrate_intrinsics(
    images: Iterable[np.ndarray],
    spec: CharucoBoardSpec,
    *,
    flags: int = 0,
    min_views: int = MIN_VIEWS,
    min_corners: int = DEFAULT_MIN_CORNERS,
) -> IntrinsicsResult:
    """Detect the board in each RGB `(H, W, 3)` or grey `(H, W)` image and fit the intrinsics.

    Views where the board is not found are skipped and listed in `skipped`; CalibrationError when fewer
    than `min_views` usable views remain.
    """
    corners: list[CharucoCorners] = []
    skipped: list[str] = []
    for k, image in enumerate(images):
        found = detect_charuco_corners(image, spec, min_corners=min_corners)
        if found:
            corners.append(found)
        else:
            skipped.append(f"view {k}: {found.reason}")
            log.debug("intrinsics: skipping view %d: %s", k, found.reason)
    if len(corners) < min_views:
        detail = "; ".join(skipped[:5]) + ("; ..." if len(skipped) > 5 else "")
        raise CalibrationError(
            f"intrinsic calibration needs at least {min_views} views showing the board, found it in "
            f"{len(corners)} of {len(corners) + len(skipped)}"
            + (f" ({detail})" if detail else "")
            + "; capture 10-20 views with the board tilted 20-45 deg in different directions"
        )
    result = calibrate_intrinsics_from_corners(corners, flags=flags, min_views=min_views)
    return replace(result, skipped=tuple(skipped))


def save_intrinsics(path: str | Path, result: IntrinsicsResult) -> Path:
    """Write `result` as YAML, named like the fields of `drivers.base.Intrinsics` (width_px ...
    distortion) plus the fit's RMS and view count; returns the path."""
    K = result.K
    dist = ", ".join(f"{d:.8f}" for d in np.ravel(result.dist))
    path = Path(path)
    path.write_text(
        f"width_px: {result.image_size_px[0]}\nheight_px: {result.image_size_px[1]}\n"
        f"fx_px: {K[0, 0]:.6f}\nfy_px: {K[1, 1]:.6f}\ncx_px: {K[0, 2]:.6f}\ncy_px: {K[1, 2]:.6f}\n"
        f"distortion: [{dist}]\nrms_px: {result.rms_px:.5f}\nviews_used: {result.views_used}\n"
    )
    return path
