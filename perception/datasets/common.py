"""What every dataset reader shares: the `Sample` record and the file readers for images, masks, rectangles.

A reader never relies on directory order (keys are sorted), never raises on one broken file while
scanning (it lists the problem), and raises `PerceptionError` when asked for a sample it cannot read.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from cell.core.errors import PerceptionError
from perception.grasp import GraspRect

__all__ = [
    "BACKGROUND",
    "DEFAULT_PLATE_EDGE",
    "PLATE_EDGES",
    "SYNTH_INFO",
    "Sample",
    "check_plate_edge",
    "class_at",
    "dataset_plate_edge",
    "grasp_classes_from_mask",
    "read_class_names",
    "read_mask",
    "read_mask_for",
    "read_object_ids",
    "read_rect_file",
    "read_rgb",
    "require_root",
    "tint_object_id",
    "with_tint_spellings",
]

log = logging.getLogger(__name__)

BACKGROUND = "background"


@dataclass
class Sample:
    """One training/evaluation example.

    image: (H, W, 3) uint8 RGB.
    mask: (H, W) uint8 class ids (uint16 when a dataset has more than 255 classes), 0 = background;
        all zeros with ``has_mask=False`` when the dataset has no mask for this image.
    grasps: positive grasp rectangles in pixels of ``image``.
    grasp_classes: class id owning each grasp (the mask class at the grasp centre, per the paper;
        0 = the centre lies on background: the grasp is kept but flagged, see `unowned`).
    depth_m: (H, W) float32 depth in metres, NaN where unknown, or None when not loaded.
    key: the image path relative to the dataset root (augmented views append ``#view``).
    object_id: the object the image shows, for object-wise splits.
    """

    image: np.ndarray
    mask: np.ndarray
    grasps: list[GraspRect] = field(default_factory=list)
    grasp_classes: list[int] = field(default_factory=list)
    depth_m: np.ndarray | None = None
    key: str = ""
    object_id: str = ""
    has_mask: bool = True

    def __post_init__(self) -> None:
        if self.image.ndim != 3 or self.image.shape[2] != 3 or self.image.dtype != np.uint8:
            raise PerceptionError(
                f"Sample.image must be (H, W, 3) uint8 RGB, got {self.image.shape} {self.image.dtype} "
                f"({self.key})"
            )
        if self.mask.shape != self.image.shape[:2]:
            raise PerceptionError(
                f"Sample.mask shape {self.mask.shape} differs from image {self.image.shape[:2]} ({self.key})"
            )
        if self.depth_m is not None and self.depth_m.shape != self.image.shape[:2]:
            raise PerceptionError(
                f"Sample.depth_m shape {self.depth_m.shape} differs from image {self.image.shape[:2]} "
                f"({self.key})"
            )
        if len(self.grasp_classes) != len(self.grasps):
            raise PerceptionError(
                f"Sample has {len(self.grasps)} grasps but {len(self.grasp_classes)} grasp classes "
                f"({self.key})"
            )

    @property
    def size(self) -> tuple[int, int]:
        """(H, W) in pixels."""
        return int(self.image.shape[0]), int(self.image.shape[1])

    @property
    def unowned(self) -> list[int]:
        """Indices of grasps whose centre lies on background (class 0)."""
        return [i for i, c in enumerate(self.grasp_classes) if c == 0]

    def replace(self, **changes) -> Sample:
        """A copy with some fields replaced (validated again)."""
        return dataclasses.replace(self, **changes)


def require_root(root: str | Path, what: str) -> Path:
    """The root as a Path; PerceptionError naming the expected layout when it is not a directory."""
    p = Path(root)
    if not p.is_dir():
        raise PerceptionError(
            f"dataset root {str(p)!r} does not exist or is not a directory; expected {what}"
        )
    return p


def read_rgb(path: Path) -> np.ndarray:
    """Read a colour image as (H, W, 3) uint8 RGB; PerceptionError when unreadable."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise PerceptionError(f"cannot read image {str(path)!r} (missing, empty or not an image file)")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_mask(path: Path) -> np.ndarray:
    """Read a class-id mask PNG as (H, W) uint8/uint16; a 3-channel PNG must have equal channels."""
    m = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if m is None:
        raise PerceptionError(f"cannot read mask {str(path)!r} (missing, empty or not an image file)")
    if m.ndim == 3:
        if m.shape[2] == 4:
            m = m[:, :, :3]
        if not (np.array_equal(m[:, :, 0], m[:, :, 1]) and np.array_equal(m[:, :, 0], m[:, :, 2])):
            raise PerceptionError(
                f"mask {str(path)!r} is a colour image; expected one channel of class ids (0 = background)"
            )
        m = m[:, :, 0]
    if m.dtype not in (np.uint8, np.uint16):
        raise PerceptionError(f"mask {str(path)!r} has dtype {m.dtype}; expected 8- or 16-bit class ids")
    return np.ascontiguousarray(m)


PLATE_EDGES = ("first", "second")
# The common reading (GG-CNN's and GR-ConvNet's Cornell readers): p0-p1 is the closing direction and
# p1-p2 a jaw plate, i.e. the plate is the second edge.
DEFAULT_PLATE_EDGE = "second"
# Synthetic datasets written before their synth.txt recorded the corner order put a plate first.
_UNRECORDED_SYNTH_PLATE_EDGE = "first"
SYNTH_INFO = "synth.txt"


# Object ids for object-wise splits (objects.txt): a fixed Table V model in colour variant v is
# "name@tint<v>", a family instance "name#<instance seed>" ("name#<seed>/all" where the "all" shape set draws
# another object from the seed: `ObjectModel.identity`). Data and checkpoints
# written before the tint had its own spelling named it "name#<v>" (v one digit: the variants are 0-4),
# which a family instance of seed v shares: such a dataset's ids are re-read as tints (`read_object_ids`),
# and such a checkpoint's "name#<v>" is taken as either (`with_tint_spellings`), ambiguous as it was
# written.
_LEGACY_TINT_ID = re.compile(r"^(?P<name>[^\s#@]+)#(?P<variant>\d)$")


def tint_object_id(name: str, variant: int) -> str:
    """The object id of fixed model `name` in colour variant `variant`: "name@tint<variant>"."""
    return f"{name}@tint{int(variant)}"


def _as_tint(object_id: str) -> str | None:
    """The tint id an old-spelling "name#<v>" (one digit) stands for, else None."""
    m = _LEGACY_TINT_ID.match(object_id)
    return tint_object_id(m["name"], int(m["variant"])) if m else None


def with_tint_spellings(object_ids: Sequence[str]) -> list[str]:
    """`object_ids` as recorded before tints had their own spelling, with every one-digit "name#<v>" also
    as the tint "name@tint<v>" (it may have been either), sorted."""
    out = set(object_ids)
    out.update(t for o in object_ids if (t := _as_tint(o)) is not None)
    return sorted(out)


def _synth_info(root: str | Path) -> dict[str, str] | None:
    """The "key: value" lines of `root`'s synth.txt, None when it has none (not written by `cell dataset
    synth`)."""
    info = Path(root) / SYNTH_INFO
    if not info.is_file():
        return None
    try:
        lines = info.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise PerceptionError(f"cannot read {str(info)!r} ({exc}); it says how the dataset was written") from exc
    out = {}
    for line in lines:
        key, sep, value = line.partition(":")
        if sep:
            out.setdefault(key.strip(), value.strip())
    return out


def read_object_ids(root: str | Path, ids: dict[str, str]) -> dict[str, str]:
    """`ids` (image stem -> object id, from `root`'s objects.txt) with the fixed models' tints spelled
    "name@tint<v>": a synthetic dataset of fixed models written before that spelling named them "name#<v>"."""
    try:
        info = _synth_info(root)
    except PerceptionError as exc:
        log.warning("%s; its objects.txt ids are taken as written", exc)
        return ids
    if info is None or info.get("objects") == "sampled":
        return ids
    return {stem: _as_tint(ident) or ident for stem, ident in ids.items()}


def read_mask_for(path: Path, shape: tuple[int, int]) -> tuple[np.ndarray, bool]:
    """The class-id mask at `path` for an image of (H, W) `shape`, and whether there was one: an image
    without a mask file gets an all-background mask (and False); a mask of another size is an error."""
    if not path.is_file():
        return np.zeros(shape, dtype=np.uint8), False
    mask = read_mask(path)
    if mask.shape != tuple(shape):
        raise PerceptionError(f"mask {str(path)!r} is {mask.shape}, image is {tuple(shape)}")
    return mask, True


def check_plate_edge(plate_edge: str) -> str:
    """Validate a ``plate_edge`` argument ("second": p1-p2 is a jaw plate and p0-p1 the closing
    direction, the common reading; "first": p0-p1 is a jaw plate)."""
    if plate_edge not in PLATE_EDGES:
        raise PerceptionError(
            f"plate_edge={plate_edge!r} is not one of {PLATE_EDGES}: 'second' (the default) reads p0-p1 as "
            "the closing direction and p1-p2 as a jaw plate (GG-CNN's and GR-ConvNet's reading), 'first' "
            "reads p0-p1 as the plate"
        )
    return plate_edge


def dataset_plate_edge(root: str | Path) -> str:
    """The corner order of the dataset at `root`: what its ``synth.txt`` records (``plate_edge: ...``), "first"
    for a synthetic dataset whose synth.txt predates that record (its writer put a plate edge first), else
    the common reading `DEFAULT_PLATE_EDGE`."""
    info = _synth_info(root)
    if info is None:
        return DEFAULT_PLATE_EDGE
    where = Path(root) / SYNTH_INFO
    if "plate_edge" in info:
        try:
            return check_plate_edge(info["plate_edge"])
        except PerceptionError as exc:
            raise PerceptionError(f"{where}: {exc}") from None
    log.info("%s records no plate_edge: written before it did, with a jaw plate as the first edge", where)
    return _UNRECORDED_SYNTH_PLATE_EDGE


def read_rect_file(path: Path, plate_edge: str = DEFAULT_PLATE_EDGE) -> tuple[list[GraspRect], int, list[str]]:
    """Read a corner file (4 lines "x y" per rectangle, Cornell / OCID_grasp style).

    Returns (rectangles, number skipped for NaN/inf, problems). Never raises on content: a
    trailing incomplete rectangle or an unparsable line is reported in ``problems``.
    ``plate_edge="second"`` (default) takes p0-p1 as the closing direction and p1-p2 as a jaw plate, as
    `GraspRect.from_corners` does; ``"first"`` takes p0-p1 as the plate (the corners are rolled by one
    before conversion).
    """
    check_plate_edge(plate_edge)
    problems: list[str] = []
    try:
        text = Path(path).read_text()
    except (OSError, UnicodeDecodeError) as exc:
        return [], 0, [f"{path}: cannot read rectangle file ({exc})"]
    pts: list[tuple[float, float]] = []
    for ln, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s:
            continue
        parts = s.replace(",", " ").split()
        if len(parts) != 2:
            problems.append(f"{path}:{ln}: expected 'x y', got {s!r}")
            return [], 0, problems
        try:
            pts.append((float(parts[0]), float(parts[1])))
        except ValueError:
            problems.append(f"{path}:{ln}: not numbers: {s!r}")
            return [], 0, problems
    if len(pts) % 4:
        problems.append(f"{path}: {len(pts)} corner lines is not a multiple of 4; last rectangle dropped")
    rects: list[GraspRect] = []
    n_nan = 0
    for i in range(len(pts) // 4):
        c = np.array(pts[4 * i : 4 * i + 4], dtype=np.float64)  # (4, 2)
        if not np.all(np.isfinite(c)):
            n_nan += 1
            continue
        if plate_edge == "first":
            c = np.roll(c, -1, axis=0)
        rects.append(GraspRect.from_corners(c))
    return rects, n_nan, problems


def read_class_names(path: Path) -> list[str] | None:
    """Class names from a ``classes.txt`` (one per line, line 0 = background); None when absent."""
    p = Path(path)
    if not p.is_file():
        return None
    names = [ln.strip() for ln in p.read_text().splitlines()]
    while names and not names[-1]:
        names.pop()
    if not names:
        raise PerceptionError(f"{str(p)!r} is empty; expected one class name per line, line 0 = background")
    if names[0].lower() != BACKGROUND:
        log.warning("%s: line 0 is %r; class 0 is treated as background anyway", p, names[0])
    return [n if n else f"class_{i}" for i, n in enumerate(names)]


def class_at(mask: np.ndarray, x: float, y: float) -> int:
    """Class id of the mask pixel nearest to (x, y); 0 outside the image or for non-finite input."""
    if not (math.isfinite(x) and math.isfinite(y)):
        return 0
    col, row = math.floor(x + 0.5), math.floor(y + 0.5)
    h, w = mask.shape[:2]
    if 0 <= row < h and 0 <= col < w:
        return int(mask[row, col])
    return 0


def grasp_classes_from_mask(grasps: list[GraspRect], mask: np.ndarray) -> list[int]:
    """The class owning each grasp: the mask class at its centre (the paper's rule)."""
    return [class_at(mask, g.x, g.y) for g in grasps]
