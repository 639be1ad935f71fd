"""Object families, sampled scenes and randomised looks: instances are deterministic and within their
ranges, every grasp label sits on its instance's geometry, scenes keep their clearances, a world of
sampled instances resets and renders, and randomisation changes the looks but not the labels."""

from __future__ import annotations

import colorsys
import dataclasses
import math
import os
import tempfile

_tmp = tempfile.mkdtemp(prefix="cell-test-families-")
os.environ.setdefault("XDG_CACHE_HOME", os.path.join(_tmp, "cache"))
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from cell.core.errors import ConfigError, DeviceError  # noqa: E402
from cell.core.validate import from_data  # noqa: E402
from cell.robot.description import aubo_i5  # noqa: E402
from drivers.sim import OBJECT_CLASSES, OBJECT_NAMES, Scene, SimWorld, SimWorldSpec, sample_scene  # noqa: E402
from drivers.sim.config import SimRandomisation, camera_pose  # noqa: E402
from drivers.sim.families import (  # noqa: E402
    CLUTTER_RANGES,
    MORE_VARIANTS,
    RANGES,
    VARIANTS,
    sample_clutter,
    sample_object,
)
from drivers.sim.objects import MAX_GRASP_WIDTH_M, ObjectModel  # noqa: E402
from drivers.sim.scene import CLEARANCE_M, fixture_outline, footprint_corners  # noqa: E402
from drivers.sim.textures import TABLE_TEXTURES, Texture, hue_in_range  # noqa: E402

DESC = aubo_i5()
W, H = 320, 240
# The default gripper as the labels assume it: TCP 12 mm behind the fingertips, each jaw 10 mm off the
# object when opened, pads 12 mm thick, plates 22 mm wide; the pads' faces reach 40 mm up from the tips.
TCP_INSET_M, JAW_GAP_M, PAD_M, PLATE_HALF_M, PAD_HEIGHT_M = 0.012, 0.01, 0.012, 0.011, 0.04
SEEDS = range(16)


# ------------------------------------------------------------------------------- geometry, by hand


def _rotation(q) -> np.ndarray:
    w, x, y, z = np.asarray(q, float) / np.linalg.norm(q)
    return np.array(
        [
            [w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z],
        ]
    )


def _solid(model: ObjectModel, pts: np.ndarray) -> np.ndarray:
    """Which of `pts` (N, 3, object frame) lie inside a part the fingers would touch. # (N,) bool"""
    inside = np.zeros(len(pts), bool)
    lo_pts, hi_pts = pts.min(axis=0), pts.max(axis=0)
    for p in model.parts:
        if p.contact not in ("all", "not_table"):
            continue
        lo, hi = p.aabb_m()  # a conservative box: only a filter, the test below is exact
        if np.any(lo > hi_pts) or np.any(hi < lo_pts):
            continue
        q = (pts - np.asarray(p.pos_m)) @ _rotation(p.quat)  # into the part's frame
        s = p.size_m
        if p.shape == "box":
            hit = np.all(np.abs(q) <= np.asarray(s) + 1e-9, axis=1)
        elif p.shape == "cylinder":
            hit = (q[:, 0] ** 2 + q[:, 1] ** 2 <= s[0] ** 2) & (np.abs(q[:, 2]) <= s[1])
        elif p.shape == "capsule":
            z = np.clip(q[:, 2], -s[1], s[1])
            hit = q[:, 0] ** 2 + q[:, 1] ** 2 + (q[:, 2] - z) ** 2 <= s[0] ** 2
        elif p.shape == "ellipsoid":
            hit = np.sum((q / np.asarray(s)) ** 2, axis=1) <= 1.0
        else:
            hit = np.sum(q**2, axis=1) <= s[0] ** 2
        inside |= hit
    return inside


def _jaw_region(model: ObjectModel, T: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Points at closing offsets `t` across the plate's width and the pads' height, for grasp `T`: every
    2 mm up from the fingertips and at the height of each part's centre (where round parts are
    widest). # (N, 3)"""
    c, plate, closing, approach = T[:3, 3], T[:3, 0], T[:3, 1], T[:3, 2]
    s = np.linspace(-PLATE_HALF_M, PLATE_HALF_M, 5)
    tip = c + approach * TCP_INSET_M
    up = np.linspace(0.0, PAD_HEIGHT_M, 21)
    centres = np.array([p.pos_m[2] for p in model.parts]) - tip[2]  # heights above the tips (approach: down)
    up = np.unique(np.concatenate([up, centres[(centres >= 0.0) & (centres <= PAD_HEIGHT_M)]]))
    g = np.stack(np.meshgrid(t, s, up, indexing="ij"), axis=-1).reshape(-1, 3)
    return tip + g[:, :1] * closing + g[:, 1:2] * plate - g[:, 2:3] * approach


def _check_grasps_on_geometry(m: ObjectModel) -> None:
    what = (m.name, m.seed, m.variant)
    for g in m.grasps:
        w, T = g.width_m, g.T_object_grasp
        assert 0.003 < w <= MAX_GRASP_WIDTH_M, what
        assert T[2, 2] == pytest.approx(-1.0), what  # top-down
        # Between the opened jaws the object spans the label's width, on both sides of the centre.
        t = np.arange(-(w / 2 + JAW_GAP_M), w / 2 + JAW_GAP_M + 1e-9, 0.0004)
        hit = _solid(m, _jaw_region(m, T, t)).reshape(len(t), -1).any(axis=1)
        assert hit.any(), (*what, "nothing between the jaws")
        lo, hi = t[hit].min(), t[hit].max()
        assert lo < 0.0 < hi, (*what, lo, hi)
        assert abs((hi - lo) - w) <= max(0.0015, 0.04 * w), (*what, "width", hi - lo, w)
        # Each pad, beyond the opening, touches nothing of the object.
        for side in (-1.0, 1.0):
            tp = side * np.linspace(w / 2 + JAW_GAP_M + 0.0005, w / 2 + JAW_GAP_M + PAD_M, 6)
            assert not _solid(m, _jaw_region(m, T, tp)).any(), (*what, "pad on the object", side)
        # Above the table: the fingertips stay clear of it.
        assert T[2, 3] - TCP_INSET_M >= 0.0039, what


def _instances(name: str, n: int = 24) -> list[ObjectModel]:
    """`n` instances of a family, and more until each of its shape variants is among them."""
    out = [sample_object(name, s) for s in range(n)]
    seed = n
    while {m.variant for m in out} != set(VARIANTS[name]) and seed < 400:
        out.append(sample_object(name, seed))
        seed += 1
    assert {m.variant for m in out} == set(VARIANTS[name]), name
    return out


# ------------------------------------------------------------------------------------- families


@pytest.mark.parametrize("name", OBJECT_NAMES)
def test_family_sampling_is_deterministic_and_within_its_ranges(name: str) -> None:
    """Same seed, same instance; parameters within the declared ranges; every variant drawn; shape
    and class the same under another hue range, colours not."""
    for m in _instances(name):
        again = sample_object(name, m.seed)
        assert again.key == m.key and again.params == m.params and len(again.parts) == len(m.parts)
        for a, b in zip(m.parts, again.parts, strict=True):
            assert a == b
        assert [g.T_object_grasp.tolist() for g in m.grasps] == [g.T_object_grasp.tolist() for g in again.grasps]
        params = dict(m.params)
        assert params["variant"] in VARIANTS[name]
        for key, (lo, hi) in RANGES[name].items():
            if key in params:
                assert lo - 1e-12 <= params[key] <= hi + 1e-12, (name, m.seed, key, params[key])
        assert m.class_id == OBJECT_CLASSES.index(name) and m.identity == f"{name}#{m.seed}"
        assert 0.01 < m.mass_kg < 0.5 and len(m.textures) <= 2
        lo, hi = m.bounds_m()
        # Rests on z = 0 (a tilted capsule's box bound reaches a little lower), hand-sized.
        assert lo[2] >= -0.001 and hi[2] < 0.17 and max(hi[:2] - lo[:2]) < 0.25
        other = sample_object(name, m.seed, hue_range_deg=(100.0, 160.0))
        assert [(p.shape, p.size_m, p.pos_m, p.quat) for p in other.parts] == [
            (p.shape, p.size_m, p.pos_m, p.quat) for p in m.parts
        ]
        assert other.key != m.key
    seeds = [sample_object(name, s) for s in range(6)]
    assert len({m.params for m in seeds}) == 6  # different seeds, different instances


def test_named_variants_have_their_shapes() -> None:
    """The variants the families promise are there: a cup without a handle has no handle rods, a round
    handle more segments than a square one; a hexagonal screwdriver is 2/sqrt(3) wider across its
    corners than its flats; a stapler's base is longer than its arm."""
    cups = {v: next(c for c in _instances("cup") if c.variant == v) for v in VARIANTS["cup"]}
    rods = {v: sum(p.shape == "capsule" for p in c.parts) for v, c in cups.items()}
    assert rods == {"no-handle": 0, "square-handle": 3, "round-handle": 6}
    hexa = next(m for m in _instances("screwdriver") if m.variant == "hexagonal")
    flats = 2 * dict(hexa.params)["handle_radius_m"]
    assert hexa.grasps[0].width_m == pytest.approx(flats * 2 / math.sqrt(3))
    for st in _instances("stapler"):
        p = dict(st.params)
        assert p["base_length_m"] * p["arm_share"] < p["base_length_m"]
    shapes = {m.variant: {p.shape for p in m.parts} for m in _instances("spectacle-case")}
    assert "capsule" in shapes["capsule"] and "ellipsoid" in shapes["ellipsoid"] and shapes["box"] == {"box"}


def _digest(models: list[ObjectModel]) -> str:
    import hashlib

    def plain(v):
        return [plain(x) for x in v] if isinstance(v, (tuple, list)) else round(float(v), 9)

    text = repr([(m.key, [(k, v if isinstance(v, str) else plain(v)) for k, v in m.params],
                  [(p.shape, plain(p.size_m), plain(p.pos_m)) for p in m.parts], len(m.grasps)) for m in models])
    return hashlib.sha256(text.encode()).hexdigest()


def test_the_base_shape_set_draws_as_it_always_has() -> None:
    """The folders the family checkpoint was trained and tested on are rendered again from their seeds:
    the base set's instances must not change when variants are added to the "all" set (the digest of eight
    instances a family, taken from the code before the "all" set was added)."""
    models = [sample_object(n, s) for n in OBJECT_NAMES for s in range(8)]
    assert _digest(models) == "c55898fcf9e33ee37ed13dac5777b1de74b8d49319d71a0e922a74f64bd03488"
    assert [m.key for m in models] == [sample_object(m.name, m.seed, shapes="base").key for m in models]


def _more(name: str, variant: str, n: int = 12) -> list[ObjectModel]:
    out = [m for m in (sample_object(name, s, shapes="all") for s in range(300)) if m.variant == variant]
    return out[:n]


def test_the_all_shape_set_adds_standing_lipsticks_and_waiters_friend_corkscrews() -> None:
    """With shapes "all" a lipstick may stand on its end (round or square, capped or open with a narrower
    bullet) and a corkscrew may be a flat waiter's friend with its worm folded out; both are new instances
    (another key), within the family's ranges, and every label lies on the geometry."""
    drawn = {n: {sample_object(n, s, shapes="all").variant for s in range(120)} for n in MORE_VARIANTS}
    assert drawn == {n: set(VARIANTS[n] + MORE_VARIANTS[n]) for n in MORE_VARIANTS}
    standing = _more("lipstick", "standing")
    looks = {(dict(m.params)["section"], dict(m.params)["cap"]) for m in standing}
    assert looks == {("round", "on"), ("round", "off"), ("square", "on"), ("square", "off")}
    for m in standing:
        lo, hi = m.bounds_m()
        r = dict(m.params)["radius_m"]
        assert lo[2] == pytest.approx(0.0) and hi[2] > 3 * r and max(hi[:2] - lo[:2]) == pytest.approx(2 * r)
        assert m.condim == 4 and m.key.endswith("|shapes all")
        assert len(m.grasps) >= 2 and all(g.width_m == pytest.approx(2 * r) for g in m.grasps)
        _check_grasps_on_geometry(m)
        if dict(m.params)["cap"] == "off":  # the bullet is narrower than the case
            assert min(p.size_m[0] for p in m.parts) < r
    for m in _more("corkscrew", "lever"):
        lo, hi = m.bounds_m()
        p = dict(m.params)
        body = m.parts[0]
        assert body.shape == "box" and body.size_m[1] > body.size_m[2]  # wider than thick
        assert hi[1] - lo[1] > 2 * body.size_m[1] + 0.04  # the worm folded out sideways
        assert lo[2] >= -0.001 and hi[2] < 0.04 and m.condim == 4  # a tilted capsule's box bound dips a little
        assert len(m.grasps) >= 4 and RANGES["corkscrew"]["handle_length_m"][0] <= p["handle_length_m"]
        _check_grasps_on_geometry(m)
    with pytest.raises(ConfigError, match="family shape set 'more'"):
        sample_object("cup", 1, shapes="more")


def _capsule_bottom_m(part) -> float:
    """The exact lowest point of a capsule part: its lower segment end less its radius."""
    _, x, y, _ = part.quat
    axis_z = 1.0 - 2.0 * (x * x + y * y)  # z of the part's local z axis
    return part.pos_m[2] - abs(axis_z) * part.size_m[1] - part.size_m[0]


def test_a_waiters_friends_worm_never_starts_below_the_table() -> None:
    """However thin its body, a waiter's friend's worm runs from its hinge down to its tip on the table and
    no part of it lies below the table (a body thinner than the worm raises the hinge)."""
    levers = [m for m in (sample_object("corkscrew", s, shapes="all") for s in range(1500)) if m.variant == "lever"]
    thin = [m for m in levers if m.parts[0].size_m[2] < next(p for p in m.parts if p.shape == "capsule").size_m[0]]
    assert len(levers) > 200 and thin  # the draw includes bodies thinner than the worm
    for m in levers:
        worm = next(p for p in m.parts if p.shape == "capsule")
        assert _capsule_bottom_m(worm) == pytest.approx(0.0, abs=1e-9), m.seed  # its tip rests on the table


def test_a_seed_drawing_another_instance_in_the_all_set_has_another_identity() -> None:
    """A lipstick or corkscrew the "all" set draws otherwise than the base set does from its seed (an added shape,
    or another base variant) is another object and says so in its identity (object-wise splits and a checkpoint's
    training objects keep them apart); where the set draws the base set's very instance, and for every family it
    leaves as it is, the identity is the base one, being the same object."""
    for name in MORE_VARIANTS:
        kinds = set()
        for seed in range(60):
            base, more = sample_object(name, seed), sample_object(name, seed, shapes="all")
            same = (base.parts, base.params) == (more.parts, more.params)
            assert more.identity == (f"{name}#{seed}" if same else f"{name}#{seed}/all"), (name, seed)
            kinds.add((same, more.variant in MORE_VARIANTS[name]))
        assert kinds == {(True, False), (False, False), (False, True)}, kinds  # all three cases were drawn
    assert sample_object("cup", 42, shapes="all").identity == sample_object("cup", 42).identity == "cup#42"


@pytest.mark.parametrize("name", OBJECT_NAMES)
def test_every_instances_grasps_lie_on_its_geometry(name: str) -> None:
    """For every label of every instance: the object spans the label's width between the opened jaws,
    on both sides of the grasp centre (over a tape's or cup's hole too), each pad lands beside it,
    clear of every other part (handles, worms), and the fingertips stay above the table."""
    # Round bodies carry two dozen labels each: fewer of them, every variant still among them.
    for m in _instances(name, 6 if name in ("cup", "tape") else 16):
        _check_grasps_on_geometry(m)


def test_colours_stay_in_the_hue_range() -> None:
    """With a hue range, every coloured surface of an instance (plain or textured) has a hue inside it;
    only greys, metal and the cardboard of a tape's core are outside the interval's say."""
    hue_range = (300.0, 40.0)  # wraps through red
    seen = 0
    for name in OBJECT_NAMES:
        for seed in range(10):
            m = sample_object(name, seed, hue_range_deg=hue_range)
            colours = [p.rgba[:3] for p in m.parts if p.texture is None and p.rgba[3] > 0]
            colours += [c for t in m.textures for c in t.colours]
            for c in colours:
                h, s, _ = colorsys.rgb_to_hsv(*c)
                if s < 0.25 or np.allclose(c, (0.66, 0.52, 0.36)):
                    continue
                seen += 1
                assert hue_in_range(h * 360.0, hue_range) or abs(h * 360.0 - 40.0) < 0.5, (name, seed, c)
    assert seen > 50


def test_clutter_is_background_sized_and_deterministic() -> None:
    """Clutter is class 0, a box or a low wide cylinder within its ranges, the same for the same seed."""
    for seed in range(30):
        c = sample_clutter(2, seed)
        assert c.class_id == 0 and c.name == "clutter-2" and not c.grasps
        assert c.key == sample_clutter(2, seed).key
        (p,) = c.parts
        if p.shape == "box":
            assert all(CLUTTER_RANGES["box_half_m"][0] <= v <= CLUTTER_RANGES["box_half_m"][1] for v in p.size_m[:2])
        else:
            assert p.shape == "cylinder" and CLUTTER_RANGES["cylinder_radius_m"][0] <= p.size_m[0]


def test_textures_are_deterministic_and_periodic() -> None:
    """A texture recipe gives the same pixels every time; noise-based ones tile without a seam (the
    jump across the wrap is like any neighbouring step)."""
    for kind in (*TABLE_TEXTURES, "stripes", "gradient"):
        t = Texture(kind, ((0.8, 0.2, 0.1), (0.1, 0.3, 0.9), (0.9, 0.9, 0.2)), 7, 6.0)
        a = t.pixels(128)
        assert a.shape == (128, 128, 3) and a.dtype == np.uint8
        assert np.array_equal(a, Texture(kind, t.colours, 7, 6.0).pixels(128))
        if kind in ("noise", "wood", "plain"):
            img = a.astype(float)
            inner = np.abs(np.diff(img, axis=1)).mean()
            seam = np.abs(img[:, 0] - img[:, -1]).mean()
            assert seam <= 3 * inner + 1.0, kind
    with pytest.raises(ValueError, match="unknown texture kind"):
        Texture("marble", ((1, 1, 1),), 0)


# ---------------------------------------------------------------------------------------- scenes


def _distance(a: np.ndarray, b: np.ndarray) -> float:
    """Smallest distance between two disjoint convex polygons (each (N, 2)); 0 when they overlap."""

    def seg(p, q, r):
        d = r - q
        u = np.clip(((p - q) @ d) / max(d @ d, 1e-18), 0.0, 1.0)
        return np.linalg.norm(p - (q + u * d))

    def inside(p, poly):
        e = np.roll(poly, -1, axis=0) - poly
        cr = e[:, 0] * (p[1] - poly[:, 1]) - e[:, 1] * (p[0] - poly[:, 0])
        return bool(np.all(cr >= 0) or np.all(cr <= 0))

    if any(inside(p, b) for p in a) or any(inside(p, a) for p in b):
        return 0.0
    best = math.inf
    for x, y in ((a, b), (b, a)):
        for i in range(len(y)):
            q, r = y[i], y[(i + 1) % len(y)]
            best = min(best, *(seg(p, q, r) for p in x))
    return best


def test_sampled_scenes_are_deterministic_and_keep_their_clearances() -> None:
    """Sampled-instance scenes with clutter: the same seed gives the same instances, clutter and looks;
    instance seeds come from sim.instance_seeds; objects stay in the scene region, clutter on the table,
    everything CLEARANCE_M apart and clear of the fixtures."""
    from drivers.sim.config import tray_fixtures

    spec = SimWorldSpec(
        objects="sampled", instance_seeds=(500, 600), fixtures=tray_fixtures((0.55, 0.2)),
        randomise=SimRandomisation.everything(clutter=(2, 5)),
    )
    tray = [fixture_outline(fx) for fx in spec.fixtures]
    x0, y0, x1, y1 = spec.scene_region_m
    n_clutter = 0
    for seed in range(6):
        s = sample_scene(spec, "multi", seed=seed)
        again = sample_scene(spec, "multi", seed=seed)
        assert [p.object.key for p in s.objects] == [p.object.key for p in again.objects]
        assert [p.object.key for p in s.clutter] == [p.object.key for p in again.clutter]
        assert s.looks == again.looks and s.looks is not None
        assert all(500 <= p.object.seed < 600 for p in s.objects)
        outlines = [footprint_corners(p.object, p.T_world_object) for p in (*s.objects, *s.clutter)]
        for o in outlines[: len(s.objects)]:
            assert o[:, 0].min() >= x0 and o[:, 0].max() <= x1 and o[:, 1].min() >= y0 and o[:, 1].max() <= y1
        for i, a in enumerate(outlines):
            for b in outlines[i + 1 :] + tray:
                assert _distance(a, b) >= CLEARANCE_M - 1e-9, seed
        n_clutter += len(s.clutter)
    assert n_clutter >= 6
    fixed = SimWorldSpec()
    a, b = sample_scene(fixed, "multi", seed=3), sample_scene(spec, "multi", seed=3)
    assert a.names == b.names and all(p.model is None for p in a.objects) and a.looks is None and not a.clutter


def test_empty_scenes_and_bad_modes() -> None:
    """An 'empty' scene holds none of the classes (clutter only); a target with it, or an unknown mode,
    is one ConfigError naming the choices."""
    spec = SimWorldSpec(randomise=SimRandomisation(clutter=(2, 2)))
    s = sample_scene(spec, "empty", seed=4)
    assert s.objects == () and s.target is None and len(s.clutter) == 2
    with pytest.raises(ConfigError, match="no target"):
        sample_scene(spec, "empty", target="cup")
    with pytest.raises(ConfigError, match="'single', 'multi', 'empty'"):
        sample_scene(spec, "crowded")


_BAD = [
    ({"objects": "random"}, "sim.objects: expected one of 'fixed', 'sampled', found 'random'"),
    ({"instance_seeds": [9, 3]}, "sim.instance_seeds: expected [first, end) with first < end, found [9, 3]"),
    ({"randomise": {"clutter": [2, 9]}}, "sim.randomise.clutter: expected a value >= 0 and <= 8, found [2, 9]"),
    ({"randomise": {"table_textures": ["marble"]}}, "sim.randomise.table_textures: expected some of plain"),
    ({"randomise": {"hue_range_deg": [20, 20]}}, "sim.randomise.hue_range_deg: expected two different hues"),
    ({"randomise": {"lightz": True}}, "sim.randomise.lightz: unknown key (did you mean 'lights'?)"),
    ({"randomise": {"light_kelvin": [6000, 3000]}}, "sim.randomise.light_kelvin: expected [low, high] with low < high"),
]


def test_light_temperature_stays_in_its_range() -> None:
    """`light_kelvin` bounds every light's colour temperature, so a warm-light test set holds lights that a
    training set drawn above it never saw: the warm lights are redder than any of the training ones."""
    from drivers.sim.looks import sample_looks

    def red_over_blue(kelvin: tuple[float, float], seed: int) -> list[float]:
        r = SimRandomisation(lights=True, light_kelvin=kelvin)
        looks = sample_looks(r, np.random.default_rng(seed), (0.6, 0.0, 0.0))
        return [lt.diffuse[0] / lt.diffuse[2] for lt in looks.lights]

    warm = [v for s in range(40) for v in red_over_blue((2700.0, 3500.0), s)]
    cool = [v for s in range(40) for v in red_over_blue((3500.0, 7500.0), s)]
    assert min(warm) >= max(cool) - 1e-9  # they meet only at 3500 K itself
    assert np.mean(warm) > 1.3 * np.mean(cool)


@pytest.mark.parametrize(("data", "message"), _BAD)
def test_family_and_randomisation_settings_are_validated(data, message: str) -> None:
    """A bad sim.objects / sim.randomise setting is one ConfigError naming the key as written."""
    with pytest.raises(ConfigError) as info:
        from_data(SimWorldSpec, data, "cell.yaml", "sim")
    assert message in str(info.value)


# ----------------------------------------------------------------------------------------- worlds


def _render(world: SimWorld, **kw):
    try:
        return world.render(W, H, **kw)
    except DeviceError as e:
        if "OpenGL" in str(e):
            pytest.skip(f"no offscreen OpenGL here: {e}")
        raise


@pytest.fixture(scope="module")
def sampled_world():
    w = SimWorld(DESC, SimWorldSpec(objects="sampled"))
    yield w
    w.close()


def _mask_inside_projection(world: SimWorld, masks, model: ObjectModel, T: np.ndarray, k: int) -> None:
    """Instance k's mask lies within the projection of its model's bounding box and spans most of it."""
    K = world.intrinsics(W, H)
    T_cw = np.linalg.inv(world.camera_pose())
    lo, hi = model.bounds_m()
    corners = np.array([[x, y, z, 1.0] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    p = (T_cw @ T @ corners.T)[:3]
    u, v = K.fx_px * p[0] / p[2] + K.cx_px, K.fy_px * p[1] / p[2] + K.cy_px
    rows, cols = np.nonzero(masks.instance_id == k)
    assert len(rows) > 20, model.name
    assert cols.min() >= u.min() - 2 and cols.max() <= u.max() + 2, model.name
    assert rows.min() >= v.min() - 2 and rows.max() <= v.max() + 2, model.name
    assert np.ptp(cols) > 0.5 * np.ptp(u) and np.ptp(rows) > 0.5 * np.ptp(v), model.name


def test_sampled_world_resets_renders_and_rests(sampled_world: SimWorld) -> None:
    """A world of family instances rebuilds itself for each scene: it holds the scene's instances, its
    masks show each where its geometry projects, they rest where placed, and a later fixed-model scene
    brings the fixed models back."""
    w = sampled_world
    for seed in (1, 2):
        scene = sample_scene(w.spec, "multi", n_distractors=(3, 3), seed=seed)
        w.reset(scene, arm_q_rad=w.spec.initial_arm_q_rad, settle_s=1.0)
        models = w.object_models()
        assert list(models) == list(scene.names)
        assert [m.key for m in models.values()] == [p.object.key for p in scene.objects]
        masks = _render(w, rgb=False, depth=False, masks=True).masks
        assert masks.instance_names == ("background", *scene.names)
        poses = w.object_poses()
        for k, p in enumerate(scene.objects, start=1):
            assert np.all(masks.class_id[masks.instance_id == k] == OBJECT_CLASSES.index(p.name))
            _mask_inside_projection(w, masks, p.object, poses[p.name], k)
            assert np.linalg.norm(poses[p.name][:2, 3] - p.T_world_object[:2, 3]) < 0.006, p.name
            assert poses[p.name][2, 2] > 0.99, p.name
    w.reset(Scene.single("cup", 0.45, 0.0))
    assert w.object_model("cup").seed is None and w.object_model("cup").key == "cup"


def test_standing_lipsticks_and_waiters_friends_rest_where_placed() -> None:
    """In a world drawing the "all" shape set, a scene holding a standing lipstick and a waiter's-friend
    corkscrew settles with both where they were put: the lipstick still upright, the corkscrew flat, and the
    masks where their geometry projects."""
    spec = SimWorldSpec(objects="sampled", family_shapes="all")
    scene = next(
        sc for sc in (sample_scene(spec, "multi", target="lipstick", n_distractors=(4, 4), seed=s) for s in range(400))
        if "corkscrew" in sc.names
        and {p.name: p.object.variant for p in sc.objects if p.name in ("lipstick", "corkscrew")}
        == {"lipstick": "standing", "corkscrew": "lever"}
    )
    w = SimWorld(DESC, spec)
    try:
        w.reset(scene, arm_q_rad=spec.initial_arm_q_rad, settle_s=1.0)
        masks = _render(w, rgb=False, depth=False, masks=True).masks
        poses = w.object_poses()
        for k, p in enumerate(scene.objects, start=1):
            _mask_inside_projection(w, masks, p.object, poses[p.name], k)
            assert np.linalg.norm(poses[p.name][:2, 3] - p.T_world_object[:2, 3]) < 0.006, p.name
            assert poses[p.name][2, 2] > 0.99, p.name
    finally:
        w.close()


def test_a_rebuilt_world_renders_like_a_fresh_one(sampled_world: SimWorld) -> None:
    """After recompiling for other instances, the kept OpenGL context renders a scene exactly as a
    world built for it from scratch does (textures, materials and settings carried over)."""
    w = sampled_world
    w.set_object_tint("mouse", (0.5, 1.0, 1.0))
    scene = sample_scene(w.spec, "multi", target="mouse", n_distractors=(2, 2), seed=21)
    w.reset(sample_scene(w.spec, "multi", seed=20), arm_q_rad=w.spec.initial_arm_q_rad)
    _render(w)
    w.reset(scene, arm_q_rad=w.spec.initial_arm_q_rad)
    a = _render(w, masks=True)
    fresh = SimWorld(DESC, w.spec)
    try:
        fresh.set_object_tint("mouse", (0.5, 1.0, 1.0))
        fresh.reset(scene, arm_q_rad=w.spec.initial_arm_q_rad)
        b = _render(fresh, masks=True)
    finally:
        fresh.close()
    assert np.array_equal(a.masks.class_id, b.masks.class_id)
    assert np.abs(a.rgb.astype(int) - b.rgb).max() <= 2
    w.set_object_tint("mouse", (1.0, 1.0, 1.0))


def test_looks_change_the_pixels_not_the_masks_and_go_back() -> None:
    """Table and light randomisation change the image and leave the masks exactly as they were; a
    scene without looks afterwards renders as before (the cell's own table and lights restored)."""
    plain = SimWorldSpec()
    looks = SimWorldSpec(randomise=SimRandomisation(table=True, lights=True))
    w = SimWorld(DESC, plain)
    try:
        scene = sample_scene(plain, "multi", seed=8)
        w.reset(scene, arm_q_rad=plain.initial_arm_q_rad)
        before = _render(w, masks=True)
        for seed in (8, 9, 10):
            dressed = sample_scene(looks, "multi", seed=seed)
            w.reset(dataclasses.replace(scene, looks=dressed.looks), arm_q_rad=plain.initial_arm_q_rad)
            r = _render(w, masks=True)
            assert np.array_equal(r.masks.class_id, before.masks.class_id), seed
            assert np.abs(r.rgb.astype(float) - before.rgb).mean() > 8.0, seed
            active = sum(light.active for light in dressed.looks.lights)
            assert int(w.model.light_active.sum()) == active
        w.reset(scene, arm_q_rad=plain.initial_arm_q_rad)
        after = _render(w, masks=True)
        assert np.abs(after.rgb.astype(int) - before.rgb).max() <= 2
        assert int(w.model.light_active.sum()) == 2
    finally:
        w.close()


def test_camera_and_intrinsics_jitter_move_the_view_and_its_truth_together() -> None:
    """With camera-pose and intrinsics jitter, the world's camera pose and intrinsics change within
    their bounds, and masks still lie where those project the objects (labels follow the view)."""
    r = SimRandomisation(camera_pose=True, intrinsics=True, principal_fraction=0.03)
    spec = SimWorldSpec(randomise=r)
    base = camera_pose(spec)
    w = SimWorld(DESC, spec)
    try:
        moved = 0
        for seed in range(4):
            scene = sample_scene(spec, "multi", n_distractors=(2, 2), seed=seed)
            w.reset(scene, arm_q_rad=spec.initial_arm_q_rad)
            T = w.camera_pose()
            dz, ddep, dyaw, roll = scene.looks.camera_jitter
            assert T[2, 3] - base[2, 3] == pytest.approx(dz, abs=1e-9) and abs(dz) <= 0.05
            dep = math.degrees(math.asin(-T[2, 2])) - math.degrees(math.asin(-base[2, 2]))
            assert dep == pytest.approx(ddep, abs=1e-6) and abs(ddep) <= 5.0
            assert abs(dyaw) <= 3.0 and abs(roll) <= 3.0
            K = w.intrinsics(W, H)
            fx, fy, px, py = scene.looks.intrinsics_jitter
            f0 = (H / 2) / math.tan(math.radians(w.camera_fovy_deg()) / 2)
            assert K.fx_px == pytest.approx(f0 * fx) and abs(fx - 1) <= 0.04 and abs(fy / fx - 1) <= 0.005
            assert K.cx_px == pytest.approx((W - 1) / 2 + px * W) and abs(py) <= 0.03
            masks = _render(w, rgb=False, depth=False, masks=True).masks
            for k, (name, T_obj) in enumerate(w.object_poses().items(), start=1):
                _mask_inside_projection(w, masks, w.object_model(name), T_obj, k)
            moved += abs(px * W) > 1.0
        assert moved >= 2
        w.reset(Scene.single("cup", 0.45, 0.0))
        assert np.allclose(w.camera_pose(), base) and w.intrinsics(W, H).cx_px == (W - 1) / 2
    finally:
        w.close()


def test_clutter_is_background_in_the_masks() -> None:
    """Clutter bodies show in the image with instance ids of their own and class id 0; in an 'empty'
    scene every pixel is background although clutter is seen; objects keep their class ids."""
    spec = SimWorldSpec(objects="sampled", randomise=SimRandomisation(clutter=(3, 3)))
    w = SimWorld(DESC, spec)
    try:
        scene = sample_scene(spec, "multi", n_distractors=(2, 2), seed=3)
        assert len(scene.clutter) == 3
        w.reset(scene, arm_q_rad=spec.initial_arm_q_rad)
        masks = _render(w, rgb=False, depth=False, masks=True).masks
        n = len(scene.objects)
        assert masks.instance_names == ("background", *scene.names, *(c.name for c in scene.clutter))
        seen = 0
        for k in range(n + 1, n + 4):
            px = masks.instance_id == k
            seen += px.sum() > 20
            assert np.all(masks.class_id[px] == 0)
        assert seen >= 2
        for k, name in enumerate(scene.names, start=1):
            assert np.all(masks.class_id[masks.instance_id == k] == OBJECT_CLASSES.index(name))
        assert set(w.object_poses()) == set(scene.names)
        empty = sample_scene(spec, "empty", seed=5)
        w.reset(empty, arm_q_rad=spec.initial_arm_q_rad)
        masks = _render(w, rgb=False, depth=False, masks=True).masks
        assert masks.class_id.max() == 0 and masks.instance_id.max() > 0 and w.object_poses() == {}
    finally:
        w.close()


def test_synthetic_data_from_families_and_randomisation(tmp_path) -> None:
    """`write_synthetic` from a sampled, randomised world: identities name#seed from the instance range,
    'none' for empty images (masks all background, no rectangles), synth.txt records the settings,
    and labelled images have rectangles of their own instance."""
    import cv2

    from perception.datasets.synth import write_synthetic

    spec = SimWorldSpec(
        objects="sampled", instance_seeds=(7000, 7100), randomise=SimRandomisation.everything(clutter=(0, 2))
    )
    w = SimWorld(DESC, spec)
    try:
        try:
            stats = write_synthetic(
                w, tmp_path, n_images=6, scene_mode="multi", seed=2, width_px=160, height_px=120, progress=False,
                empty_fraction=0.35,
            )
        except DeviceError as e:
            if "OpenGL" in str(e):
                pytest.skip(f"no offscreen OpenGL here: {e}")
            raise
    finally:
        w.close()
    lines = (tmp_path / "objects.txt").read_text().split("\n")
    entries = dict(line.split() for line in lines if line)
    assert len(entries) == 6 and stats.images == 6 and stats.positives > 0
    empties = [k for k, v in entries.items() if v == "none"]
    assert 0 < len(empties) < 6
    for key, ident in entries.items():
        mask = cv2.imread(str(tmp_path / "01" / f"{key}mask.png"), cv2.IMREAD_UNCHANGED)
        rects = (tmp_path / "01" / f"{key}cpos.txt").read_text().split()
        if ident == "none":
            assert mask.max() == 0 and not rects
        else:
            name, seed = ident.split("#")
            assert name in OBJECT_NAMES and 7000 <= int(seed) < 7100
            assert (mask == OBJECT_CLASSES.index(name)).any() and rects
    text = (tmp_path / "synth.txt").read_text()
    assert "objects: sampled" in text and "instance_seeds: 7000:7100" in text and "empty_fraction: 0.35" in text
