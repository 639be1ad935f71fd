"""GraspRect conventions and the evaluation metrics, tested by invariants and analytic cases."""

from __future__ import annotations

import itertools
import math

import cv2
import numpy as np
import pytest

from cell.core.errors import PerceptionError
from perception.grasp import GraspRect, normalize_angle_rad, rects_from_array, rects_to_array
from perception.metrics import (
    accuracy_table,
    angle_diff_deg,
    jaccard,
    mean_iou,
    per_class_iou,
    rectangle_match,
    segmentation_confusion,
)


def _random_rects(n: int, seed: int = 0) -> list[GraspRect]:
    rng = np.random.default_rng(seed)
    return [
        GraspRect(
            rng.uniform(50, 600),
            rng.uniform(50, 400),
            rng.uniform(-4, 4),
            rng.uniform(5, 80),
            rng.uniform(5, 40),
        )
        for _ in range(n)
    ]


# --- GraspRect ---------------------------------------------------------------------------------------
def test_angle_normalised_to_half_open_range():
    """Angles are stored in [-pi/2, pi/2): +pi/2 becomes -pi/2, a turn of pi changes nothing."""
    assert GraspRect(0, 0, math.pi / 2, 1, 1).angle_rad == pytest.approx(-math.pi / 2)
    assert GraspRect(0, 0, 0.3 + math.pi, 1, 1).angle_rad == pytest.approx(0.3)
    for a in np.linspace(-10, 10, 101):
        n = normalize_angle_rad(a)
        assert -math.pi / 2 <= n < math.pi / 2


def test_invalid_values_raise():
    """NaN fields or negative sizes raise PerceptionError naming the values."""
    with pytest.raises(PerceptionError, match="finite"):
        GraspRect(float("nan"), 0, 0, 1, 1)
    with pytest.raises(PerceptionError, match=">= 0"):
        GraspRect(0, 0, 0, -1, 1)


def test_corners_round_trip():
    """from_corners(r.corners()) returns r for random rectangles."""
    for r in _random_rects(50):
        back = GraspRect.from_corners(r.corners())
        np.testing.assert_allclose(back.to_array(), r.to_array(), atol=1e-9)


def test_corner_order_convention_closing_first():
    """Corners follow the common Cornell reading: p0-p1 runs along the closing line (length opening_px),
    p1-p2 along a jaw plate (length jaw_px)."""
    r = GraspRect(100.0, 50.0, math.radians(30), opening_px=40.0, jaw_px=10.0)
    p = r.corners()
    assert np.linalg.norm(p[1] - p[0]) == pytest.approx(40.0)
    assert np.linalg.norm(p[2] - p[1]) == pytest.approx(10.0)
    closing = (p[1] - p[0]) / 40.0
    assert float(np.dot(closing, r.closing_dir())) == pytest.approx(1.0)


def test_closing_direction_counter_clockwise_on_screen():
    """A positive angle turns the closing direction up on screen (towards smaller rows)."""
    d = GraspRect(0, 0, math.radians(45), 1, 1).closing_dir()
    np.testing.assert_allclose(d, [math.sqrt(0.5), -math.sqrt(0.5)], atol=1e-12)
    # A horizontal Cornell rectangle: first edge along x (closing, 40 px), second vertical (plate) -> angle 0.
    r = GraspRect.from_corners([[10, 10], [50, 10], [50, 20], [10, 20]])
    assert (r.x, r.y, r.angle_rad, r.opening_px, r.jaw_px) == pytest.approx((30, 15, 0, 40, 10))
    # A zero-opening rectangle still has a closing direction: the normal of its plate edge.
    z = GraspRect.from_corners([[10, 10], [10, 10], [10, 30], [10, 30]])
    assert (z.opening_px, z.jaw_px, z.angle_deg) == pytest.approx((0, 20, 0))


def test_from_corners_rejects_nan_and_bad_shapes():
    """from_corners raises PerceptionError on NaN corners or a shape other than (4, 2)."""
    with pytest.raises(PerceptionError):
        GraspRect.from_corners([[0, 0], [1, float("nan")], [1, 1], [0, 1]])
    with pytest.raises(PerceptionError):
        GraspRect.from_corners([[0, 0], [1, 0], [1, 1]])


def test_angle_class_mapping():
    """class = round((theta_deg + 90) / 10), 0-based: -90 -> 0, 0 -> 9, 85 -> 18; halves round up."""
    cases = {-90: 0, -85: 1, -84.9: 1, -5: 9, 0: 9, 4.9: 9, 5: 10, 30: 12, 84: 17, 85: 18, 89.9: 18}
    for deg, k in cases.items():
        assert GraspRect(0, 0, math.radians(deg), 1, 1).angle_class() == k, deg
    assert GraspRect.angle_from_class(9) == pytest.approx(0.0)
    assert GraspRect.angle_from_class(0) == pytest.approx(-math.pi / 2)
    for k in range(18):
        assert GraspRect(0, 0, GraspRect.angle_from_class(k), 1, 1).angle_class() == k
    # Class 18 (+90 deg) is the same grasp as class 0 once normalised.
    assert GraspRect(0, 0, GraspRect.angle_from_class(18), 1, 1).angle_class() == 0
    with pytest.raises(PerceptionError):
        GraspRect.angle_from_class(19)


def test_transformed_rotation_scale_translation():
    """A cv2 rotation by +phi adds phi to the angle, scale multiplies sizes, translation moves the centre."""
    r = GraspRect(100.0, 80.0, math.radians(10), 30.0, 12.0)
    M = cv2.getRotationMatrix2D((100.0, 80.0), 25.0, 2.0)
    M[:, 2] += (5.0, -7.0)
    t = r.transformed(M)
    assert (t.x, t.y) == pytest.approx((105.0, 73.0))
    assert t.angle_deg == pytest.approx(35.0)
    assert (t.opening_px, t.jaw_px) == pytest.approx((60.0, 24.0))
    # The transformed corners are the transformed polygon.
    pts = np.c_[r.corners(), np.ones(4)] @ M.T
    assert jaccard(t, pts) == pytest.approx(1.0, abs=1e-9)


def test_array_round_trip():
    """to_array/from_array and the list helpers are inverse."""
    rects = _random_rects(5)
    arr = rects_to_array(rects)
    assert arr.shape == (5, 5)
    assert rects_from_array(arr) == rects
    assert GraspRect.from_array(rects[0].to_array()) == rects[0]
    assert rects_to_array([]).shape == (0, 5)


# --- Jaccard ------------------------------------------------------------------------------------------
def test_jaccard_identical_is_one():
    """Identical rectangles have Jaccard 1.0."""
    for r in _random_rects(30):
        assert jaccard(r, r) == pytest.approx(1.0, abs=1e-12)


def test_jaccard_symmetric():
    """jaccard(a, b) == jaccard(b, a) for overlapping random pairs."""
    rng = np.random.default_rng(1)
    for a in _random_rects(30, seed=2):
        b = GraspRect(a.x + rng.uniform(-20, 20), a.y + rng.uniform(-20, 20), rng.uniform(-2, 2), 40, 20)
        assert jaccard(a, b) == pytest.approx(jaccard(b, a), abs=1e-12)


def test_jaccard_half_offset_squares_exact():
    """Two equal squares offset by half a side share 1/3 of their union, to 1e-9, at any common rotation."""
    for ang in (0.0, 0.3, math.pi / 4, -1.2):
        a = GraspRect(50.0, 50.0, ang, 10.0, 10.0)
        d = a.closing_dir() * 5.0
        b = GraspRect(50.0 + d[0], 50.0 + d[1], ang, 10.0, 10.0)
        assert abs(jaccard(a, b) - 1.0 / 3.0) < 1e-9


def test_jaccard_square_and_rotated_copy_exact():
    """A square and its 45 deg turn about the same centre overlap in an octagon of area 2(sqrt2 - 1)a^2."""
    a = GraspRect(0.0, 0.0, 0.0, 2.0, 2.0)
    b = GraspRect(0.0, 0.0, math.pi / 4, 2.0, 2.0)
    inter = 2 * (math.sqrt(2) - 1) * 4.0
    assert abs(jaccard(a, b) - inter / (8.0 - inter)) < 1e-9


def test_jaccard_contained_and_disjoint():
    """A rectangle inside another gives the area ratio; disjoint or edge-touching ones give 0."""
    big = GraspRect(0.0, 0.0, 0.4, 20.0, 10.0)
    small = GraspRect(0.0, 0.0, 0.4, 10.0, 5.0)
    assert abs(jaccard(big, small) - 0.25) < 1e-9
    assert jaccard(big, GraspRect(500.0, 0.0, 0.0, 20.0, 10.0)) == 0.0
    assert jaccard(GraspRect(0, 0, 0, 10, 10), GraspRect(10, 0, 0, 10, 10)) == pytest.approx(0.0, abs=1e-12)


def test_jaccard_invariant_under_common_motion():
    """Moving both rectangles by the same rotation and translation keeps their Jaccard."""
    M = cv2.getRotationMatrix2D((320.0, 240.0), 37.0, 1.0)
    M[:, 2] += (11.0, -3.0)
    rects = _random_rects(20, seed=5)
    for a, b in itertools.pairwise(rects):
        b = GraspRect(a.x + 7, a.y - 4, b.angle_rad, b.opening_px, b.jaw_px)
        assert jaccard(a.transformed(M), b.transformed(M)) == pytest.approx(jaccard(a, b), abs=1e-9)


def test_jaccard_zero_area():
    """A degenerate (zero-area) rectangle has Jaccard 0 with anything, itself included."""
    z = GraspRect(0.0, 0.0, 0.0, 0.0, 10.0)
    assert jaccard(z, z) == 0.0


# --- angle rule and rectangle metric ------------------------------------------------------------------
def test_angle_diff_wraps_at_180():
    """Angle differences are modulo 180 deg: 89 vs -89 is 2 deg, 0 vs 180 is 0, 10 vs 100 is 90."""
    assert angle_diff_deg(89, -89) == pytest.approx(2.0)
    assert angle_diff_deg(0, 180) == pytest.approx(0.0)
    assert angle_diff_deg(10, 100) == pytest.approx(90.0)
    a = GraspRect(0, 0, math.radians(89), 1, 1)
    b = GraspRect(0, 0, math.radians(-89), 1, 1)
    assert angle_diff_deg(a, b) == pytest.approx(2.0)


def test_rectangle_match_thresholds():
    """A match needs angle < 30 deg and Jaccard > 0.25 against some truth; the wrap at 90 deg counts."""
    truth = GraspRect(100, 100, math.radians(88), 40, 20)
    near = GraspRect(102, 101, math.radians(-80), 40, 20)  # 12 deg away through the wrap
    assert rectangle_match(near, [truth])
    assert not rectangle_match(GraspRect(100, 100, math.radians(88 - 31), 40, 20), [truth])
    assert not rectangle_match(GraspRect(300, 300, math.radians(88), 40, 20), [truth])
    assert rectangle_match(GraspRect(300, 300, 0, 40, 20), [truth, GraspRect(300, 300, 0.1, 40, 20)])
    assert not rectangle_match(near, [])
    # Half-offset squares: Jaccard 1/3 passes 0.25 but not 0.35.
    a, b = GraspRect(0, 0, 0, 10, 10), GraspRect(5, 0, 0, 10, 10)
    assert rectangle_match(a, [b], min_jaccard=0.25)
    assert not rectangle_match(a, [b], min_jaccard=0.35)


def test_accuracy_table():
    """accuracy_table counts hits per Jaccard threshold (at 30 deg) and per angle threshold (at 0.25)."""
    t = GraspRect(0, 0, 0, 10, 10)
    results = [
        (t, [t]),  # perfect
        (GraspRect(5, 0, 0, 10, 10), [t]),  # Jaccard 1/3
        (GraspRect(0, 0, math.radians(15), 10, 10), [t]),  # 15 deg off, large overlap
        (None, [t]),  # no prediction
    ]
    table = accuracy_table(results)
    assert table["n"] == 4
    assert table["jaccard"] == pytest.approx({0.20: 0.75, 0.25: 0.75, 0.30: 0.75, 0.35: 0.5})
    assert table["angle"] == pytest.approx({10.0: 0.5, 20.0: 0.75, 30.0: 0.75})


# --- segmentation -------------------------------------------------------------------------------------
def test_segmentation_confusion_and_miou():
    """Confusion rows are truth, columns prediction; mIoU ignores absent classes and ignore labels."""
    gt = np.array([[0, 0, 1, 1], [0, 0, 1, 255]])
    pred = np.array([[0, 1, 1, 1], [0, 0, 0, 3]])
    c = segmentation_confusion(pred, gt, 4)
    assert c.shape == (4, 4) and c.sum() == 7
    assert c[0, 0] == 3 and c[0, 1] == 1 and c[1, 1] == 2 and c[1, 0] == 1
    iou = per_class_iou(c)
    assert iou[0] == pytest.approx(3 / 5) and iou[1] == pytest.approx(2 / 4)
    assert np.isnan(iou[2]) and np.isnan(iou[3])
    assert mean_iou(c) == pytest.approx((3 / 5 + 2 / 4) / 2)
    assert mean_iou(c, include_background=False) == pytest.approx(0.5)
    assert math.isnan(mean_iou(np.zeros((3, 3))))
    with pytest.raises(PerceptionError):
        segmentation_confusion(pred, gt[:1], 4)
