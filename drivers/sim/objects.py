"""The ten objects of the paper's physical trials (Table V), built from MuJoCo primitives.

Each object is described in its own frame: origin on the table-contact plane (z = 0 is where it rests),
x along its longest dimension. Sizes, masses and friction are those of ordinary household items. Every
object lists grasp frames in its own coordinates (TCP convention: z = approach direction, y = closing
direction) with the jaw opening each needs: the source of synthetic grasp labels and the ground truth
for scoring. A parallel-plate grasp is symmetric under a half turn about its approach axis; only one
of the two frames is listed (`flipped` gives the other).

Labels cover each object's good grasps densely, as a careful annotator covers a Cornell object: a
family of grasps along a handle or a body is listed every `LABEL_SPACING_M` (under half a plate
width, so any grasp on the family lies within a few pixels of a label), a family of angles about an
axis every `LABEL_ANGLE_STEP_DEG`. Sparse labels made the rectangle metric fail grasps as good as the
labelled ones because they fell between two of them.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass, field

import numpy as np

from cell.core.errors import ConfigError
from drivers.sim.textures import Texture

__all__ = [
    "ALONG_X",
    "ALONG_Y",
    "LABEL_ANGLE_STEP_DEG",
    "LABEL_SPACING_M",
    "LOW_TCP_Z_M",
    "MAX_GRASP_WIDTH_M",
    "MAX_OBJECT_TEXTURES",
    "OBJECTS",
    "OBJECT_CLASSES",
    "OBJECT_NAMES",
    "GraspLabel",
    "ObjectModel",
    "Part",
    "angle_count",
    "closing_angles",
    "flipped",
    "object_model",
    "positions_along",
    "quat_about",
    "ring_parts",
    "rod_part",
    "top_down_grasp",
    "world_grasps",
    "z_onto",
]

# Grasp heights assume the default gripper: the TCP sits this far back from the fingertips, and the
# fingertips stay this far above the table so that a top-down grasp never pushes into it.
_TCP_INSET_M = 0.012
_TIP_CLEARANCE_M = 0.004
LOW_TCP_Z_M = _TCP_INSET_M + _TIP_CLEARANCE_M

_IDENTITY_QUAT = (1.0, 0.0, 0.0, 0.0)

# Grasps wider than this are not labelled: the default gripper's 0.085 m stroke less 5 mm a side.
MAX_GRASP_WIDTH_M = 0.075
MAX_OBJECT_TEXTURES = 2
LABEL_SPACING_M = 0.01  # between neighbouring labels of a family of grasps along a line
LABEL_ANGLE_STEP_DEG = 15.0  # between neighbouring labels of a family of grasps about an axis


def quat_about(axis: tuple[float, float, float], angle_rad: float) -> tuple[float, float, float, float]:
    a = np.asarray(axis, float)
    a /= np.linalg.norm(a)
    s = math.sin(angle_rad / 2)
    return (math.cos(angle_rad / 2), float(a[0] * s), float(a[1] * s), float(a[2] * s))


ALONG_X = quat_about((0, 1, 0), math.pi / 2)  # a cylinder's / capsule's axis (local z) laid along x
ALONG_Y = quat_about((1, 0, 0), -math.pi / 2)  # ... laid along y


def z_onto(direction: np.ndarray) -> tuple[float, float, float, float]:
    """The quaternion turning the local z axis onto `direction`."""
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    axis = np.cross((0.0, 0.0, 1.0), d)
    s = float(np.linalg.norm(axis))
    if s < 1e-12:
        return _IDENTITY_QUAT if d[2] > 0 else (0.0, 1.0, 0.0, 0.0)
    return quat_about(tuple(axis / s), math.atan2(s, float(d[2])))


@dataclass(frozen=True)
class Part:
    """One primitive of an object, in the object frame.

    `size_m` follows MuJoCo: box half-extents (3), cylinder and capsule (radius, half-length of the
    axis, which is the part's local z), ellipsoid semi-axes (3), sphere (radius,).

    `contact`: "all" (a solid part), "none" (looks only), "not_table" (touches everything but the
    table) or "table_only" (an unseen, massless support touching only the table). The last two let a
    ring of many boxes rest on one cheap support instead of on dozens of contact points.
    """

    shape: str
    size_m: tuple[float, ...]
    pos_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quat: tuple[float, float, float, float] = _IDENTITY_QUAT  # (w, x, y, z)
    rgba: tuple[float, float, float, float] = (0.5, 0.5, 0.5, 1.0)
    contact: str = "all"
    # A texture tinted by rgba: "grain" (the world's shared matte grain) or "@0", "@1" (the object's own
    # `ObjectModel.textures`, in that order).
    texture: str | None = None
    # Material: specular and shininess in [0, 1] (None: the default material, or 0.2 with a texture);
    # texrepeat: the texture's repeats per metre (None: twice across each face).
    specular: float | None = None
    shininess: float | None = None
    texrepeat: float | None = None

    @property
    def has_material(self) -> bool:
        return self.texture is not None or self.specular is not None or self.shininess is not None

    @property
    def has_mass(self) -> bool:
        return self.contact in ("all", "not_table")

    @property
    def volume_m3(self) -> float:
        s = self.size_m
        if self.shape == "box":
            return 8.0 * s[0] * s[1] * s[2]
        if self.shape == "cylinder":
            return math.pi * s[0] ** 2 * 2 * s[1]
        if self.shape == "capsule":
            return math.pi * s[0] ** 2 * 2 * s[1] + 4.0 / 3.0 * math.pi * s[0] ** 3
        if self.shape == "ellipsoid":
            return 4.0 / 3.0 * math.pi * s[0] * s[1] * s[2]
        if self.shape == "sphere":
            return 4.0 / 3.0 * math.pi * s[0] ** 3
        raise ValueError(f"unknown part shape {self.shape!r}")

    def aabb_m(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounds of the part in the object frame: (lower (3,), upper (3,))."""
        s = self.size_m
        if self.shape in ("box", "ellipsoid"):
            half_local = np.asarray(s, float)
        elif self.shape == "cylinder":
            half_local = np.array([s[0], s[0], s[1]])
        elif self.shape == "capsule":
            half_local = np.array([s[0], s[0], s[1] + s[0]])
        else:
            half_local = np.array([s[0], s[0], s[0]])
        R = _quat_matrix(self.quat)
        half = np.abs(R) @ half_local
        p = np.asarray(self.pos_m, float)
        return p - half, p + half


def _quat_matrix(q: tuple[float, float, float, float]) -> np.ndarray:
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


@dataclass(frozen=True, eq=False)
class GraspLabel:
    """A good grasp of an object: TCP pose in the object frame and the jaw opening it needs."""

    T_object_grasp: np.ndarray  # (4, 4) z = approach, y = closing direction
    width_m: float  # distance between the two contact faces of the object along the closing direction


@dataclass(frozen=True, eq=False)
class ObjectModel:
    """An object's primitives, physical properties and grasp labels."""

    name: str
    class_id: int
    mass_kg: float
    friction: float  # sliding friction coefficient of its surface
    parts: tuple[Part, ...]
    grasps: tuple[GraspLabel, ...] = field(default=())
    # 4: sliding and torsional friction; 6 adds rolling friction, for round things lying on their side.
    condim: int = 4
    # The object's own textures (`Part.texture` "@0" is the first); at most `MAX_OBJECT_TEXTURES`.
    textures: tuple[Texture, ...] = ()
    # A family instance's seed (None: the fixed Table V model) and its shape variant in words.
    seed: int | None = None
    variant: str = ""
    # What makes two models the same body in a world (equal keys: equal geometry and looks).
    key: str = ""
    # A family instance's drawn parameters, as (name, value) pairs (the family's `RANGES` keys, variant).
    params: tuple[tuple[str, float | str], ...] = ()
    # The shape set a family instance was drawn from when it is not the base set's instance of its seed ("all"
    # for a lipstick or corkscrew drawn another way, `families.MORE_VARIANTS`); "" for the base set's instance.
    shape_set: str = ""

    @property
    def identity(self) -> str:
        """The object's identity for object-wise splits: its name, name#seed for a family instance, or
        name#seed/<set> for one a shape set draws otherwise than the base set does from that seed."""
        if self.seed is None:
            return self.name
        return f"{self.name}#{self.seed}" + (f"/{self.shape_set}" if self.shape_set else "")

    def bounds_m(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounds of the whole object in its own frame: (lower (3,), upper (3,))."""
        lo, hi = self._bounds
        return lo.copy(), hi.copy()

    @functools.cached_property
    def _bounds(self) -> tuple[np.ndarray, np.ndarray]:
        # Scene sampling asks for the footprint at every placement try: computed once per model.
        boxes = [p.aabb_m() for p in self.parts]
        return np.min([b[0] for b in boxes], axis=0), np.max([b[1] for b in boxes], axis=0)

    @property
    def footprint_m(self) -> tuple[float, float, float, float]:
        """(x_min, y_min, x_max, y_max) of the object's outline on the table, object frame."""
        lo, hi = self.bounds_m()
        return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])

    @property
    def height_m(self) -> float:
        return float(self.bounds_m()[1][2])


def top_down_grasp(x_m: float, y_m: float, tcp_z_m: float, closing_angle_rad: float, width_m: float) -> GraspLabel:
    """A vertical grasp from above: approach = -z of the object, closing direction at
    `closing_angle_rad` from the object's x axis in its xy plane."""
    c, s = math.cos(closing_angle_rad), math.sin(closing_angle_rad)
    T = np.eye(4)
    T[:3, 0] = (-s, c, 0.0)
    T[:3, 1] = (c, s, 0.0)
    T[:3, 2] = (0.0, 0.0, -1.0)
    T[:3, 3] = (x_m, y_m, tcp_z_m)
    return GraspLabel(T, width_m)


def flipped(T_object_grasp: np.ndarray) -> np.ndarray:
    """The same parallel-plate grasp turned half a turn about its approach axis. # (4, 4)"""
    F = np.diag([-1.0, -1.0, 1.0, 1.0])
    return T_object_grasp @ F


def world_grasps(model: ObjectModel, T_world_object: np.ndarray) -> list[tuple[np.ndarray, float]]:
    """Grasp labels of `model` posed at `T_world_object`: [(T_world_grasp (4, 4), width_m)]."""
    return [(T_world_object @ g.T_object_grasp, g.width_m) for g in model.grasps]


def ring_parts(
    r_out_m: float,
    r_in_m: float,
    z0_m: float,
    z1_m: float,
    n: int,
    rgba: tuple[float, ...],
    contact: str = "all",
    texture: str | None = None,
    **material: float | None,
) -> tuple[Part, ...]:
    """A hollow cylinder (cup wall, tape roll) as `n` boxes whose outer faces form a regular n-gon.

    Boxes rather than one mesh: a ring is not convex, and box-box contacts give the finger pads
    several contact points where a convex-hull mesh would give one.
    """
    half_t = (r_out_m - r_in_m) / 2
    half_len = r_out_m * math.tan(math.pi / n)
    r_mid = r_out_m - half_t
    half_h = (z1_m - z0_m) / 2
    parts = []
    for k in range(n):
        th = 2 * math.pi * k / n
        parts.append(
            Part(
                "box",
                (half_t, half_len, half_h),
                (r_mid * math.cos(th), r_mid * math.sin(th), z0_m + half_h),
                quat_about((0, 0, 1), th),
                rgba,
                contact,
                texture,
                **material,
            )
        )
    return tuple(parts)


def closing_angles(n: int, skip_deg: tuple[float, ...] = (), skip_within_deg: float = 0.0) -> list[float]:
    """n closing angles evenly over [-90, 90) deg, minus those within `skip_within_deg` of `skip_deg`."""
    out = []
    for k in range(n):
        a = -90.0 + 180.0 * k / n
        if any(abs((a - s + 90.0) % 180.0 - 90.0) < skip_within_deg for s in skip_deg):
            continue
        out.append(math.radians(a))
    return out


def positions_along(x0_m: float, x1_m: float) -> list[float]:
    """Positions from x0 to x1 (both included) at most `LABEL_SPACING_M` apart, evenly spaced."""
    n = max(1, math.ceil(round((x1_m - x0_m) / LABEL_SPACING_M, 9)))
    return [x0_m + (x1_m - x0_m) * k / n for k in range(n + 1)]


def angle_count(span_deg: float = 180.0) -> int:
    return round(span_deg / LABEL_ANGLE_STEP_DEG)


def rod_part(p0_m, p1_m, radius_m: float, rgba: tuple[float, ...], **look) -> Part:
    """A capsule from `p0_m` to `p1_m` (segment end points, object frame); `look`: Part's texture and
    material fields."""
    a, b = np.asarray(p0_m, float), np.asarray(p1_m, float)
    return Part(
        "capsule", (radius_m, float(np.linalg.norm(b - a)) / 2), tuple((a + b) / 2), z_onto(b - a), rgba, **look
    )


def _stapler(cid: int) -> ObjectModel:
    black, red = (0.08, 0.08, 0.09, 1.0), (0.8, 0.1, 0.12, 1.0)
    parts = (
        Part("box", (0.075, 0.018, 0.006), (0.0, 0.0, 0.006), rgba=black),  # base plate
        Part("box", (0.067, 0.015, 0.011), (-0.004, 0.0, 0.027), rgba=red),  # top arm
        Part("box", (0.015, 0.017, 0.012), (-0.06, 0.0, 0.024), rgba=black),  # hinge block
        Part("box", (0.008, 0.016, 0.004), (0.06, 0.0, 0.016), rgba=black),  # anvil nose
    )
    grasps = tuple(top_down_grasp(x, 0.0, LOW_TCP_Z_M, math.pi / 2, 0.036) for x in positions_along(-0.03, 0.045))
    return ObjectModel("stapler", cid, 0.25, 0.7, parts, grasps)


def _cup(cid: int) -> ObjectModel:
    blue, r_out, r_in, h, bottom = (0.15, 0.4, 0.85, 1.0), 0.036, 0.031, 0.09, 0.008
    handle_r, handle_x = 0.005, 0.056
    parts = (
        Part("cylinder", (r_out, bottom / 2), (0.0, 0.0, bottom / 2), rgba=blue),
        *ring_parts(r_out, r_in, bottom, h, 16, blue),
        # Handle on +x: two horizontal bars and an upright.
        rod_part((r_out - 0.002, 0.0, 0.072), (handle_x, 0.0, 0.072), handle_r, blue),
        rod_part((r_out - 0.002, 0.0, 0.028), (handle_x, 0.0, 0.028), handle_r, blue),
        rod_part((handle_x, 0.0, 0.028), (handle_x, 0.0, 0.072), handle_r, blue),
    )
    diameter = [
        top_down_grasp(0.0, 0.0, h - 0.03, a, 2 * r_out)
        for a in closing_angles(angle_count(), skip_deg=(0.0,), skip_within_deg=35)
    ]
    # Rim grasps (one finger inside) all round but the handle's side.
    rim = [
        top_down_grasp(
            (r_out + r_in) / 2 * math.cos(th), (r_out + r_in) / 2 * math.sin(th), h - 0.008, th, r_out - r_in
        )
        for th in (math.radians(d) for d in range(60, 301, 30))
    ]
    return ObjectModel("cup", cid, 0.2, 0.6, parts, (*diameter, *rim))


def _mouse(cid: int) -> ObjectModel:
    grey, dark = (0.32, 0.33, 0.36, 1.0), (0.1, 0.1, 0.1, 1.0)
    parts = (
        # A flat sole hidden inside the shell: the mouse rests flat instead of rocking on a point.
        Part("box", (0.033, 0.018, 0.006), (0.0, 0.0, 0.006), rgba=grey),
        Part("ellipsoid", (0.052, 0.029, 0.02), (0.0, 0.0, 0.02), rgba=grey, texture="grain"),
        Part("cylinder", (0.005, 0.003), (0.03, 0.0, 0.0335), ALONG_Y, dark, contact="none"),  # wheel
    )
    # Across the shell, the opening following the ellipse's width at x.
    grasps = tuple(
        top_down_grasp(x, 0.0, LOW_TCP_Z_M, math.pi / 2, 2 * 0.029 * math.sqrt(1 - (x / 0.052) ** 2))
        for x in positions_along(-0.02, 0.02)
    )
    return ObjectModel("mouse", cid, 0.09, 0.5, parts, grasps)


def _ring_pull_can(cid: int) -> ObjectModel:
    green, silver, r, h = (0.1, 0.6, 0.25, 1.0), (0.78, 0.78, 0.8, 1.0), 0.033, 0.115
    parts = (
        Part("cylinder", (r, h / 2 - 0.003), (0.0, 0.0, h / 2 - 0.003), rgba=green),
        Part("cylinder", (r - 0.003, 0.003), (0.0, 0.0, h - 0.003), rgba=silver),  # lid
        Part("box", (0.012, 0.006, 0.0008), (0.008, 0.0, h + 0.0008), rgba=silver, contact="none"),  # ring pull
    )
    grasps = tuple(top_down_grasp(0.0, 0.0, h - 0.03, a, 2 * r) for a in closing_angles(angle_count()))
    return ObjectModel("ring-pull-can", cid, 0.35, 0.5, parts, grasps)


def _toothbrush(cid: int) -> ObjectModel:
    cyan, white = (0.1, 0.75, 0.8, 1.0), (0.95, 0.95, 0.95, 1.0)
    parts = (
        Part("box", (0.06, 0.007, 0.008), (-0.03, 0.0, 0.008), rgba=cyan),  # handle
        Part("box", (0.02, 0.004, 0.004), (0.05, 0.0, 0.004), rgba=cyan),  # neck
        Part("box", (0.016, 0.006, 0.004), (0.084, 0.0, 0.004), rgba=cyan),  # head
        Part("box", (0.013, 0.0055, 0.006), (0.084, 0.0, 0.014), rgba=white),  # bristles
    )
    grasps = tuple(top_down_grasp(x, 0.0, LOW_TCP_Z_M, math.pi / 2, 0.014) for x in positions_along(-0.075, 0.015))
    return ObjectModel("toothbrush", cid, 0.02, 0.5, parts, grasps)


def _corkscrew(cid: int) -> ObjectModel:
    wood, steel = (0.55, 0.35, 0.15, 1.0), (0.7, 0.7, 0.72, 1.0)
    r = 0.012
    # T-handle lying on the table; the worm slopes down to rest its tip on the table.
    parts = (
        Part("capsule", (r, 0.045), (0.0, 0.0, r), ALONG_X, wood),
        rod_part((0.0, 0.01, r), (0.0, 0.075, 0.0045), 0.0045, steel),
    )
    # Either side of the worm (a pad over it would land on the steel).
    grasps = tuple(
        top_down_grasp(x, 0.0, LOW_TCP_Z_M, math.pi / 2, 2 * r)
        for x in (*positions_along(-0.04, -0.02), *positions_along(0.02, 0.04))
    )
    return ObjectModel("corkscrew", cid, 0.07, 0.6, parts, grasps, condim=6)


def _lipstick(cid: int) -> ObjectModel:
    gold, black, r = (0.85, 0.68, 0.25, 1.0), (0.12, 0.05, 0.08, 1.0), 0.011
    parts = (
        Part("cylinder", (r, 0.025), (-0.0125, 0.0, r), ALONG_X, gold),  # case
        Part("cylinder", (r, 0.0125), (0.025, 0.0, r), ALONG_X, black),  # cap
    )
    grasps = tuple(top_down_grasp(x, 0.0, LOW_TCP_Z_M, math.pi / 2, 2 * r) for x in positions_along(-0.025, 0.025))
    return ObjectModel("lipstick", cid, 0.03, 0.5, parts, grasps, condim=6)


def _screwdriver(cid: int) -> ObjectModel:
    yellow, steel, r = (0.95, 0.8, 0.1, 1.0), (0.7, 0.7, 0.72, 1.0), 0.015
    parts = (
        Part("capsule", (r, 0.035), (-0.04, 0.0, r), ALONG_X, yellow),  # handle
        Part("capsule", (0.003, 0.05), (0.05, 0.0, r), ALONG_X, steel),  # shaft
    )
    grasps = tuple(top_down_grasp(x, 0.0, LOW_TCP_Z_M, math.pi / 2, 2 * r) for x in positions_along(-0.065, -0.015))
    return ObjectModel("screwdriver", cid, 0.1, 0.6, parts, grasps, condim=6)


def _tape(cid: int) -> ObjectModel:
    orange, r_out, r_in, h = (0.95, 0.5, 0.1, 1.0), 0.0325, 0.019, 0.025
    # The ring's boxes touch everything but the table; it rests on two thin unseen discs (one per
    # face, should it land upside down), 4 contacts instead of 80.
    parts = (
        *ring_parts(r_out, r_in, 0.0, h, 20, orange, contact="not_table", texture="grain"),
        Part("cylinder", (r_out, 0.0005), (0.0, 0.0, 0.0005), rgba=(0, 0, 0, 0), contact="table_only"),
        Part("cylinder", (r_out, 0.0005), (0.0, 0.0, h - 0.0005), rgba=(0, 0, 0, 0), contact="table_only"),
    )
    diameter = [top_down_grasp(0.0, 0.0, LOW_TCP_Z_M, a, 2 * r_out) for a in closing_angles(angle_count())]
    r_mid = (r_out + r_in) / 2
    rim = [
        top_down_grasp(r_mid * math.cos(th), r_mid * math.sin(th), LOW_TCP_Z_M, th, r_out - r_in)
        for th in (math.radians(d) for d in range(0, 360, 30))
    ]
    return ObjectModel("tape", cid, 0.06, 0.8, parts, (*diameter, *rim))


def _spectacle_case(cid: int) -> ObjectModel:
    purple, half_w, half_h = (0.45, 0.2, 0.6, 1.0), 0.029, 0.016
    parts = (
        # The box stops short of the end caps' top faces: coplanar overlapping faces would flicker.
        Part("box", (0.0625, half_w, half_h - 0.0005), (0.0, 0.0, half_h - 0.0005), rgba=purple, texture="grain"),
        Part("cylinder", (half_w, half_h), (-0.0625, 0.0, half_h), rgba=purple, texture="grain"),
        Part("cylinder", (half_w, half_h), (0.0625, 0.0, half_h), rgba=purple, texture="grain"),
    )
    grasps = tuple(top_down_grasp(x, 0.0, 0.02, math.pi / 2, 2 * half_w) for x in positions_along(-0.06, 0.06))
    return ObjectModel("spectacle-case", cid, 0.12, 0.6, parts, grasps)


_BUILDERS = (
    _stapler,
    _cup,
    _mouse,
    _ring_pull_can,
    _toothbrush,
    _corkscrew,
    _lipstick,
    _screwdriver,
    _tape,
    _spectacle_case,
)

OBJECTS: dict[str, ObjectModel] = {}
for _i, _build in enumerate(_BUILDERS, start=1):
    _m = _build(_i)
    OBJECTS[_m.name] = dataclasses.replace(_m, key=_m.name)

OBJECT_NAMES: tuple[str, ...] = tuple(OBJECTS)
# Class ids of segmentation masks: 0 = background (table, robot, fixtures), then Table V's order.
OBJECT_CLASSES: tuple[str, ...] = ("background", *OBJECT_NAMES)


def object_model(name: str) -> ObjectModel:
    """The model of object `name`; `ConfigError` naming the choices for an unknown name."""
    try:
        return OBJECTS[name]
    except KeyError:
        raise ConfigError(f"unknown sim object {name!r}; one of {', '.join(OBJECT_NAMES)}") from None
