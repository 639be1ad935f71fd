"""The no-learning baseline: the mask's centroid, closing across its short axis, and its place in `evaluate`."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from perception.baseline import JAW_FACTOR, OPENING_FACTOR, mask_grasp
from perception.datasets.common import Sample
from perception.evaluate import evaluate
from perception.grasp import GraspRect
from perception.metrics import angle_diff_deg
from perception.model import build_model

CLASSES = ["background", "pen", "box"]

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _bar(h: int, w: int, cx: float, cy: float, angle_deg: float, length: float, thickness: float) -> np.ndarray:
    """A filled bar (bool mask) whose long axis lies at angle_deg (counter-clockwise on screen)."""
    m = np.zeros((h, w), np.uint8)
    box = GraspRect(cx, cy, math.radians(angle_deg), length, thickness)  # its geometry only
    cv2.fillPoly(m, [np.round(box.corners()).astype(np.int32)], 1)
    return m.astype(bool)


@pytest.mark.parametrize("angle_deg", [0.0, 30.0, -65.0, 90.0])
def test_baseline_closes_across_a_bar_at_its_centre(angle_deg: float) -> None:
    """On a 70 px long bar the baseline grasp sits at the bar's centre, closes across it (angle + 90 deg) and
    opens OPENING_FACTOR times the mask's thickness (its area over its length), plates JAW_FACTOR of that."""
    bar = _bar(90, 120, 60.0, 45.0, angle_deg, 70.0, 12.0)
    g = mask_grasp(bar)
    assert (g.x, g.y) == pytest.approx((60.0, 45.0), abs=0.6)
    assert angle_diff_deg(g.angle_deg, angle_deg + 90.0) < 2.0
    assert g.opening_px == pytest.approx(bar.sum() / 70.0 * OPENING_FACTOR, rel=0.1)
    assert g.jaw_px == pytest.approx(g.opening_px * JAW_FACTOR)


def test_baseline_of_an_empty_or_one_pixel_mask() -> None:
    """An empty mask has no baseline grasp; a single pixel gets a small one on that pixel."""
    m = np.zeros((8, 8), bool)
    assert mask_grasp(m) is None
    m[3, 5] = True
    g = mask_grasp(m)
    assert (g.x, g.y) == (5.0, 3.0) and g.opening_px > 0


class _Samples(list):
    class_names = CLASSES


def test_evaluate_reports_the_baseline_beside_the_network() -> None:
    """On images whose true grasps close across each bar, `evaluate` scores the baseline 100 % at every
    threshold; with the true grasps along the bars instead, 0 %. The network's own figures stand apart."""
    rng = np.random.default_rng(0)
    across, along = _Samples(), _Samples()
    for i in range(4):
        h, w = 64, 96
        mask = np.zeros((h, w), np.uint8)
        gts_across, gts_along = [], []
        for c, cx in ((1, 28.0), (2, 68.0)):
            a = float(rng.uniform(-80, 80))
            bar = _bar(h, w, cx, 32.0, a, 40.0, 10.0)
            mask[bar] = c
            gts_across.append(GraspRect(cx, 32.0, math.radians(a + 90.0), 14.0, 7.0))
            gts_along.append(GraspRect(cx, 32.0, math.radians(a), 14.0, 7.0))
        image = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
        for out, gts in ((across, gts_across), (along, gts_along)):
            out.append(Sample(image=image, mask=mask, grasps=gts, grasp_classes=[1, 2], key=f"i{i}"))
    torch.manual_seed(0)
    model = build_model({"n_classes": 3, "backbone": "mobilenet_v2", "width": 0.25}).eval()
    good = evaluate(model, across, measure_latency=False)["baseline"]
    assert good["accuracy"] == 1.0 and good["image_accuracy"] == 1.0 and good["n_pairs"] == 8
    assert set(good["accuracy_jaccard"].values()) == {1.0} and good["per_class_accuracy"] == {"pen": 1.0, "box": 1.0}
    bad = evaluate(model, along, measure_latency=False)
    assert bad["baseline"]["accuracy"] == 0.0
    assert set(bad) >= {"accuracy", "false_detections", "baseline", "recall"}


def test_baseline_needs_masks() -> None:
    """Images without a mask give no baseline (None), not a made-up figure."""
    s = Sample(image=np.zeros((32, 32, 3), np.uint8), mask=np.zeros((32, 32), np.uint8),
               grasps=[GraspRect(16, 16, 0, 8, 4)], grasp_classes=[0], has_mask=False)
    data = _Samples([s])
    data.class_names = ["background", "object"]
    torch.manual_seed(0)
    model = build_model({"n_classes": 2, "backbone": "mobilenet_v2", "width": 0.25}).eval()
    res = evaluate(model, data, measure_latency=False)
    assert res["baseline"] is None and res["false_detections"]["images"] == 0
