"""Report benchmark: `cell report` on 100 trial recordings against merely opening the files.

    python tests/bench/bench_report.py [--json] [--trials N] [--runs R]

Writes N trial recordings (default 100) in the layout of docs/recording.md with rerun's own API
(tests/cell/rrd_helpers.py) into a temporary folder: two runs, five targets, single and multi scenes, each
file the size and chunk count of a simulated trial (one 640x480 capture with depth and masks, twenty
motion segments of twelve joint series: about 3.5 MB and 260 chunks; a `cell run --sim` trial is 2.7 MB
and 308 chunks). Then, R times each, the median wall time of:

* baseline: opening every file the way any reader must (`rerun.chunk.RrdReader(path).store()`: header,
  footer and chunk manifest, no chunk data);
* decoding every chunk of every file (`store().stream().to_chunks()`), which the report does to find
  corrupt files: the floor under the report's time;
* report: `tasks.report.build_report` on the two run folders plus rendering it as Markdown (what
  `cell report` does after start-up);
* `cell report` as a process: the same, plus Python start-up and imports.

Prints a table of medians and ratios against the baseline; `--json` prints one object with
`report_seconds_per_100_trials`. The header carries the 1-minute load average: compare runs on an
otherwise idle machine only.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
os.environ["RERUN"] = "on"  # a RERUN=off in the environment would make the writer a no-op

import rerun as rr

from tasks.report import build_report, to_markdown
from tests.cell.rrd_helpers import Trial, write_trial

ROOT = Path(__file__).resolve().parents[2]
TARGETS = ("cup", "mouse", "stapler", "tape", "lipstick")
REASONS = ("grasp_missed", "unreachable", "target_not_found", "lift_failed")


def write_runs(root: Path, n: int) -> list[Path]:
    """N trials over two run folders; every seventh trial fails with one of REASONS."""
    dirs = [root / "run-bench-1", root / "run-bench-2"]
    for i in range(n):
        d = dirs[i % 2]
        number = i // 2 + 1
        failed = i % 7 == 3
        t = Trial(number, target=TARGETS[(i // 2) % len(TARGETS)], scene=("single", "multi")[(i // 10) % 2],
                  lifted=not failed, reason=REASONS[i % len(REASONS)] if failed else "none",
                  reason_state="grasp" if failed else "none", target_iou=0.5 + 0.4 * ((i * 37) % 100) / 100)
        write_trial(d, t, image_hw=(480, 640), motion_segments=20)
    return dirs


def median_s(fn, runs: int) -> float:
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    ap.add_argument("--trials", type=int, default=100, help="trial recordings to write and report on")
    ap.add_argument("--runs", type=int, default=3, help="timed repetitions of each measurement (median)")
    args = ap.parse_args()
    if args.trials < 2 or args.runs < 1:
        ap.error("--trials must be at least 2 and --runs at least 1")

    with tempfile.TemporaryDirectory(prefix="bench-report-") as tmp:
        t0 = time.perf_counter()
        dirs = write_runs(Path(tmp), args.trials)
        write_s = time.perf_counter() - t0
        files = sorted(p for d in dirs for p in d.glob("trial-*.rrd"))
        size_mb = sum(p.stat().st_size for p in files) / len(files) / 1e6

        def open_all() -> None:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                for p in files:
                    rr.chunk.RrdReader(p).store()

        def decode_all() -> None:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                for p in files:
                    rr.chunk.RrdReader(p).store().stream().to_chunks()

        def report() -> None:
            rep = build_report(dirs)
            to_markdown(rep)
            assert rep["trials_counted"] == args.trials, rep["skipped"]

        def report_process() -> None:
            subprocess.run([sys.executable, "-m", "cell.cli", "report", *map(str, dirs), "--format", "json"],
                           cwd=ROOT, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                           env={**os.environ, "PYTHONPATH": str(ROOT)})

        open_all()  # first touch: page cache and lazy imports out of the timings
        baseline = median_s(open_all, args.runs)
        decode_s = median_s(decode_all, args.runs)
        rep_s = median_s(report, args.runs)
        proc_s = median_s(report_process, args.runs)

    per100 = 100.0 / args.trials
    res = {
        "trials": args.trials,
        "runs": args.runs,
        "file_mb": round(size_mb, 2),
        "write_seconds": round(write_s, 3),
        "baseline_open_seconds_per_100_trials": baseline * per100,
        "decode_all_seconds_per_100_trials": decode_s * per100,
        "report_seconds_per_100_trials": rep_s * per100,
        "report_process_seconds_per_100_trials": proc_s * per100,
        "report_to_open_ratio": rep_s / baseline,
        "target_seconds_per_100_trials": 5.0,
        "load_average_1min": os.getloadavg()[0],
        "rerun_sdk": rr.__version__,
    }
    if args.json:
        print(json.dumps(res))
        return 0
    print(f"report benchmark: {args.trials} trials ({size_mb:.1f} MB each), median of {args.runs} runs, "
          f"load average {res['load_average_1min']:.1f}, rerun-sdk {rr.__version__}")
    print(f"{'measurement':40s} {'median s':>9s} {'ms/trial':>9s} {'x open':>7s}")
    for name, s in (("baseline: open every file (store())", baseline),
                    ("decode every chunk (to_chunks())", decode_s), ("report (build + markdown)", rep_s),
                    ("cell report as a process", proc_s)):
        print(f"{name:40s} {s:9.3f} {1000 * s / args.trials:9.2f} {s / baseline:7.2f}")
    print(f"report per 100 trials: {res['report_seconds_per_100_trials']:.2f} s (target < 5 s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
