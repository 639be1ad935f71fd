"""Next-best grasps for re-planning: ranked by logit, on the class, and apart from each other."""

import math

import torch

from perception.targets import best_grasp_on_class, ranked_grasps_on_class


def _decoded(xs, ys, logits):
    n = len(xs)
    return {
        "x": torch.tensor(xs, dtype=torch.float32), "y": torch.tensor(ys, dtype=torch.float32),
        "logit": torch.tensor(logits, dtype=torch.float32), "score": torch.sigmoid(torch.tensor(logits)),
        "angle_rad": torch.zeros(n), "opening_px": torch.full((n,), 10.0), "jaw_px": torch.full((n,), 4.0),
    }


def test_ranked_grasps_are_best_first_on_the_class_and_separated():
    """Cells off the class are skipped, near-duplicates of a better cell too, and the first equals the best."""
    labels = torch.zeros((20, 20), dtype=torch.long)
    labels[:, :10] = 1
    dec = _decoded([2, 3, 8, 15, 5], [5, 5, 5, 5, 15], [5.0, 4.0, 3.0, 9.0, 2.0])
    ranked = ranked_grasps_on_class(dec, labels, 1, k=3, min_separation_px=4.0)
    assert [(r.x, r.y) for _, r in ranked] == [(2, 5), (8, 5), (5, 15)]  # (15, 5) is off the class; (3, 5) too close
    scores = [s for s, _ in ranked]
    assert scores == sorted(scores, reverse=True)
    best = best_grasp_on_class(dec, labels, 1)
    assert best is not None and math.isclose(best[0], ranked[0][0]) and best[1] == ranked[0][1]
    assert ranked_grasps_on_class(dec, labels, 2, k=3) == []
