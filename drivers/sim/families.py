"""Parametric families of the ten Table V objects: each category sampled per seed within the ranges of
ordinary household items, with its grasp frames computed from the instance's own geometry.

`sample_object(name, seed)` draws one instance: overall dimensions and part proportions from `RANGES`
(metres), part presence and shape variants (a cup without a handle or with a square or round one, a
stapler whose base is longer than its arm, a screwdriver with a round, hexagonal or flattened handle,
...), colours over a hue interval with multi-coloured parts, procedural textures and a material. The
geometry comes from one random stream and the looks from another, so a seed gives the same shape under
any hue interval (a held-out colour range changes only colours).

Grasp frames follow the same rules as the fixed models (`drivers.sim.objects`): top-down, closing
across the body every `LABEL_SPACING_M` along it, every `LABEL_ANGLE_STEP_DEG` about a round body's
axis, every 30 deg round a rim, each with the width between the contact faces. A grasp is listed only
where the default gripper's pads (12 mm thick, 22 mm plates, opened 20 mm wider than the object) close
on the part the label names and nothing else, and where the width fits the stroke (`MAX_GRASP_WIDTH_M`).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from cell.core.errors import ConfigError
from drivers.sim.config import FAMILY_SHAPES
from drivers.sim.objects import (
    ALONG_X,
    ALONG_Y,
    LOW_TCP_Z_M,
    MAX_GRASP_WIDTH_M,
    MAX_OBJECT_TEXTURES,
    OBJECT_NAMES,
    GraspLabel,
    ObjectModel,
    Part,
    angle_count,
    closing_angles,
    positions_along,
    quat_about,
    ring_parts,
    rod_part,
    top_down_grasp,
)
from drivers.sim.textures import OBJECT_TEXTURES, Texture, sample_colour

__all__ = ["CLUTTER_RANGES", "FAMILY_SHAPES", "MORE_VARIANTS", "RANGES", "VARIANTS", "sample_clutter", "sample_object"]

# The default gripper, as the label generator sees it: each jaw stands this far off the object when
# opened for a grasp (half the 20 mm opening margin), its pad is this thick, its plate this wide.
_JAW_GAP_M = 0.01
_PAD_M = 0.012
_PLATE_HALF_M = 0.011
_TALL_M = 0.06  # objects taller than this are grasped 30 mm below their top, lower ones near the table
_RIM_STEP_DEG = 30

# Ranges of each family's dimensions (metres) and mass (kg): ordinary household items.
RANGES: dict[str, dict[str, tuple[float, float]]] = {
    "stapler": {
        "base_length_m": (0.10, 0.18),
        "base_width_m": (0.028, 0.045),
        "base_height_m": (0.007, 0.014),
        "arm_share": (0.78, 0.95),
        "arm_width_share": (0.75, 1.0),
        "arm_height_m": (0.014, 0.026),
        "gap_m": (0.003, 0.006),
        "hinge_length_m": (0.02, 0.035),
        "mass_kg": (0.12, 0.35),
    },
    "cup": {
        "radius_m": (0.030, 0.042),
        "height_m": (0.07, 0.115),
        "wall_m": (0.003, 0.006),
        "bottom_m": (0.005, 0.01),
        "handle_radius_m": (0.004, 0.007),
        "handle_reach_m": (0.014, 0.026),
        "handle_span_share": (0.4, 0.6),
        "mass_kg": (0.12, 0.35),
    },
    "mouse": {
        "half_length_m": (0.045, 0.062),
        "half_width_m": (0.026, 0.034),
        "height_m": (0.026, 0.042),
        "corner_share": (0.4, 0.9),
        "mass_kg": (0.06, 0.13),
    },
    "ring-pull-can": {"radius_m": (0.026, 0.034), "height_m": (0.09, 0.16), "mass_kg": (0.2, 0.4)},
    "toothbrush": {
        "handle_length_m": (0.10, 0.135),
        "handle_width_m": (0.010, 0.016),
        "handle_height_m": (0.010, 0.016),
        "neck_length_m": (0.03, 0.045),
        "head_length_m": (0.025, 0.035),
        "head_width_m": (0.010, 0.014),
        "mass_kg": (0.012, 0.03),
    },
    "corkscrew": {
        "handle_length_m": (0.08, 0.11),
        "handle_radius_m": (0.009, 0.013),
        "worm_length_m": (0.05, 0.08),
        "worm_radius_m": (0.0035, 0.005),
        "mass_kg": (0.05, 0.12),
    },
    "lipstick": {
        "radius_m": (0.008, 0.0125),
        "case_length_m": (0.04, 0.06),
        "cap_length_m": (0.025, 0.04),
        "mass_kg": (0.02, 0.045),
    },
    "screwdriver": {
        "handle_length_m": (0.06, 0.11),
        "handle_radius_m": (0.010, 0.017),
        "shaft_length_m": (0.05, 0.14),
        "shaft_radius_m": (0.0025, 0.004),
        "mass_kg": (0.04, 0.15),
    },
    "tape": {
        "outer_radius_m": (0.028, 0.056),
        "inner_radius_m": (0.012, 0.038),
        "width_m": (0.012, 0.05),
        "mass_kg": (0.03, 0.15),
    },
    "spectacle-case": {
        "length_m": (0.13, 0.17),
        "width_m": (0.04, 0.065),
        "height_m": (0.022, 0.04),
        "mass_kg": (0.05, 0.15),
    },
}
VARIANTS: dict[str, tuple[str, ...]] = {
    "stapler": ("box", "domed"),
    "cup": ("no-handle", "square-handle", "round-handle"),
    "mouse": ("ellipsoid", "rounded-box"),
    "ring-pull-can": ("plain", "banded"),
    "toothbrush": ("flat", "round"),
    "corkscrew": ("capsule", "cylinder", "bar"),
    "lipstick": ("round", "square"),
    "screwdriver": ("round", "hexagonal", "flat"),
    "tape": ("bare", "cored"),
    "spectacle-case": ("stadium", "box", "ellipsoid", "capsule"),
}
# Shape variants drawn only with the "all" shape set (`sim.family_shapes`, `cell dataset synth --family-shapes`):
# a lipstick standing on its end (capped, or open with its bullet showing) and a waiter's-friend corkscrew (a
# flat body with a folded lever, the worm folded out sideways). The "base" set is what the family checkpoint
# was trained on; it draws exactly as before, so every folder rendered from its seeds comes out the same.
MORE_VARIANTS: dict[str, tuple[str, ...]] = {"lipstick": ("standing",), "corkscrew": ("lever",)}
# The revision of what a seed draws with a set other than "base" (the base set never changes). A render's run
# record keeps it, so a folder drawn by an earlier revision is not resumed with images of another. 2: a
# waiter's friend's worm hinge raised above a thin body, and instances named apart from the base set's.
SHAPE_SET_REVISION = 2
CLUTTER_RANGES: dict[str, tuple[float, float]] = {
    "box_half_m": (0.01, 0.045),
    "box_half_height_m": (0.005, 0.04),
    "cylinder_radius_m": (0.035, 0.05),
    "cylinder_half_height_m": (0.005, 0.03),
    "mass_kg": (0.05, 0.3),
}
_STEEL = (0.72, 0.72, 0.74)
_CARDBOARD = (0.66, 0.52, 0.36)


def _tcp_z(height_m: float) -> float:
    return max(height_m - 0.03, LOW_TCP_Z_M) if height_m > _TALL_M else LOW_TCP_Z_M


class _Draw:
    """The geometry stream of one instance: draws named parameters within the family's ranges and
    records them (an instance's `params`)."""

    def __init__(self, rng: np.random.Generator, family: str, shapes: str = "base") -> None:
        self.rng = rng
        self.ranges = RANGES[family]
        self.params: dict[str, float | str] = {}
        self.shapes = VARIANTS[family] + (MORE_VARIANTS.get(family, ()) if shapes == "all" else ())

    def __call__(self, key: str, lo: float | None = None, hi: float | None = None) -> float:
        r_lo, r_hi = self.ranges[key]
        v = float(self.rng.uniform(r_lo if lo is None else max(lo, r_lo), r_hi if hi is None else min(hi, r_hi)))
        self.params[key] = v
        return v

    def variant(self, choices: tuple[str, ...], p: tuple[float, ...] | None = None) -> str:
        v = str(self.rng.choice(choices, p=p))
        self.params["variant"] = v
        return v

    def chance(self, p: float) -> bool:
        return bool(self.rng.random() < p)


class _Painter:
    """The looks stream of one instance: colours inside the hue interval, finishes (material, texture)
    and the instance's own textures (at most `MAX_OBJECT_TEXTURES`)."""

    def __init__(self, rng: np.random.Generator, hue_range_deg: tuple[float, float], kinds: tuple[str, ...]) -> None:
        self.rng = rng
        self.hue_range = hue_range_deg
        self.kinds = kinds
        self.textures: list[Texture] = []

    def colour(self, grey_share: float = 0.12) -> tuple[float, float, float]:
        return sample_colour(self.rng, self.hue_range, grey_share)

    def finish(self, rgb: tuple[float, float, float] | None = None, textured: bool = True) -> dict:
        """Part keywords (rgba, texture, specular, shininess, texrepeat) of one painted surface."""
        rgb = rgb or self.colour()
        look = {"specular": float(self.rng.uniform(0.0, 0.7)), "shininess": float(self.rng.uniform(0.0, 1.0))}
        kind = str(self.rng.choice(self.kinds)) if textured else "plain"
        if kind == "plain" or len(self.textures) >= MAX_OBJECT_TEXTURES:
            return {"rgba": (*rgb, 1.0), **look}
        self.textures.append(
            Texture(kind, (rgb, self.colour()), int(self.rng.integers(2**31)), float(self.rng.integers(2, 9)))
        )
        tile_m = float(self.rng.uniform(0.02, 0.08))
        return {
            "rgba": (1.0, 1.0, 1.0, 1.0),
            "texture": f"@{len(self.textures) - 1}",
            "texrepeat": 1.0 / tile_m,
            **look,
        }

    def metal(self) -> dict:
        v = float(self.rng.uniform(0.55, 0.85))
        return {
            "rgba": (v, v, v * 1.02, 1.0),
            "specular": float(self.rng.uniform(0.6, 1.0)),
            "shininess": float(self.rng.uniform(0.6, 1.0)),
        }

    def fixed(self, rgb: tuple[float, float, float]) -> dict:
        """A colour that does not follow the hue interval (steel, cardboard, white bristles)."""
        return {
            "rgba": (*rgb, 1.0),
            "specular": float(self.rng.uniform(0.05, 0.4)),
            "shininess": float(self.rng.uniform(0.1, 0.6)),
        }


def _across(xs: list[float], tcp_z_m: float, width: Callable[[float], float] | float) -> list[GraspLabel]:
    """Grasps closing across the long axis (y) at each x, the width a number or a function of x."""
    out = []
    for x in xs:
        w = width(x) if callable(width) else width
        if 0.003 < w <= MAX_GRASP_WIDTH_M:
            out.append(top_down_grasp(x, 0.0, tcp_z_m, math.pi / 2, w))
    return out


def _ellipse_width(width_m: float, half_length_m: float, x_m: float) -> float:
    """Width of an ellipse (`width_m` across, `half_length_m` along x) where a plate centred at `x_m`
    first touches it: the widest chord under the plate's span."""
    u = max(0.0, abs(x_m) - _PLATE_HALF_M) / half_length_m
    return width_m * math.sqrt(max(0.0, 1.0 - u * u))


def _round_body(tcp_z_m: float, width_m: float, skip_deg: tuple[float, ...] = (), within_deg: float = 0.0):
    """Grasps across a round body's axis (centre on the axis) every LABEL_ANGLE_STEP_DEG."""
    if width_m > MAX_GRASP_WIDTH_M:
        return []
    return [top_down_grasp(0.0, 0.0, tcp_z_m, a, width_m) for a in closing_angles(angle_count(), skip_deg, within_deg)]


def _rim(r_out_m: float, r_in_m: float, tcp_z_m: float, skip_within_deg: float = 0.0) -> list[GraspLabel]:
    """Grasps on a rim every 30 deg (one pad inside), closing radially; none within `skip_within_deg`
    of +x (a handle). The flat plates close on the outer wall at the plate's middle and on the inner
    wall at its edges, so the jaws stop wider apart than the wall is thick."""
    r_mid_m = (r_out_m + r_in_m) / 2
    width_m = r_out_m - math.sqrt(max(r_in_m**2 - _PLATE_HALF_M**2, 0.0))
    out = []
    for d in range(0, 360, _RIM_STEP_DEG):
        if abs((d + 180) % 360 - 180) < skip_within_deg:
            continue
        th = math.radians(d)
        out.append(top_down_grasp(r_mid_m * math.cos(th), r_mid_m * math.sin(th), tcp_z_m, th, width_m))
    return out


def _inner_pad_fits(r_hole_m: float) -> bool:
    """Whether a pad inside a round hole of this radius clears its wall, with 1 mm to spare: the pad
    reaches from `_JAW_GAP_M` to `_JAW_GAP_M + _PAD_M` inside the wall, `_PLATE_HALF_M` to each side."""
    far = max(abs(r_hole_m - _JAW_GAP_M), abs(r_hole_m - _JAW_GAP_M - _PAD_M))
    return math.hypot(far, _PLATE_HALF_M) < r_hole_m - 0.001


# ------------------------------------------------------------------------------------------ families


def _stapler(d: _Draw, p: _Painter) -> tuple[tuple[Part, ...], list[GraspLabel]]:
    lb, wb, tb = d("base_length_m"), d("base_width_m"), d("base_height_m")
    la, wa, ha = lb * d("arm_share"), wb * d("arm_width_share"), d("arm_height_m")
    gap, lh = d("gap_m"), d("hinge_length_m")
    shape = d.variant(VARIANTS["stapler"])
    nose = d.chance(0.7)
    dark = (0.06, 0.06, 0.07) if p.rng.random() < 0.5 else p.colour()
    base, arm = p.finish(dark, textured=False), p.finish()
    x_back = -lb / 2
    xa0 = x_back + 0.002
    arm_front = xa0 + la
    z_arm = tb + gap
    parts = [Part("box", (lb / 2, wb / 2, tb / 2), (0.0, 0.0, tb / 2), **base)]
    if shape == "box":
        parts.append(Part("box", (la / 2, wa / 2, ha / 2), (xa0 + la / 2, 0.0, z_arm + ha / 2), **arm))
    else:
        parts.append(Part("box", (la / 2, wa / 2, 0.3 * ha), (xa0 + la / 2, 0.0, z_arm + 0.3 * ha), **arm))
        parts.append(Part("ellipsoid", (la / 2, wa / 2, 0.4 * ha), (xa0 + la / 2, 0.0, z_arm + 0.6 * ha), **arm))
    hinge_h = gap + 0.5 * ha
    parts.append(Part("box", (lh / 2, min(wa, wb) / 2, hinge_h / 2), (x_back + lh / 2, 0.0, tb + hinge_h / 2), **base))
    if nose:
        parts.append(Part("box", (0.008, 0.45 * wa, gap / 2), (arm_front - 0.008, 0.0, tb + gap / 2), **base))
    xs = positions_along(x_back + lh + 0.012, min(arm_front, lb / 2) - 0.012)
    return tuple(parts), _across(xs, LOW_TCP_Z_M, max(wa, wb))


def _cup_handle(shape: str, r_out: float, d: _Draw, h: float, look: dict) -> list[Part]:
    rh, reach = d("handle_radius_m"), d("handle_reach_m")
    span = h * d("handle_span_share")
    z_top = min(h - rh - 0.004, h * 0.55 + span / 2)
    z_bot = z_top - span
    x0, x1 = r_out - 0.002, r_out + reach
    if shape == "square-handle":
        return [
            rod_part((x0, 0.0, z_top), (x1, 0.0, z_top), rh, **look),
            rod_part((x0, 0.0, z_bot), (x1, 0.0, z_bot), rh, **look),
            rod_part((x1, 0.0, z_bot), (x1, 0.0, z_top), rh, **look),
        ]
    zc, a, b = (z_top + z_bot) / 2, x1 - x0, span / 2
    pts = [(x0 + a * math.cos(t), 0.0, zc + b * math.sin(t)) for t in np.linspace(math.pi / 2, -math.pi / 2, 7)]
    return [rod_part(pts[k], pts[k + 1], rh, **look) for k in range(len(pts) - 1)]


def _cup(d: _Draw, p: _Painter) -> tuple[tuple[Part, ...], list[GraspLabel]]:
    r_out, h, wall, bottom = d("radius_m"), d("height_m"), d("wall_m"), d("bottom_m")
    r_in = r_out - wall
    handle = d.variant(VARIANTS["cup"], p=(0.2, 0.4, 0.4))
    body = p.finish()
    parts = [
        Part("cylinder", (r_out, bottom / 2), (0.0, 0.0, bottom / 2), **body),
        *ring_parts(r_out, r_in, bottom, h, 16, **body),
    ]
    if handle != "no-handle":
        parts += _cup_handle(handle, r_out, d, h, body if d.chance(0.6) else p.finish(textured=False))
    if d.chance(0.35):  # a decorative band: looks only, just proud of the wall
        z0 = float(d.rng.uniform(bottom, h * 0.7))
        z1 = min(h - 0.003, z0 + float(d.rng.uniform(0.008, 0.03)))
        parts += ring_parts(r_out + 0.0006, r_out - 0.002, z0, z1, 16, contact="none", **p.finish(textured=False))
    skip = 35.0 if handle != "no-handle" else 0.0
    grasps = _round_body(_tcp_z(h), 2 * r_out, (0.0,), skip) + _rim(
        r_out, r_in, h - 0.008, 60.0 if handle != "no-handle" else 0.0
    )
    return tuple(parts), grasps


def _mouse(d: _Draw, p: _Painter) -> tuple[tuple[Part, ...], list[GraspLabel]]:
    a, b, height = d("half_length_m"), d("half_width_m"), d("height_m")
    shape = d.variant(VARIANTS["mouse"])
    shell = p.finish()
    dark = p.fixed((0.08, 0.08, 0.09))
    if shape == "ellipsoid":
        c = height / 2
        parts = [
            # A flat sole hidden in the shell: the mouse rests flat instead of rocking on a point.
            Part("box", (0.63 * a, 0.62 * b, 0.006), (0.0, 0.0, 0.006), **shell),
            Part("ellipsoid", (a, b, c), (0.0, 0.0, c), **shell),
        ]
        if d.chance(0.5):  # a palm cap in a second colour, proud of the shell's top
            parts.append(
                Part(
                    "ellipsoid",
                    (0.85 * a, 0.8 * b, c),
                    (-0.1 * a, 0.0, 1.12 * c),
                    contact="none",
                    **p.finish(textured=False),
                )
            )
        top_at_wheel = c + c * math.sqrt(1 - 0.58**2)
        xs = positions_along(-0.4 * a, 0.4 * a)
        grasps = _across(xs, LOW_TCP_Z_M, lambda x: _ellipse_width(2 * b, a, x))
    else:
        rr = b * d("corner_share")
        hz = height / 2
        parts = [Part("box", (a - rr, b, hz), (0.0, 0.0, hz), **shell)]
        if b - rr > 1e-3:
            parts.append(Part("box", (a, b - rr, hz), (0.0, 0.0, hz), **shell))
        parts += [
            Part("cylinder", (rr, hz), (sx * (a - rr), sy * (b - rr), hz), **shell) for sx in (-1, 1) for sy in (-1, 1)
        ]
        top_at_wheel = height
        xs = positions_along(-min(a - rr, 0.5 * a), min(a - rr, 0.5 * a))
        grasps = _across(xs, LOW_TCP_Z_M, 2 * b)
    if d.chance(0.8):
        parts.append(
            Part("cylinder", (0.005, 0.003), (0.58 * a, 0.0, top_at_wheel - 0.0028), ALONG_Y, contact="none", **dark)
        )
    return tuple(parts), grasps


def _ring_pull_can(d: _Draw, p: _Painter) -> tuple[tuple[Part, ...], list[GraspLabel]]:
    r, h = d("radius_m"), d("height_m")
    banded = d.variant(VARIANTS["ring-pull-can"]) == "banded"
    metal = p.metal()
    parts = [
        Part("cylinder", (r, h / 2 - 0.003), (0.0, 0.0, h / 2 - 0.003), **p.finish()),
        Part("cylinder", (r - 0.003, 0.003), (0.0, 0.0, h - 0.003), **metal),  # lid
        Part("box", (0.012, 0.006, 0.0008), (0.008, 0.0, h + 0.0008), contact="none", **metal),  # ring pull
    ]
    if banded:  # a label band in another colour, just proud of the body
        z0 = float(d.rng.uniform(0.01, 0.5 * h))
        hb = float(d.rng.uniform(0.15, 0.4)) * h
        hb = min(hb, h - 0.012 - z0)
        parts.append(Part("cylinder", (r + 0.0005, hb / 2), (0.0, 0.0, z0 + hb / 2), contact="none", **p.finish()))
    return tuple(parts), _round_body(_tcp_z(h), 2 * r)


def _toothbrush(d: _Draw, p: _Painter) -> tuple[tuple[Part, ...], list[GraspLabel]]:
    lh, wh, hh = d("handle_length_m"), d("handle_width_m"), d("handle_height_m")
    ln, lhd, whd = d("neck_length_m"), d("head_length_m"), d("head_width_m")
    shape = d.variant(VARIANTS["toothbrush"])
    body = p.finish()
    x0 = -(lh + ln + lhd) / 2
    hn = 0.55 * min(wh, hh) + 0.002
    if shape == "round":
        rh = min(wh, hh) / 2
        wh = hh = 2 * rh
        handle = Part("capsule", (rh, lh / 2 - rh), (x0 + lh / 2, 0.0, rh), ALONG_X, **body)
        ends = rh + 0.004
    else:
        handle = Part("box", (lh / 2, wh / 2, hh / 2), (x0 + lh / 2, 0.0, hh / 2), **body)
        ends = 0.008
    x_neck, x_head = x0 + lh, x0 + lh + ln
    head_h = hn
    parts = [
        handle,
        Part("box", (ln / 2, 0.6 * whd / 2, hn / 2), (x_neck + ln / 2, 0.0, hn / 2), **body),
        Part("box", (lhd / 2, whd / 2, head_h / 2), (x_head + lhd / 2, 0.0, head_h / 2), **body),
    ]
    bristle_h = float(d.rng.uniform(0.008, 0.013))
    bristles = p.fixed((0.94, 0.94, 0.94)) if p.rng.random() < 0.6 else p.finish(textured=False)
    parts.append(
        Part("box", (0.4 * lhd, 0.45 * whd, bristle_h / 2), (x_head + lhd / 2, 0.0, head_h + bristle_h / 2), **bristles)
    )
    if d.chance(0.5):  # a rubber grip in a second colour on the handle's top
        parts.append(
            Part(
                "box",
                (0.3 * lh, 0.35 * wh, 0.0008),
                (x0 + 0.45 * lh, 0.0, hh + 0.0006),
                contact="none",
                **p.finish(textured=False),
            )
        )
    xs = positions_along(x0 + ends, x_neck - 0.005)
    return tuple(parts), _across(xs, LOW_TCP_Z_M, wh)


def _corkscrew(d: _Draw, p: _Painter) -> tuple[tuple[Part, ...], list[GraspLabel]]:
    length, r = d("handle_length_m"), d("handle_radius_m")
    lw, rw = d("worm_length_m"), d("worm_radius_m")
    shape = d.variant(d.shapes)
    wood = p.finish()
    steel = p.metal()
    if shape == "lever":
        return _waiters_friend(d, length, r, lw, rw, wood, steel, p)
    if shape == "capsule":
        handle = Part("capsule", (r, length / 2 - r), (0.0, 0.0, r), ALONG_X, **wood)
        x_max = length / 2 - 0.5 * r
    elif shape == "cylinder":
        handle = Part("cylinder", (r, length / 2), (0.0, 0.0, r), ALONG_X, **wood)
        x_max = length / 2 - 0.006
    else:
        handle = Part("box", (length / 2, r, r), (0.0, 0.0, r), **wood)
        x_max = length / 2 - 0.006
    # The worm slopes down from the handle to rest its tip on the table.
    run = math.sqrt(max(lw**2 - (r - rw) ** 2, 1e-6))
    parts = [handle, rod_part((0.0, 0.8 * r, r), (0.0, 0.8 * r + run, rw), rw, **steel)]
    clear = rw
    if d.chance(0.5):  # a collar where the worm leaves the handle
        rc = min(float(d.rng.uniform(1.5, 2.2)) * rw, 0.95 * r)
        half = float(d.rng.uniform(0.004, 0.008))
        parts.append(Part("cylinder", (rc, half), (0.0, r + half - 0.002, r), ALONG_Y, **steel))
        clear = rc
    # Either side of the worm: a pad over it would land on the steel.
    x_min = clear + _PLATE_HALF_M + 0.004
    xs = [*positions_along(-x_max, -x_min), *positions_along(x_min, x_max)] if x_max > x_min else []
    width = 2 * r
    return tuple(parts), _across(xs, LOW_TCP_Z_M, width)


def _waiters_friend(
    d: _Draw, length: float, r: float, lw: float, rw: float, body: dict, steel: dict, p: _Painter
) -> tuple[tuple[Part, ...], list[GraspLabel]]:
    """A waiter's-friend corkscrew lying flat: a flat body (wider than thick), its lever folded along the top at
    one end, the worm folded out sideways from a hinge off the middle and resting its tip on the table."""
    hw = r * float(d.rng.uniform(0.75, 0.95))  # half the body's width
    ht = r * float(d.rng.uniform(0.4, 0.55))  # half its thickness
    x_worm = length * float(d.rng.uniform(-0.15, 0.15))
    lever = length * float(d.rng.uniform(0.3, 0.45))
    lever_h = float(d.rng.uniform(0.0015, 0.003))
    side = 1.0 if d.chance(0.5) else -1.0  # the end the lever folds onto
    parts = [
        Part("box", (length / 2, hw, ht), (0.0, 0.0, ht), **body),
        Part("box", (lever / 2, 0.7 * hw, lever_h), (side * (length - lever) / 2, 0.0, 2 * ht + lever_h), **steel),
    ]
    z_hinge = max(ht, rw)  # a body thinner than the worm: the hinge sits high enough to keep it above the table
    run = math.sqrt(max(lw**2 - (z_hinge - rw) ** 2, 1e-6))
    parts.append(rod_part((x_worm, 0.8 * hw, z_hinge), (x_worm, 0.8 * hw + run, rw), rw, **steel))
    if d.chance(0.5):  # the hinge's rivet, proud of the top
        parts.append(Part("cylinder", (0.7 * rw, 0.0008), (x_worm, 0.4 * hw, 2 * ht + 0.0008), contact="none",
                          **p.metal()))
    # Either side of the worm's hinge, the pads on the body alone.
    clear = rw + _PLATE_HALF_M + 0.004
    x_end = length / 2 - 0.006
    xs = [*positions_along(-x_end, x_worm - clear), *positions_along(x_worm + clear, x_end)]
    return tuple(parts), _across(xs, LOW_TCP_Z_M, 2 * hw)


def _lipstick(d: _Draw, p: _Painter) -> tuple[tuple[Part, ...], list[GraspLabel]]:
    r, lc, lp = d("radius_m"), d("case_length_m"), d("cap_length_m")
    shape = d.variant(d.shapes)
    case = p.metal() if p.rng.random() < 0.3 else p.finish()
    cap = p.finish()
    if shape == "standing":
        return _standing_lipstick(d, r, lc, lp, case, cap, p)
    x0 = -(lc + lp) / 2
    if shape == "round":
        parts = [
            Part("cylinder", (r, lc / 2), (x0 + lc / 2, 0.0, r), ALONG_X, **case),
            Part("cylinder", (r, lp / 2), (x0 + lc + lp / 2, 0.0, r), ALONG_X, **cap),
        ]
    else:
        parts = [
            Part("box", (lc / 2, r, r), (x0 + lc / 2, 0.0, r), **case),
            Part("box", (lp / 2, r, r), (x0 + lc + lp / 2, 0.0, r), **cap),
        ]
    if shape == "round" and d.chance(0.5):  # a collar band where case and cap meet
        half = float(d.rng.uniform(0.001, 0.003))
        parts.append(
            Part("cylinder", (r + 0.0004, half), (x0 + lc - half, 0.0, r), ALONG_X, contact="none", **p.metal())
        )
    xs = positions_along(x0 + 0.006, -x0 - 0.006)
    return tuple(parts), _across(xs, LOW_TCP_Z_M, 2 * r)


def _standing_lipstick(
    d: _Draw, r: float, lc: float, lp: float, case: dict, cap: dict, p: _Painter
) -> tuple[tuple[Part, ...], list[GraspLabel]]:
    """A lipstick standing on its end, round or square, capped or open with its bullet showing; grasped
    across its body from above, 30 mm below its top when it stands taller than 60 mm as every tall object is
    (a capped one then mostly by its cap: case and cap are one rigid body here)."""
    square = d.chance(0.3)
    capped = d.chance(0.5)
    d.params["section"] = "square" if square else "round"
    d.params["cap"] = "on" if capped else "off"
    if square:
        parts = [Part("box", (r, r, lc / 2), (0.0, 0.0, lc / 2), **case)]
    else:
        parts = [Part("cylinder", (r, lc / 2), (0.0, 0.0, lc / 2), **case)]
    if capped:
        h = lc + lp
        shell = ("box", (r, r, lp / 2)) if square else ("cylinder", (r, lp / 2))
        parts.append(Part(*shell, (0.0, 0.0, lc + lp / 2), **cap))
    else:  # the bullet: a narrower stick with a rounded tip, in the lipstick's own colour
        rb, lb = 0.72 * r, float(d.rng.uniform(0.012, 0.022))
        tip = p.finish(textured=False)
        parts += [
            Part("cylinder", (rb, lb / 2), (0.0, 0.0, lc + lb / 2), **tip),
            Part("ellipsoid", (rb, rb, 0.8 * rb), (0.0, 0.0, lc + lb), **tip),
        ]
        h = lc + lb + 0.8 * rb
    tcp_z = _tcp_z(h)
    if square:
        grasps = [top_down_grasp(0.0, 0.0, tcp_z, a, 2 * r) for a in (0.0, math.pi / 2)]
    else:
        grasps = _round_body(tcp_z, 2 * r)
    return tuple(parts), grasps


def _screwdriver(d: _Draw, p: _Painter) -> tuple[tuple[Part, ...], list[GraspLabel]]:
    lh, r = d("handle_length_m"), d("handle_radius_m")
    ls, rs = d("shaft_length_m", hi=0.24 - lh), d("shaft_radius_m")
    shape = d.variant(VARIANTS["screwdriver"])
    grip = p.finish()
    steel = p.metal()
    x0 = -(lh + ls) / 2
    xc = x0 + lh / 2
    if shape == "round":
        axis_z, width, ends = r, 2 * r, r
        parts = [Part("capsule", (r, lh / 2 - r), (xc, 0.0, r), ALONG_X, **grip)]
        if d.chance(0.5):  # a rubber band in a second colour round the middle
            parts.append(
                Part(
                    "cylinder",
                    (r + 0.0005, 0.2 * lh),
                    (xc, 0.0, r),
                    ALONG_X,
                    contact="none",
                    **p.finish(textured=False),
                )
            )
    elif shape == "hexagonal":
        # A hexagonal prism lying on a flat: three boxes about the axis, each spanning two opposite
        # flats (apothem r); across the corners, at the axis's height, it is 2 r / cos 30 deg wide.
        big_r = r / math.cos(math.pi / 6)
        axis_z, width, ends = r, 2 * big_r, 0.006
        parts = [
            Part("box", (lh / 2, big_r / 2, r), (xc, 0.0, r), quat_about((1, 0, 0), k * math.pi / 3), **grip)
            for k in range(3)
        ]
    else:
        half_h = r * float(d.rng.uniform(0.55, 0.75))
        axis_z, width, ends = half_h, 2 * r, 0.006
        parts = [Part("box", (lh / 2, r, half_h), (xc, 0.0, half_h), **grip)]
    x_front = x0 + lh
    rs = min(rs, 0.9 * axis_z)
    if d.chance(0.5):  # a steel ferrule where the shaft enters the handle
        half = float(d.rng.uniform(0.004, 0.0075))
        parts.append(
            Part("cylinder", (min(2 * rs, 0.9 * axis_z), half), (x_front + half, 0.0, axis_z), ALONG_X, **steel)
        )
    parts.append(Part("capsule", (rs, ls / 2), (x_front + ls / 2, 0.0, axis_z), ALONG_X, **steel))
    xs = positions_along(x0 + ends, x_front - 0.006)
    return tuple(parts), _across(xs, LOW_TCP_Z_M, width)


def _tape(d: _Draw, p: _Painter) -> tuple[tuple[Part, ...], list[GraspLabel]]:
    r_out = d("outer_radius_m")
    # The hole leaves a rim of at least 6 mm and stays inside 72 % of the radius, so that the points
    # where the jaws close across the diameter (80 % out) lie on the rim. A roll too wide to grasp
    # across has a core wide enough for a pad inside (as large rolls have: 3-inch cores).
    wide = 2 * r_out > MAX_GRASP_WIDTH_M
    r_in = d("inner_radius_m", lo=0.017 if wide else None, hi=min(0.72 * r_out, r_out - 0.006))
    h = d("width_m")
    cored = d.variant(VARIANTS["tape"]) == "cored" and r_out - r_in >= 0.008
    n = 24 if r_out > 0.045 else 20
    tape = p.finish()
    parts: list[Part] = []
    r_tape = r_in
    if cored:
        t = float(d.rng.uniform(0.0015, 0.003))
        parts += ring_parts(r_in + t, r_in, 0.0, h, n, contact="not_table", **p.fixed(_CARDBOARD))
        r_tape = r_in + t
    # The ring's boxes touch everything but the table; it rests on two thin unseen discs (one per
    # face, should it land upside down), 4 contacts instead of 80.
    parts += ring_parts(r_out, r_tape, 0.0, h, n, contact="not_table", **tape)
    parts += [
        Part("cylinder", (r_out, 0.0005), (0.0, 0.0, 0.0005), rgba=(0, 0, 0, 0), contact="table_only"),
        Part("cylinder", (r_out, 0.0005), (0.0, 0.0, h - 0.0005), rgba=(0, 0, 0, 0), contact="table_only"),
    ]
    grasps = _round_body(LOW_TCP_Z_M, 2 * r_out)
    if _inner_pad_fits(r_in):
        grasps += _rim(r_out, r_in, LOW_TCP_Z_M)
    return tuple(parts), grasps


def _spectacle_case(d: _Draw, p: _Painter) -> tuple[tuple[Part, ...], list[GraspLabel]]:
    length, w = d("length_m"), d("width_m")
    h = d("height_m", hi=0.85 * w)
    shape = d.variant(VARIANTS["spectacle-case"])
    shell = p.finish()
    half_l, hw = length / 2, w / 2
    if shape == "stadium":
        straight = half_l - hw
        parts = [
            # The box stops short of the end caps' top faces: coplanar overlapping faces would flicker.
            Part("box", (straight, hw, h / 2 - 0.0005), (0.0, 0.0, h / 2 - 0.0005), **shell),
            Part("cylinder", (hw, h / 2), (-straight, 0.0, h / 2), **shell),
            Part("cylinder", (hw, h / 2), (straight, 0.0, h / 2), **shell),
        ]
        grasps = _across(positions_along(-straight, straight), LOW_TCP_Z_M, w)
    elif shape == "box":
        parts = [Part("box", (half_l, hw, h / 2), (0.0, 0.0, h / 2), **shell)]
        grasps = _across(positions_along(-half_l + 0.012, half_l - 0.012), LOW_TCP_Z_M, w)
    elif shape == "ellipsoid":
        parts = [
            Part("box", (0.6 * half_l, 0.6 * hw, 0.003), (0.0, 0.0, 0.003), **shell),  # a hidden flat sole
            Part("ellipsoid", (half_l, hw, h / 2), (0.0, 0.0, h / 2), **shell),
        ]
        xs = positions_along(-0.45 * half_l, 0.45 * half_l)
        grasps = _across(xs, LOW_TCP_Z_M, lambda x: _ellipse_width(w, half_l, x))
    else:
        rc = min(hw, 0.02)  # a hard round case, as high as it is wide: 40 mm, inside both ranges
        d.params["height_m"] = 2 * rc
        d.params["width_m"] = 2 * rc
        parts = [Part("capsule", (rc, half_l - rc), (0.0, 0.0, rc), ALONG_X, **shell)]
        grasps = _across(positions_along(-(half_l - rc), half_l - rc), LOW_TCP_Z_M, 2 * rc)
    if shape in ("stadium", "box") and d.chance(0.5):  # the lid's seam, a dark line round the case
        seam = p.fixed((0.05, 0.05, 0.05))
        z = 0.6 * h
        if shape == "box":
            parts.append(Part("box", (half_l + 0.0004, hw + 0.0004, 0.0006), (0.0, 0.0, z), contact="none", **seam))
        else:
            straight = half_l - hw
            parts.append(Part("box", (straight, hw + 0.0004, 0.0006), (0.0, 0.0, z), contact="none", **seam))
            parts += [
                Part("cylinder", (hw + 0.0004, 0.0006), (sx * straight, 0.0, z), contact="none", **seam)
                for sx in (-1, 1)
            ]
    return tuple(parts), grasps


_FAMILIES: dict[str, Callable[[_Draw, _Painter], tuple[tuple[Part, ...], list[GraspLabel]]]] = {
    "stapler": _stapler,
    "cup": _cup,
    "mouse": _mouse,
    "ring-pull-can": _ring_pull_can,
    "toothbrush": _toothbrush,
    "corkscrew": _corkscrew,
    "lipstick": _lipstick,
    "screwdriver": _screwdriver,
    "tape": _tape,
    "spectacle-case": _spectacle_case,
}
# Round things lying on their side roll: they get rolling friction (condim 6).
_ROLLS = {
    "corkscrew": ("capsule", "cylinder"),
    "lipstick": ("round",),
    "screwdriver": ("round",),
    "spectacle-case": ("capsule",),
}


def _check_looks(hue_range_deg: tuple[float, float], textures: tuple[str, ...]) -> None:
    lo, hi = hue_range_deg
    if not (0.0 <= lo <= 360.0 and 0.0 <= hi <= 360.0) or lo == hi:
        raise ConfigError(f"hue range {list(hue_range_deg)} must be two different angles within 0..360 deg")
    bad = [t for t in textures if t not in OBJECT_TEXTURES]
    if not textures or bad:
        raise ConfigError(f"object textures {list(textures)}: expected some of {', '.join(OBJECT_TEXTURES)}")


def sample_object(
    name: str,
    seed: int,
    hue_range_deg: tuple[float, float] = (0.0, 360.0),
    textures: tuple[str, ...] = OBJECT_TEXTURES,
    shapes: str = "base",
) -> ObjectModel:
    """Instance `seed` of family `name`: shape from the seed alone, colours inside `hue_range_deg`
    (wrapping at 360) with textures of the kinds in `textures`, its shape variants from the set `shapes`
    ("base", or "all" with `MORE_VARIANTS`). Deterministic by its arguments."""
    if name not in _FAMILIES:
        raise ConfigError(f"unknown sim object {name!r}; one of {', '.join(OBJECT_NAMES)}")
    if shapes not in FAMILY_SHAPES:
        raise ConfigError(f"unknown family shape set {shapes!r}; one of {', '.join(FAMILY_SHAPES)}")
    _check_looks(hue_range_deg, tuple(textures))
    cid = OBJECT_NAMES.index(name) + 1
    d = _Draw(np.random.default_rng([int(seed), cid, 0]), name, shapes)
    p = _Painter(np.random.default_rng([int(seed), cid, 1]), hue_range_deg, tuple(textures))
    parts, grasps = _FAMILIES[name](d, p)
    mass = d("mass_kg")
    friction = float(d.rng.uniform(0.45, 0.9))
    variant = str(d.params.get("variant", ""))
    condim = 6 if variant in _ROLLS.get(name, ()) else 4
    key = f"{name}#{seed}|hue {hue_range_deg[0]:g}-{hue_range_deg[1]:g}|{','.join(textures)}"
    if shapes != "base":
        key += f"|shapes {shapes}"
    # The set's longer variant list draws from the same stream: a seed landing on the base set's variant draws
    # the base set's very instance, which keeps its identity; any other is another object, named apart.
    shape_set = ""
    if shapes != "base" and name in MORE_VARIANTS:
        base = sample_object(name, seed, hue_range_deg, textures)
        if (base.parts, base.params) != (parts, tuple(d.params.items())):
            shape_set = shapes
    return ObjectModel(
        name,
        cid,
        mass,
        friction,
        parts,
        tuple(grasps),
        condim,
        tuple(p.textures),
        int(seed),
        variant,
        key,
        tuple(d.params.items()),
        shape_set,
    )


def sample_clutter(
    index: int,
    seed: int,
    hue_range_deg: tuple[float, float] = (0.0, 360.0),
    textures: tuple[str, ...] = OBJECT_TEXTURES,
) -> ObjectModel:
    """A non-class object (`clutter-<index>`, class id 0 = background): a box, or a wide low cylinder
    (a tin lid, a coaster; not can-shaped), standing upright, painted like the class objects."""
    _check_looks(hue_range_deg, tuple(textures))
    g = np.random.default_rng([int(seed), 101, 0])
    p = _Painter(np.random.default_rng([int(seed), 101, 1]), hue_range_deg, tuple(textures))
    r = CLUTTER_RANGES
    look = p.finish()
    if g.random() < 0.6:
        hx, hy = (float(g.uniform(*r["box_half_m"])) for _ in range(2))
        hz = float(g.uniform(*r["box_half_height_m"]))
        parts = (Part("box", (hx, hy, hz), (0.0, 0.0, hz), **look),)
        variant = "box"
    else:
        rad, hz = float(g.uniform(*r["cylinder_radius_m"])), float(g.uniform(*r["cylinder_half_height_m"]))
        parts = (Part("cylinder", (rad, hz), (0.0, 0.0, hz), **look),)
        variant = "cylinder"
    name = f"clutter-{index}"
    return ObjectModel(
        name,
        0,
        float(g.uniform(*r["mass_kg"])),
        float(g.uniform(0.4, 0.9)),
        parts,
        (),
        4,
        tuple(p.textures),
        int(seed),
        variant,
        f"{name}#{seed}|{hue_range_deg}|{','.join(textures)}",
    )
