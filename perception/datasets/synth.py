"""Synthetic grasp data rendered in the simulated cell, written in the Cornell layout.

Each image is a seeded scene (one object, or a target among distractors) seen by the tripod camera.
Labels come from the objects' grasp frames: each frame is projected into the image as a grasp
rectangle and kept as a positive when it is visible (its centre shows that object), approached
roughly along the view (the rectangle metric is a top view), and collision-free (the finger pads land
on nothing but the table or the object itself); visible frames that fail the collision test are
written as negatives. Objects are tinted with one of a few colour variants per image; the variant is
the object's identity for object-wise splits (`objects.txt`), so an object-wise test set shows
instances never seen in training.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from cell.core.errors import PerceptionError
from perception.grasp import GraspRect

__all__ = ["COLOUR_VARIANTS", "SynthStats", "project_grasp", "write_synthetic"]

log = logging.getLogger(__name__)

# Per-channel colour multipliers: variant 0 is the object's own colour.
COLOUR_VARIANTS = (
    (1.0, 1.0, 1.0),
    (0.75, 0.9, 1.15),
    (1.15, 0.85, 0.7),
    (0.85, 1.15, 0.85),
    (0.6, 0.6, 0.6),
)
PLATE_WIDTH_M = 0.022  # the paper's w: the width of a gripper plate
OPENING_MARGIN_M = 0.02  # the jaws open this much wider than the object at the grasp
PAD_THICKNESS_M = 0.012
MAX_APPROACH_TILT_DEG = 30.0  # from the camera ray: beyond this the top-view rectangle misrepresents it


@dataclass
class SynthStats:
    images: int = 0
    positives: int = 0
    negatives: int = 0
    occluded: int = 0
    tilted: int = 0
    per_class: dict[str, int] | None = None


def _project(T_camera_world: np.ndarray, K: np.ndarray, p_world: np.ndarray) -> tuple[np.ndarray, float]:
    p = T_camera_world[:3, :3] @ p_world + T_camera_world[:3, 3]
    return np.array([K[0, 0] * p[0] / p[2] + K[0, 2], K[1, 1] * p[1] / p[2] + K[1, 2]]), float(p[2])


def project_grasp(
    T_world_grasp: np.ndarray,
    width_m: float,
    T_world_camera: np.ndarray,
    K: np.ndarray,
    max_opening_m: float,
) -> tuple[GraspRect, float]:
    """The grasp rectangle of a TCP grasp frame (z approach, y closing) in the image, and the approach
    tilt from the camera ray in degrees."""
    T_camera_world = np.linalg.inv(T_world_camera)
    c = T_world_grasp[:3, 3]
    closing, plate, approach = T_world_grasp[:3, 1], T_world_grasp[:3, 0], T_world_grasp[:3, 2]
    opening_m = min(width_m + OPENING_MARGIN_M, max_opening_m)
    uv, depth = _project(T_camera_world, K, c)
    if depth <= 0:
        raise PerceptionError("grasp behind the camera")
    a, _ = _project(T_camera_world, K, c - closing * opening_m / 2)
    b, _ = _project(T_camera_world, K, c + closing * opening_m / 2)
    p0, _ = _project(T_camera_world, K, c - plate * PLATE_WIDTH_M / 2)
    p1, _ = _project(T_camera_world, K, c + plate * PLATE_WIDTH_M / 2)
    d = b - a
    # GraspRect angles are counter-clockwise on screen (image y points down).
    angle = math.atan2(-d[1], d[0])
    rect = GraspRect(float(uv[0]), float(uv[1]), angle, float(np.linalg.norm(d)), float(np.linalg.norm(p1 - p0)))
    ray = c - T_world_camera[:3, 3]
    ray /= np.linalg.norm(ray)
    tilt = math.degrees(math.acos(max(-1.0, min(1.0, float(ray @ approach)))))
    return rect, tilt


def _pads_free(rect: GraspRect, instance: np.ndarray, own: int, pad_px: float) -> bool:
    """True when both finger-pad footprints (beyond the opening) cover no other object."""
    h, w = instance.shape
    cdir = np.array([math.cos(rect.angle_rad), -math.sin(rect.angle_rad)])
    pdir = np.array([-cdir[1], cdir[0]])
    for side in (-1.0, 1.0):
        centre = np.array([rect.x, rect.y]) + side * cdir * (rect.opening_px / 2 + pad_px / 2)
        corners = np.array([
            centre + sx * cdir * pad_px / 2 + sy * pdir * rect.jaw_px / 2
            for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))
        ])
        if np.any(corners < -pad_px) or np.any(corners[:, 0] > w + pad_px) or np.any(corners[:, 1] > h + pad_px):
            return False  # a pad off the image cannot be checked
        poly = np.zeros((h, w), np.uint8)
        cv2.fillConvexPoly(poly, np.round(corners).astype(np.int32), 1)
        under = instance[poly.astype(bool)]
        if np.any((under != 0) & (under != own)):
            return False
    return True


def _write_rects(path: Path, rects: list[GraspRect]) -> None:
    lines = []
    for r in rects:
        for x, y in r.corners():
            lines.append(f"{x:.2f} {y:.2f}")
    path.write_text("\n".join(lines) + ("\n" if lines else ""))


def write_synthetic(
    world: Any,
    out: str | Path,
    *,
    n_images: int,
    scene_mode: str = "single",
    seed: int = 0,
    width_px: int = 640,
    height_px: int = 480,
    max_opening_m: float = 0.085,
    arm_q_rad: np.ndarray | None = None,
    progress: bool = True,
    command: str = "",
    variants: Sequence[int] | None = None,
) -> SynthStats:
    """Render `n_images` scenes from `world` (a `drivers.sim.SimWorld`) into `out` in the Cornell layout.

    Files: `<out>/<NN>/pcdNNNNr.png`, `pcdNNNNcpos.txt`, `pcdNNNNcneg.txt`, `pcdNNNNd.tiff` (depth in
    metres, float32), `pcdNNNNmask.png` (class ids), and at the root `classes.txt`, `objects.txt`,
    `synth.txt` (how it was made). Deterministic by `seed`. ``variants``: the indices into
    `COLOUR_VARIANTS` that objects may wear (default all); leaving one out of a training set makes
    every instance in that tint unseen, for an object-wise figure on a test set that has it.
    """
    from drivers.sim import OBJECT_CLASSES, object_model, sample_scene  # rendering only (see DESIGN)

    if n_images < 1:
        raise PerceptionError(f"--images must be at least 1, got {n_images}")
    allowed = list(range(len(COLOUR_VARIANTS))) if variants is None else sorted({int(v) for v in variants})
    if not allowed or any(not 0 <= v < len(COLOUR_VARIANTS) for v in allowed):
        raise PerceptionError(
            f"colour variants must be a non-empty subset of 0..{len(COLOUR_VARIANTS) - 1}, got {list(variants or [])}"
        )
    if scene_mode not in ("single", "multi"):
        raise PerceptionError(f"--scene must be single or multi, got {scene_mode!r}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if any(out.glob("[0-9][0-9]/pcd*r.png")):
        raise PerceptionError(f"{out} already holds a dataset; choose an empty --out folder")
    (out / "classes.txt").write_text("\n".join(OBJECT_CLASSES) + "\n")
    T_world_camera = world.camera_pose()
    fovy = math.radians(world.camera_fovy_deg())
    f = height_px / 2 / math.tan(fovy / 2)
    K = np.array([[f, 0, (width_px - 1) / 2], [0, f, (height_px - 1) / 2], [0, 0, 1.0]])
    stats = SynthStats(per_class={})
    objects_lines = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n_images, desc="rendering", unit="img")
    rng = np.random.default_rng(seed)
    try:
        for i in range(n_images):
            folder = i // 100 + 1
            stem = f"pcd{folder * 100 + i % 100:04d}"
            d = out / f"{folder:02d}"
            d.mkdir(exist_ok=True)
            scene = sample_scene(world.spec, mode=scene_mode, seed=int(rng.integers(2**31)))
            tints = {p.name: allowed[int(rng.integers(len(allowed)))] for p in scene.objects}
            for name, v in tints.items():
                world.set_object_tint(name, COLOUR_VARIANTS[v])
            world.reset(scene, arm_q_rad=arm_q_rad)
            r = world.render(width_px, height_px, rgb=True, depth=True, masks=True)
            inst, cls = r.masks.instance_id, r.masks.class_id
            pos, neg = [], []
            pad_px = PAD_THICKNESS_M * f / max(float(np.nanmedian(r.depth_m)), 0.1)
            for k, (name, T_world_object) in enumerate(world.object_poses().items(), start=1):
                own = r.masks.instance_names.index(name) if name in r.masks.instance_names else k
                for g in object_model(name).grasps:
                    rect, tilt = project_grasp(T_world_object @ g.T_object_grasp, g.width_m, T_world_camera, K,
                                               max_opening_m)
                    u, v = round(rect.x), round(rect.y)
                    if not (0 <= u < width_px and 0 <= v < height_px) or inst[v, u] != own:
                        stats.occluded += 1
                        continue
                    if tilt > MAX_APPROACH_TILT_DEG:
                        stats.tilted += 1
                        continue
                    if _pads_free(rect, inst, own, pad_px):
                        pos.append(rect)
                        stats.per_class[name] = stats.per_class.get(name, 0) + 1
                    else:
                        neg.append(rect)
            cv2.imwrite(str(d / f"{stem}r.png"), cv2.cvtColor(r.rgb, cv2.COLOR_RGB2BGR))
            cv2.imwrite(str(d / f"{stem}d.tiff"), r.depth_m.astype(np.float32))
            cv2.imwrite(str(d / f"{stem}mask.png"), cls.astype(np.uint8))
            _write_rects(d / f"{stem}cpos.txt", pos)
            _write_rects(d / f"{stem}cneg.txt", neg)
            target = scene.objects[0].name
            objects_lines.append(f"{stem} {target}#{tints[target]}")
            stats.images += 1
            stats.positives += len(pos)
            stats.negatives += len(neg)
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    (out / "objects.txt").write_text("\n".join(objects_lines) + "\n")
    (out / "synth.txt").write_text(
        f"command: {command}\nimages: {n_images}\nscene: {scene_mode}\nseed: {seed}\n"
        f"variants: {' '.join(map(str, allowed))}\n"
        f"positives: {stats.positives}\nnegatives: {stats.negatives}\n"
    )
    return stats
