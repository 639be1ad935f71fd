"""Geometric and colour augmentation of `Sample`s, rectangles transformed with the pixels.

The paper's training views: 480x480 crops at the centre, left and right of the 640x480 Cornell
image, each at rotations 0..340 deg in 20 deg steps (3 x 18 = 54 views per image). Rotations turn
about the image centre ((W - 1) / 2, (H - 1) / 2) in pixel coordinates, counter-clockwise on screen
for a positive angle, so a rectangle's ``angle_rad`` grows by the rotation. Pixels uncovered by a
rotation are 0 in the image and mask (background) and NaN in the depth. A rectangle whose centre
leaves the image is dropped with its class; one that only sticks out is kept.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import cv2
import numpy as np

from cell.core.errors import PerceptionError
from perception.datasets.common import Sample
from perception.grasp import GraspRect

__all__ = [
    "CROP_POSITIONS",
    "ROTATIONS_DEG",
    "augment_views",
    "color_jitter",
    "crop",
    "crop_origin",
    "depth_effects",
    "random_augment",
    "rotate",
    "rotation_matrix",
    "sensor_effects",
]

CROP_POSITIONS = ("center", "left", "right")
ROTATIONS_DEG = tuple(range(0, 360, 20))  # 0, 20, ..., 340


def _size_hw(size: int | Sequence[int]) -> tuple[int, int]:
    if isinstance(size, int | np.integer):
        h = w = int(size)
    else:
        if len(size) != 2:
            raise PerceptionError(f"crop size must be an int or (height, width), got {size!r}")
        h, w = int(size[0]), int(size[1])
    if h < 1 or w < 1:
        raise PerceptionError(f"crop size must be positive, got {(h, w)}")
    return h, w


def _inside(g: GraspRect, h: int, w: int) -> bool:
    # Same rounding as the class lookup: the centre must land on a pixel of the image.
    return -0.5 <= g.x < w - 0.5 and -0.5 <= g.y < h - 0.5


def _keep_inside(
    grasps: list[GraspRect], classes: list[int], h: int, w: int
) -> tuple[list[GraspRect], list[int]]:
    kept = [(g, c) for g, c in zip(grasps, classes, strict=True) if _inside(g, h, w)]
    return [g for g, _ in kept], [c for _, c in kept]


def crop_origin(
    image_hw: tuple[int, int], size: int | Sequence[int], where: str = "center"
) -> tuple[int, int]:
    """(x0, y0) of the crop window's top-left pixel; the window is centred vertically.

    "left" starts at column 0, "right" ends at the last column, "center" is centred. Negative
    values mean the image is smaller than the window (the crop pads).
    """
    if where not in CROP_POSITIONS:
        raise PerceptionError(f"crop where={where!r} is not one of {CROP_POSITIONS}")
    H, W = image_hw
    h, w = _size_hw(size)
    y0 = (H - h) // 2
    if where == "left":
        x0 = 0 if w <= W else (W - w) // 2
    elif where == "right":
        x0 = W - w if w <= W else (W - w) // 2
    else:
        x0 = (W - w) // 2
    return x0, y0


def _window(a: np.ndarray, x0: int, y0: int, h: int, w: int, fill: float) -> np.ndarray:
    """a[y0:y0+h, x0:x0+w] with out-of-image pixels set to fill."""
    H, W = a.shape[:2]
    out = np.full((h, w, *a.shape[2:]), fill, dtype=a.dtype)
    sy0, sy1 = max(y0, 0), min(y0 + h, H)
    sx0, sx1 = max(x0, 0), min(x0 + w, W)
    if sy1 > sy0 and sx1 > sx0:
        out[sy0 - y0 : sy1 - y0, sx0 - x0 : sx1 - x0] = a[sy0:sy1, sx0:sx1]
    return out


def crop(sample: Sample, size: int | Sequence[int], where: str = "center") -> Sample:
    """Cut a size (int or (h, w)) window at the centre, left or right; rectangles shift with it.

    An image smaller than the window is padded (image/mask 0, depth NaN).
    """
    h, w = _size_hw(size)
    x0, y0 = crop_origin(sample.size, (h, w), where)
    grasps = [g.translated(-x0, -y0) for g in sample.grasps]
    grasps, classes = _keep_inside(grasps, list(sample.grasp_classes), h, w)
    return sample.replace(
        image=_window(sample.image, x0, y0, h, w, 0),
        mask=_window(sample.mask, x0, y0, h, w, 0),
        depth_m=None if sample.depth_m is None else _window(sample.depth_m, x0, y0, h, w, np.nan),
        grasps=grasps,
        grasp_classes=classes,
    )


def rotation_matrix(image_hw: tuple[int, int], angle_deg: float) -> np.ndarray:
    """(2, 3) pixel map of a rotation by angle_deg (counter-clockwise on screen) about the image centre."""
    H, W = image_hw
    return cv2.getRotationMatrix2D(((W - 1) / 2.0, (H - 1) / 2.0), float(angle_deg), 1.0)


def rotate(sample: Sample, angle_deg: float) -> Sample:
    """Rotate image (bilinear), mask and depth (nearest) and rectangles about the image centre; same size."""
    H, W = sample.size
    M = rotation_matrix((H, W), angle_deg)
    image = cv2.warpAffine(
        sample.image, M, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0
    )
    mask = cv2.warpAffine(
        sample.mask, M, (W, H), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0
    )
    depth = None
    if sample.depth_m is not None:
        depth = cv2.warpAffine(
            sample.depth_m.astype(np.float32),
            M,
            (W, H),
            flags=cv2.INTER_NEAREST,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=float("nan"),
        )
    grasps = [g.transformed(M) for g in sample.grasps]
    grasps, classes = _keep_inside(grasps, list(sample.grasp_classes), H, W)
    return sample.replace(image=image, mask=mask, depth_m=depth, grasps=grasps, grasp_classes=classes)


def color_jitter(image: np.ndarray, rng: np.random.Generator, strength: float = 1.0) -> np.ndarray:
    """Random contrast (x0.8-1.2), brightness (+-20), saturation (x0.8-1.2), hue (+-10 deg) on uint8 RGB.

    ``strength`` scales every range (0 returns an identical copy). Geometry is untouched.
    """
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise PerceptionError(f"color_jitter needs (H, W, 3) uint8 RGB, got {image.shape} {image.dtype}")
    s = float(strength)
    f = image.astype(np.float32)
    contrast = 1.0 + s * rng.uniform(-0.2, 0.2)
    brightness = s * rng.uniform(-20.0, 20.0)
    saturation = 1.0 + s * rng.uniform(-0.2, 0.2)
    hue_shift = round(s * rng.uniform(-5.0, 5.0))  # OpenCV hue unit = 2 deg
    mean = f.mean()
    f = (f - mean) * contrast + mean + brightness
    gray = f @ np.array([0.299, 0.587, 0.114], dtype=np.float32)
    f = gray[..., None] + (f - gray[..., None]) * saturation
    out = np.clip(f + 0.5, 0, 255).astype(np.uint8)
    if hue_shift:
        hsv = cv2.cvtColor(out, cv2.COLOR_RGB2HSV)
        hsv[..., 0] = ((hsv[..., 0].astype(np.int16) + hue_shift) % 180).astype(np.uint8)
        out = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    return out


def sensor_effects(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """What another camera does to the same scene, on uint8 RGB: white balance (per-channel gains
    0.85-1.15), exposure (x0.6-1.5 in linear light), then each with its own chance defocus or motion
    blur, read and shot noise, and JPEG compression (quality 30-90). Geometry is untouched."""
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise PerceptionError(f"sensor_effects needs (H, W, 3) uint8 RGB, got {image.shape} {image.dtype}")
    gains = rng.uniform(0.85, 1.15, size=3) * rng.uniform(0.6, 1.5)
    # One table per channel: to linear light, the gain, back to display values.
    linear = (np.arange(256, dtype=np.float64) / 255.0) ** 2.2
    tables = [np.clip(np.clip(linear * g, 0.0, 1.0) ** (1.0 / 2.2) * 255.0 + 0.5, 0, 255).astype(np.uint8)
              for g in gains]
    out = np.stack([tables[c][image[..., c]] for c in range(3)], axis=-1).astype(np.float32)
    if rng.random() < 0.3:
        sigma = float(rng.uniform(0.3, 1.2))
        if rng.random() < 0.7:
            out = cv2.GaussianBlur(out, (0, 0), sigma)
        else:  # a short motion streak in a random direction
            n = 2 * round(sigma * 2) + 1
            kernel = np.zeros((n, n), np.float32)
            kernel[n // 2, :] = 1.0 / n
            turn = cv2.getRotationMatrix2D(((n - 1) / 2, (n - 1) / 2), float(rng.uniform(0, 180)), 1.0)
            kernel = cv2.warpAffine(kernel, turn, (n, n))
            out = cv2.filter2D(out, -1, kernel / max(float(kernel.sum()), 1e-6))
    if rng.random() < 0.5:
        read = float(rng.uniform(0.5, 4.0))
        shot = float(rng.uniform(0.0, 0.4))  # DN of std per sqrt(DN)
        std = np.sqrt(read**2 + shot**2 * np.maximum(out, 0.0))
        out = out + rng.standard_normal(out.shape).astype(np.float32) * std
    out = np.clip(out + 0.5, 0, 255).astype(np.uint8)
    if rng.random() < 0.3:
        ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(30, 91))])
        if ok:
            out = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    return out


def depth_effects(depth_m: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """What a real depth sensor adds to clean depth (metres, NaN unknown): holes in blobs, more of them
    where the depth jumps (object edges), and noise growing with the square of the range."""
    d = np.array(depth_m, dtype=np.float32, copy=True)
    h, w = d.shape
    if rng.random() < 0.6:  # blobs of missing depth, from a coarse random field
        coarse = rng.random((max(1, h // 16), max(1, w // 16))).astype(np.float32)
        field = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
        d[field < rng.uniform(0.0, 0.08)] = np.nan
    if rng.random() < 0.6:  # edge holes where the depth jumps by more than 2 cm
        filled = np.nan_to_num(d, nan=0.0)
        jump = np.zeros(d.shape, bool)
        jump[:, 1:] |= np.abs(np.diff(filled, axis=1)) > 0.02
        jump[1:, :] |= np.abs(np.diff(filled, axis=0)) > 0.02
        drop = cv2.dilate(jump.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        d[drop & (rng.random(d.shape) < rng.uniform(0.2, 0.8))] = np.nan
    scale = float(rng.uniform(0.0, 0.003))  # std at 1 m
    return d + rng.standard_normal(d.shape).astype(np.float32) * scale * d**2


def _view(sample: Sample, size: int | Sequence[int], where: str, angle_deg: float, rotated: Sample) -> Sample:
    out = crop(rotated, size, where)
    return out.replace(key=f"{sample.key}#{where}@{angle_deg:g}")


def augment_views(
    sample: Sample,
    size: int | Sequence[int] = 480,
    rotations_deg: Sequence[float] = ROTATIONS_DEG,
    positions: Sequence[str] = CROP_POSITIONS,
) -> Iterator[Sample]:
    """Yield, lazily, each rotation of the full image cut at each crop position (54 views by default).

    The image is rotated before cropping so the crop keeps real pixels where the rotated corners
    would otherwise be empty. Each view's key is ``"<key>#<position>@<angle>"``.
    """
    for angle in rotations_deg:
        rotated = rotate(sample, angle) if angle % 360 else sample
        for where in positions:
            yield _view(sample, size, where, angle, rotated)


def random_augment(
    sample: Sample,
    size: int | Sequence[int],
    rng: np.random.Generator,
    rotations_deg: Sequence[float] = ROTATIONS_DEG,
    positions: Sequence[str] = CROP_POSITIONS,
    jitter: bool = True,
    sensor: bool = False,
) -> Sample:
    """One random training view: a rotation and crop position from the paper's grid, then colour jitter;
    with `sensor`, another camera's effects too (`sensor_effects`, `depth_effects` on a sample's depth)."""
    angle = float(rotations_deg[int(rng.integers(len(rotations_deg)))])
    where = positions[int(rng.integers(len(positions)))]
    rotated = rotate(sample, angle) if angle % 360 else sample
    out = _view(sample, size, where, angle, rotated)
    if jitter:
        out = out.replace(image=color_jitter(out.image, rng))
    if sensor:
        out = out.replace(image=sensor_effects(out.image, rng))
        if out.depth_m is not None:
            out = out.replace(depth_m=depth_effects(out.depth_m, rng))
    return out
