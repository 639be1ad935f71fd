"""Procedural colours and textures for the simulated cell: object surfaces, the table, clutter.

Everything is drawn from a seeded generator, so a texture is a small recipe (`Texture`) whose pixels are
made when a world needs them. Noise is made periodic (filtered in the Fourier domain), so a texture
repeated across the table shows no seams.

Colours are drawn inside a hue interval (degrees, wrapping at 360: (300, 60) runs through red), so
that a test set can use hues no training image showed; a share of colours are near-greys (black,
white, grey), which have no hue and appear whatever the interval.
"""

from __future__ import annotations

import colorsys
import functools
import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "OBJECT_TEXTURES",
    "TABLE_TEXTURES",
    "Texture",
    "colour_temperature_rgb",
    "hue_in_range",
    "sample_colour",
    "sample_hue",
]

OBJECT_TEXTURES = ("plain", "stripes", "checks", "noise", "gradient")
# "image" stands for backgrounds that are not a table at all: random shapes over a noisy gradient.
TABLE_TEXTURES = ("plain", "wood", "checks", "noise", "cloth", "image")
_KINDS = frozenset(OBJECT_TEXTURES) | frozenset(TABLE_TEXTURES)
_GREY_SHARE = 0.12  # of sampled colours: near-greys, black and white


def hue_in_range(hue_deg: float, hue_range_deg: tuple[float, float]) -> bool:
    """Whether `hue_deg` lies in the interval [lo, hi) (wrapping at 360 when lo > hi)."""
    lo, hi = hue_range_deg
    h = hue_deg % 360.0
    if hi - lo >= 360.0:
        return True
    lo, hi = lo % 360.0, hi % 360.0
    return lo <= h < hi if lo <= hi else (h >= lo or h < hi)


def sample_hue(rng: np.random.Generator, hue_range_deg: tuple[float, float]) -> float:
    """A hue uniform over the interval, degrees in [0, 360)."""
    lo, hi = hue_range_deg
    span = (hi - lo) % 360.0 if hi - lo < 360.0 else 360.0
    span = span or 360.0
    return float((lo + rng.uniform(0.0, span)) % 360.0)


def sample_colour(
    rng: np.random.Generator,
    hue_range_deg: tuple[float, float] = (0.0, 360.0),
    grey_share: float = _GREY_SHARE,
    value: tuple[float, float] = (0.08, 1.0),
) -> tuple[float, float, float]:
    """An RGB colour in [0, 1]: a hue from the interval with any saturation and brightness (dark and
    saturated ones included), or, `grey_share` of the time, a near-grey."""
    if rng.random() < grey_share:
        v = float(rng.uniform(0.04, 0.95))
        return (v, v, v)
    h = sample_hue(rng, hue_range_deg) / 360.0
    s = float(rng.uniform(0.3, 1.0))
    v = float(rng.uniform(*value))
    return tuple(float(c) for c in colorsys.hsv_to_rgb(h, s, v))  # type: ignore[return-value]


def colour_temperature_rgb(kelvin: float) -> tuple[float, float, float]:
    """The colour of a black body at `kelvin` (1000-40000 K), brightest channel 1 (a fit to the
    CIE 1964 tables, good to a few percent in the 2000-10000 K of lamps and daylight)."""
    t = min(max(kelvin, 1000.0), 40000.0) / 100.0
    r = 255.0 if t <= 66 else 329.698727446 * (t - 60) ** -0.1332047592
    g = 99.4708025861 * math.log(t) - 161.1195681661 if t <= 66 else 288.1221695283 * (t - 60) ** -0.0755148492
    b = 255.0 if t >= 66 else (0.0 if t <= 19 else 138.5177312231 * math.log(t - 10) - 305.0447927307)
    rgb = np.clip(np.array([r, g, b]) / 255.0, 0.0, 1.0)
    return tuple(float(c) for c in rgb / rgb.max())  # type: ignore[return-value]


@dataclass(frozen=True)
class Texture:
    """A procedural texture: `kind` (one of OBJECT_TEXTURES or TABLE_TEXTURES) drawn in `colours`
    (RGB in [0, 1]; the first is the main one) from `seed`. `scale` is the pattern's feature count
    across the texture (stripes, checks, blobs); `pixels(size)` makes it, periodic in both axes."""

    kind: str
    colours: tuple[tuple[float, float, float], ...]
    seed: int
    scale: float = 6.0

    def __post_init__(self) -> None:
        if self.kind not in _KINDS:
            raise ValueError(f"unknown texture kind {self.kind!r}; one of {', '.join(sorted(_KINDS))}")

    def pixels(self, size: int) -> np.ndarray:
        """The texture as (size, size, 3) uint8 RGB (made once per size, then cached)."""
        return _pixels(self, size)


@functools.lru_cache(maxsize=64)
def _pixels(tex: Texture, size: int) -> np.ndarray:
    rng = np.random.default_rng(tex.seed)
    c = np.array(tex.colours, np.float32)
    c0, c1 = c[0], c[1] if len(c) > 1 else c[0] * 0.6
    y, x = (np.mgrid[0:size, 0:size].astype(np.float32) + 0.5) / size  # texture coordinates in [0, 1)
    k = max(1, round(tex.scale))
    if tex.kind == "plain":
        t = 0.04 * _noise(rng, size, 2.0)
        img = c0[None, None] * (1.0 + t[..., None])
    elif tex.kind == "stripes":
        # Integer stripe counts along each axis keep the pattern periodic at any angle.
        a, b = int(rng.integers(0, 3)), k
        phase = (a * x + b * y) if rng.random() < 0.5 else (b * x + a * y)
        duty = rng.uniform(0.3, 0.7)
        t = ((phase % 1.0) < duty).astype(float)
        img = _mix(c0, c1, t)
    elif tex.kind == "checks":
        t = ((np.floor(x * k) + np.floor(y * k)) % 2).astype(float)
        img = _mix(c0, c1, t)
    elif tex.kind == "noise":
        t = _normalise(_noise(rng, size, rng.uniform(1.5, 3.0)))
        img = _mix(c0, c1, t)
    elif tex.kind == "gradient":
        t = 0.5 - 0.5 * np.cos(2 * math.pi * (y if rng.random() < 0.5 else x))
        img = _mix(c0, c1, t)
    elif tex.kind == "wood":
        # Growth rings: stripes along one axis, bent by smooth noise, with fine grain along them.
        warp = _noise(rng, size, 3.0)
        rings = np.sin(2 * math.pi * (k * y + 1.5 * warp))
        grain = _noise(rng, size, 1.2, stretch_x=8.0)
        t = np.clip(0.5 + 0.35 * rings + 0.25 * grain, 0.0, 1.0)
        img = _mix(c0, c1, t)
    elif tex.kind == "cloth":
        # A weave: fine threads both ways, a larger check in two colours, slight fuzz.
        threads = 0.5 + 0.25 * (np.sin(2 * math.pi * 64 * x) + np.sin(2 * math.pi * 64 * y))
        check = ((np.floor(x * k) + np.floor(y * k)) % 2).astype(float) if rng.random() < 0.6 else 0.0
        fuzz = 0.15 * _noise(rng, size, 1.0)
        t = np.clip(0.6 * check + 0.25 * threads + fuzz, 0.0, 1.0)
        img = _mix(c0, c1, t)
    elif tex.kind == "image":
        img = _shapes(rng, size, c)
    else:
        raise ValueError(f"unknown texture kind {tex.kind!r}")
    out = np.clip(img * 255.0, 0, 255).astype(np.uint8)
    out.setflags(write=False)
    return out


def _mix(c0: np.ndarray, c1: np.ndarray, t: np.ndarray) -> np.ndarray:
    return c0[None, None] * (1.0 - t[..., None]) + c1[None, None] * t[..., None]


def _normalise(a: np.ndarray) -> np.ndarray:
    lo, hi = float(a.min()), float(a.max())
    return (a - lo) / (hi - lo) if hi > lo else np.zeros_like(a)


def _noise(rng: np.random.Generator, size: int, beta: float, stretch_x: float = 1.0) -> np.ndarray:
    """Periodic 1/f^beta noise, zero mean, unit standard deviation; `stretch_x` > 1 draws it out along
    x (wood grain). # (size, size) float32"""
    fy = np.fft.fftfreq(size).astype(np.float32)[:, None]
    fx = np.fft.rfftfreq(size).astype(np.float32)[None, :]
    fr = np.hypot(fx * np.float32(stretch_x), fy)
    fr[0, 0] = 1.0
    spectrum = np.fft.rfft2(rng.standard_normal((size, size), dtype=np.float32)) / fr ** np.float32(beta)
    spectrum[0, 0] = 0.0
    n = np.fft.irfft2(spectrum, s=(size, size))
    return n / (n.std() or 1.0)


def _shapes(rng: np.random.Generator, size: int, colours: np.ndarray) -> np.ndarray:
    """A procedural picture: a noisy two-colour gradient under random discs, boxes and strokes in the
    given colours and their blends (a background that is no table). # (size, size, 3) float"""
    import cv2

    base = _mix(colours[0], colours[-1], _normalise(_noise(rng, size, 2.5)))
    img = np.ascontiguousarray(base * 255.0).astype(np.float32)
    for _ in range(int(rng.integers(8, 30))):
        a, b = colours[rng.integers(len(colours))], colours[rng.integers(len(colours))]
        col = tuple(float(v) for v in (_mix(a, b, np.array([[rng.random()]]))[0, 0] * 255.0))
        cx, cy = (int(v) for v in rng.integers(0, size, 2))
        r = int(rng.integers(size // 40, size // 5))
        kind = rng.integers(3)
        if kind == 0:
            cv2.circle(img, (cx, cy), r, col, -1, lineType=cv2.LINE_AA)
        elif kind == 1:
            cv2.rectangle(img, (cx - r, cy - r // 2), (cx + r, cy + r // 2), col, -1)
        else:
            ex, ey = (int(v) for v in rng.integers(0, size, 2))
            cv2.line(img, (cx, cy), (ex, ey), col, int(rng.integers(2, max(3, size // 40))), lineType=cv2.LINE_AA)
    return img / 255.0
