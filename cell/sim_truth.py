"""What the simulator knows about a trial, for scoring it (the grasp trial never decides on it).

"Detected" follows the paper's Table V: the chosen grasp matches a ground-truth grasp of the target by
the rectangle metric (Jaccard > 0.25, angle < 30 deg) and the class is right. The ground-truth grasps
are the target's grasp frames seen from the true camera, filtered as the synthetic data's labels are
(centre visible on the object, approach tilt, pads clear of other objects).
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["SimTruth"]


class SimTruth:
    """Ground truth of the simulated world `world` (a `drivers.sim.SimWorld`) at `width_px` x `height_px`."""

    def __init__(self, world: Any, width_px: int, height_px: int, max_opening_m: float) -> None:
        self.world = world
        self.width_px, self.height_px = width_px, height_px
        self.max_opening_m = max_opening_m
        self._masks = None
        self._start_z: dict[str, float] = {}

    def new_scene(self) -> None:
        """Call after a reset: remembers where the objects stand."""
        self._masks = None
        self._start_z = {n: float(T[2, 3]) for n, T in self.world.object_poses().items()}

    def truth_mask(self) -> np.ndarray:
        self._masks = self.world.render_masks(self.width_px, self.height_px)
        return self._masks.class_id

    def true_grasps(self, target: str) -> list:
        from perception.datasets.synth import MAX_APPROACH_TILT_DEG, PAD_THICKNESS_M, _pads_free, project_grasp

        masks = self._masks or self.world.render_masks(self.width_px, self.height_px)
        poses = self.world.object_poses()
        if target not in poses:
            return []
        T_world_camera = self.world.camera_pose()
        # The scene's own camera (jittered when randomised) and its own instance of the target.
        K = self.world.intrinsics(self.width_px, self.height_px).K
        f = float(K[1, 1])
        inst = masks.instance_id
        own = masks.instance_names.index(target) if target in masks.instance_names else -1
        dist = float(np.linalg.norm(poses[target][:3, 3] - T_world_camera[:3, 3]))
        pad_px = PAD_THICKNESS_M * f / max(dist, 0.1)
        rects = []
        for g in self.world.object_model(target).grasps:
            rect, tilt = project_grasp(poses[target] @ g.T_object_grasp, g.width_m, T_world_camera, K,
                                       self.max_opening_m)
            u, v = round(rect.x), round(rect.y)
            if not (0 <= u < self.width_px and 0 <= v < self.height_px) or inst[v, u] != own:
                continue
            if tilt > MAX_APPROACH_TILT_DEG or not _pads_free(rect, inst, own, pad_px):
                continue
            rects.append(rect)
        return rects

    def _true_mask(self, target: str) -> np.ndarray:
        """(H, W) bool: the target's pixels in the last capture's truth."""
        from drivers.sim import OBJECT_CLASSES

        masks = self._masks or self.world.render_masks(self.width_px, self.height_px)
        cid = OBJECT_CLASSES.index(target) if target in OBJECT_CLASSES else -1
        return masks.class_id == cid

    @staticmethod
    def _iou(predicted: np.ndarray, true_mask: np.ndarray) -> float:
        """IoU of a predicted mask (resized to the truth's size where it differs) with the true one; NaN when
        both are empty."""
        pred = np.asarray(predicted, bool)
        if pred.shape != true_mask.shape:
            import cv2

            pred = cv2.resize(pred.astype(np.uint8), true_mask.shape[::-1], interpolation=cv2.INTER_NEAREST) > 0
        union = np.logical_or(pred, true_mask).sum()
        return float(np.logical_and(pred, true_mask).sum() / union) if union else float("nan")

    def score_detection(self, detection: Any, labels: np.ndarray, target: str) -> tuple[bool, float]:
        from perception.metrics import rectangle_match

        iou = self._iou(detection.mask, self._true_mask(target))
        truths = self.true_grasps(target)
        ok = detection.class_name == target and bool(truths) and rectangle_match(detection.grasp, truths)
        return bool(ok), iou

    def score_miss(self, predicted: np.ndarray, target: str, min_visible_px: int = 1) -> float | None:
        true_mask = self._true_mask(target)
        if int(true_mask.sum()) < max(1, int(min_visible_px)):
            return None
        return self._iou(predicted, true_mask)

    def target_lifted(self, target: str) -> bool:
        poses = self.world.object_poses()
        if target not in poses or target not in self._start_z:
            return False
        return float(poses[target][2, 3]) > self._start_z[target] + 0.05
