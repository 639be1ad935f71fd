"""Grasp-trial benchmark: the paper's Table V on the simulated cell, per-state medians, compute vs motion.

    python tests/bench/bench_trial.py [--trials-per-object N] [--objects cup,mouse] [--scenes single,multi]
                                      [--variants 2] [--sampled] [--randomise] [--checkpoint CKPT]
                                      [--grasp-candidates N] [--json]

Runs `cell run`'s trial loop (`cell.commands.run.execute`) for every object and scene kind with the
shipped checkpoint and calibration, recordings into a temporary folder. Prints the success table (detected
and physical success per object, single and multi, with the paper's figures beside the averages), the
failures by reason, per-state median times, and the compute-to-motion ratio: seconds of perception,
grasp pose, planning and recording per second of (simulated) motion, measured in the same trials.

`--sampled` rehearses on family instances from seeds kept out of every training set here
(`sim.objects: sampled`, instance seeds 1000000-1100000: the novel-instance range of the README's
held-out sets); `--randomise` also randomises the table, lights and intrinsics (each frame reports its own, as
a real camera does) and adds 0-4 clutter objects, but keeps the camera where the calibration has it: the trial's
grasps go through the calibration's T_base_camera, which a tripod moved by centimetres would invalidate, so
jittering it would measure the calibration's error, not the perception. `--checkpoint` runs another checkpoint
than the shipped one; `--grasp-candidates` tries that many of the target's grasps before a trial fails on
planning (`task.retries.grasp_candidates`, default 20).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from cell.commands.run import execute
from cell.config import load_config, shipped_config_path
from drivers.sim.config import SimRandomisation

OBJECTS = ("stapler", "cup", "mouse", "ring-pull-can", "toothbrush", "corkscrew", "lipstick", "screwdriver", "tape",
           "spectacle-case")
PAPER = {"detected_single": 0.96, "detected_multi": 0.87, "physical_success_single": 0.85,
         "physical_success_multi": 0.82}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials-per-object", type=int, default=10)
    ap.add_argument("--objects", default=",".join(OBJECTS))
    ap.add_argument("--scenes", default="single,multi")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--variants", default="", help="sim colour variants the objects wear (e.g. 2: the unseen tint)")
    ap.add_argument("--sampled", action="store_true", help="family instances from held-out seeds")
    ap.add_argument("--randomise", action="store_true",
                    help="randomised tables, lights, intrinsics and clutter (the camera stays where it is calibrated)")
    ap.add_argument("--checkpoint", help="a checkpoint file, or a shipped checkpoint's name (default: the default one)")
    ap.add_argument("--grasp-candidates", type=int, metavar="N",
                    help="the target's grasps tried before planning fails (task.retries.grasp_candidates)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    objects = [o for o in args.objects.split(",") if o]
    scenes = [s for s in args.scenes.split(",") if s]
    overrides = []
    if args.variants:
        overrides.append(f"task.sim_colour_variants=[{args.variants}]")
    if args.sampled:
        overrides += ["sim.objects=sampled", "sim.instance_seeds=[1000000,1100000]"]
    if args.grasp_candidates is not None:
        overrides.append(f"task.retries.grasp_candidates={args.grasp_candidates}")
    if args.checkpoint:
        from cell.config import SHIPPED_CHECKPOINTS

        name = args.checkpoint.strip()  # a shipped checkpoint's name, or a file from the working folder
        overrides.append(f"paths.checkpoint={name if name in SHIPPED_CHECKPOINTS else Path(name).resolve()}")
    rows: dict[str, dict[str, list]] = {o: {s: [] for s in scenes} for o in objects}
    outcomes = []
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory() as logs:
        base = load_config(shipped_config_path("sim.yaml"), [f"paths.logs_dir={logs}", *overrides])
        if args.randomise:
            looks = SimRandomisation.everything(camera_pose=False)  # the calibration holds for the trials
            base = dataclasses.replace(base, sim=dataclasses.replace(base.sim, randomise=looks))
        for o in objects:
            for s in scenes:
                task = dataclasses.replace(base.task, target=o, scene=s, trials=args.trials_per_object,
                                           seed=args.seed)
                cfg = dataclasses.replace(base, task=task)
                _, got, code = execute(cfg, prompt=False, yes=True, command="bench_trial")
                if code:
                    print(f"bench_trial: {o} {s} ended with code {code}", file=sys.stderr)
                    return code
                rows[o][s] = got
                outcomes += got
                if not args.json:
                    lifted = sum(x.lifted for x in got)
                    print(f"  {o:15s} {s:6s} lifted {lifted}/{len(got)}", file=sys.stderr, flush=True)
    wall = time.perf_counter() - t_start

    def frac(items, key):
        items = [x for x in items if key != "detected" or x.detected_known]
        return (sum(bool(getattr(x, key)) for x in items) / len(items)) if items else None

    result: dict = {"trials": len(outcomes), "wall_s": wall}
    for s in scenes:
        every = [x for o in objects for x in rows[o][s]]
        result[f"detected_{s}"] = frac(every, "detected")
        result[f"physical_success_{s}"] = frac(every, "lifted")
    motion = sum(x.motion_s for x in outcomes)
    compute = sum(x.compute_s for x in outcomes)
    result["compute_to_motion_ratio"] = compute / motion if motion else None
    result["seconds_per_trial"] = statistics.median(x.duration_s for x in outcomes) if outcomes else None
    result["motion_s_per_trial"] = statistics.median(x.motion_s for x in outcomes) if outcomes else None
    result["compute_s_per_trial"] = statistics.median(x.compute_s for x in outcomes) if outcomes else None
    states: dict[str, list[float]] = {}
    for x in outcomes:
        for k, v in x.state_durations_s.items():
            states.setdefault(k, []).append(v)
    result["state_median_s"] = {k: statistics.median(v) for k, v in states.items()}
    result["failures"] = dict(Counter(x.reason for x in outcomes if x.reason != "none"))
    result["per_object"] = {
        o: {f"{k}_{s}": frac(rows[o][s], key) for s in scenes for k, key in (("detected", "detected"),
                                                                            ("physical", "lifted"))}
        for o in objects
    }
    if args.json:
        print(json.dumps(result, indent=2))
        return 0

    def pct(v):
        return "   -  " if v is None else f"{100 * v:5.1f}%"

    head = " | ".join(f"{k} {s}" for s in scenes for k in ("detected", "physical"))
    print(f"| object | {head} |")
    print("|---" * (1 + 2 * len(scenes)) + "|")
    for o in objects:
        cells = " | ".join(pct(result["per_object"][o][f"{k}_{s}"]) for s in scenes for k in ("detected", "physical"))
        print(f"| {o} | {cells} |")
    avg = " | ".join(pct(result[f"{k}_{s}"]) for s in scenes for k in ("detected", "physical_success"))
    print(f"| average | {avg} |")
    paper = " | ".join(pct(PAPER.get(f"{k}_{s}")) for s in scenes for k in ("detected", "physical_success"))
    print(f"| paper (Table V) | {paper} |")
    print(f"\nfailures: {result['failures'] or 'none'}")
    print("per-state median (s): " + ", ".join(f"{k} {v:.3f}" for k, v in result["state_median_s"].items()))
    print(f"per trial (median): wall {result['seconds_per_trial']:.2f} s, motion {result['motion_s_per_trial']:.2f} s, "
          f"compute {result['compute_s_per_trial']:.3f} s; compute-to-motion ratio "
          f"{result['compute_to_motion_ratio']:.3f}; {len(outcomes)} trials in {wall:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
