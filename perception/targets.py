"""Ground-truth encoding of grasp rectangles per grid cell, its inverse, and grasp ownership.

The grasp head works on a grid of cells of ``stride`` pixels (8 at C3/F3, 16 at C4); cell (i, j)
covers rows ``[i*s, (i+1)*s)`` and columns ``[j*s, (j+1)*s)``, its centre is ``((j+0.5)*s, (i+0.5)*s)``.

Encoding (regression targets are per positive cell):

* ``dx = x / s - (j + 0.5)``, ``dy = y / s - (i + 0.5)``: grasp centre minus cell centre, in strides.
  Not clamped to the cell: neighbouring cells also predict the same grasp (see below), so the
  offsets can exceed +-0.5.
* ``log(opening_px / size_ref_px)``, ``log(jaw_px / size_ref_px)``: log sizes against a fixed
  reference, so the regression is scale-balanced and the decoded size is always positive.
* angle class ``round((theta_deg + 90) / 10)`` (`GraspRect.angle_class`).
* graspable = 1.

Positive cells of a grasp: the cell holding its centre, plus every cell whose centre lies inside
the rectangle shrunk by ``positive_fraction`` about its centre (GG-CNN marks the centre third of a
rectangle as graspable in the same spirit). A single positive cell per grasp gave a 1:1000
imbalance and a head that fires nowhere; the shrunk rectangle keeps positives on the object. A
cell claimed by several grasps takes the one whose centre is nearest (in strides).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np
import torch

from perception.grasp import N_ANGLE_CLASSES, GraspRect

__all__ = [
    "POSITIVE_FRACTION",
    "best_grasp_on_class",
    "class_grasps",
    "decode_grasp_maps",
    "encode_grasps",
    "grasp_owners",
    "grid_size",
    "ranked_grasps_on_class",
]

POSITIVE_FRACTION = 0.5  # share of opening and jaw width (about the centre) whose cells are positive
_MIN_SIZE_PX = 1.0  # sizes below this are clamped before the log


def grid_size(height: int, width: int, stride: int) -> tuple[int, int]:
    """Cells (h, w) covering an image of (height, width) pixels: ceil division, as the model crops."""
    return math.ceil(height / stride), math.ceil(width / stride)


def encode_grasps(
    grasps: Sequence[GraspRect],
    *,
    height: int,
    width: int,
    stride: int,
    size_ref_px: float,
    n_angle_classes: int = N_ANGLE_CLASSES,
    positive_fraction: float = POSITIVE_FRACTION,
) -> dict[str, np.ndarray]:
    """Encode grasps into per-cell targets for an image of (height, width) pixels.

    Returns, with (h, w) = `grid_size`:
    ``score`` (h, w) float32 {0, 1}; ``offsets`` (4, h, w) float32 (zeros off positives);
    ``angle`` (h, w) int64 class, -1 off positives; ``positive`` (h, w) bool.
    Grasps whose centre falls outside the image are skipped.
    """
    h, w = grid_size(height, width, stride)
    score = np.zeros((h, w), np.float32)
    offsets = np.zeros((4, h, w), np.float32)
    angle = np.full((h, w), -1, np.int64)
    best_dist = np.full((h, w), np.inf)
    cy, cx = np.meshgrid((np.arange(h) + 0.5) * stride, (np.arange(w) + 0.5) * stride, indexing="ij")
    for g in grasps:
        if not (0.0 <= g.x < width and 0.0 <= g.y < height):
            continue
        # Cell-centre coordinates in the grasp's frame (along closing, along plate).
        d = g.closing_dir()
        p = g.plate_dir()
        rx, ry = cx - g.x, cy - g.y
        u = rx * d[0] + ry * d[1]
        v = rx * p[0] + ry * p[1]
        inside = (np.abs(u) <= 0.5 * positive_fraction * g.opening_px) & (
            np.abs(v) <= 0.5 * positive_fraction * g.jaw_px
        )
        ci, cj = min(int(g.y // stride), h - 1), min(int(g.x // stride), w - 1)
        inside[ci, cj] = True
        dist = np.hypot(rx, ry) / stride
        take = inside & (dist < best_dist)
        if not take.any():
            continue
        best_dist[take] = dist[take]
        score[take] = 1.0
        offsets[0][take] = (g.x - cx[take]) / stride
        offsets[1][take] = (g.y - cy[take]) / stride
        offsets[2][take] = math.log(max(g.opening_px, _MIN_SIZE_PX) / size_ref_px)
        offsets[3][take] = math.log(max(g.jaw_px, _MIN_SIZE_PX) / size_ref_px)
        angle[take] = g.angle_class(n_angle_classes)
    return {"score": score, "offsets": offsets, "angle": angle, "positive": score > 0}


def decode_grasp_maps(
    offsets: torch.Tensor,
    angle_logits: torch.Tensor,
    score_logits: torch.Tensor,
    *,
    stride: int,
    size_ref_px: float,
) -> dict[str, torch.Tensor]:
    """Inverse of `encode_grasps` for one image's network output, every cell at once.

    offsets (4, h, w), angle_logits (n_angle, h, w), score_logits (h, w) -> flat (h*w,) tensors
    ``x``, ``y`` (pixels), ``angle_rad``, ``opening_px``, ``jaw_px``, ``score`` (sigmoid) and
    ``logit`` (the score before the sigmoid, which ranks cells whose sigmoid rounds to 1.0).
    """
    n_angle, h, w = angle_logits.shape
    ii, jj = torch.meshgrid(
        torch.arange(h, device=offsets.device, dtype=offsets.dtype),
        torch.arange(w, device=offsets.device, dtype=offsets.dtype),
        indexing="ij",
    )
    off = offsets.float()
    x = (jj + 0.5 + off[0]) * stride
    y = (ii + 0.5 + off[1]) * stride
    # Clamp the log sizes: an untrained head may emit huge values, exp() would overflow.
    opening = torch.exp(off[2].clamp(-10.0, 10.0)) * size_ref_px
    jaw = torch.exp(off[3].clamp(-10.0, 10.0)) * size_ref_px
    k = angle_logits.max(0).indices.float()
    angle = torch.deg2rad(k * (180.0 / (n_angle - 1)) - 90.0)
    return {
        "x": x.reshape(-1),
        "y": y.reshape(-1),
        "angle_rad": angle.reshape(-1),
        "opening_px": opening.reshape(-1),
        "jaw_px": jaw.reshape(-1),
        "score": torch.sigmoid(score_logits.float()).reshape(-1),
        "logit": score_logits.float().reshape(-1),
    }


def ranked_grasps_on_class(
    decoded: dict[str, torch.Tensor], labels: torch.Tensor, class_id: int, k: int = 1, min_separation_px: float = 4.0
) -> list[tuple[float, GraspRect]]:
    """The `k` highest-scoring decoded grasps whose centre pixel is labelled ``class_id`` in ``labels``
    (H, W), best first, each centre at least `min_separation_px` from those ranked above it (so that the
    next-best grasp is another grasp, not the neighbouring cell's copy of the best).

    Cells are ranked by their logit (``decoded["logit"]``): a trained head saturates the sigmoid of
    many cells to exactly 1.0 in float32, and ranking those by probability would pick the first in
    raster order instead of the most confident. Returns [(score, GraspRect)], empty when no grasp centre
    lies on that class.
    """
    H, W = labels.shape
    x, y = decoded["x"], decoded["y"]
    # Pixel centres sit at integer coordinates (`perception.datasets.common.class_at` rounds too).
    col = torch.floor(x + 0.5).long()
    row = torch.floor(y + 0.5).long()
    inside = (col >= 0) & (col < W) & (row >= 0) & (row < H)
    on = torch.zeros_like(inside)
    on[inside] = labels[row[inside], col[inside]] == class_id
    if not bool(on.any()):
        return []
    rank = torch.where(on, decoded["logit"], torch.full_like(decoded["logit"], -math.inf))
    order = torch.argsort(rank, descending=True)[: int(on.sum())]
    out: list[tuple[float, GraspRect]] = []
    for i in order.tolist():
        if len(out) >= k:
            break
        xi, yi = float(x[i]), float(y[i])
        if any(math.hypot(xi - r.x, yi - r.y) < min_separation_px for _, r in out):
            continue
        rect = GraspRect(xi, yi, float(decoded["angle_rad"][i]), float(decoded["opening_px"][i]),
                         float(decoded["jaw_px"][i]))
        out.append((float(decoded["score"][i]), rect))
    return out


def best_grasp_on_class(
    decoded: dict[str, torch.Tensor], labels: torch.Tensor, class_id: int
) -> tuple[float, GraspRect] | None:
    """The highest-scoring decoded grasp whose centre pixel is labelled ``class_id`` (see
    `ranked_grasps_on_class`); None when no grasp centre lies on that class."""
    ranked = ranked_grasps_on_class(decoded, labels, class_id, 1)
    return ranked[0] if ranked else None


def grasp_owners(
    mask: np.ndarray, grasps: Sequence[GraspRect], classes: Sequence[int] | None = None
) -> list[int]:
    """The class owning each grasp: the mask class at its centre (the paper's rule).

    ``classes`` are owners already known (e.g. `Sample.grasp_classes`); an entry > 0 is kept. A
    grasp whose centre lies on background (a mug handle, a mask a pixel short) goes to the class
    covering most of its rectangle, else to the only object class in the image; 0 if neither exists.
    """
    H, W = mask.shape[:2]
    present = [int(c) for c in np.unique(mask) if c != 0]
    owners = []
    for n, g in enumerate(grasps):
        known = int(classes[n]) if classes is not None and n < len(classes) else 0
        if known > 0:
            owners.append(known)
            continue
        col, row = math.floor(g.x + 0.5), math.floor(g.y + 0.5)
        c = int(mask[row, col]) if 0 <= row < H and 0 <= col < W else 0
        if c == 0:
            c = _majority_class_under(mask, g)
        if c == 0 and len(present) == 1:
            c = present[0]
        owners.append(c)
    return owners


def _majority_class_under(mask: np.ndarray, g: GraspRect) -> int:
    """Most frequent non-zero mask class inside the rectangle (0 if none)."""
    H, W = mask.shape[:2]
    poly = np.round(g.corners()).astype(np.int32).reshape(-1, 1, 2)
    inside = np.zeros((H, W), np.uint8)
    cv2.fillPoly(inside, [poly], 1)
    vals = mask[inside.astype(bool)]
    vals = vals[vals != 0]
    if vals.size == 0:
        return 0
    return int(np.bincount(vals.astype(np.int64)).argmax())


def class_grasps(sample: Any, n_classes: int) -> dict[int, list[GraspRect]]:
    """Ground-truth grasps of a `Sample` grouped by owning class (> 0); unowned grasps are left out.

    Ownership follows `grasp_owners`. A sample without a mask (``has_mask=False``) in a two-class
    setup (background + one object class) gives every grasp to class 1.
    """
    if not getattr(sample, "has_mask", True):
        return {1: list(sample.grasps)} if n_classes == 2 and sample.grasps else {}
    owners = grasp_owners(sample.mask, sample.grasps, sample.grasp_classes)
    out: dict[int, list[GraspRect]] = {}
    for g, c in zip(sample.grasps, owners, strict=True):
        if 0 < c < n_classes:
            out.setdefault(c, []).append(g)
    return out
