"""Simulator benchmark: rendering the tripod view and stepping physics.

    python tests/bench/bench_sim.py [--json] [--repeats N]

Prints a table of medians. Baselines measured in the same run: a bare `mujoco.mj_step` loop on the
same model and scene (no servo interpolation, no Python per step), and a plain RGB render, so the
ratios say what the driver layer costs on top of MuJoCo itself; the camera's capture (lens warp, colour
noise, depth model) is compared with the same capture through ideal sensors (a pinhole lens, no colour
noise). The AUBO driver's round trip
(`AuboArm.joint_positions()` against the fake controller on 127.0.0.1) is compared the same way with
the identical JSON-RPC exchange written and read on a bare socket.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import socket
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import mujoco
import numpy as np

from cell.robot.description import aubo_i5
from cell.robot.trajectory import JointTrajectory
from drivers.aubo import AuboArm, AuboConfig
from drivers.aubo_fake import FakeAuboController
from drivers.sim import SimArmConfig, SimCameraConfig, SimGripperConfig, SimWorld, SimWorldSpec, sample_scene
from drivers.sim.arm import SimArm
from drivers.sim.camera import SimCamera
from drivers.sim.gripper import SimGripper

PERIOD_S = 0.008


def _ms(samples: list[float]) -> float:
    return 1e3 * statistics.median(samples)


def _timed(fn, repeats: int) -> list[float]:
    fn()  # warm-up: the first call creates the GL context and uploads textures
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def _interleaved(fns, repeats: int) -> list[list[float]]:
    """`_timed` for several functions taking turns, so that a measurement and its baseline see the same
    machine load (other jobs come and go within a run)."""
    for fn in fns:
        fn()
    out: list[list[float]] = [[] for _ in fns]
    for _ in range(repeats):
        for samples, fn in zip(out, fns, strict=True):
            t0 = time.perf_counter()
            fn()
            samples.append(time.perf_counter() - t0)
    return out


def _back_and_forth(q0: np.ndarray, q1: np.ndarray, duration_s: float) -> JointTrajectory:
    """q0 -> q1 -> q0 with a cosine profile, sampled at the controller period."""
    t = np.arange(0.0, duration_s + 1e-9, PERIOD_S)
    s = 0.5 - 0.5 * np.cos(2 * np.pi * t / duration_s)  # (N,)
    sd = np.pi / duration_s * np.sin(2 * np.pi * t / duration_s)
    sdd = 2 * np.pi**2 / duration_s**2 * np.cos(2 * np.pi * t / duration_s)
    dq = q1 - q0
    return JointTrajectory(t, q0 + s[:, None] * dq, sd[:, None] * dq, sdd[:, None] * dq, PERIOD_S, "bench")


def _aubo_fake_roundtrips(n: int) -> tuple[list[float], list[float]]:
    """Round trips against a `FakeAuboController` on 127.0.0.1: `AuboArm.joint_positions()` with the
    session (getRobotNames) set up beforehand, so that the JSON-RPC call is counted alone; and, as the
    baseline, the same bare-JSON request encoded, written, its reply read and decoded on a bare socket."""
    method = "rob1.RobotState.getJointPositions"
    with FakeAuboController() as fake:
        with AuboArm(AuboConfig(host=fake.host, port=fake.port)) as arm:
            driver = _timed(arm.joint_positions, n)
        with socket.create_connection((fake.host, fake.port), timeout=2.0) as sock:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # as the driver does
            ids = itertools.count(1)
            decoder = json.JSONDecoder()

            def call(name: str, params: list) -> object:
                request = {"jsonrpc": "2.0", "method": name, "params": params, "id": next(ids)}
                sock.sendall(json.dumps(request, separators=(",", ":")).encode())
                text = ""
                while True:  # one bare JSON object, no delimiter: decode until it is whole
                    text += sock.recv(65536).decode()
                    try:
                        reply, _ = decoder.raw_decode(text)
                        break
                    except json.JSONDecodeError:
                        continue
                if "result" not in reply:
                    raise RuntimeError(f"fake AUBO controller answered {name} with {reply}")
                return reply["result"]

            call("getRobotNames", [])
            bare = _timed(lambda: call(method, []), n)
    return driver, bare


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    ap.add_argument("--repeats", type=int, default=20, help="renders per measurement")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    world = SimWorld(aubo_i5(), SimWorldSpec())
    cam_cfg = SimCameraConfig()
    camera = SimCamera(cam_cfg, world)
    arm = SimArm(SimArmConfig(), world)
    gripper = SimGripper(SimGripperConfig(), world)
    for dev in (camera, arm, gripper):
        dev.connect()
    scene = sample_scene(world.spec, "multi", n_distractors=(5, 5), seed=args.seed)
    world.reset(scene)
    w, h = cam_cfg.width_px, cam_cfg.height_px

    rgb_only, rgbd_seg = _interleaved([lambda: world.render(w, h, rgb=True, depth=False),
                                       lambda: world.render(w, h, rgb=True, depth=True, masks=True)], args.repeats)
    # The same capture with ideal sensors (a pinhole lens, no colour noise): what the realism costs.
    ideal = SimCamera(SimCameraConfig(distortion=(0.0,) * 5, rgb_read_noise_dn=0.0, rgb_shot_noise_gain_dn=0.0), world)
    ideal.connect()
    capture, ideal_capture = _interleaved([camera.capture, ideal.capture], args.repeats)
    masks = _timed(lambda: world.render_masks(w, h), args.repeats)

    # Physics while the arm plays a trajectory through the scene's airspace (objects resting below).
    q_home = arm.joint_positions()
    q_far = q_home + np.array([0.6, -0.3, 0.4, 0.3, 0.0, 0.5])
    traj = _back_and_forth(q_home, q_far, 4.0)
    exec_rtf = []
    for _ in range(3):
        t0 = time.perf_counter()
        res = arm.execute(traj)
        exec_rtf.append(res.duration_s / (time.perf_counter() - t0))

    # Grasp-sized physics: gripper close and open on nothing (its own control loop).
    grip_t = _timed(lambda: (gripper.close(0.5), gripper.open()), 3)

    # Baseline: bare mj_step on a copy of the same state, as many steps as one trajectory run.
    data = mujoco.MjData(world.model)
    mujoco.mj_copyData(data, world.model, world.data)
    n_steps = round(traj.duration_s / world.model.opt.timestep)
    bare_rtf = []
    for _ in range(3):
        t0 = time.perf_counter()
        mujoco.mj_step(world.model, data, nstep=n_steps)
        bare_rtf.append(n_steps * world.model.opt.timestep / (time.perf_counter() - t0))
    world.close()

    aubo_rt, bare_rt = _aubo_fake_roundtrips(max(50, 25 * args.repeats))

    result = {
        "render_rgbd_seg_median_ms": _ms(rgbd_seg),
        "render_rgb_median_ms": _ms(rgb_only),
        "render_masks_median_ms": _ms(masks),
        "camera_capture_median_ms": _ms(capture),
        "camera_capture_ideal_sensors_median_ms": _ms(ideal_capture),
        "physics_realtime_factor": statistics.median(exec_rtf),
        "bare_mj_step_realtime_factor": statistics.median(bare_rtf),
        "gripper_close_open_median_ms": _ms(grip_t),
        "aubo_fake_roundtrip_median_ms": _ms(aubo_rt),
        "bare_jsonrpc_roundtrip_median_ms": _ms(bare_rt),
        "aubo_roundtrips_timed": len(aubo_rt),
        "image_size_px": [w, h],
        "objects_in_scene": len(scene.objects),
        "timestep_s": float(world.model.opt.timestep),
        "mujoco_version": mujoco.__version__,
        "gl_backend": os.environ.get("MUJOCO_GL", ""),
        # Other work on the machine slows rendering most: say how busy it was.
        "load_average_1min": os.getloadavg()[0],
        "cpu_count": os.cpu_count(),
    }
    if args.json:
        print(json.dumps(result))
        return 0
    rows = [
        ("render RGB + depth + segmentation", f"{result['render_rgbd_seg_median_ms']:.1f} ms",
         f"{result['render_rgbd_seg_median_ms'] / result['render_rgb_median_ms']:.2f}x RGB alone"),
        ("render RGB alone (baseline)", f"{result['render_rgb_median_ms']:.1f} ms", "1.00x"),
        ("render masks alone", f"{result['render_masks_median_ms']:.1f} ms", ""),
        ("camera capture (lens, colour noise, depth model)", f"{result['camera_capture_median_ms']:.1f} ms",
         f"{result['camera_capture_median_ms'] / result['camera_capture_ideal_sensors_median_ms']:.2f}x ideal"),
        ("camera capture, ideal sensors (baseline)", f"{result['camera_capture_ideal_sensors_median_ms']:.1f} ms",
         "1.00x"),
        ("physics while executing (x real time)", f"{result['physics_realtime_factor']:.1f}",
         f"{result['physics_realtime_factor'] / result['bare_mj_step_realtime_factor']:.2f}x bare"),
        ("bare mj_step (x real time, baseline)", f"{result['bare_mj_step_realtime_factor']:.1f}", "1.00x"),
        ("gripper close + open on nothing", f"{result['gripper_close_open_median_ms']:.1f} ms", ""),
        ("AUBO joint_positions() round trip (fake)", f"{result['aubo_fake_roundtrip_median_ms']:.3f} ms",
         f"{result['aubo_fake_roundtrip_median_ms'] / result['bare_jsonrpc_roundtrip_median_ms']:.2f}x bare"),
        ("bare JSON-RPC round trip (baseline)", f"{result['bare_jsonrpc_roundtrip_median_ms']:.3f} ms", "1.00x"),
    ]
    print(f"sim benchmark: {w}x{h}, {len(scene.objects)} objects, MuJoCo {mujoco.__version__}, "
          f"MUJOCO_GL={result['gl_backend']}; load average {result['load_average_1min']:.2f} "
          f"on {result['cpu_count']} cores")
    width = max(len(r[0]) for r in rows)
    for name, value, ratio in rows:
        print(f"  {name:<{width}}  {value:>10}  {ratio}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
