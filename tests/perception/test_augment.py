"""Augmentation: rectangles follow the pixels through crops and rotations."""

from __future__ import annotations

import inspect
import math

import numpy as np
import pytest

from cell.core.errors import PerceptionError
from perception.augment import (
    ROTATIONS_DEG,
    augment_views,
    color_jitter,
    crop,
    crop_origin,
    depth_effects,
    random_augment,
    rotate,
    sensor_effects,
)
from perception.datasets.common import Sample
from perception.grasp import GraspRect


def _sample(h: int = 120, w: int = 160, depth: bool = True) -> Sample:
    """A sample with a white square at (90, 50) under grasp 0 and two more grasps near the centre."""
    img = np.zeros((h, w, 3), dtype=np.uint8)
    img[48:53, 88:93] = 255
    mask = np.zeros((h, w), dtype=np.uint8)
    mask[40:80, 60:100] = 2
    mask[40:60, 86:95] = 5
    grasps = [
        GraspRect(90.0, 50.0, 0.3, 20.0, 8.0),
        GraspRect(80.0, 60.0, -1.0, 30.0, 10.0),
        GraspRect(75.0, 62.0, 1.4, 12.0, 6.0),
    ]
    d = np.full((h, w), 0.7, dtype=np.float32) if depth else None
    return Sample(
        image=img, mask=mask, grasps=grasps, grasp_classes=[5, 2, 2], depth_m=d, key="01/pcd0100r.png"
    )


def test_rotate_back_restores_rectangles():
    """rotate(rotate(s, a), -a) returns the rectangles within 1e-6 for every paper angle."""
    s = _sample()
    for a in ROTATIONS_DEG:
        back = rotate(rotate(s, a), -a)
        assert len(back.grasps) == 3 and back.grasp_classes == [5, 2, 2]
        for g0, g1 in zip(s.grasps, back.grasps, strict=True):
            np.testing.assert_allclose(g1.to_array(), g0.to_array(), atol=1e-6)


def test_rotate_adds_angle_and_moves_pixels_with_rectangles():
    """A +20 deg rotation adds 20 deg to each angle, and the white square stays under its grasp centre."""
    s = _sample()
    for a in (20.0, 90.0, -130.0):
        r = rotate(s, a)
        for g0, g1 in zip(s.grasps, r.grasps, strict=True):
            assert math.degrees(g1.angle_rad - g0.angle_rad) % 180 == pytest.approx(a % 180, abs=1e-9)
        ys, xs = np.nonzero(r.image[..., 0] > 128)
        assert (xs.mean(), ys.mean()) == pytest.approx((r.grasps[0].x, r.grasps[0].y), abs=0.75)
        assert set(np.unique(r.mask)) <= {0, 2, 5}  # nearest neighbour: no blended ids
        assert r.mask[round(r.grasps[0].y), round(r.grasps[0].x)] == 5
        # Uncovered corners read NaN depth, the content keeps its value.
        assert np.isnan(r.depth_m[0, 0]) and r.depth_m[round(r.grasps[0].y), round(r.grasps[0].x)] == 0.7


def test_rotate_drops_rectangles_leaving_the_image():
    """A rectangle whose centre rotates out of the image is dropped together with its class."""
    grasps = [GraspRect(2.0, 60.0, 0, 10, 5), GraspRect(80, 60, 0, 10, 5)]
    s = _sample().replace(grasps=grasps, grasp_classes=[0, 2])
    r = rotate(s, 90)  # (2, 60) goes to row ~ -18 in a 120x160 image
    assert len(r.grasps) == 1 and r.grasp_classes == [2]


def test_crop_math():
    """480x480 crops of 480x640 start at x = 80 / 0 / 160 (centre/left/right); pixels and rectangles agree."""
    assert crop_origin((480, 640), 480, "center") == (80, 0)
    assert crop_origin((480, 640), 480, "left") == (0, 0)
    assert crop_origin((480, 640), 480, "right") == (160, 0)
    assert crop_origin((480, 640), (400, 300), "center") == (170, 40)
    s = _sample(h=120, w=160)
    for where, x0 in (("center", 20), ("left", 0), ("right", 40)):
        c = crop(s, 120, where)
        np.testing.assert_array_equal(c.image, s.image[:, x0 : x0 + 120])
        np.testing.assert_array_equal(c.mask, s.mask[:, x0 : x0 + 120])
        assert c.grasps[0].x == pytest.approx(90.0 - x0) and c.grasps[0].y == pytest.approx(50.0)
        assert c.grasps[0].angle_rad == s.grasps[0].angle_rad
    with pytest.raises(PerceptionError, match="where"):
        crop(s, 100, "top")


def test_crop_drops_outside_and_pads_small_images():
    """Crops drop rectangles whose centre falls outside and pad images smaller than the window."""
    s = _sample()
    c = crop(s, (40, 40), "left")  # columns 0..39, rows 40..79
    assert c.grasps == [] and c.grasp_classes == []
    big = crop(s, (130, 170), "center")
    assert big.image.shape == (130, 170, 3)
    assert big.grasps[0].x == pytest.approx(95.0) and big.grasps[0].y == pytest.approx(55.0)
    assert np.isnan(big.depth_m[0, 0]) and big.mask[0, 0] == 0


def test_augment_views_lazy_54_views():
    """augment_views is a generator of 3 crops x 18 rotations, each of the requested size."""
    s = _sample(depth=False)
    gen = augment_views(s, size=120)
    assert inspect.isgenerator(gen)
    first = next(gen)
    assert first.key == "01/pcd0100r.png#center@0" and first.image.shape == (120, 120, 3)
    rest = list(gen)
    assert len(rest) == 53
    keys = {v.key for v in [first, *rest]}
    assert len(keys) == 54 and "01/pcd0100r.png#right@340" in keys
    for v in rest:
        assert all(-0.5 <= g.x < 119.5 and -0.5 <= g.y < 119.5 for g in v.grasps)


def test_color_jitter():
    """color_jitter keeps shape and dtype, is reproducible per seed, and is the identity at strength 0."""
    img = np.random.default_rng(0).integers(0, 256, size=(30, 40, 3), dtype=np.uint8)
    a = color_jitter(img, np.random.default_rng(1))
    b = color_jitter(img, np.random.default_rng(1))
    assert a.shape == img.shape and a.dtype == np.uint8
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, img)
    np.testing.assert_array_equal(color_jitter(img, np.random.default_rng(1), strength=0.0), img)
    with pytest.raises(PerceptionError):
        color_jitter(img.astype(np.float32), np.random.default_rng(0))


def test_random_augment():
    """random_augment gives a view of the requested size, reproducible for a seed, rectangles inside."""
    s = _sample()
    a = random_augment(s, 100, np.random.default_rng(7))
    b = random_augment(s, 100, np.random.default_rng(7))
    assert a.image.shape == (100, 100, 3) and a.mask.shape == (100, 100)
    assert a.key == b.key and a.grasps == b.grasps
    np.testing.assert_array_equal(a.image, b.image)
    assert all(-0.5 <= g.x < 99.5 and -0.5 <= g.y < 99.5 for g in a.grasps)


def test_sensor_effects_change_pixels_not_geometry() -> None:
    """Another camera's effects: deterministic by seed, the image's size and type kept, its look changed
    (white balance, exposure, noise, blur, JPEG), and the rectangles and mask untouched by random_augment."""
    rng = np.random.default_rng(1)
    img = (rng.random((64, 80, 3)) * 200 + 20).astype(np.uint8)
    a = sensor_effects(img, np.random.default_rng(7))
    assert a.shape == img.shape and a.dtype == np.uint8
    assert np.array_equal(a, sensor_effects(img, np.random.default_rng(7)))
    changed = [np.abs(sensor_effects(img, np.random.default_rng(s)).astype(int) - img).mean() for s in range(20)]
    assert min(changed) > 0.5
    # Channel gains differ: a grey image does not stay grey.
    grey = np.full((32, 32, 3), 128, np.uint8)
    tints = [sensor_effects(grey, np.random.default_rng(s)).reshape(-1, 3).mean(0) for s in range(10)]
    assert max(float(np.ptp(t)) for t in tints) > 5.0
    with pytest.raises(PerceptionError, match="uint8 RGB"):
        sensor_effects(img.astype(np.float32), rng)

    s = _sample()
    plain = random_augment(s, 64, np.random.default_rng(3))
    real = random_augment(s, 64, np.random.default_rng(3), sensor=True)
    assert np.array_equal(plain.mask, real.mask) and plain.grasps == real.grasps
    assert not np.array_equal(plain.image, real.image)


def test_depth_effects_leave_holes_at_edges_and_noise() -> None:
    """Depth holes come in blobs and where the depth jumps (more there than elsewhere); noise grows with
    range; what is left stays near the true depth."""
    d = np.full((96, 96), 0.7, np.float32)
    d[30:60, 30:60] = 0.62  # an 8 cm tall box
    edge = np.zeros(d.shape, bool)
    edge[28:62, 28:62] = True
    edge[32:58, 32:58] = False
    at_edge, elsewhere = [], []
    for seed in range(30):
        out = depth_effects(d, np.random.default_rng(seed))
        assert out.shape == d.shape and out.dtype == np.float32
        holes = np.isnan(out)
        at_edge.append(holes[edge].mean())
        elsewhere.append(holes[~edge].mean())
        assert np.nanmax(np.abs(out - d)) < 0.02
    assert np.mean(at_edge) > 3 * np.mean(elsewhere) > 0
    assert np.array_equal(depth_effects(d, np.random.default_rng(4)), depth_effects(d, np.random.default_rng(4)),
                          equal_nan=True)
