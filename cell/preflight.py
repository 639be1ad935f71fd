"""`cell check`: load every component of a cell and report one line each."""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from cell.core.errors import CellError, ConfigError
from cell.core.validate import closest

if TYPE_CHECKING:
    from cell.config import CellConfig

__all__ = ["check_target", "report_config_error", "run_preflight"]


class _Report:
    def __init__(self) -> None:
        self.failed = 0

    def line(self, component: str, ok: bool, text: str) -> None:
        self.failed += not ok
        print(f"{component:<12} {'ok  ' if ok else 'FAIL'} {text}", flush=True)

    def run(self, component: str, fn: Callable[[], str]) -> Any:
        t0 = time.perf_counter()
        try:
            text = fn()
        except CellError as e:
            self.line(component, False, str(e))
            return False
        except Exception as e:
            self.line(component, False, f"{type(e).__name__}: {e}")
            return False
        self.line(component, True, f"{text} ({(time.perf_counter() - t0) * 1000:.0f} ms)")
        return True


def report_config_error(error: ConfigError) -> int:
    """The preflight's line for a config that does not load; its exit status (2, a config error)."""
    _Report().line("config", False, str(error))
    return 2


def run_preflight(cfg: CellConfig, *, connect: bool = True) -> int:
    """Load and check every component of the cell `cfg`, one line each (connecting to the devices unless
    `connect` is false); 0 when every component is ok, 1 otherwise."""
    rep = _Report()
    rep.line("config", True, f"{cfg.source}{' (simulated cell)' if cfg.is_sim else ''}")

    state: dict[str, Any] = {}

    def robot() -> str:
        from cell.wiring import build_robot_model

        model = build_robot_model(cfg)
        state["model"] = model
        home = np.asarray(cfg.robot.home_rad)
        hit = model.collisions(home)
        if hit:
            raise CellError(f"robot.home_deg collides ({hit[0]}); pick a home pose clear of the table and fixtures")
        return f"{model.description.name}, {model.n_collision_pairs} collision pairs, home collision-free"

    def motion() -> str:
        from cell.wiring import build_planner

        model = state["model"]
        planner = build_planner(cfg, model)
        home = np.asarray(cfg.robot.home_rad)
        T_home = model.fk(home)
        q = planner.ik.solve(T_home, home)
        err_mm = float(np.linalg.norm(model.fk(q).translation - T_home.translation)) * 1000
        nudge = planner.joint_segment(home, home + np.radians([5.0, -5.0, 5.0, -5.0, 5.0, -5.0]), "check")
        p = T_home.translation
        return (
            f"home TCP at ({p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f}) m, IK round trip {err_mm:.4f} mm, "
            f"5 deg nudge timed at {nudge.duration_s:.2f} s, speed scale {cfg.robot.speed_scale}"
        )

    if rep.run("robot", robot):
        rep.run("motion", motion)

    def calibration() -> str:
        from calibration import load_calibration, resolve_calibration

        path, source = resolve_calibration(cfg.calibration_path, cfg.name)
        rec = load_calibration(path)
        md = rec.metadata
        t = rec.T_base_camera[:3, 3]
        return (
            f"{source} calibration {path}: camera at ({t[0]:.3f}, {t[1]:.3f}, {t[2]:.3f}) m, "
            f"{md.get('method')}, {md.get('samples')} samples, {md.get('residual_position_mm_rms'):.2f} mm rms, "
            f"made {md.get('created_utc')}{_age(md.get('created_utc'))}"
        )

    def checkpoint() -> str:
        from perception.detector import GraspDetector

        det = GraspDetector.from_checkpoint(cfg.checkpoint_path)
        state["classes"] = det.object_classes
        return f"{cfg.checkpoint_path.name}: {det.describe()}"

    def target() -> str:
        return check_target(cfg.task.target, state["classes"], cfg.checkpoint_path.name)

    rep.run("calibration", calibration)
    if rep.run("checkpoint", checkpoint):
        rep.run("target", target)

    if rep.failed == 0 or "model" in state:
        from cell.wiring import build_devices

        devices = None

        def build() -> str:
            nonlocal devices
            devices = build_devices(cfg, state.get("model"))
            return ", ".join(f"{k}: {d.type}" for k, d in cfg.devices.items())

        if rep.run("drivers", build) and devices is not None and connect:
            try:
                rep.run("arm", lambda: _check_arm(devices.arm))
                rep.run("gripper", lambda: _check_gripper(devices.gripper))
                rep.run("camera", lambda: _check_camera(devices.camera))
            finally:
                devices.disconnect()

    if rep.failed:
        print(f"{rep.failed} component(s) failed", file=sys.stderr)
        return 1
    return 0


def check_target(target: str, classes: Sequence[str], checkpoint: str) -> str:
    """The preflight line for `task.target`; `ConfigError` listing the valid names when the checkpoint
    `checkpoint` has no class `target` (its object classes are `classes`)."""
    if target not in classes:
        raise ConfigError(
            f"task.target {target!r} is not a class of {checkpoint}{closest(target, classes)}; "
            f"valid targets: {', '.join(classes)}; set task.target to one of them"
        )
    return f"task.target {target!r} is a class of {checkpoint}"


def _check_arm(arm) -> str:
    arm.connect()
    q = arm.joint_positions()
    mode = arm.safety_mode()
    if not mode.can_move:
        raise CellError(f"arm safety mode is {mode.value}; clear it on the controller before running")
    return f"connected, safety mode {mode.value}, q = [{', '.join(f'{math.degrees(v):.1f}' for v in q)}] deg"


def _check_gripper(gripper) -> str:
    gripper.connect()
    s = gripper.state()
    if s.fault:
        raise CellError(f"gripper reports a fault: {s.fault}")
    return f"connected, width {s.width_m * 1000:.1f} mm"


def _check_camera(camera) -> str:
    camera.connect()
    f = camera.capture()
    valid = float(np.isfinite(f.depth_m).mean()) * 100
    h, w = f.depth_m.shape
    return f"connected, {w}x{h}, {valid:.0f}% valid depth"


def _age(created_utc) -> str:
    """' (N days ago)' for an ISO UTC time stamp, '' when it cannot be read."""
    from datetime import UTC, datetime

    try:
        made = datetime.strptime(str(created_utc), "%Y-%m-%dT%H:%M:%SZ").replace(tzinfo=UTC)
    except ValueError:
        return ""
    days = (datetime.now(UTC) - made).total_seconds() / 86400.0
    return f" ({days:.0f} days ago)" if days >= 1 else f" ({days * 24:.1f} hours ago)"
