"""The OCID_grasp reader (multi-object scenes, 31 object classes + background).

Layout read (relative to the root)::

    data_split/training_0.txt, validation_0.txt   lines "<seq_path>,<img_name>"
    classes.txt                                    optional, one name per line, line 0 = background
    <seq_path>/rgb/<img_name>                      RGB image
    <seq_path>/seg_mask_labeled_combi/<img_name>   class-id mask (pixel = class id)
    <seq_path>/Annotations/<stem>.txt              all rectangles, 4 lines "x y" each
    <seq_path>/Annotations_per_class/<stem>/<class_id>/<stem>.txt   rectangles of one class
    <seq_path>/depth/<img_name>                    optional 16-bit depth in millimetres

A key is ``"<seq_path>/rgb/<img_name>"``; the object id of an image is its sequence path (one
scene arrangement). Each grasp's class is taken from ``Annotations_per_class`` when that folder
exists for the image (the dataset's own labels), otherwise from the mask at the grasp centre (the
paper's rule). Class names come from an optional ``classes.txt`` and default to the dataset's published
id-to-name table (`OCID_CLASS_NAMES`, from its ``OCID_class_dict.py``). Rectangle corners are read as
Cornell's (p0 -> p1 the closing direction by default; ``plate_edge="first"`` for the other order).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from cell.core.errors import PerceptionError
from perception.datasets.common import (
    BACKGROUND,
    DEFAULT_PLATE_EDGE,
    Sample,
    check_plate_edge,
    grasp_classes_from_mask,
    read_class_names,
    read_mask,
    read_mask_for,
    read_rect_file,
    read_rgb,
    require_root,
)
from perception.grasp import GraspRect

__all__ = ["OCID_CLASS_NAMES", "OCID_N_CLASSES", "OcidDataset", "inspect_ocid", "looks_like_ocid", "read_split_file"]

log = logging.getLogger(__name__)

# The dataset's own id -> name table (grasp_det_seg_cnn, OCID_class_dict.py): index = class id in the masks.
OCID_CLASS_NAMES: tuple[str, ...] = (
    BACKGROUND, "apple", "ball", "banana", "bell_pepper", "binder", "bowl", "cereal_box", "coffee_mug",
    "flashlight", "food_bag", "food_box", "food_can", "glue_stick", "hand_towel", "instant_noodles", "keyboard",
    "kleenex", "lemon", "lime", "marker", "orange", "peach", "pear", "potato", "shampoo", "soda_can", "sponge",
    "stapler", "tomato", "toothpaste", "unknown",
)
OCID_N_CLASSES = len(OCID_CLASS_NAMES)  # 31 object classes + background
SPLIT_FILES = {"train": "training_0.txt", "val": "validation_0.txt"}
_LAYOUT = (
    "OCID_grasp layout <root>/data_split/{training_0,validation_0}.txt and per sequence rgb/, "
    "seg_mask_labeled_combi/, Annotations/"
)
_MAX_SEARCH_DEPTH = 6  # OCID sequences sit 4 levels deep (ARID20/table/top/seq08)


@dataclass(frozen=True)
class _Entry:
    key: str
    seq: str
    img: str

    @property
    def stem(self) -> str:
        return Path(self.img).stem

    def rgb(self, root: Path) -> Path:
        return root / self.seq / "rgb" / self.img

    def mask(self, root: Path) -> Path:
        return root / self.seq / "seg_mask_labeled_combi" / self.img

    def depth(self, root: Path) -> Path:
        return root / self.seq / "depth" / self.img

    def annotations(self, root: Path) -> Path:
        return root / self.seq / "Annotations" / f"{self.stem}.txt"

    def per_class_dir(self, root: Path) -> Path:
        return root / self.seq / "Annotations_per_class" / self.stem


def _make_entry(seq: str, img: str) -> _Entry:
    seq = seq.strip().strip("/")
    img = img.strip()
    return _Entry(key=f"{seq}/rgb/{img}", seq=seq, img=img)


def read_split_file(path: Path) -> tuple[list[tuple[str, str]], list[str]]:
    """Parse a data_split file into (seq_path, img_name) pairs and a list of malformed lines."""
    pairs, problems = [], []
    for ln, line in enumerate(Path(path).read_text().splitlines(), start=1):
        s = line.strip()
        if not s:
            continue
        seq, sep, img = s.partition(",")
        if not sep or not seq.strip() or not img.strip():
            problems.append(f"{path}:{ln}: expected '<seq_path>,<img_name>', got {s!r}")
            continue
        pairs.append((seq.strip(), img.strip()))
    return pairs, problems


def _walk_rgb_dirs(root: Path) -> list[Path]:
    """Folders named rgb (with an Annotations sibling) at most _MAX_SEARCH_DEPTH levels below root."""
    found: list[Path] = []
    frontier = [root]
    for _ in range(_MAX_SEARCH_DEPTH):
        nxt = []
        for d in frontier:
            try:
                children = sorted(p for p in d.iterdir() if p.is_dir())
            except OSError:
                continue
            for c in children:
                if c.name == "rgb" and (d / "Annotations").is_dir():
                    found.append(c)
                elif c.name not in ("rgb", "depth", "Annotations", "Annotations_per_class"):
                    nxt.append(c)
        frontier = nxt
    return found


def looks_like_ocid(root: Path) -> bool:
    """True when the root has data_split/ or a sequence with rgb/ beside Annotations/."""
    root = Path(root)
    return (root / "data_split").is_dir() or bool(_walk_rgb_dirs(root))


def _discover(root: Path) -> list[_Entry]:
    entries = []
    for rgb in _walk_rgb_dirs(root):
        seq = rgb.parent.relative_to(root).as_posix()
        entries.extend(_make_entry(seq, f.name) for f in sorted(rgb.glob("*.png")))
    return entries


def _read_grasps(
    root: Path, e: _Entry, mask: np.ndarray | None, plate_edge: str
) -> tuple[list[GraspRect], list[int], int, list[str]]:
    """(grasps, class ids, NaN count, problems) from per-class files if present, else Annotations + mask."""
    per_class = e.per_class_dir(root)
    if per_class.is_dir():
        grasps: list[GraspRect] = []
        classes: list[int] = []
        n_nan, problems = 0, []
        cdirs = sorted((p for p in per_class.iterdir() if p.is_dir()), key=lambda p: (len(p.name), p.name))
        for cdir in cdirs:
            if not cdir.name.isdigit():
                problems.append(f"{cdir}: class folder name is not a class id")
                continue
            f = cdir / f"{e.stem}.txt"
            if not f.is_file():
                problems.append(f"{f}: per-class rectangle file is missing")
                continue
            rects, nan, probs = read_rect_file(f, plate_edge)
            grasps.extend(rects)
            classes.extend([int(cdir.name)] * len(rects))
            n_nan += nan
            problems.extend(probs)
        return grasps, classes, n_nan, problems
    ann = e.annotations(root)
    if not ann.is_file():
        return [], [], 0, [f"{e.key}: rectangle file {ann.relative_to(root)} is missing"]
    rects, nan, probs = read_rect_file(ann, plate_edge)
    classes = grasp_classes_from_mask(rects, mask) if mask is not None else [0] * len(rects)
    return rects, classes, nan, probs


class OcidDataset:
    """OCID_grasp images with masks, rectangles and their classes.

    Args:
        root: the OCID_grasp folder (see the module docstring).
        split: "train" (data_split/training_0.txt), "val" (validation_0.txt) or None for every image
            listed in either file (or, without split files, every rgb/*.png found).
        load_depth: read ``depth/<img>`` (uint16 millimetres) into ``Sample.depth_m``.
        plate_edge: which corner edge is a jaw plate, "second" (p1-p2, default: p0-p1 is the closing
            direction) or "first" (p0-p1).

    The folder is read on first use, not in the constructor.
    """

    def __init__(
        self,
        root: str | Path,
        split: str | None = "train",
        *,
        load_depth: bool = False,
        plate_edge: str = DEFAULT_PLATE_EDGE,
    ) -> None:
        if split is not None and split not in SPLIT_FILES:
            raise PerceptionError(f"OCID split={split!r} is not one of None, {tuple(SPLIT_FILES)}")
        self.root = Path(root)
        self.split = split
        self.load_depth = load_depth
        self.plate_edge = check_plate_edge(plate_edge)

    def __repr__(self) -> str:
        return f"OcidDataset(root={str(self.root)!r}, split={self.split!r})"

    @cached_property
    def _entries(self) -> list[_Entry]:
        root = require_root(self.root, _LAYOUT)
        names = [SPLIT_FILES[self.split]] if self.split else list(SPLIT_FILES.values())
        files = [root / "data_split" / n for n in names]
        if self.split is not None and not files[0].is_file():
            raise PerceptionError(f"OCID split file {str(files[0])!r} does not exist; expected the {_LAYOUT}")
        entries: dict[str, _Entry] = {}
        existing = [f for f in files if f.is_file()]
        for f in existing:
            pairs, problems = read_split_file(f)
            for p in problems:
                log.warning("%s", p)
            for seq, img in pairs:
                e = _make_entry(seq, img)
                entries[e.key] = e
        if not existing:
            entries = {e.key: e for e in _discover(root)}
        if not entries:
            raise PerceptionError(f"no OCID_grasp images found under {str(root)!r}; expected the {_LAYOUT}")
        return [entries[k] for k in sorted(entries)]

    @property
    def keys(self) -> list[str]:
        """Sorted image keys of this split."""
        return [e.key for e in self._entries]

    @cached_property
    def class_names(self) -> list[str]:
        """Index 0 = "background"; from classes.txt, else the dataset's published table (`OCID_CLASS_NAMES`)."""
        names = read_class_names(self.root / "classes.txt")
        if names is not None:
            return names
        return list(OCID_CLASS_NAMES)

    def __len__(self) -> int:
        return len(self._entries)

    def object_id(self, i: int) -> str:
        """The sequence path of image i."""
        return self._entries[i].seq

    @property
    def has_object_ids(self) -> bool:
        """True: an image's object id is its sequence (one arrangement of objects)."""
        return True

    def object_ids(self) -> set[str]:
        """The sequences of this split's images."""
        return {e.seq for e in self._entries}

    def __getitem__(self, i: int) -> Sample:
        if not -len(self) <= i < len(self):
            raise IndexError(f"index {i} out of range for {len(self)} OCID images")
        e = self._entries[i]
        root = self.root
        image = read_rgb(e.rgb(root))
        h, w = image.shape[:2]
        mask, has_mask = read_mask_for(e.mask(root), (h, w))
        grasps, classes, _, problems = _read_grasps(root, e, mask if has_mask else None, self.plate_edge)
        for p in problems:
            log.warning("%s", p)
        depth = None
        if self.load_depth and e.depth(root).is_file():
            raw = cv2.imread(str(e.depth(root)), cv2.IMREAD_UNCHANGED)
            if raw is None or raw.shape[:2] != (h, w):
                raise PerceptionError(f"cannot read depth {str(e.depth(root))!r} as a {(h, w)} image")
            depth = raw.astype(np.float32) / 1000.0
            depth[raw == 0] = np.nan
        return Sample(
            image=image,
            mask=mask,
            grasps=grasps,
            grasp_classes=classes,
            depth_m=depth,
            key=e.key,
            object_id=e.seq,
            has_mask=has_mask,
        )

    def stats(self) -> dict:
        """`inspect_ocid` restricted to this split's images."""
        return inspect_ocid(self.root, split=self.split, plate_edge=self.plate_edge)


def inspect_ocid(root: str | Path, split: str | None = None, plate_edge: str = DEFAULT_PLATE_EDGE) -> dict:
    """Count images, rectangles, NaN rectangles and grasps per class; list problems, never raise on one."""
    root = require_root(root, _LAYOUT)
    ds = OcidDataset(root, split=split, plate_edge=plate_edge)
    missing: list[str] = []
    for name in [SPLIT_FILES[split]] if split else SPLIT_FILES.values():
        f = root / "data_split" / name
        if f.is_file():
            missing.extend(read_split_file(f)[1])
        else:
            missing.append(f"data_split/{name} is missing")
    try:
        names = ds.class_names
    except PerceptionError as exc:
        missing.append(str(exc))
        names = list(OCID_CLASS_NAMES)
    try:
        entries = ds._entries
    except PerceptionError as exc:
        missing.append(str(exc))
        entries = []
    class_counts: dict[str, int] = {}
    n_images = n_rects = n_nan = 0
    for e in tqdm(entries, desc="inspect ocid", unit="img", disable=None, leave=False):
        img = cv2.imread(str(e.rgb(root)), cv2.IMREAD_COLOR)
        if img is None:
            missing.append(f"{e.key}: unreadable or missing image")
        else:
            n_images += 1
        mask = None
        mp = e.mask(root)
        if not mp.is_file():
            missing.append(f"{e.key}: mask seg_mask_labeled_combi/{e.img} is missing")
        else:
            try:
                mask = read_mask(mp)
            except PerceptionError as exc:
                missing.append(f"{e.key}: {exc}")
            if mask is not None and img is not None and mask.shape != img.shape[:2]:
                missing.append(f"{e.key}: mask is {mask.shape}, image is {img.shape[:2]}")
                mask = None
        rects, classes, nan, problems = _read_grasps(root, e, mask, plate_edge)
        missing.extend(problems)
        n_rects += len(rects)
        n_nan += nan
        for c in classes:
            name = names[c] if c < len(names) else f"class_{c}"
            class_counts[name] = class_counts.get(name, 0) + 1
    return {
        "format": "ocid",
        "images": n_images,
        "rectangles": n_rects,
        "skipped_nan": n_nan,
        "classes": dict(sorted(class_counts.items())),
        "missing": missing,
    }
