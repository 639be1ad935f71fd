"""Seeded scenes for the simulated cell: which objects lie where on the table, and how it looks.

`sample_scene` is deterministic by seed. Objects rest in their canonical pose (object z up) at a random
yaw; their outlines (oriented rectangles, grown by a clearance that leaves room for the fingers) neither
overlap each other nor the fixtures, and lie inside the spec's scene region, which is in the camera's
view and in the arm's reach.

With `sim.objects: sampled` each object is an instance of its family (`drivers.sim.families`), its
seed drawn from `sim.instance_seeds`; with `sim.randomise` the scene also carries non-class clutter
(background) and its looks (`drivers.sim.looks`). Each of these is drawn from a random stream of its
own, so the fixed models' scenes are the same as they were before families existed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cell.core.errors import ConfigError
from cell.core.geometry import convex_hull_2d, rpy_matrix
from cell.robot.config import BoxConfig
from drivers.sim.config import SimWorldSpec
from drivers.sim.families import sample_clutter, sample_object
from drivers.sim.looks import SceneLooks, sample_looks
from drivers.sim.objects import OBJECT_NAMES, ObjectModel, object_model

__all__ = ["SCENE_MODES", "PlacedObject", "Scene", "fixture_outline", "footprint_corners", "sample_scene"]

# "empty": no object of the ten classes (clutter only, when the spec asks for clutter): every pixel is
# background, the scene a detector must report nothing in.
SCENE_MODES = ("single", "multi", "empty")
CLEARANCE_M = 0.02  # free gap kept between objects: room for a 12 mm finger beside the opened jaw
_REST_LIFT_M = 0.0005  # objects start this far above the table and settle onto it
_TRIES_PER_OBJECT = 300
_TRIES_PER_SCENE = 30
_CLUTTER_MARGIN_M = 0.08  # clutter may stand this far beyond the scene region (still on the table)
# Random streams of a scene seed besides placement: instance seeds, clutter, looks.
_STREAM_INSTANCES, _STREAM_CLUTTER, _STREAM_LOOKS = 1, 2, 3


@dataclass(frozen=True, eq=False)
class PlacedObject:
    """An object on the table: its class `name`, pose, and the model it is (None: the fixed model)."""

    name: str
    T_world_object: np.ndarray  # (4, 4)
    model: ObjectModel | None = None

    @property
    def object(self) -> ObjectModel:
        return self.model if self.model is not None else object_model(self.name)


@dataclass(frozen=True, eq=False)
class Scene:
    """Objects on the table; `target` is the one a trial should pick (None for a bare layout)."""

    objects: tuple[PlacedObject, ...]
    target: str | None = None
    mode: str = "single"
    seed: int | None = None
    clutter: tuple[PlacedObject, ...] = ()  # non-class objects (class id 0, background)
    looks: SceneLooks | None = None  # randomised looks (None: the cell as configured)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.objects)

    def model(self, name: str) -> ObjectModel:
        """The model object `name` is in this scene (a family instance or the fixed model)."""
        for p in self.objects:
            if p.name == name:
                return p.object
        raise KeyError(f"{name!r} is not in this scene; it holds {', '.join(self.names)}")

    def pose(self, name: str) -> np.ndarray:
        """T_world_object of `name` as placed (before physics settles it). # (4, 4)"""
        for p in self.objects:
            if p.name == name:
                return p.T_world_object
        raise KeyError(f"{name!r} is not in this scene; it holds {', '.join(self.names)}")

    @staticmethod
    def single(name: str, x_m: float, y_m: float, yaw_rad: float = 0.0, table_top_z_m: float = 0.0) -> Scene:
        """A scene of one object at a chosen place (tests, demonstrations)."""
        object_model(name)  # unknown names fail here, with the choices
        return Scene((PlacedObject(name, _pose(x_m, y_m, yaw_rad, table_top_z_m)),), target=name)


def _pose(x_m: float, y_m: float, yaw_rad: float, table_top_z_m: float) -> np.ndarray:
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    T = np.eye(4)
    T[:2, :2] = ((c, -s), (s, c))
    T[:3, 3] = (x_m, y_m, table_top_z_m + _REST_LIFT_M)
    return T


def footprint_corners(obj: str | ObjectModel, T_world_object: np.ndarray, grow_m: float = 0.0) -> np.ndarray:
    """Corners of the outline on the table of object `obj` (a model, or a fixed model's name), world
    xy, grown by `grow_m`. # (4, 2)"""
    return _corners((object_model(obj) if isinstance(obj, str) else obj).footprint_m, T_world_object, grow_m)


def _corners(footprint_m: tuple[float, float, float, float], T_world_object: np.ndarray, grow_m: float) -> np.ndarray:
    x0, y0, x1, y1 = footprint_m
    local = np.array(
        [[x0 - grow_m, y0 - grow_m], [x1 + grow_m, y0 - grow_m], [x1 + grow_m, y1 + grow_m], [x0 - grow_m, y1 + grow_m]]
    )
    return local @ T_world_object[:2, :2].T + T_world_object[:2, 3]


def _separated(a: np.ndarray, b: np.ndarray) -> bool:
    """True when convex polygons a and b (each (N, 2)) have a separating axis (SAT)."""
    # Disjoint bounding boxes settle most pairs at once (and agree with SAT: the polygons are apart).
    lo_a, hi_a, lo_b, hi_b = a.min(axis=0), a.max(axis=0), b.min(axis=0), b.max(axis=0)
    if np.any(hi_a < lo_b) or np.any(hi_b < lo_a):
        return True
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


def _place(
    models: list[ObjectModel],
    rng: np.random.Generator,
    region: tuple[float, float, float, float],
    table_top_z_m: float,
    obstacles: list[np.ndarray],
) -> list[tuple[np.ndarray, np.ndarray]] | None:
    """Poses for `models` inside `region`, clear of each other and of `obstacles` (outlines, each
    (M, 2)) by CLEARANCE_M: [(T_world_object, outline)], or None when one does not fit."""
    x_min, y_min, x_max, y_max = region
    out: list[tuple[np.ndarray, np.ndarray]] = []
    for m in models:
        footprint = m.footprint_m
        for _ in range(_TRIES_PER_OBJECT):
            yaw = float(rng.uniform(-math.pi, math.pi))
            T = _pose(float(rng.uniform(x_min, x_max)), float(rng.uniform(y_min, y_max)), yaw, table_top_z_m)
            outline = _corners(footprint, T, 0.0)
            if not (np.all(outline >= (x_min, y_min)) and np.all(outline <= (x_max, y_max))):
                continue
            grown = _corners(footprint, T, CLEARANCE_M)
            if all(_separated(grown, o) for o in [o for _, o in out] + obstacles):
                out.append((T, outline))
                break
        else:
            return None
    return out


def _place_scene(
    models: list[ObjectModel], rng: np.random.Generator, spec: SimWorldSpec, obstacles: list[np.ndarray]
) -> list[tuple[np.ndarray, np.ndarray]] | None:
    """`_place` tried afresh up to _TRIES_PER_SCENE times in `spec`'s scene region; None when none fits."""
    for _ in range(_TRIES_PER_SCENE):
        poses = _place(models, rng, spec.scene_region_m, spec.table_top_z_m, obstacles)
        if poses is not None:
            return poses
    return None


def _check_mode(mode: str, target: str | None, n_distractors: tuple[int, int]) -> None:
    if mode not in SCENE_MODES:
        raise ConfigError(f"scene mode {mode!r}; one of {', '.join(repr(m) for m in SCENE_MODES)}")
    if target is not None and target not in OBJECT_NAMES:
        raise ConfigError(f"unknown target {target!r}; one of {', '.join(OBJECT_NAMES)}")
    if mode == "empty" and target is not None:
        raise ConfigError(f"an 'empty' scene holds no target, got target {target!r}")
    lo, hi = n_distractors
    if not 0 <= lo <= hi <= len(OBJECT_NAMES) - 1:
        raise ConfigError(f"n_distractors = {n_distractors} must satisfy 0 <= min <= max <= {len(OBJECT_NAMES) - 1}")


def sample_scene(
    spec: SimWorldSpec,
    mode: str = "single",
    target: str | None = None,
    n_distractors: tuple[int, int] = (2, 5),
    seed: int = 0,
) -> Scene:
    """A random scene: the target alone (`single`), with distractors of other classes (`multi`,
    between n_distractors[0] and n_distractors[1] of them, inclusive; drawn ones that do not fit beside
    the others are left out, down to n_distractors[0]), or none of the classes (`empty`). Objects are
    fixed models or family instances as `spec.objects` says; clutter and looks follow `spec.randomise`.
    Deterministic by `seed`."""
    _check_mode(mode, target, n_distractors)
    lo, hi = n_distractors
    rng = np.random.default_rng(seed)
    names: list[str] = []
    if mode != "empty":
        if target is None:
            target = str(rng.choice(OBJECT_NAMES))
        names = [target]
    if mode == "multi":
        others = [n for n in OBJECT_NAMES if n != target]
        k = int(rng.integers(lo, hi + 1))
        names += [str(n) for n in rng.choice(others, size=k, replace=False)]
    r = spec.randomise
    models: list[ObjectModel] = [object_model(n) for n in names]
    if spec.objects == "sampled":
        inst = np.random.default_rng([seed, _STREAM_INSTANCES])
        s0, s1 = spec.instance_seeds
        models = [
            sample_object(n, int(inst.integers(s0, s1)), r.hue_range_deg, r.object_textures, spec.family_shapes)
            for n in names
        ]
    fixtures = [fixture_outline(fx) for fx in spec.fixtures]
    poses = _place_scene(models, rng, spec, fixtures)
    # Large instances drawn together can crowd the region: the scene keeps fewer of its drawn distractors
    # (the last drawn goes first), never fewer than n_distractors[0].
    while poses is None and mode == "multi" and len(names) - 1 > lo:
        names, models = names[:-1], models[:-1]
        poses = _place_scene(models, rng, spec, fixtures)
    if poses is None:
        fewer = f"lower n_distractors[0] ({lo})" if mode == "multi" else "use smaller objects"
        raise ConfigError(
            f"could not place {names} without overlap in sim.scene_region_m = {spec.scene_region_m}; "
            f"enlarge the region or {fewer}"
        )
    sampled = spec.objects == "sampled"
    placed = tuple(
        PlacedObject(n, T, m if sampled else None) for n, m, (T, _) in zip(names, models, poses, strict=True)
    )
    clutter = _clutter(spec, seed, [o for _, o in poses] + fixtures)
    looks = None
    if r.table or r.lights or r.camera_pose or r.intrinsics:
        looks = sample_looks(r, np.random.default_rng([seed, _STREAM_LOOKS]), spec.camera_look_at_m)
    return Scene(placed, target=target, mode=mode, seed=seed, clutter=clutter, looks=looks)


def _clutter(spec: SimWorldSpec, seed: int, obstacles: list[np.ndarray]) -> tuple[PlacedObject, ...]:
    """Non-class boxes and cylinders around the objects, as many of the drawn number as fit (each
    placed in turn, clear of the objects, the fixtures and the clutter before it)."""
    lo, hi = spec.randomise.clutter
    if hi == 0:
        return ()
    rng = np.random.default_rng([seed, _STREAM_CLUTTER])
    n = int(rng.integers(lo, hi + 1))
    x0, y0, x1, y1 = spec.scene_region_m
    tx, ty = spec.table_center_xy_m
    sx, sy = spec.table_size_m
    g = _CLUTTER_MARGIN_M
    region = (max(x0 - g, tx - sx / 2), max(y0 - g, ty - sy / 2), min(x1 + g, tx + sx / 2), min(y1 + g, ty + sy / 2))
    r = spec.randomise
    out: list[PlacedObject] = []
    outlines = list(obstacles)
    for k in range(n):
        m = sample_clutter(k, int(rng.integers(2**31)), r.hue_range_deg, r.object_textures)
        pose = _place([m], rng, region, spec.table_top_z_m, outlines)
        if pose is None:
            continue  # crowded: fewer clutter objects, not a failed scene
        ((T, outline),) = pose
        out.append(PlacedObject(m.name, T, m))
        outlines.append(outline)
    return tuple(out)
