"""Grasp datasets: Cornell and OCID_grasp readers producing `Sample`s, `inspect_dataset`, and the data
sets a training run or an evaluation opens from folders."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cell.core.errors import PerceptionError
from perception.datasets.common import Sample, require_root
from perception.datasets.concat import ConcatSamples
from perception.datasets.cornell import CornellDataset, inspect_cornell, looks_like_cornell, make_splits
from perception.datasets.ocid import OcidDataset, inspect_ocid, looks_like_ocid

__all__ = [
    "CornellDataset",
    "OcidDataset",
    "Sample",
    "TrainingData",
    "detect_format",
    "inspect_dataset",
    "make_splits",
    "open_dataset",
    "open_training_data",
]

_EXPECTED = (
    "a Cornell folder (<root>/<01..10>/pcdNNNNr.png + pcdNNNNcpos.txt) or an OCID_grasp folder "
    "(<root>/data_split/ and per sequence rgb/, seg_mask_labeled_combi/, Annotations/)"
)


def detect_format(root: str | Path) -> str:
    """The format of the dataset at root, "ocid" or "cornell"; PerceptionError when neither is found."""
    p = require_root(root, _EXPECTED)
    # OCID first: its sequences never hold pcdNNNN files, while a Cornell root has no data_split/.
    if looks_like_ocid(p):
        return "ocid"
    if looks_like_cornell(p):
        return "cornell"
    raise PerceptionError(f"{str(p)!r} holds no recognised dataset; expected {_EXPECTED}")


def inspect_dataset(root: str | Path) -> dict:
    """Detect the format and count what is there without raising on broken files.

    Returns a dict with ``format``, ``images`` (readable images), ``rectangles`` (valid positive
    rectangles), ``skipped_nan``, ``classes`` (class name -> grasp count) and ``missing`` (one line
    per problem: unreadable images, missing masks or rectangle files, malformed lines). Raises
    PerceptionError only when root does not exist or no format is recognised.
    """
    fmt = detect_format(root)
    if fmt == "ocid":
        return inspect_ocid(root)
    return inspect_cornell(root)


def open_dataset(root: str | Path, split: str = "all", *, load_depth: bool = False) -> CornellDataset | OcidDataset:
    """The dataset at `root` for evaluation: every image (`split` "all"), or the test list of its
    "image" or "object" split (an OCID_grasp folder has one validation list, used for either);
    `load_depth` reads each image's depth too (for an RGB-D model)."""
    fmt = detect_format(root)
    if fmt == "ocid":
        return OcidDataset(root, split=None if split == "all" else "val", load_depth=load_depth)
    if split == "all":
        return CornellDataset(root, load_depth=load_depth)
    return CornellDataset(root, split="test", split_kind=split, load_depth=load_depth)


@dataclass(frozen=True)
class TrainingData:
    """What a training run reads from its dataset folders."""

    train_set: ConcatSamples
    val_set: ConcatSamples
    # The object instances trained on: `cell eval` reports images of any other instance object-wise.
    training_objects: list[str]
    # The training images' width: the detector resizes camera frames of another width to it.
    input_width_px: int


def open_training_data(
    roots: Sequence[str | Path],
    split_kind: str = "image",
    *,
    val_max_images: int | None = None,
    seed: int = 0,
    load_depth: bool = False,
) -> TrainingData:
    """The train and test lists of `split_kind` ("image" or "object") of Cornell-layout folders `roots`,
    each read as one data set; validation keeps a seeded subset of at most `val_max_images`. `load_depth`
    reads each image's depth too (for an RGB-D model). An OCID_grasp folder brings its own lists
    (data_split/training_0.txt and validation_0.txt, whatever `split_kind`)."""
    train_parts, val_parts = [], []
    for d in roots:
        if detect_format(d) == "ocid":
            train_parts.append(OcidDataset(d, split="train", load_depth=load_depth))
            val_parts.append(OcidDataset(d, split="val", load_depth=load_depth))
            continue
        if not (Path(d) / "splits" / f"{split_kind}_train.txt").is_file():
            raise PerceptionError(
                f"{d}: no splits/{split_kind}_train.txt; write the split lists with `cell dataset synth` "
                "or perception.datasets.make_splits (an object-wise split needs two objects or more in the folder)"
            )
        train_parts.append(CornellDataset(d, split="train", split_kind=split_kind, load_depth=load_depth))
        val_parts.append(CornellDataset(d, split="test", split_kind=split_kind, load_depth=load_depth))
    train_set = ConcatSamples(train_parts)
    return TrainingData(
        train_set=train_set,
        val_set=ConcatSamples(val_parts, limit=val_max_images, seed=seed),
        training_objects=sorted(set().union(*(p.object_ids() for p in train_parts))),
        input_width_px=int(np.asarray(train_set[0].image).shape[1]),
    )
