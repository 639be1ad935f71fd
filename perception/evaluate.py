"""Evaluation of a grasp detector on a dataset of `Sample`s: the paper's tables plus OCID-style scores.

Per (image, ground-truth class) pair (OCID_grasp's protocol, and Cornell's image-wise one when an
image shows one object): the prediction is the highest-confidence grasp whose centre lies on that
class in the predicted segmentation (`GraspDetector.detect` keeps exactly that one per class; with
attention it comes from that class's own attention pass). It is correct when its angle differs by
less than the angle threshold (mod 180 deg) from, and its Jaccard exceeds the threshold with, some
ground-truth grasp of that class. A class absent from the prediction counts as a miss.

Reported: ``accuracy`` (J 0.25 / 30 deg, over pairs), ``image_accuracy`` (an image counts when all
its pairs are correct: the image-wise figure used for validation), ``accuracy_jaccard`` at Jaccard
0.20/0.25/0.30/0.35 (angle 30, Table III), ``accuracy_angle`` at 10/20/30 deg (Jaccard 0.25,
Table IV), ``per_class_accuracy``, segmentation ``miou`` (classes present in truth or prediction,
background included) and ``miou_objects`` (background left out), ``latency_ms_median`` of
`GraspDetector.detect` (None when not measured).

Object-wise: when the detector knows the object instances it was trained on (``training_objects``,
recorded by `cell train`) and the dataset names each image's object (objects.txt), ``by_instance``
gives the image-wise accuracy separately over images of ``seen`` and of ``unseen`` instances; the
unseen figure is the object-wise one (instances never shown in training).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from cell.core.errors import PerceptionError
from perception.detector import GraspDetector
from perception.grasp import GraspRect
from perception.metrics import (
    ANGLE_THRESHOLDS_DEG,
    JACCARD_THRESHOLDS,
    accuracy_table,
    mean_iou,
    rectangle_match,
    segmentation_confusion,
)
from perception.model import AttentionGraspNet
from perception.targets import class_grasps

__all__ = ["evaluate"]

log = logging.getLogger(__name__)


def evaluate(
    detector_or_model: GraspDetector | AttentionGraspNet,
    dataset: Any,
    *,
    class_names: Sequence[str] | None = None,
    device: str | torch.device = "cpu",
    progress: bool = False,
    measure_latency: bool = True,
    max_images: int | None = None,
) -> dict[str, Any]:
    """Evaluate on every image of ``dataset`` (or the first ``max_images``); see the module docstring.

    A bare model is wrapped in a `GraspDetector` with ``class_names`` (default: the dataset's).
    Returns a dict of plain floats/ints (``per_class_accuracy`` maps class name -> accuracy; each
    threshold dict maps a formatted threshold, e.g. ``"0.25"`` or ``"30"``, to an accuracy).
    """
    names = list(class_names) if class_names is not None else list(getattr(dataset, "class_names", []))
    if isinstance(detector_or_model, GraspDetector):
        det = detector_or_model
        if names and names != det.class_names:
            raise PerceptionError(f"dataset classes {names} differ from the detector's {det.class_names}")
    else:
        net = getattr(detector_or_model, "module", detector_or_model)
        if not names:
            raise PerceptionError(
                "evaluate needs class_names for a bare model (or a dataset with class_names)"
            )
        det = GraspDetector(net, names, device=device)
    n_classes = len(det.class_names)
    n = len(dataset) if max_images is None else min(len(dataset), int(max_images))
    if n == 0:
        raise PerceptionError("evaluate got an empty dataset")

    pairs: list[tuple[GraspRect | None, list[GraspRect]]] = []
    pair_classes: list[int] = []
    image_ok: list[bool] = []
    seen_set = set(det.info.get("training_objects") or [])
    by_instance_ok: dict[str, list[bool]] = {"seen": [], "unseen": []}
    instance_of = dataset.object_id if seen_set and getattr(dataset, "has_object_ids", False) else None
    confusion = np.zeros((n_classes, n_classes), np.int64)
    any_mask = False
    latencies_ms: list[float] = []
    for i in tqdm(range(n), desc="evaluate", disable=not progress, leave=False):
        s = dataset[i]
        t0 = time.perf_counter()
        detections, labels = det.detect_with_labels(s.image)
        dt_ms = 1000.0 * (time.perf_counter() - t0)
        if measure_latency and i > 0:  # the first call pays one-off allocation costs
            latencies_ms.append(dt_ms)
        if getattr(s, "has_mask", True):
            confusion += segmentation_confusion(labels, s.mask, n_classes)
            any_mask = True
        by_pred = {det.class_names.index(d.class_name): d for d in detections}
        truths = class_grasps(s, n_classes)
        ok_all = True
        for c, gts in sorted(truths.items()):
            d = by_pred.get(c)
            pred = None if d is None else d.grasp
            pairs.append((pred, gts))
            pair_classes.append(c)
            ok_all &= pred is not None and rectangle_match(pred, gts, 0.25, 30.0)
        if truths:
            image_ok.append(ok_all)
            if instance_of is not None:
                by_instance_ok["seen" if instance_of(i) in seen_set else "unseen"].append(ok_all)
    if not pairs:
        raise PerceptionError("evaluate found no ground-truth grasp owned by an object class in the dataset")

    table = accuracy_table(pairs, JACCARD_THRESHOLDS, ANGLE_THRESHOLDS_DEG)
    correct = [p is not None and rectangle_match(p, g, 0.25, 30.0) for p, g in pairs]
    per_class: dict[str, float] = {}
    for c in sorted(set(pair_classes)):
        hits = [ok for ok, pc in zip(correct, pair_classes, strict=True) if pc == c]
        per_class[det.class_names[c]] = float(np.mean(hits))
    result = {
        "accuracy": float(np.mean(correct)),
        "image_accuracy": float(np.mean(image_ok)) if image_ok else 0.0,
        "accuracy_jaccard": {f"{t:.2f}": float(v) for t, v in table["jaccard"].items()},
        "accuracy_angle": {f"{t:g}": float(v) for t, v in table["angle"].items()},
        "per_class_accuracy": per_class,
        "miou": mean_iou(confusion) if any_mask else math.nan,
        "miou_objects": mean_iou(confusion, include_background=False) if any_mask else math.nan,
        "latency_ms_median": float(np.median(latencies_ms)) if latencies_ms else None,
        "n_images": n,
        "n_pairs": len(pairs),
    }
    if instance_of is not None:
        result["by_instance"] = {
            k: {"images": len(v), "image_accuracy": float(np.mean(v)) if v else math.nan}
            for k, v in by_instance_ok.items()
        }
    log.info(
        "evaluated %d images / %d pairs: accuracy %.4f, image accuracy %.4f, mIoU %.4f",
        n,
        len(pairs),
        result["accuracy"],
        result["image_accuracy"],
        result["miou"],
    )
    return result
