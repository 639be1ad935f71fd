"""Seeded scenes for the simulated cell: which objects lie where on the table.

`sample_scene` is deterministic by seed. Objects rest in their canonical pose (object z up) at a random
yaw; their outlines (oriented rectangles, grown by a clearance that leaves room for the fingers) neither
overlap each other nor the fixtures, and lie inside the spec's scene region, which is in the camera's
view and in the arm's reach.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cell.core.errors import ConfigError
from cell.core.geometry import convex_hull_2d, rpy_matrix
from cell.robot.config import BoxConfig
from drivers.sim.config import SimWorldSpec
from drivers.sim.objects import OBJECT_NAMES, object_model

__all__ = ["PlacedObject", "Scene", "fixture_outline", "footprint_corners", "sample_scene"]

CLEARANCE_M = 0.02  # free gap kept between objects: room for a 12 mm finger beside the opened jaw
_REST_LIFT_M = 0.0005  # objects start this far above the table and settle onto it
_TRIES_PER_OBJECT = 300
_TRIES_PER_SCENE = 30


@dataclass(frozen=True, eq=False)
class PlacedObject:
    name: str
    T_world_object: np.ndarray  # (4, 4)


@dataclass(frozen=True, eq=False)
class Scene:
    """Objects on the table; `target` is the one a trial should pick (None for a bare layout)."""

    objects: tuple[PlacedObject, ...]
    target: str | None = None
    mode: str = "single"
    seed: int | None = None

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.objects)

    def pose(self, name: str) -> np.ndarray:
        """T_world_object of `name` as placed (before physics settles it). # (4, 4)"""
        for p in self.objects:
            if p.name == name:
                return p.T_world_object
        raise KeyError(f"{name!r} is not in this scene; it holds {', '.join(self.names)}")

    @staticmethod
    def single(name: str, x_m: float, y_m: float, yaw_rad: float = 0.0, table_top_z_m: float = 0.0) -> Scene:
        """A scene of one object at a chosen place (tests, demonstrations)."""
        return Scene((PlacedObject(name, _pose(name, x_m, y_m, yaw_rad, table_top_z_m)),), target=name)


def _pose(name: str, x_m: float, y_m: float, yaw_rad: float, table_top_z_m: float) -> np.ndarray:
    object_model(name)  # unknown names fail here, with the choices
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    T = np.eye(4)
    T[:2, :2] = ((c, -s), (s, c))
    T[:3, 3] = (x_m, y_m, table_top_z_m + _REST_LIFT_M)
    return T


def footprint_corners(name: str, T_world_object: np.ndarray, grow_m: float = 0.0) -> np.ndarray:
    """Corners of the object's outline on the table, world xy, grown by `grow_m`. # (4, 2)"""
    x0, y0, x1, y1 = object_model(name).footprint_m
    local = np.array(
        [[x0 - grow_m, y0 - grow_m], [x1 + grow_m, y0 - grow_m], [x1 + grow_m, y1 + grow_m], [x0 - grow_m, y1 + grow_m]]
    )
    return local @ T_world_object[:2, :2].T + T_world_object[:2, 3]


def _separated(a: np.ndarray, b: np.ndarray) -> bool:
    """True when convex polygons a and b (each (N, 2)) have a separating axis (SAT)."""
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=0) - poly
        normals = np.stack([-edges[:, 1], edges[:, 0]], axis=1)
        for n in normals:
            pa, pb = a @ n, b @ n
            if pa.max() < pb.min() or pb.max() < pa.min():
                return True
    return False


def fixture_outline(fx: BoxConfig) -> np.ndarray:
    """The fixture's outline on the table: convex hull of its corners seen from above. # (M, 2)"""
    half = np.asarray(fx.size_m) / 2
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half
    world = corners @ rpy_matrix(np.radians(fx.rpy_deg)).T + np.asarray(fx.position_m)
    return convex_hull_2d(world[:, :2])


def sample_scene(
    spec: SimWorldSpec,
    mode: str = "single",
    target: str | None = None,
    n_distractors: tuple[int, int] = (2, 5),
    seed: int = 0,
) -> Scene:
    """A random scene: the target alone (`single`) or with distractors of other classes (`multi`,
    between n_distractors[0] and n_distractors[1] of them, inclusive). Deterministic by `seed`."""
    if mode not in ("single", "multi"):
        raise ConfigError(f"scene mode {mode!r}; one of 'single', 'multi'")
    if target is not None and target not in OBJECT_NAMES:
        raise ConfigError(f"unknown target {target!r}; one of {', '.join(OBJECT_NAMES)}")
    lo, hi = n_distractors
    if not 0 <= lo <= hi <= len(OBJECT_NAMES) - 1:
        raise ConfigError(
            f"n_distractors = {n_distractors} must satisfy 0 <= min <= max <= {len(OBJECT_NAMES) - 1}"
        )
    rng = np.random.default_rng(seed)
    if target is None:
        target = str(rng.choice(OBJECT_NAMES))
    names = [target]
    if mode == "multi":
        others = [n for n in OBJECT_NAMES if n != target]
        k = int(rng.integers(lo, hi + 1))
        names += [str(n) for n in rng.choice(others, size=k, replace=False)]
    x_min, y_min, x_max, y_max = spec.scene_region_m
    region = np.array([[x_min, y_min], [x_max, y_min], [x_max, y_max], [x_min, y_max]])
    fixtures = [fixture_outline(fx) for fx in spec.fixtures]
    for _ in range(_TRIES_PER_SCENE):
        placed: list[PlacedObject] = []
        outlines: list[np.ndarray] = []
        for name in names:
            for _ in range(_TRIES_PER_OBJECT):
                yaw = float(rng.uniform(-math.pi, math.pi))
                T = _pose(name, float(rng.uniform(x_min, x_max)), float(rng.uniform(y_min, y_max)), yaw,
                          spec.table_top_z_m)
                outline = footprint_corners(name, T)
                inside = np.all(outline >= region[0]) and np.all(outline <= region[2])
                grown = footprint_corners(name, T, CLEARANCE_M)
                if inside and all(_separated(grown, o) for o in outlines + fixtures):
                    placed.append(PlacedObject(name, T))
                    outlines.append(outline)
                    break
            else:
                break
        if len(placed) == len(names):
            return Scene(tuple(placed), target=target, mode=mode, seed=seed)
    raise ConfigError(
        f"could not place {names} without overlap in sim.scene_region_m = {spec.scene_region_m}; "
        "enlarge the region or ask for fewer distractors"
    )
