"""Evaluation metrics: the rectangle metric (exact Jaccard of rotated rectangles + angle rule) and mIoU.

The Jaccard index is computed on the exact polygons: the intersection of two convex quadrilaterals
by Sutherland-Hodgman clipping, areas by the shoelace formula. No raster, so results do not depend on
a pixel grid and agree with the analytic value to float precision.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import numpy as np

from cell.core.errors import PerceptionError
from perception.grasp import GraspRect

__all__ = [
    "ANGLE_THRESHOLDS_DEG",
    "JACCARD_THRESHOLDS",
    "accuracy_table",
    "angle_diff_deg",
    "clip_convex",
    "jaccard",
    "mean_iou",
    "per_class_iou",
    "polygon_area",
    "rectangle_match",
    "segmentation_confusion",
]

JACCARD_THRESHOLDS = (0.20, 0.25, 0.30, 0.35)  # the paper's Table III
ANGLE_THRESHOLDS_DEG = (10.0, 20.0, 30.0)  # the paper's Table IV


def polygon_area(pts: np.ndarray) -> float:
    """Signed shoelace area of a polygon given as an (N, 2) array; positive for the x-to-y turning sense."""
    p = np.asarray(pts, dtype=np.float64)
    if len(p) < 3:
        return 0.0
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def clip_convex(subject: np.ndarray, clip: np.ndarray) -> np.ndarray:
    """Intersection of a polygon with a convex polygon (Sutherland-Hodgman); returns (M, 2), M may be 0.

    Both polygons may have either winding; the clip polygon is re-oriented internally.
    """
    out = [tuple(p) for p in np.asarray(subject, dtype=np.float64)]
    c = np.asarray(clip, dtype=np.float64)
    if polygon_area(c) < 0:
        c = c[::-1]
    n = len(c)
    for i in range(n):
        if not out:
            break
        ax, ay = c[i]
        bx, by = c[(i + 1) % n]
        ex, ey = bx - ax, by - ay

        def side(p: tuple[float, float], ax=ax, ay=ay, ex=ex, ey=ey) -> float:
            # > 0: left of the directed edge a->b, i.e. inside for a positively wound clip polygon.
            return ex * (p[1] - ay) - ey * (p[0] - ax)

        inp = out
        out = []
        m = len(inp)
        for j in range(m):
            cur = inp[j]
            prev = inp[j - 1]
            s_cur, s_prev = side(cur), side(prev)
            if s_cur >= 0:
                if s_prev < 0:
                    t = s_prev / (s_prev - s_cur)
                    out.append((prev[0] + t * (cur[0] - prev[0]), prev[1] + t * (cur[1] - prev[1])))
                out.append(cur)
            elif s_prev >= 0:
                t = s_prev / (s_prev - s_cur)
                out.append((prev[0] + t * (cur[0] - prev[0]), prev[1] + t * (cur[1] - prev[1])))
    return np.array(out, dtype=np.float64).reshape(-1, 2)


def _as_corners(r: GraspRect | np.ndarray) -> np.ndarray:
    if isinstance(r, GraspRect):
        return r.corners()
    a = np.asarray(r, dtype=np.float64)
    if a.shape != (4, 2):
        raise PerceptionError(f"jaccard needs GraspRect or (4, 2) corner arrays, got shape {a.shape}")
    return a


def jaccard(a: GraspRect | np.ndarray, b: GraspRect | np.ndarray) -> float:
    """Exact area(a & b) / area(a | b) of two rotated rectangles (GraspRect or (4, 2) corners).

    0.0 when the union has no area.
    """
    pa, pb = _as_corners(a), _as_corners(b)
    area_a, area_b = abs(polygon_area(pa)), abs(polygon_area(pb))
    inter = abs(polygon_area(clip_convex(pa, pb)))
    union = area_a + area_b - inter
    if union <= 0.0:
        return 0.0
    return float(min(max(inter / union, 0.0), 1.0))


def angle_diff_deg(a: float | GraspRect, b: float | GraspRect) -> float:
    """Smallest difference between two grasp angles modulo 180 deg, in [0, 90].

    Floats are angles in degrees; a GraspRect contributes its ``angle_deg``.
    """
    da = a.angle_deg if isinstance(a, GraspRect) else float(a)
    db = b.angle_deg if isinstance(b, GraspRect) else float(b)
    d = abs(da - db) % 180.0
    return min(d, 180.0 - d)


def rectangle_match(
    pred: GraspRect,
    truths: Iterable[GraspRect],
    min_jaccard: float = 0.25,
    max_angle_deg: float = 30.0,
) -> bool:
    """The rectangle metric: some truth has angle difference < max_angle_deg and Jaccard > min_jaccard."""
    return any(angle_diff_deg(pred, t) < max_angle_deg and jaccard(pred, t) > min_jaccard for t in truths)


def accuracy_table(
    results: Iterable[tuple[GraspRect | None, Sequence[GraspRect]]],
    jaccard_thresholds: Sequence[float] = JACCARD_THRESHOLDS,
    angle_thresholds_deg: Sequence[float] = ANGLE_THRESHOLDS_DEG,
    base_jaccard: float = 0.25,
    base_angle_deg: float = 30.0,
) -> dict:
    """Grasp accuracy over a set of (top prediction, ground truths) pairs, one pair per image.

    Returns ``{"n": int, "jaccard": {thr: acc}, "angle": {thr_deg: acc}}`` with accuracies in [0, 1]:
    ``"jaccard"`` varies the Jaccard threshold at ``base_angle_deg`` (the paper's Table III),
    ``"angle"`` varies the angle threshold at ``base_jaccard`` (Table IV). A missing prediction
    (None) counts as a miss. Each (pred, truth) pair is measured once and re-thresholded.
    """
    jaccard_thresholds = tuple(float(t) for t in jaccard_thresholds)
    angle_thresholds_deg = tuple(float(t) for t in angle_thresholds_deg)
    hits_j = dict.fromkeys(jaccard_thresholds, 0)
    hits_a = dict.fromkeys(angle_thresholds_deg, 0)
    n = 0
    for pred, truths in results:
        n += 1
        if pred is None or not truths:
            continue
        pairs = [(jaccard(pred, t), angle_diff_deg(pred, t)) for t in truths]
        for thr in jaccard_thresholds:
            if any(j > thr and d < base_angle_deg for j, d in pairs):
                hits_j[thr] += 1
        for thr in angle_thresholds_deg:
            if any(j > base_jaccard and d < thr for j, d in pairs):
                hits_a[thr] += 1
    denom = max(n, 1)
    return {
        "n": n,
        "jaccard": {thr: hits_j[thr] / denom for thr in jaccard_thresholds},
        "angle": {thr: hits_a[thr] / denom for thr in angle_thresholds_deg},
    }


def segmentation_confusion(pred: np.ndarray, gt: np.ndarray, n_classes: int) -> np.ndarray:
    """(n_classes, n_classes) int64 confusion matrix, rows = ground truth, columns = prediction.

    Pixels whose ground truth or prediction is outside 0..n_classes-1 (e.g. an ignore label 255)
    are not counted.
    """
    p = np.asarray(pred).astype(np.int64).reshape(-1)
    g = np.asarray(gt).astype(np.int64).reshape(-1)
    if p.shape != g.shape:
        raise PerceptionError(
            f"segmentation_confusion needs equal shapes, got pred {np.shape(pred)} and gt {np.shape(gt)}"
        )
    if n_classes < 1:
        raise PerceptionError(f"segmentation_confusion needs n_classes >= 1, got {n_classes}")
    keep = (p >= 0) & (p < n_classes) & (g >= 0) & (g < n_classes)
    idx = g[keep] * n_classes + p[keep]
    return np.bincount(idx, minlength=n_classes * n_classes).reshape(n_classes, n_classes).astype(np.int64)


def per_class_iou(confusion: np.ndarray) -> np.ndarray:
    """(C,) IoU per class = TP / (TP + FP + FN); NaN for a class absent from both prediction and truth."""
    c = np.asarray(confusion, dtype=np.float64)
    tp = np.diag(c)
    denom = c.sum(axis=0) + c.sum(axis=1) - tp
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = np.where(denom > 0, tp / np.where(denom > 0, denom, 1.0), np.nan)
    return iou


def mean_iou(confusion: np.ndarray, include_background: bool = True) -> float:
    """Mean IoU over classes present in the prediction or the truth (absent classes ignored).

    Returns NaN when no class is present. ``include_background=False`` leaves class 0 out.
    """
    iou = per_class_iou(confusion)
    if not include_background:
        iou = iou[1:]
    present = iou[~np.isnan(iou)]
    if present.size == 0:
        return math.nan
    return float(present.mean())
