"""The paper's loss: L = L_seg + 0.5 * (L_reg + L_angle + L_score).

* ``L_seg``: pixel-wise cross-entropy of the segmentation logits (ignore label 255). With
  ``seg_object_weight`` w > 1 a pixel of an object counts w times a background pixel (the weighted
  mean): objects cover a few percent of a table-top image, and at w = 1 the loss is mostly the
  background's, so that on varied scenes the object classes are learnt slowly. With
  ``seg_hard_fraction`` f < 1 only the hardest f of the known pixels in the batch (those with the
  largest cross-entropy, per process under torchrun) are averaged, the bootstrapped cross-entropy:
  the easy pixels, most of the table and the middle of well-recognised objects, drop out, and the
  pixels that are mistaken or nearly so (clutter or a patterned table taken for an object, thin
  objects, edges) make up the loss. Unlike an object weight it does not favour calling a pixel an
  object. With both, the kept pixels are averaged with the object weight.
* ``L_reg``: smooth-L1 on the four regression channels (dx, dy, log opening, log jaw), mean over
  positive cells.
* ``L_angle``: cross-entropy on the 19 angle classes, mean over positive cells. Classes 0 (-90 deg)
  and 18 (+90 deg) are the same physical grasp, so for a target in either the probability of the
  two is pooled (``-log(p0 + p18)``); elsewhere it is the plain cross-entropy.
* ``L_score``: cross-entropy of the graspable score (binary, on the logit), balanced: the mean over
  positive cells and the mean over negative cells are averaged, as positives are ~1 % of cells.
  With ``split_negatives`` the negatives are split in two: cells on the target object (the
  attention mask) and the rest, and the three means are averaged. Behind the attention the cells off
  the object see blanked features and are trivially negative; pooled with them, the negatives that
  matter (a corkscrew's worm, the gap between two handles) carry almost no weight.

A term with no cells to average over (no positive cell in the batch) is 0 and keeps the graph.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as nnf

from cell.core.errors import PerceptionError

__all__ = ["GRASP_WEIGHT", "IGNORE_INDEX", "angle_cross_entropy", "grasp_net_loss"]

GRASP_WEIGHT = 0.5  # the paper's weight of the grasp terms against the segmentation term
IGNORE_INDEX = 255  # segmentation label that contributes no loss (unknown / no mask)


def angle_cross_entropy(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Per-sample angle loss with the first and last class pooled. logits (N, K), target (N,) -> (N,)."""
    logp = nnf.log_softmax(logits.float(), dim=1)
    k = logits.shape[1]
    picked = logp.gather(1, target[:, None]).squeeze(1)
    pooled = torch.logsumexp(torch.stack([logp[:, 0], logp[:, k - 1]], dim=1), dim=1)
    at_end = (target == 0) | (target == k - 1)
    return -torch.where(at_end, pooled, picked)


def _balanced_bce(
    logits: torch.Tensor, target: torch.Tensor, on_object: torch.Tensor | None = None
) -> torch.Tensor:
    bce = nnf.binary_cross_entropy_with_logits(logits.float(), target.float(), reduction="none")
    pos = target > 0.5
    groups = (pos, ~pos) if on_object is None else (pos, ~pos & on_object, ~pos & ~on_object)
    terms = []
    for sel in groups:
        if bool(sel.any()):
            terms.append(bce[sel].mean())
    if not terms:
        return logits.sum() * 0.0
    return torch.stack(terms).mean()


def grasp_net_loss(
    outputs: dict[str, torch.Tensor],
    targets: dict[str, torch.Tensor],
    *,
    grasp_weight: float = GRASP_WEIGHT,
    split_negatives: bool = False,
    seg_object_weight: float = 1.0,
    seg_hard_fraction: float = 1.0,
) -> tuple[torch.Tensor, dict[str, float]]:
    """Total loss and its parts (as floats, for logging).

    outputs: the model's forward dict (``seg_logits`` (B, K, H, W), ``grasp_offsets`` (B, 4, h, w),
    ``angle_logits`` (B, A, h, w), ``score_logits`` (B, 1, h, w)).
    targets: ``mask`` (B, H, W) long (255 = ignore), ``score`` (B, h, w) float, ``offsets``
    (B, 4, h, w) float, ``angle`` (B, h, w) long (-1 off positives); with ``split_negatives`` also
    ``attention_mask`` (B, H, W) {0, 1} (a cell is on the object when any of its pixels is).
    """
    if not 0.0 < seg_hard_fraction <= 1.0:
        raise PerceptionError(f"seg_hard_fraction must be in (0, 1], got {seg_hard_fraction}")
    seg_target = targets["mask"].long()
    known = seg_target != IGNORE_INDEX
    if bool(known.any()) and (seg_hard_fraction < 1.0 or seg_object_weight != 1.0):
        per_pixel = nnf.cross_entropy(
            outputs["seg_logits"].float(), seg_target, ignore_index=IGNORE_INDEX, reduction="none"
        )[known]
        weight = torch.where(seg_target > 0, float(seg_object_weight), 1.0)[known]
        if seg_hard_fraction < 1.0:
            k = max(1, math.ceil(seg_hard_fraction * per_pixel.numel()))
            hardest = torch.topk(per_pixel.detach(), k, sorted=False).indices
            per_pixel, weight = per_pixel[hardest], weight[hardest]
        l_seg = (per_pixel * weight).sum() / weight.sum()
    elif bool(known.any()):
        l_seg = nnf.cross_entropy(outputs["seg_logits"].float(), seg_target, ignore_index=IGNORE_INDEX)
    else:
        l_seg = outputs["seg_logits"].sum() * 0.0
    pos = targets["score"] > 0.5  # (B, h, w)
    if bool(pos.any()):
        pred_off = outputs["grasp_offsets"].permute(0, 2, 3, 1)[pos]  # (P, 4)
        true_off = targets["offsets"].permute(0, 2, 3, 1)[pos]
        l_reg = nnf.smooth_l1_loss(pred_off.float(), true_off.float())
        ang_logits = outputs["angle_logits"].permute(0, 2, 3, 1)[pos]  # (P, A)
        l_ang = angle_cross_entropy(ang_logits, targets["angle"][pos]).mean()
    else:
        l_reg = outputs["grasp_offsets"].sum() * 0.0
        l_ang = outputs["angle_logits"].sum() * 0.0
    on_object = None
    if split_negatives:
        if "attention_mask" not in targets:
            raise PerceptionError("split_negatives needs the batch's attention_mask")
        h, w = targets["score"].shape[-2:]
        att = targets["attention_mask"].float()[:, None]
        stride = math.ceil(att.shape[-1] / w)
        on_object = nnf.max_pool2d(att, stride, stride, ceil_mode=True)[:, 0, :h, :w] > 0.5
    l_score = _balanced_bce(outputs["score_logits"][:, 0], targets["score"], on_object)
    total = l_seg + grasp_weight * (l_reg + l_ang + l_score)
    parts = {
        "seg": float(l_seg.detach()),
        "reg": float(l_reg.detach()),
        "angle": float(l_ang.detach()),
        "score": float(l_score.detach()),
        "total": float(total.detach()),
    }
    return total, parts
