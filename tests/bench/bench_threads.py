"""Perception thread-count benchmark: a shipped detector on the simulated camera's 640x480 frame, 1 vs 2 torch
threads, on a quiet machine and with one core kept busy by another process.

    python tests/bench/bench_threads.py [--repeats N] [--checkpoint CKPT] [--json]

`--checkpoint`: a checkpoint file or a shipped checkpoint's name (default: the default one, `families-rgbd`).

The baseline is 1 thread on the quiet machine, measured in the same run; `task.perception_threads`
takes its default from these figures.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))


def _spin(stop) -> None:
    x = 0
    while not stop.is_set():
        for _ in range(100000):
            x += 1


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--checkpoint", help="a checkpoint file or a shipped checkpoint's name")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    import torch

    from cell.config import resolve_checkpoint
    from perception.detector import GraspDetector
    from tests.bench.bench_perception import camera_frame

    rgb, depth = camera_frame()  # as the trial passes it (an RGB checkpoint ignores the depth)
    det = GraspDetector.from_checkpoint(resolve_checkpoint(args.checkpoint))

    def timed(threads: int) -> float:
        torch.set_num_threads(threads)
        det.detect_with_labels(rgb, None, 5, depth_m=depth)
        ts = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            det.detect_with_labels(rgb, None, 5, depth_m=depth)
            ts.append(time.perf_counter() - t0)
        return statistics.median(ts)

    rows = {}
    for busy in (False, True):
        stop = mp.Event()
        spinner = mp.Process(target=_spin, args=(stop,), daemon=True) if busy else None
        if spinner:
            spinner.start()
            time.sleep(0.5)
        try:
            for threads in (1, 2):
                rows[f"{'busy' if busy else 'quiet'}, {threads} thread{'s' if threads > 1 else ''}"] = timed(threads)
        finally:
            if spinner:
                stop.set()
                spinner.join(5)
    base = rows["quiet, 1 thread"]
    if args.json:
        print(json.dumps({k.replace(", ", "_").replace(" ", "_"): v for k, v in rows.items()}, indent=2))
        return 0
    print(f"{'machine, threads':24s} {'median':>10s} {'vs quiet 1 thread':>18s}")
    for k, v in rows.items():
        print(f"{k:24s} {v * 1000:8.1f} ms {v / base:17.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
