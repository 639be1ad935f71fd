"""How one scene looks, beyond its objects: the table's texture, the lights, the tripod camera's pose
and intrinsics jitter -- the randomisation sim-to-real practice draws per image.

`sample_looks(randomise, rng)` draws a `SceneLooks` from a scene's seed under the `sim.randomise`
settings; `SimWorld.reset` applies it (None = the cell as configured). Sensor effects (noise, blur,
JPEG, depth holes) belong to the simulated camera, not here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cell.core.geometry import look_at
from drivers.sim.config import SimRandomisation
from drivers.sim.textures import Texture, colour_temperature_rgb, hue_in_range, sample_colour

__all__ = ["LIGHT_SLOTS", "LightLook", "SceneLooks", "jittered_camera_pose", "sample_looks"]

# The world's lights, in the order of its model: a directional key light, a spot fill light, then two
# more (directional, spot) that only randomised scenes switch on.
LIGHT_SLOTS = ("key", "fill", "extra1", "extra2")
_WOOD_HUES_DEG = (18.0, 42.0)


@dataclass(frozen=True)
class LightLook:
    """One light of a randomised scene (`dir` points from the light into the scene)."""

    active: bool
    pos_m: tuple[float, float, float]
    dir: tuple[float, float, float]
    diffuse: tuple[float, float, float]
    specular: tuple[float, float, float]
    castshadow: bool


@dataclass(frozen=True)
class SceneLooks:
    """A scene's randomised looks; a None field keeps the cell's own.

    `table`: the table top's texture, one tile spanning `table_tile_m`. `lights`: one per
    `LIGHT_SLOTS`, with the headlight's `ambient` light. `camera_jitter`: (height m, depression deg,
    yaw deg, roll deg) added to the tripod's pose. `intrinsics_jitter`: (fx scale, fy scale, principal
    point x and y shift as shares of the image width and height).
    """

    table: Texture | None = None
    table_tile_m: float = 0.4
    table_specular: float = 0.1
    table_shininess: float = 0.1
    lights: tuple[LightLook, ...] | None = None
    ambient: tuple[float, float, float] | None = None
    camera_jitter: tuple[float, float, float, float] | None = None
    intrinsics_jitter: tuple[float, float, float, float] | None = None


def _table(r: SimRandomisation, rng: np.random.Generator) -> tuple[Texture, float]:
    kind = str(rng.choice(r.table_textures))
    hues = r.hue_range_deg
    seed = int(rng.integers(2**31))
    if kind == "wood":
        # Wood hues where the interval allows them, else the interval's own.
        lo, hi = _WOOD_HUES_DEG
        wood = hue_in_range(lo, hues) and hue_in_range(hi - 1e-6, hues)
        c0 = sample_colour(rng, _WOOD_HUES_DEG if wood else hues, grey_share=0.0, value=(0.35, 0.9))
        c1 = tuple(c * float(rng.uniform(0.45, 0.75)) for c in c0)
        return Texture("wood", (c0, c1), seed, float(rng.integers(6, 20))), float(rng.uniform(0.3, 0.8))
    if kind == "image":
        colours = tuple(sample_colour(rng, hues) for _ in range(int(rng.integers(3, 6))))
        return Texture("image", colours, seed), float(rng.uniform(0.6, 1.0))
    c0 = sample_colour(rng, hues, grey_share=0.25)
    c1 = sample_colour(rng, hues) if rng.random() < 0.7 else tuple(c * float(rng.uniform(0.6, 0.9)) for c in c0)
    if kind == "plain":
        return Texture("plain", (c0,), seed), 0.5
    if kind == "checks":
        return Texture("checks", (c0, c1), seed, float(rng.integers(2, 10))), float(rng.uniform(0.1, 0.5))
    if kind == "cloth":
        return Texture("cloth", (c0, c1), seed, float(rng.integers(2, 12))), float(rng.uniform(0.2, 0.5))
    return Texture("noise", (c0, c1), seed), float(rng.uniform(0.2, 0.6))


def _direction(rng: np.random.Generator, elevation_deg: tuple[float, float]) -> np.ndarray:
    el = math.radians(rng.uniform(*elevation_deg))
    az = rng.uniform(-math.pi, math.pi)
    return -np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])


def _lights(
    rng: np.random.Generator, target_m: np.ndarray, kelvin_range: tuple[float, float]
) -> tuple[tuple[LightLook, ...], tuple[float, ...]]:
    n = int(rng.choice([1, 2, 3, 4], p=[0.25, 0.35, 0.25, 0.15]))
    lo, hi = kelvin_range
    kelvin = float(rng.uniform(lo, hi))
    out = []
    for k in range(len(LIGHT_SLOTS)):
        # Each light strays a little from the scene's temperature, never out of the range.
        tint = np.array(colour_temperature_rgb(float(np.clip(kelvin + rng.normal(0.0, 300.0), lo, hi))))
        d = _direction(rng, (35.0, 90.0) if k == 0 else (20.0, 80.0))
        strength = rng.uniform(0.35, 0.9) if k == 0 else rng.uniform(0.05, 0.4)
        pos = target_m - d * float(rng.uniform(0.8, 1.8))
        out.append(
            LightLook(
                active=k < n,
                pos_m=tuple(float(v) for v in pos),
                dir=tuple(float(v) for v in d),
                diffuse=tuple(float(v) for v in strength * tint),
                specular=tuple(float(v) for v in rng.uniform(0.0, 0.3) * tint),
                castshadow=bool(k == 0 and rng.random() < 0.6),
            )
        )
    ambient = float(rng.uniform(0.1, 0.45)) * np.array(colour_temperature_rgb(kelvin))
    return tuple(out), tuple(float(v) for v in ambient)


def sample_looks(r: SimRandomisation, rng: np.random.Generator, target_m: tuple[float, float, float]) -> SceneLooks:
    """A scene's looks under the randomisation settings `r` (what is off keeps the cell's own);
    `target_m` is where the lights aim (the camera's look-at point)."""
    table = tile = None
    if r.table:
        table, tile = _table(r, rng)
    lights = ambient = None
    if r.lights:
        lights, ambient = _lights(rng, np.asarray(target_m, float), r.light_kelvin)
    jitter = None
    if r.camera_pose:
        jitter = (
            float(rng.uniform(-r.camera_height_m, r.camera_height_m)),
            float(rng.uniform(-r.camera_depression_deg, r.camera_depression_deg)),
            float(rng.uniform(-r.camera_yaw_deg, r.camera_yaw_deg)),
            float(rng.uniform(-r.camera_roll_deg, r.camera_roll_deg)),
        )
    intrinsics = None
    if r.intrinsics:
        fx = 1.0 + float(rng.uniform(-r.focal_fraction, r.focal_fraction))
        # Pixels are square to within half a percent on real sensors.
        fy = fx * (1.0 + float(rng.uniform(-0.005, 0.005)))
        p = r.principal_fraction
        intrinsics = (fx, fy, float(rng.uniform(-p, p)), float(rng.uniform(-p, p)))
    return SceneLooks(
        table=table,
        table_tile_m=tile or 0.4,
        table_specular=float(rng.uniform(0.0, 0.5)) if r.table else 0.1,
        table_shininess=float(rng.uniform(0.0, 0.6)) if r.table else 0.1,
        lights=lights,
        ambient=ambient,
        camera_jitter=jitter,
        intrinsics_jitter=intrinsics,
    )


def jittered_camera_pose(T_world_camera: np.ndarray, jitter: tuple[float, float, float, float]) -> np.ndarray:
    """The tripod pose `T_world_camera` (OpenCV convention) raised by jitter[0] m, tilted down by
    jitter[1] deg more, turned by jitter[2] deg about the vertical and rolled by jitter[3] deg about its
    optical axis. # (4, 4)"""
    dz, d_dep, d_yaw, roll = jitter
    eye = T_world_camera[:3, 3] + (0.0, 0.0, dz)
    f = T_world_camera[:3, 2]
    depression = math.asin(-f[2]) + math.radians(d_dep)
    azimuth = math.atan2(f[1], f[0]) + math.radians(d_yaw)
    forward = np.array(
        [math.cos(depression) * math.cos(azimuth), math.cos(depression) * math.sin(azimuth), -math.sin(depression)]
    )
    T = look_at(eye, eye + forward, up=(0.0, 0.0, 1.0))
    c, s = math.cos(math.radians(roll)), math.sin(math.radians(roll))
    R_roll = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    T[:3, :3] = T[:3, :3] @ R_roll
    return T
