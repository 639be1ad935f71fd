"""Write small trial recordings in the layout of docs/recording.md (version 1), with rerun's own API and
nothing of this package, so that the report and review tests (and the report benchmark) read files
exactly as a third-party writer following the document would produce them."""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import rerun as rr

APPLICATION_ID = "cell-trial"
CLASS_NAMES = ("background", "cup", "mouse", "stapler")
STATES = ("capture", "segment", "select_target", "plan", "grasp", "verify_lift", "place")


@dataclass
class Trial:
    """One trial's outcome, as `trial/outcome` holds it, plus what the writer varies in tests."""

    trial: int
    target: str = "cup"
    scene: str = "single"
    detected: bool = True
    detected_known: bool = True
    lifted: bool = True
    reason: str = "none"
    reason_state: str = "none"
    target_iou: float = 0.8
    duration_s: float = 7.0
    durations: dict[str, float] = field(default_factory=lambda: {s: 0.1 * (i + 1) for i, s in enumerate(STATES)})
    sim: bool = True
    seed: int = 0
    misses_counted: bool | None = True  # None: a recording from before the field existed


def write_trial(
    run_dir: Path,
    t: Trial,
    *,
    run_id: str | None = None,
    checkpoint_sha256: str = "0f" * 32,
    application_id: str = APPLICATION_ID,
    layout_version: int = 1,
    image_hw: tuple[int, int] = (48, 64),
    rgb_fill: tuple[int, int, int] | None = None,
    captures: int = 1,
    motion_segments: int = 1,
    outcome: bool = True,
) -> Path:
    """Write `run_dir/trial-NNN.rrd` for trial `t` and close it (footer written); return its path.
    `rgb_fill` paints the camera image one colour (random noise otherwise), for a viewer test to find;
    `captures` and `motion_segments` make a file as large and as many-chunked as a real trial's."""
    run_dir.mkdir(parents=True, exist_ok=True)
    run_id = run_id or run_dir.name
    path = run_dir / f"trial-{t.trial:03d}.rrd"
    rec = rr.RecordingStream(application_id, recording_id=f"{run_id}/trial-{t.trial:03d}")
    rec.save(path)
    rec.log("trial/meta", rr.AnyValues(
        layout_version=layout_version, run_id=run_id, trial=t.trial, target=t.target, scene=t.scene, sim=t.sim,
        checkpoint_sha256=checkpoint_sha256, class_names=list(CLASS_NAMES), seed=t.seed if t.sim else -1,
    ), static=True)
    rec.log("world/camera/image", rr.AnnotationContext(list(enumerate(CLASS_NAMES))), static=True)
    rec.log("world/robot/base", rr.Boxes3D(centers=[[0, 0, 0.06]], half_sizes=[[0.08, 0.08, 0.06]]), static=True)

    h, w = image_hw
    target_id = CLASS_NAMES.index(t.target) if t.target in CLASS_NAMES else 1
    rng = np.random.default_rng(t.trial)
    rec.set_time("trial_time", duration=0.0)
    rec.log("world/camera", rr.Transform3D(translation=[0.6, 0.0, 0.6], mat3x3=np.diag([1.0, -1.0, -1.0])))
    rec.log("world/camera/image", rr.Pinhole(focal_length=[60.0, 60.0], principal_point=[w / 2, h / 2],
                                             resolution=[w, h]))
    seg = np.zeros((h, w), np.uint8)
    seg[h // 4: h // 2, w // 4: w // 2] = target_id
    for k in range(captures):
        rec.set_time("trial_time", duration=0.01 * k)
        rgb = rng.integers(0, 255, (h, w, 3), dtype=np.uint8) if rgb_fill is None else np.full((h, w, 3), rgb_fill,
                                                                                                  np.uint8)
        rec.log("world/camera/image/rgb", rr.Image(rgb))
        depth = rng.uniform(0.5, 0.7, (h, w)).astype(np.float32)
        depth[0, 0] = np.nan
        rec.log("world/camera/image/depth", rr.DepthImage(depth, meter=1.0))
        rec.log("world/camera/image/truth", rr.SegmentationImage(seg))
    states = ("capture", *STATES[1:], "done" if t.lifted else "failed")
    now = 0.0
    for a, b in itertools.pairwise(states):
        now += t.durations.get(a, 0.05)
        rec.set_time("trial_time", duration=now)
        failed = b == "failed"
        rec.log("trial/states", rr.TextLog(f"{a} -> {b}" + (f" ({t.reason})" if failed else ""),
                                           level="ERROR" if failed else "INFO"))
        if a == "segment":
            rec.log("world/camera/image/segmentation", rr.SegmentationImage(seg))
            box = [[w / 4, h / 4], [w / 2, h / 4], [w / 2, h / 2], [w / 4, h / 2], [w / 4, h / 4]]
            rec.log("world/camera/image/detections",
                    rr.LineStrips2D([box], labels=[f"{t.target} 0.97"], class_ids=[target_id]))
            rec.log("world/camera/image/chosen", rr.LineStrips2D([box], colors=[[255, 200, 0]]))
        if a == "plan":
            rec.log("world/grasp", rr.Transform3D(translation=[0.5, 0.1, 0.05]))
            x0, x1, y0, y1 = w * 0.3, w * 0.45, h * 0.3, h * 0.45
            inner = [[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]]
            rec.log("world/camera/image/executed_grasp", rr.LineStrips2D([inner], colors=[[0, 255, 255]],
                                                                         labels=["executed, opening 60.0 mm"]))
            rec.log("world/grasp", rr.Arrows3D(vectors=np.eye(3) * 0.05, colors=[[255, 0, 0], [0, 255, 0],
                                                                                 [0, 0, 255]]))
            # the joint series live on motion_time alone, one column batch per motion segment
            for seg_k in range(motion_segments):
                t_s = 2.0 * seg_k + np.linspace(0.0, 2.0, 200 if motion_segments > 1 else 4)
                for base, offset in (("joints/planned", 0.0), ("joints/executed", 0.001)):
                    for j in range(6):
                        rec.send_columns(f"{base}/j{j + 1}", indexes=[rr.TimeColumn("motion_time", duration=t_s)],
                                         columns=rr.Scalars.columns(scalars=0.1 * j * np.sin(t_s) + offset))
        if a == "grasp":
            rec.log("gripper/width_m", rr.Scalars(0.03))
            rec.log("gripper/state", rr.TextLog("close: closed holding" if t.lifted else "close: closed empty"))
    rec.set_time("trial_time", duration=t.duration_s)
    rec.log("trial/state_durations", rr.AnyValues(**t.durations))
    if outcome:
        rec.log("trial/outcome", rr.AnyValues(
            trial=t.trial, target=t.target, scene=t.scene, detected=t.detected, detected_known=t.detected_known,
            lifted=t.lifted, reason=t.reason, reason_state=t.reason_state if not t.lifted else "none",
            reason_detail="none", final_state="done" if t.lifted else "failed",
            target_iou=float(t.target_iou) if t.sim else math.nan, duration_s=t.duration_s,
            motion_s=t.duration_s * 0.9, compute_s=t.duration_s * 0.05, opening_m=0.06,
            **({"truth_lifted": t.lifted} if t.sim else {}),
            **({} if t.misses_counted is None else {"misses_counted": t.misses_counted}),
        ))
    rec.disconnect()  # writes the footer: the file is closed as the recorder closes it
    return path
