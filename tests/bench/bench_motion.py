"""Motion benchmark: IK, collision checks, ruckig segments and whole grasp plans.

    python tests/bench/bench_motion.py [--json] [--poses N]

Prints a table of medians; the baseline measured in the same run is one bare Pinocchio forward
kinematics call (the unit every IK iteration and collision check pays), so ratios are comparable
across machines.

The collision check is timed twice: on uniformly random configurations, most of which collide and
return at the first colliding pair, and on collision-free ones, where every pair is tested -- the cost
the planner pays on every sample of a path it accepts.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import pinocchio as pin

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from cell.core.errors import PlanningError
from cell.robot.config import PlanningConfig, RobotConfig, WorkspaceConfig
from cell.robot.model import RobotModel
from cell.robot.motion import MotionPlanner


def _timed(fn, *args):
    t0 = time.perf_counter()
    out = fn(*args)
    return time.perf_counter() - t0, out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    ap.add_argument("--poses", type=int, default=1000, help="random reachable TCP poses for IK")
    ap.add_argument("--plans", type=int, default=100, help="grasp plans to time")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    robot = RobotConfig()
    model = RobotModel.from_config(robot, WorkspaceConfig(), margin_m=PlanningConfig().collision_margin_m)
    planner = MotionPlanner(model, robot, PlanningConfig())
    rng = np.random.default_rng(args.seed)
    home = np.asarray(robot.home_rad)

    # Baseline: one forward kinematics call.
    fk_t = []
    for _ in range(2000):
        q = rng.uniform(model.lower_rad, model.upper_rad)
        t0 = time.perf_counter()
        pin.forwardKinematics(model.model, model.data, q)
        pin.updateFramePlacement(model.model, model.data, model.tcp_frame)
        fk_t.append(time.perf_counter() - t0)

    # IK over random reachable (in-limit, collision-free) TCP poses, from home.
    goals, free_q, drawn = [], [], 0
    while len(goals) < args.poses:
        q = rng.uniform(model.lower_rad, model.upper_rad)
        drawn += 1
        if not model.in_collision(q):
            goals.append(model.fk(q))
            free_q.append(q)
    ik_t, ok = [], 0
    for T in goals:
        t0 = time.perf_counter()
        try:
            q = planner.ik.solve(T, home)
            good = np.linalg.norm(pin.log6(model.fk(q).actInv(T)).vector) < 1e-4
        except PlanningError:
            good = False
        ik_t.append(time.perf_counter() - t0)
        ok += good

    col_t, col_hits = [], 0
    for _ in range(2000):
        q = rng.uniform(model.lower_rad, model.upper_rad)
        dt, hit = _timed(model.in_collision, q)
        col_t.append(dt)
        col_hits += hit
    # The full check: collision-free configurations (the IK goals' own), each pair tested.
    free_t = []
    for q in free_q * max(1, 2000 // len(free_q)):
        dt, hit = _timed(model.in_collision, q)
        assert not hit
        free_t.append(dt)

    seg_t = []
    for _ in range(500):
        a = home + rng.uniform(-0.5, 0.5, 6)
        b = home + rng.uniform(-0.5, 0.5, 6)
        seg_t.append(_timed(planner._ruckig, planner._otg6, a, b, planner.limits.velocity_rad_s,
                            planner.limits.acceleration_rad_s2, planner.limits.jerk_rad_s3)[0])

    # Whole grasp motions to random top-down grasps on the table in front of the arm.
    plan_t, plan_fail = [], 0
    down = np.diag([1.0, -1.0, -1.0])
    while len(plan_t) < args.plans:
        xy = rng.uniform([0.30, -0.25], [0.60, 0.25])
        T = pin.SE3(down @ pin.exp3(np.array([0.0, 0.0, rng.uniform(-np.pi / 2, np.pi / 2)])),
                    np.array([xy[0], xy[1], rng.uniform(0.02, 0.06)]))
        t0 = time.perf_counter()
        try:
            planner.plan_grasp(T, home)
        except PlanningError:
            plan_fail += 1
            if plan_fail > 10 * args.plans:
                break
            continue
        plan_t.append(time.perf_counter() - t0)

    ms, us = 1e3, 1e6
    fk_med = statistics.median(fk_t)
    res = {
        "fk_median_us": fk_med * us,
        "ik_median_ms": statistics.median(ik_t) * ms,
        "ik_p95_ms": float(np.percentile(ik_t, 95)) * ms,
        "ik_success_rate": ok / len(goals),
        "ik_poses": len(goals),
        "collision_check_median_us": statistics.median(col_t) * us,
        "collision_check_random_colliding_fraction": col_hits / len(col_t),
        "collision_check_free_median_us": statistics.median(free_t) * us,
        "collision_check_free_p95_us": float(np.percentile(free_t, 95)) * us,
        "collision_free_fraction_of_random_q": len(free_q) / drawn,
        "collision_pairs": model.n_collision_pairs,
        "ruckig_segment_median_us": statistics.median(seg_t) * us,
        "grasp_plan_median_ms": statistics.median(plan_t) * ms if plan_t else float("nan"),
        "grasp_plan_p95_ms": float(np.percentile(plan_t, 95)) * ms if plan_t else float("nan"),
        "grasp_plans": len(plan_t),
        "grasp_plans_refused": plan_fail,
    }
    if args.json:
        print(json.dumps(res))
        return 0
    rows = [
        ("forward kinematics (baseline)", res["fk_median_us"], "us", 1.0),
        ("IK solve, median", res["ik_median_ms"] * 1e3, "us", res["ik_median_ms"] * 1e3 / res["fk_median_us"]),
        ("IK solve, p95", res["ik_p95_ms"] * 1e3, "us", res["ik_p95_ms"] * 1e3 / res["fk_median_us"]),
        ("collision check, random q", res["collision_check_median_us"], "us",
         res["collision_check_median_us"] / res["fk_median_us"]),
        ("collision check, free q (full)", res["collision_check_free_median_us"], "us",
         res["collision_check_free_median_us"] / res["fk_median_us"]),
        ("ruckig segment", res["ruckig_segment_median_us"], "us",
         res["ruckig_segment_median_us"] / res["fk_median_us"]),
        ("grasp plan, median", res["grasp_plan_median_ms"] * 1e3, "us",
         res["grasp_plan_median_ms"] * 1e3 / res["fk_median_us"]),
    ]
    print(f"{'measure':<32} {'median':>12} {'unit':>5} {'x FK':>10}")
    for name, v, unit, ratio in rows:
        print(f"{name:<32} {v:>12.1f} {unit:>5} {ratio:>10.1f}")
    print(f"IK success rate {res['ik_success_rate']:.4f} over {res['ik_poses']} poses; "
          f"{res['grasp_plans']} grasp plans timed, {res['grasp_plans_refused']} refused (unreachable/colliding); "
          f"{res['collision_pairs']} collision pairs; "
          f"{100 * res['collision_check_random_colliding_fraction']:.0f}% of the random q collide (their check "
          f"stops at the first hit), the free q are the IK goals ({len(free_q)}, each timed "
          f"{len(free_t) // len(free_q)}x)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
