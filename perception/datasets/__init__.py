"""Grasp datasets: Cornell and OCID_grasp readers producing `Sample`s, and `inspect_dataset`."""

from __future__ import annotations

from pathlib import Path

from cell.core.errors import PerceptionError
from perception.datasets.common import Sample
from perception.datasets.cornell import CornellDataset, inspect_cornell, looks_like_cornell, make_splits
from perception.datasets.ocid import OcidDataset, inspect_ocid, looks_like_ocid

__all__ = [
    "CornellDataset",
    "OcidDataset",
    "Sample",
    "detect_format",
    "inspect_dataset",
    "make_splits",
]

_EXPECTED = (
    "a Cornell folder (<root>/<01..10>/pcdNNNNr.png + pcdNNNNcpos.txt) or an OCID_grasp folder "
    "(<root>/data_split/ and per sequence rgb/, seg_mask_labeled_combi/, Annotations/)"
)


def detect_format(root: str | Path) -> str:
    """The format of the dataset at root, "ocid" or "cornell"; PerceptionError when neither is found."""
    p = Path(root)
    if not p.is_dir():
        raise PerceptionError(
            f"dataset root {str(p)!r} does not exist or is not a directory; expected {_EXPECTED}"
        )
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
