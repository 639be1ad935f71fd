"""Calibrated detection scores: the presence threshold chosen on held-out images.

Without a threshold the detector reports every class its segmentation finds, and an untrained-for
scene (a real photo, a table of another colour, an object in an unseen tint) makes it report objects
that are not there. The threshold is chosen on held-out images with ground-truth masks: a detection of
a class the mask does not hold is a false detection. `choose_threshold` takes the smallest threshold at
which there are at most ``max_false_per_100_images`` (default 1) false detections per 100 images
overall, and per class per 100 images that do not hold that class -- the smallest, so that as many
true objects as possible are still reported (the recall before and after is recorded beside it).

The score thresholded is a detection's presence (`Detection.presence`): the mean probability the segmentation gives
its class over its mask, combined with the crop verifier's probabilities when the checkpoint has one
(`perception.verifier`; by the detector's presence rule, `perception.detector`). The grasp score cannot serve: on
the shipped checkpoint's held-out scenes false detections (mostly an object in an unseen tint labelled as another
class) had grasp scores as high as true ones, so a grasp-score threshold meeting the target kept under 10 % of the
true objects, while the presence of false detections stayed below that of nearly every true one.

One threshold serves every class. Thresholds per class were tried on the family checkpoint's
held-out scenes and not kept: chosen on 200 images to the same target (the largest recall for at most
1 false detection per 100 images), they let 5-6 false detections per 100 images through on 400 other
images of the same kind (the single threshold: 1-2), because each class's threshold then sits just
above the few false detections of that class that the choice happened to see.

Other scores were measured on the family checkpoint and not kept either (chosen on fam-val-mixed2 to the
same target, figures on the novel-instance sets): the median, 90th percentile or maximum of the class
probability over the mask; the mean over its largest blob, or over the object blob it wins by summed
probability; the area or the count of confident pixels; the grasp score; the mask's height above the
table around it. None gained more than about 4 points of accuracy at the target on any set. The thin
classes' true objects are sure to be objects (background probability about 0.05) but split between
look-alike classes (a stapler about 0.66 stapler and 0.24 spectacle case). About three quarters of the
false detections then lay on the table, two thirds of those screwdrivers: a sliver the network painted
along the right edge of every 320x240 frame, an edge it had never seen without padding after it
(`perception.model` now always pads). With that gone, the false detections that set the threshold are
mostly one class taken for another on a real object (a spectacle case called a mouse or a stapler, a
stapler called a spectacle case), with presences as high as the thin classes' true objects. A logistic
regression over some twenty of the features above (fit on another held-out set's detections) gained 4-7
points on the multi-object sets but let 1.33 false detections per 100 images through on two of them, so
it was not kept either: the model's class separation, not the score, sets the gap. With a crop verifier,
fusing the segmentation's mean class distribution over the mask with the verifier's (their product,
normalised over the classes) instead of multiplying the detected class's two probabilities lost 1.9
points on the set the threshold is chosen on while gaining 4.8 on the other, so the product stayed then;
with the segmentation averaged with the mirror image's it led on all three choice sets at every
false-detection rate measured, and the family checkpoint ships it (the ``normalised`` presence rule).

`cell train` chooses it on its validation split at the end of training and stores it in the best
checkpoint (``detection``); `cell eval --set-threshold` chooses it on another data set and stores it.
`GraspDetector` drops detections below it; a checkpoint without one reports every detection.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch

from cell.core.errors import PerceptionError
from perception.detector import GraspDetector
from perception.evaluate import Collected, as_detector, collect, false_detections, kept
from perception.model import AttentionGraspNet

__all__ = ["MAX_FALSE_PER_100_IMAGES", "ScoreCalibration", "calibrate_scores", "choose_threshold"]

log = logging.getLogger(__name__)

MAX_FALSE_PER_100_IMAGES = 1.0  # the target: a scene without the class gives no detection of it


@dataclass(frozen=True)
class ScoreCalibration:
    """A chosen presence threshold and what it does on the images it was chosen on."""

    presence_threshold: float | None  # None: no false detection at any presence, nothing to drop
    max_false_per_100_images: float
    images: int  # images with a ground-truth mask the choice was made on
    false_per_100_images: float  # at the threshold
    false_per_100_images_before: float  # with every detection reported
    worst_class: str | None  # the class with the most false detections per 100 images without it, at the threshold
    worst_class_per_100_images: float
    recall: float  # share of (image, object) pairs still detected at the threshold
    recall_before: float
    data: str = ""  # what it was chosen on (a folder, "validation split")
    seg_flip: bool = False  # chosen on detections segmented with the mirror image, which the detector then uses
    presence_rule: str = "product"  # chosen on presences combined so (`GraspDetector.presence_rule`)

    def to_dict(self) -> dict[str, Any]:
        """Plain values for the checkpoint's ``detection`` entry."""
        return asdict(self)

    def describe(self) -> str:
        """One line: the threshold, the false-detection rate before and after it, the recall kept."""
        t = "none needed" if self.presence_threshold is None else f"{self.presence_threshold:.3f}"
        return (
            f"presence threshold {t} on {self.images} images: false detections {self.false_per_100_images_before:.2f}"
            f" -> {self.false_per_100_images:.2f} per 100 images (target <= {self.max_false_per_100_images:g}), "
            f"recall {self.recall_before * 100:.1f}% -> {self.recall * 100:.1f}%"
        )


def _worst(fd: dict[str, Any]) -> tuple[str | None, float]:
    rates = [(v["per_100_images"], k) for k, v in fd["per_class"].items() if v["images_without"]]
    if not rates:
        return None, math.nan
    rate, name = max(rates)
    return name, rate


def _recall(collected: Collected, threshold: float | None) -> float:
    names = collected.class_names
    hit = total = 0
    for r in collected.records:
        found = {names.index(d.class_name) for d in kept(r, threshold)}
        total += len(r.truths)
        hit += sum(c in found for c in r.truths)
    return hit / total if total else math.nan


def choose_threshold(
    collected: Collected, max_false_per_100_images: float = MAX_FALSE_PER_100_IMAGES, data: str = ""
) -> ScoreCalibration:
    """The smallest presence threshold meeting the false-detection target on a `collect` pass (see the
    module docstring). PerceptionError when no image has a ground-truth mask, or none lacks a class."""
    if not max_false_per_100_images >= 0:
        raise PerceptionError(f"max false detections per 100 images must be >= 0, got {max_false_per_100_images}")
    names = collected.class_names
    scored = [r for r in collected.records if r.present is not None]
    if not scored:
        raise PerceptionError(
            "choosing a presence threshold needs images with ground-truth masks (pcdNNNNmask.png); this data has none"
        )
    n_classes = len(names)
    without = np.zeros(n_classes, np.int64)
    false_presence: list[float] = []
    false_class: list[int] = []
    for r in scored:
        for c in range(1, n_classes):
            without[c] += c not in r.present
        for d in r.detections:
            c = names.index(d.class_name)
            if c not in r.present:
                false_presence.append(d.presence)
                false_class.append(c)
    if not without[1:].any():
        raise PerceptionError(
            "choosing a presence threshold needs images that lack some class (to count false detections); every "
            "image here holds every class"
        )
    values = np.asarray(false_presence, np.float64)
    classes = np.asarray(false_class, np.int64)
    allowed_total = max_false_per_100_images * len(scored) / 100.0
    allowed = max_false_per_100_images * without / 100.0  # (K,)

    def meets(t: float) -> bool:
        keep = values >= t
        per_class = np.bincount(classes[keep], minlength=n_classes)
        return keep.sum() <= allowed_total and bool(np.all(per_class[1:] <= allowed[1:]))

    threshold: float | None = None
    if not meets(-math.inf):
        # Candidates: just above each false detection's presence, smallest first; the highest always meets it.
        for v in np.unique(values):
            t = float(np.nextafter(v, math.inf))
            if meets(t):
                threshold = t
                break
    before = false_detections(collected, None)
    after = false_detections(collected, threshold)
    worst, worst_rate = _worst(after)
    cal = ScoreCalibration(
        presence_threshold=threshold,
        max_false_per_100_images=float(max_false_per_100_images),
        images=len(scored),
        false_per_100_images=after["per_100_images"],
        false_per_100_images_before=before["per_100_images"],
        worst_class=worst,
        worst_class_per_100_images=worst_rate,
        recall=_recall(collected, threshold),
        recall_before=_recall(collected, None),
        data=data,
        seg_flip=collected.seg_flip,
        presence_rule=collected.presence_rule,
    )
    log.info("%s", cal.describe())
    return cal


def calibrate_scores(
    detector_or_model: GraspDetector | AttentionGraspNet,
    dataset: Any,
    *,
    class_names: Sequence[str] | None = None,
    device: str | torch.device = "cpu",
    max_false_per_100_images: float = MAX_FALSE_PER_100_IMAGES,
    max_images: int | None = None,
    progress: bool = False,
    data: str = "",
) -> ScoreCalibration:
    """Run the detector (or a bare model with `class_names`) on `dataset`, a held-out set with masks, and
    choose its presence threshold (`choose_threshold`)."""
    det = as_detector(detector_or_model, dataset, class_names, device)
    collected = collect(det, dataset, max_images=max_images, progress=progress, measure_latency=False)
    return choose_threshold(collected, max_false_per_100_images, data)
