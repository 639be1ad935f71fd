"""The device contracts of `drivers/base.py`, checked the same way against every implementation, and the
registry that builds them (which loads a driver's module only when its type is asked for).

Arm: the simulated arm (bare, and behind the safety envelope as `cell.wiring` hands it to tasks) and the
AUBO driver against its loopback JSON-RPC fake. Gripper: the simulated one and the AG-95 / 2F-85 drivers
against pymodbus peers. Camera: the simulated one and the RealSense driver against a fake SDK replaying
a recording. The simulated devices share one world, built from the shipped sim config.
"""

from __future__ import annotations

import ast
import dataclasses
import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from cell.config import load_config, shipped_config_path
from cell.core.errors import ConfigError, DeviceNotConnectedError
from cell.robot.trajectory import JointTrajectory
from cell.wiring import build_devices
from drivers import registry
from drivers.aubo import AuboArm, AuboConfig
from drivers.aubo_fake import FakeAuboController
from drivers.base import Arm, Camera, ExecutionResult, Frame, Gripper, GripperState, SafetyMode
from drivers.realsense import RealSenseCamera
from drivers.safety import SafeArm
from tests.drivers.modbus_peers import make_rig
from tests.drivers.test_realsense import FakeSdk, record_frames
from tests.drivers.test_realsense import config as realsense_config

AUBO_PASSWORD = "contract-Zq7-s3cret"
AUBO_Q0 = np.array([0.1, -0.2, 0.3, -0.4, 0.5, -0.6])
AUBO_PERIOD_S = 0.002
GOAL_TOLERANCE_RAD = 5e-3  # the sim servos settle to ~1e-4 rad; the fake controller lands exactly
OPEN_TOLERANCE_M = 2e-3  # the sim stops within 0.5 mm per finger; Modbus positions are counts
NOT_CONNECTED = "call connect() first"

ROOT = Path(__file__).resolve().parents[2]

ARM_TYPES = ["sim", "sim-safe", "aubo"]
GRIPPER_TYPES = ["sim", "ag95", "robotiq"]
CAMERA_TYPES = ["sim", "realsense"]


# ------------------------------------------------------------------------------------------- rigs


@dataclass
class ArmRig:
    arm: Arm
    period_s: float
    nominal_q_rad: np.ndarray  # (6,) where the arm rests before any test moves it
    progress: Callable[[], float]  # controller periods executed so far (grows while a trajectory runs)


@dataclass
class GripperRig:
    gripper: Gripper
    stroke_m: float


@dataclass
class CameraRig:
    camera: Camera
    extras: dict[str, Any] = field(default_factory=dict)


@pytest.fixture(scope="module")
def sim_cell() -> Iterator[SimpleNamespace]:
    """One simulated cell from the shipped sim config; its world is shared by every sim device here."""
    cfg = load_config(shipped_config_path("sim.yaml"))
    wired = build_devices(cfg)
    yield SimpleNamespace(cfg=cfg, wired=wired, ctx=wired.context)
    wired.disconnect()
    wired.context.sim_world.close()


def _sim_device(cell: SimpleNamespace, kind: str) -> Any:
    """A fresh, unconnected sim driver of `kind` built by the registry on the cell's shared world."""
    dev = cell.cfg.devices[kind]
    return registry.build(kind, dev.type, dev.settings, cell.ctx)


def _sim_progress(cell: SimpleNamespace) -> Callable[[], float]:
    world = cell.ctx.sim_world
    period = cell.cfg.robot.controller_period_s
    return lambda: world.time_s / period


def _arm_rig(kind: str, request: pytest.FixtureRequest, stack: ExitStack) -> ArmRig:
    if kind in ("sim", "sim-safe"):
        cell = request.getfixturevalue("sim_cell")
        arm = _sim_device(cell, "arm")
        if kind == "sim-safe":
            arm = SafeArm(arm, cell.wired.arm.envelope)
        return ArmRig(arm, cell.cfg.robot.controller_period_s, np.asarray(cell.cfg.robot.home_rad), _sim_progress(cell))
    monkeypatch = request.getfixturevalue("monkeypatch")
    monkeypatch.setenv("CELL_AUBO_PASSWORD", AUBO_PASSWORD)
    fake = stack.enter_context(FakeAuboController(password=AUBO_PASSWORD, q0_rad=AUBO_Q0))
    config = AuboConfig(
        host="127.0.0.1", port=fake.port, servo_period_s=AUBO_PERIOD_S, call_timeout_s=1.0,
        reconnect_backoff_s=0.01, poll_period_s=0.002,
    )
    return ArmRig(AuboArm(config), AUBO_PERIOD_S, AUBO_Q0, lambda: float(len(fake.received_servo_points)))


def _gripper_rig(kind: str, request: pytest.FixtureRequest, stack: ExitStack) -> GripperRig:
    if kind == "sim":
        cell = request.getfixturevalue("sim_cell")
        return GripperRig(_sim_device(cell, "gripper"), cell.cfg.robot.gripper.stroke_m)
    rig = make_rig(kind)
    stack.callback(rig.server.__exit__)
    return GripperRig(rig.gripper, rig.stroke_m)


def _camera_rig(kind: str, request: pytest.FixtureRequest, stack: ExitStack) -> CameraRig:
    if kind == "sim":
        return CameraRig(_sim_device(request.getfixturevalue("sim_cell"), "camera"))
    path = request.getfixturevalue("tmp_path") / "realsense_recording.npz"
    record_frames(path)
    sdk = FakeSdk(path)
    request.getfixturevalue("monkeypatch").setitem(sys.modules, "pyrealsense2", sdk.module)
    return CameraRig(RealSenseCamera(realsense_config()), {"sdk": sdk})


def _rig_fixtures(kind: str, types: list[str], make: Callable[..., Any]) -> tuple[Any, Any]:
    """Two fixtures for device `kind` over the implementations in `types`: `<kind>_rig`, an unconnected
    rig, and `<kind>`, a connected one; both disconnect their device afterwards."""

    def rig_of(request: pytest.FixtureRequest, connect: bool) -> Iterator[Any]:
        with ExitStack() as stack:
            rig = make(request.param, request, stack)
            device = getattr(rig, kind)
            stack.callback(device.disconnect)
            if connect:
                device.connect()
            yield rig

    @pytest.fixture(name=f"{kind}_rig", params=types)
    def unconnected(request: pytest.FixtureRequest) -> Iterator[Any]:
        yield from rig_of(request, connect=False)

    @pytest.fixture(name=kind, params=types)
    def connected(request: pytest.FixtureRequest) -> Iterator[Any]:
        yield from rig_of(request, connect=True)

    return unconnected, connected


arm_rig, arm = _rig_fixtures("arm", ARM_TYPES, _arm_rig)
gripper_rig, gripper = _rig_fixtures("gripper", GRIPPER_TYPES, _gripper_rig)
camera_rig, camera = _rig_fixtures("camera", CAMERA_TYPES, _camera_rig)


# ---------------------------------------------------------------------------------------- helpers


def smooth_trajectory(q_from: np.ndarray, q_to: np.ndarray, n: int, period_s: float) -> JointTrajectory:
    """A cosine-profile joint path from q_from to q_to in n samples, at rest at both ends."""
    t = np.arange(n) * period_s  # (N,)
    s = 0.5 - 0.5 * np.cos(np.pi * np.linspace(0.0, 1.0, n))  # (N,)
    sd = 0.5 * np.pi / t[-1] * np.sin(np.pi * np.linspace(0.0, 1.0, n))
    sdd = 0.5 * (np.pi / t[-1]) ** 2 * np.cos(np.pi * np.linspace(0.0, 1.0, n))
    dq = q_to - q_from  # (6,)
    return JointTrajectory(t, q_from + s[:, None] * dq, sd[:, None] * dq, sdd[:, None] * dq, period_s, "contract")


def _arm_commands(rig: ArmRig) -> list[tuple[str, Callable[[], object]]]:
    q = rig.nominal_q_rad
    return [
        ("joint_positions", rig.arm.joint_positions),
        ("safety_mode", rig.arm.safety_mode),
        ("stop", rig.arm.stop),
        ("execute", lambda: rig.arm.execute(smooth_trajectory(q, q + 0.01, 5, rig.period_s))),
    ]


def _gripper_commands(rig: GripperRig) -> list[tuple[str, Callable[[], object]]]:
    g = rig.gripper
    return [("state", g.state), ("open", g.open), ("close", g.close)]


def _camera_commands(rig: CameraRig) -> list[tuple[str, Callable[[], object]]]:
    return [("capture", rig.camera.capture)]


def _assert_not_connected(commands: list[tuple[str, Callable[[], object]]]) -> None:
    for name, call in commands:
        try:
            call()
        except DeviceNotConnectedError as exc:
            assert NOT_CONNECTED in str(exc), f"{name}(): {exc}"
        else:
            pytest.fail(f"{name}() on a disconnected device did not raise DeviceNotConnectedError")


def _assert_lifecycle(device: Any, read: Callable[[], object]) -> None:
    """Context manager, idempotent connect/disconnect, and reconnect after disconnect."""
    assert not device.is_connected
    with device as entered:
        assert entered is device
        assert device.is_connected
        device.connect()
        assert device.is_connected
        read()
    assert not device.is_connected
    device.disconnect()
    assert not device.is_connected
    device.connect()
    read()
    device.disconnect()
    with pytest.raises(RuntimeError, match="inside the with block"), device:
        raise RuntimeError("inside the with block")
    assert not device.is_connected


def _wait_for(condition: Callable[[], bool], timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError("condition not reached in time")
        time.sleep(0.0005)


# -------------------------------------------------------------------------------------------- arm


def test_arm_commands_before_connect_raise(arm_rig: ArmRig) -> None:
    """Every arm command before connect() and after disconnect() raises DeviceNotConnectedError."""
    _assert_not_connected(_arm_commands(arm_rig))
    arm_rig.arm.connect()
    arm_rig.arm.disconnect()
    _assert_not_connected(_arm_commands(arm_rig))


def test_arm_lifecycle(arm_rig: ArmRig) -> None:
    """The arm connects and disconnects as a context manager (also on error), idempotently, and again."""
    _assert_lifecycle(arm_rig.arm, arm_rig.arm.joint_positions)


def test_arm_reads(arm: ArmRig) -> None:
    """joint_positions() is a finite (6,) array near the rest pose; safety_mode() is a SafetyMode that can move."""
    q = arm.arm.joint_positions()
    assert isinstance(q, np.ndarray) and q.shape == (6,)
    assert np.all(np.isfinite(q))
    mode = arm.arm.safety_mode()
    assert isinstance(mode, SafetyMode) and mode.can_move


def test_arm_executes_a_short_trajectory(arm: ArmRig) -> None:
    """A short smooth trajectory from the measured position completes, sends every sample, ends at its goal."""
    q0 = arm.arm.joint_positions()
    goal = q0 + np.array([0.04, -0.03, 0.03, 0.02, -0.02, 0.05])
    trajectory = smooth_trajectory(q0, goal, 60, arm.period_s)
    result = arm.arm.execute(trajectory)
    assert isinstance(result, ExecutionResult)
    assert result.completed and result.reason == ""
    assert result.samples_sent == len(trajectory)
    assert result.final_q_rad.shape == (6,)
    np.testing.assert_allclose(result.final_q_rad, goal, atol=GOAL_TOLERANCE_RAD)
    np.testing.assert_allclose(arm.arm.joint_positions(), goal, atol=GOAL_TOLERANCE_RAD)
    assert arm.arm.safety_mode().can_move


def test_arm_abort_from_another_thread(arm: ArmRig) -> None:
    """abort() from another thread ends a running execute early with completed=False."""
    q0 = arm.arm.joint_positions()
    trajectory = smooth_trajectory(q0, q0 + np.array([0.3, -0.2, 0.2, 0.2, -0.2, 0.3]), 3000, arm.period_s)
    start = arm.progress()

    def abort_once_moving() -> None:
        _wait_for(lambda: arm.progress() >= start + 20)
        arm.arm.abort()

    aborter = threading.Thread(target=abort_once_moving, daemon=True)
    aborter.start()
    result = arm.arm.execute(trajectory)
    aborter.join(timeout=5.0)
    assert not result.completed
    assert result.reason
    assert 1 <= result.samples_sent < len(trajectory)
    assert np.abs(result.final_q_rad - trajectory.q_rad[-1]).max() > 0.05
    assert arm.arm.safety_mode().can_move


# ---------------------------------------------------------------------------------------- gripper


def test_gripper_commands_before_connect_raise(gripper_rig: GripperRig) -> None:
    """Every gripper command before connect() and after disconnect() raises DeviceNotConnectedError."""
    _assert_not_connected(_gripper_commands(gripper_rig))
    gripper_rig.gripper.connect()
    gripper_rig.gripper.disconnect()
    _assert_not_connected(_gripper_commands(gripper_rig))


def test_gripper_lifecycle(gripper_rig: GripperRig) -> None:
    """The gripper connects and disconnects as a context manager (also on error), idempotently, and again."""
    _assert_lifecycle(gripper_rig.gripper, gripper_rig.gripper.state)


def test_gripper_open_and_close_on_nothing(gripper: GripperRig) -> None:
    """open() reaches the full stroke; close() on nothing ends not holding, near closed, without a fault."""
    opened = gripper.gripper.open()
    assert isinstance(opened, GripperState)
    assert opened.width_m == pytest.approx(gripper.stroke_m, abs=OPEN_TOLERANCE_M)
    assert not opened.holding and opened.fault == ""
    closed = gripper.gripper.close()
    assert isinstance(closed, GripperState)
    assert not closed.holding and closed.fault == ""
    assert closed.width_m < 0.1 * gripper.stroke_m
    reopened = gripper.gripper.open()
    assert reopened.width_m == pytest.approx(gripper.stroke_m, abs=OPEN_TOLERANCE_M)


def test_gripper_state_fields(gripper: GripperRig) -> None:
    """state() is a GripperState: float width within the stroke, bool holding and moving, empty fault."""
    state = gripper.gripper.state()
    assert isinstance(state, GripperState)
    assert isinstance(state.width_m, float)
    assert -1e-9 <= state.width_m <= gripper.stroke_m + OPEN_TOLERANCE_M
    assert isinstance(state.holding, bool)
    assert isinstance(state.moving, bool)
    assert isinstance(state.fault, str) and state.fault == ""


# ----------------------------------------------------------------------------------------- camera


def test_camera_commands_before_connect_raise(camera_rig: CameraRig) -> None:
    """capture() before connect() and after disconnect() raises DeviceNotConnectedError."""
    _assert_not_connected(_camera_commands(camera_rig))
    camera_rig.camera.connect()
    camera_rig.camera.disconnect()
    _assert_not_connected(_camera_commands(camera_rig))


def test_camera_lifecycle(camera_rig: CameraRig) -> None:
    """The camera connects and disconnects as a context manager (also on error), idempotently, and again."""
    _assert_lifecycle(camera_rig.camera, lambda: camera_rig.camera.intrinsics)


def test_camera_capture_frame(camera: CameraRig) -> None:
    """capture() gives uint8 (H, W, 3) RGB, float32 depth (NaN or finite > 0) and intrinsics of that size."""
    frame = camera.camera.capture()
    assert isinstance(frame, Frame)
    h, w = frame.depth_m.shape
    assert frame.rgb.dtype == np.uint8 and frame.rgb.shape == (h, w, 3)
    assert frame.depth_m.dtype == np.float32
    valid = ~np.isnan(frame.depth_m)
    assert valid.any(), "a frame with no valid depth at all"
    assert np.all(np.isfinite(frame.depth_m[valid])) and np.all(frame.depth_m[valid] > 0)
    intr = frame.intrinsics
    assert (intr.width_px, intr.height_px) == (w, h)
    assert intr == camera.camera.intrinsics
    assert intr.fx_px > 0 and intr.fy_px > 0
    assert 0 <= intr.cx_px <= w and 0 <= intr.cy_px <= h
    assert np.isfinite(frame.timestamp_s)


# --------------------------------------------------------------------------------------- registry


def _fresh_python(code: str) -> dict[str, Any]:
    """Run `code` in a new interpreter (no MUJOCO_GL set) and return the JSON it prints last."""
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120, check=False
    )
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


_LOADED = """
import json, os, sys
def loaded():
    return {"drivers": sorted(m for m in sys.modules if m.startswith("drivers.")),
            "heavy": sorted(m for m in ("mujoco", "torch") if m in sys.modules),
            "MUJOCO_GL": os.environ.get("MUJOCO_GL")}
"""


def test_registry_lists_types_without_importing_a_driver() -> None:
    """types_of() names every built-in type from the table alone; get() imports that type's module only."""
    out = _fresh_python(_LOADED + """
from drivers import registry
listed = {k: registry.types_of(k) for k in registry.KINDS}
before = loaded()
registry.get("arm", "aubo")
after = loaded()
print(json.dumps({"listed": listed, "before": before, "after": after}))
""")
    assert out["listed"] == {k: sorted(t for (kk, t) in registry._BUILTIN if kk == k) for k in registry.KINDS}
    assert all("sim" in types for types in out["listed"].values())
    assert out["before"]["drivers"] == ["drivers.registry"]
    assert set(out["after"]["drivers"]) - {"drivers.base"} == {"drivers.registry", "drivers.aubo"}
    assert out["after"]["heavy"] == [] and out["after"]["MUJOCO_GL"] is None


def test_real_cell_config_and_devices_import_neither_mujoco_nor_torch() -> None:
    """Loading the shipped real-cell config and building its drivers loads no MuJoCo, no torch and no
    simulator module, and leaves MUJOCO_GL unset."""
    out = _fresh_python(_LOADED + """
from cell.config import load_config, shipped_config_path
from cell.wiring import build_devices
devices = build_devices(load_config(shipped_config_path("aubo-real.yaml")))
print(json.dumps({**loaded(), "types": [type(d).__name__ for _, d in devices.all()]}))
""")
    assert out["heavy"] == [], f"a real cell imported {out['heavy']}"
    assert out["MUJOCO_GL"] is None
    assert not [m for m in out["drivers"] if m.startswith("drivers.sim")]
    assert out["types"] == ["SafeArm", "Ag95Gripper", "RealSenseCamera"]


def test_sim_config_loads_without_mujoco_until_the_world_is_built() -> None:
    """A sim config validates without importing MuJoCo or choosing a GL backend; building the world
    does both (EGL unless the caller chose)."""
    out = _fresh_python(_LOADED + """
from cell.config import load_config, shipped_config_path
from cell.wiring import build_sim_world
cfg = load_config(shipped_config_path("sim.yaml"))
before = loaded()
build_sim_world(cfg)
print(json.dumps({"before": before, "after": loaded()}))
""")
    assert out["before"]["heavy"] == [] and out["before"]["MUJOCO_GL"] is None
    assert out["after"]["heavy"] == ["mujoco"] and out["after"]["MUJOCO_GL"] == "egl"


def test_driver_modules_do_not_import_the_registry() -> None:
    """No driver module imports drivers.registry (also inside functions), so the registry's lazy imports
    can never close a loop."""
    offenders = []
    for path in sorted((ROOT / "drivers").rglob("*.py")):
        if path.name == "registry.py":
            continue
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
            if isinstance(node, ast.ImportFrom):
                names = [node.module or ""] + [f"{node.module}.{a.name}" for a in node.names]
            if "drivers.registry" in names:
                offenders.append(f"{path.relative_to(ROOT)}:{node.lineno}")
    assert not offenders


def test_every_builtin_type_resolves_to_a_config_and_a_factory() -> None:
    """Each table entry names a config dataclass and a callable factory in its module."""
    for kind in registry.KINDS:
        for type_name in registry.types_of(kind):
            spec = registry.get(kind, type_name)
            assert (spec.kind, spec.type_name) == (kind, type_name)
            assert dataclasses.is_dataclass(spec.config_cls) and callable(spec.factory)
            assert registry.get(kind, type_name) is spec  # loaded once


def test_register_adds_a_driver_and_unknown_names_are_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    """register() adds an outside driver under a new name; built-in names, unknown kinds and unknown
    types are refused with the valid choices."""
    monkeypatch.setattr(registry, "_REGISTERED", dict(registry._REGISTERED))

    @dataclasses.dataclass(frozen=True)
    class EchoConfig:
        width_px: int = 8

    @registry.register("camera", "echo", EchoConfig)
    def build_echo(config: EchoConfig, context: Any = None) -> tuple[str, int]:
        return ("echo", config.width_px)

    assert "echo" in registry.types_of("camera")
    assert registry.build("camera", "echo", EchoConfig(3)) == ("echo", 3)
    with pytest.raises(ValueError, match="built-in"):
        registry.register("camera", "sim", EchoConfig)
    with pytest.raises(ConfigError, match="one of arm, gripper, camera"):
        registry.types_of("lidar")
    valid = ", ".join(registry.types_of("camera"))
    assert valid.startswith("echo, ")
    with pytest.raises(ConfigError, match=f"unknown camera type 'kinect'; registered types: {valid}$"):
        registry.get("camera", "kinect")
