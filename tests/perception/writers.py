"""Write tiny datasets in the real on-disk formats (Cornell, OCID_grasp), for tests.

Every writer is deterministic for a seed and documents exactly what it writes, so a test can state
its expectations from the arguments alone. Objects are filled rotated rectangles on a textured
background; every valid grasp is centred on its object (so its class, read from the mask at the
centre, is that object's class) and lies well inside the image.

Functions:
    write_cornell(root, n_images=4, size=(480, 640), seed=0, ...) -> root
    write_ocid(root, n_sequences=2, images_per_sequence=2, size=(480, 640), seed=0, ...) -> root
    write_garbage(path) -> path        overwrite a file with bytes no reader can decode
    cornell_key(i, per_folder) -> str  the key of the i-th image write_cornell writes
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from perception.grasp import GraspRect

__all__ = [
    "CORNELL_CLASSES",
    "OCID_SEQUENCES",
    "cornell_key",
    "write_cornell",
    "write_garbage",
    "write_ocid",
]

CORNELL_CLASSES = ("background", "cup", "mouse", "stapler")
OCID_SEQUENCES = ("ARID20/table/top/seq01", "ARID20/table/bottom/seq02", "YCB10/floor/top/seq03")
FOCAL_PX = 525.0  # pinhole used to back-project the synthetic depth into a point cloud
TABLE_DEPTH_M = 0.70
OBJECT_DEPTH_M = 0.65


def write_garbage(path: str | Path) -> Path:
    """Overwrite path with bytes that are not a valid image or text file; returns the path."""
    p = Path(path)
    p.write_bytes(b"\x89PNG\r\n\x1a\n this is not really a png \x00\xff")
    return p


def cornell_key(i: int, per_folder: int) -> str:
    """Key of the i-th Cornell image: folder (i // per_folder) + 1, number folder * 100 + i % per_folder."""
    folder = i // per_folder + 1
    return f"{folder:02d}/pcd{folder * 100 + i % per_folder:04d}r.png"


def _background(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    base = rng.integers(90, 140, size=3)
    noise = rng.integers(-12, 13, size=(h, w, 3))
    return np.clip(base[None, None, :] + noise, 0, 255).astype(np.uint8)


def _object_box(rng: np.random.Generator, h: int, w: int, cx: float, cy: float) -> GraspRect:
    """A rotated box for an object (stored as a GraspRect for its geometry only)."""
    s = min(h, w)
    return GraspRect(cx, cy, rng.uniform(-math.pi / 2, math.pi / 2), 0.22 * s, 0.16 * s)


def _fill(img: np.ndarray, box: GraspRect, value) -> None:
    cv2.fillPoly(img, [np.round(box.corners()).astype(np.int32)], value)


def _grasps_on(rng: np.random.Generator, box: GraspRect, n: int) -> list[GraspRect]:
    s = min(box.opening_px, box.jaw_px)
    out = []
    for _ in range(n):
        # Centres stay within a small disc around the box centre: always on the object.
        r, t = 0.15 * s * rng.uniform(), rng.uniform(0, 2 * math.pi)
        out.append(
            GraspRect(
                box.x + r * math.cos(t),
                box.y + r * math.sin(t),
                rng.uniform(-math.pi / 2, math.pi / 2),
                0.8 * box.opening_px,
                0.3 * box.jaw_px,
            )
        )
    return out


def _rect_lines(rects: Sequence[GraspRect], n_nan: int) -> str:
    lines = []
    for r in rects:
        lines.extend(f"{x:.3f} {y:.3f}" for x, y in r.corners())
    for k in range(n_nan):
        # Real files hold NaN in one or two coordinates of an otherwise normal rectangle.
        bad = "NaN 210.0" if k % 2 == 0 else "130.0 NaN"
        lines.extend(["120.0 200.0", bad, "150.0 215.0", "140.0 195.0"])
    return "".join(f"{ln}\n" for ln in lines)


def _depth_image(mask: np.ndarray) -> np.ndarray:
    d = np.full(mask.shape, TABLE_DEPTH_M, dtype=np.float32)
    d[mask > 0] = OBJECT_DEPTH_M
    return d


def _write_pcd(path: Path, depth_m: np.ndarray, unit: str, holes: np.ndarray) -> None:
    """ASCII PCD with fields x y z rgb index, one point per pixel that is not a hole."""
    h, w = depth_m.shape
    scale = 1000.0 if unit == "mm" else 1.0
    rows, cols = np.nonzero(~holes)
    z = depth_m[rows, cols].astype(np.float64)
    x = (cols - (w - 1) / 2.0) * z / FOCAL_PX
    y = (rows - (h - 1) / 2.0) * z / FOCAL_PX
    idx = rows * w + cols
    header = (
        "# .PCD v.7 - Point Cloud Data file format\n"
        "FIELDS x y z rgb index\nSIZE 4 4 4 4 4\nTYPE F F F F U\nCOUNT 1 1 1 1 1\n"
        f"WIDTH {len(idx)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(idx)}\nDATA ascii\n"
    )
    body = "".join(
        f"{a * scale:.5g} {b * scale:.5g} {c * scale:.6g} 4.2108e+06 {i}\n"
        for a, b, c, i in zip(x, y, z, idx, strict=True)
    )
    path.write_text(header + body)


def write_cornell(
    root: str | Path,
    n_images: int = 4,
    size: tuple[int, int] = (480, 640),
    seed: int = 0,
    *,
    per_folder: int = 2,
    rects_per_image: int = 3,
    nan_per_image: int = 1,
    classes: Sequence[str] = CORNELL_CLASSES,
    with_masks: bool = True,
    with_classes_txt: bool = True,
    n_objects: int | None = None,
    depth: str = "none",
    depth_unit: str = "mm",
) -> Path:
    """Write a Cornell-format folder and return root.

    Image i (key `cornell_key(i, per_folder)`) shows one object of class ``1 + i % (len(classes) - 1)``
    with ``rects_per_image`` valid positive rectangles centred on it plus ``nan_per_image``
    rectangles holding a NaN, written in the common Cornell corner order (``GraspRect.corners``: p0-p1
    along the closing direction, p1-p2 along a jaw plate).
    with_masks: write ``pcdNNNNmask.png`` (object pixels = class id); with_classes_txt: write
    ``classes.txt``. n_objects: also write ``objects.txt`` mapping image i to ``obj<i % n_objects>``.
    depth: "none", "tiff" (``pcdNNNNd.tiff`` float32) or "pcd" (``pcdNNNN.txt`` ASCII point cloud,
    a few pixels left without a point); both hold table 0.70 m / object 0.65 m, in depth_unit
    ("mm" or "m").
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    h, w = size
    rng = np.random.default_rng(seed)
    n_cls = len(classes) - 1
    objects_lines = []
    for i in range(n_images):
        key = cornell_key(i, per_folder)
        folder, name = key.split("/")
        stem = name[: -len("r.png")]
        d = root / folder
        d.mkdir(exist_ok=True)
        cls = 1 + i % n_cls
        img = _background(rng, h, w)
        mask = np.zeros((h, w), dtype=np.uint8)
        box = _object_box(rng, h, w, w / 2 + rng.uniform(-0.1, 0.1) * w, h / 2 + rng.uniform(-0.1, 0.1) * h)
        _fill(img, box, tuple(int(v) for v in rng.integers(0, 255, size=3)))
        _fill(mask, box, cls)
        cv2.imwrite(str(d / f"{stem}r.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        if with_masks:
            cv2.imwrite(str(d / f"{stem}mask.png"), mask)
        rects = _grasps_on(rng, box, rects_per_image)
        (d / f"{stem}cpos.txt").write_text(_rect_lines(rects, nan_per_image))
        if depth != "none":
            dm = _depth_image(mask)
            if depth == "tiff":
                scale = 1000.0 if depth_unit == "mm" else 1.0
                cv2.imwrite(str(d / f"{stem}d.tiff"), (dm * scale).astype(np.float32))
            elif depth == "pcd":
                holes = np.zeros((h, w), dtype=bool)
                holes[0, :3] = True
                _write_pcd(d / f"{stem}.txt", dm, depth_unit, holes)
            else:
                raise ValueError(f"depth={depth!r} is not one of 'none', 'tiff', 'pcd'")
        if n_objects:
            objects_lines.append(f"{stem} obj{i % n_objects}")
    if with_classes_txt:
        (root / "classes.txt").write_text("".join(f"{c}\n" for c in classes))
    if n_objects:
        (root / "objects.txt").write_text("".join(f"{ln}\n" for ln in objects_lines))
    return root


def write_ocid(
    root: str | Path,
    n_sequences: int = 2,
    images_per_sequence: int = 2,
    size: tuple[int, int] = (480, 640),
    seed: int = 0,
    *,
    objects_per_image: int = 2,
    rects_per_object: int = 2,
    nan_per_image: int = 1,
    val_sequences: int = 1,
    per_class: bool = True,
    class_names: Sequence[str] | None = None,
    with_depth: bool = False,
) -> Path:
    """Write an OCID_grasp-format folder and return root.

    Sequences are the first n_sequences of `OCID_SEQUENCES`; each holds images_per_sequence images
    ``result_2018-08-21-14-44-<kk>.png`` (kk = 00, 01, ...) with objects_per_image objects of distinct
    class ids, object j of image k in sequence s has class ``1 + (3 * s + 5 * k + j) % 31``; each
    object has rects_per_object valid rectangles, and each image nan_per_image NaN rectangles,
    all listed in ``Annotations/<stem>.txt``. per_class: also write
    ``Annotations_per_class/<stem>/<class_id>/<stem>.txt`` (the NaN rectangles go with the first
    object). The last val_sequences sequences go to ``data_split/validation_0.txt``, the others to
    ``training_0.txt``. class_names: write a ``classes.txt``. with_depth: ``depth/<img>`` uint16 mm.
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    if n_sequences > len(OCID_SEQUENCES):
        raise ValueError(f"write_ocid writes at most {len(OCID_SEQUENCES)} sequences")
    h, w = size
    rng = np.random.default_rng(seed)
    train_lines, val_lines = [], []
    for s in range(n_sequences):
        seq = OCID_SEQUENCES[s]
        sd = root / seq
        for sub in ("rgb", "seg_mask_labeled_combi", "Annotations", "Annotations_per_class", "depth"):
            if sub != "depth" or with_depth:
                (sd / sub).mkdir(parents=True, exist_ok=True)
        for k in range(images_per_sequence):
            img_name = f"result_2018-08-21-14-44-{k:02d}.png"
            stem = img_name[:-4]
            img = _background(rng, h, w)
            mask = np.zeros((h, w), dtype=np.uint8)
            all_rects: list[GraspRect] = []
            for j in range(objects_per_image):
                cls = 1 + (3 * s + 5 * k + j) % 31
                cx = w * (j + 1) / (objects_per_image + 1)
                box = _object_box(rng, h, w, cx, h / 2)
                box = GraspRect(box.x, box.y, box.angle_rad, box.opening_px * 0.6, box.jaw_px * 0.6)
                _fill(img, box, tuple(int(v) for v in rng.integers(0, 255, size=3)))
                _fill(mask, box, cls)
                rects = _grasps_on(rng, box, rects_per_object)
                all_rects.extend(rects)
                if per_class:
                    cd = sd / "Annotations_per_class" / stem / str(cls)
                    cd.mkdir(parents=True, exist_ok=True)
                    (cd / f"{stem}.txt").write_text(_rect_lines(rects, nan_per_image if j == 0 else 0))
            (sd / "Annotations" / f"{stem}.txt").write_text(_rect_lines(all_rects, nan_per_image))
            cv2.imwrite(str(sd / "rgb" / img_name), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
            cv2.imwrite(str(sd / "seg_mask_labeled_combi" / img_name), mask)
            if with_depth:
                dm = np.round(_depth_image(mask) * 1000.0).astype(np.uint16)
                dm[0, :3] = 0  # no reading
                cv2.imwrite(str(sd / "depth" / img_name), dm)
            (val_lines if s >= n_sequences - val_sequences else train_lines).append(f"{seq},{img_name}")
    (root / "data_split").mkdir(exist_ok=True)
    (root / "data_split" / "training_0.txt").write_text("".join(f"{ln}\n" for ln in train_lines))
    (root / "data_split" / "validation_0.txt").write_text("".join(f"{ln}\n" for ln in val_lines))
    if class_names is not None:
        (root / "classes.txt").write_text("".join(f"{c}\n" for c in class_names))
    return root
