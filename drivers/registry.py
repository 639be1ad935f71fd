"""Build drivers from config by type name, loading a driver's module only when its type is asked for.

The built-in drivers are named in a table by module path, config class and factory; nothing is imported
until `get` (or `build`) asks for one type, so a real cell never loads the simulator and a simulated one
never loads an SDK. `types_of` lists type names from the table alone. Driver modules do not import this
one; other drivers join through `register`. `cell.config` validates a device section against the
type's config class, and `build` constructs the driver. No if/elif chains over device types anywhere.
"""

from __future__ import annotations

import importlib
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from cell.core.errors import ConfigError

__all__ = ["KINDS", "DriverSpec", "build", "get", "register", "types_of"]

# The order in which a cell config lists (and messages name) its devices.
KINDS = ("arm", "gripper", "camera")


@dataclass(frozen=True)
class DriverSpec:
    kind: str
    type_name: str
    config_cls: type
    factory: Callable[..., Any]  # factory(config, context: DriverContext | None) -> Device


@dataclass(frozen=True)
class _Builtin:
    module: str  # imported on first use
    config: str  # names in that module
    factory: str


_BUILTIN: dict[tuple[str, str], _Builtin] = {
    ("arm", "aubo"): _Builtin("drivers.aubo", "AuboConfig", "build_aubo"),
    ("arm", "sim"): _Builtin("drivers.sim.arm", "SimArmConfig", "build_sim_arm"),
    ("gripper", "ag95"): _Builtin("drivers.gripper_modbus", "Ag95Config", "build_ag95"),
    ("gripper", "robotiq"): _Builtin("drivers.gripper_modbus", "RobotiqConfig", "build_robotiq"),
    ("gripper", "sim"): _Builtin("drivers.sim.gripper", "SimGripperConfig", "build_sim_gripper"),
    ("camera", "realsense"): _Builtin("drivers.realsense", "RealSenseConfig", "build_realsense"),
    ("camera", "replay"): _Builtin("drivers.replay", "ReplayCameraConfig", "build_replay_camera"),
    ("camera", "sim"): _Builtin("drivers.sim.camera", "SimCameraConfig", "build_sim_camera"),
}

_REGISTERED: dict[tuple[str, str], DriverSpec] = {}  # by register(), and built-ins once loaded
_LOCK = threading.Lock()


def _check_kind(kind: str) -> None:
    if kind not in KINDS:
        raise ConfigError(f"unknown device kind {kind!r}; one of {', '.join(KINDS)}")


def register(kind: str, type_name: str, config_cls: type) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Decorator: register `factory(config, context)` building a `kind` driver named `type_name` (for
    drivers outside this package; a built-in type name cannot be taken)."""
    _check_kind(kind)
    if (kind, type_name) in _BUILTIN:
        raise ValueError(f"{kind} type {type_name!r} is a built-in driver; register under another name")

    def deco(factory: Callable[..., Any]) -> Callable[..., Any]:
        with _LOCK:
            _REGISTERED[(kind, type_name)] = DriverSpec(kind, type_name, config_cls, factory)
        return factory

    return deco


def types_of(kind: str) -> list[str]:
    """The type names of `kind`, without importing any driver."""
    _check_kind(kind)
    return sorted({t for (k, t) in (*_BUILTIN, *_REGISTERED) if k == kind})


def _load(kind: str, type_name: str, where: _Builtin) -> DriverSpec:
    module = importlib.import_module(where.module)
    spec = DriverSpec(kind, type_name, getattr(module, where.config), getattr(module, where.factory))
    with _LOCK:
        return _REGISTERED.setdefault((kind, type_name), spec)


def get(kind: str, type_name: str) -> DriverSpec:
    """The driver registered as `(kind, type_name)`, importing its module the first time."""
    _check_kind(kind)
    spec = _REGISTERED.get((kind, type_name))
    if spec is not None:
        return spec
    where = _BUILTIN.get((kind, type_name))
    if where is None:
        raise ConfigError(
            f"unknown {kind} type {type_name!r}; registered types: {', '.join(types_of(kind)) or 'none'}"
        )
    return _load(kind, type_name, where)


def build(kind: str, type_name: str, config: Any, context: Any = None) -> Any:
    """Construct (not connect) the driver registered under `(kind, type_name)`; `context` is the cell's
    `drivers.context.DriverContext` (sim drivers need its world; real ones take None)."""
    return get(kind, type_name).factory(config, context)
