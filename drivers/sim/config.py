"""Configuration of the simulated cell: the world (table, tripod camera, fixtures, physics) and the
three simulated devices.

Every numeric field carries `metadata={"min": .., "max": ..}`; the project's config loader checks those,
and `__post_init__` checks them again so that direct construction is just as safe. For tuple fields the
bounds apply to each element.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cell.core.errors import ConfigError

__all__ = [
    "FixtureBox",
    "SimArmConfig",
    "SimCameraConfig",
    "SimGripperConfig",
    "SimWorldSpec",
    "camera_pose",
    "depression_angle_deg",
    "tray_fixtures",
]

# The paper's tripod: about 60 cm above the table, optical axis 80 deg below the horizontal, on the
# side of the table opposite the arm. Looking at the workspace centre from 0.6 m up at 80 deg puts the
# camera 0.6 / tan(80 deg) = 0.106 m beyond that centre.
_CAMERA_HEIGHT_M = 0.60
_DEPRESSION_DEG = 80.0
_WORKSPACE_CENTRE_M = (0.45, 0.0, 0.0)
_CAMERA_POSITION_M = (
    _WORKSPACE_CENTRE_M[0] + _CAMERA_HEIGHT_M / math.tan(math.radians(_DEPRESSION_DEG)),
    0.0,
    _CAMERA_HEIGHT_M,
)


def _check_ranges(obj: Any, section: str) -> None:
    for f in dataclasses.fields(obj):
        meta = f.metadata
        value = getattr(obj, f.name)
        if value is None:
            continue
        if "length" in meta and isinstance(value, tuple) and len(value) != meta["length"]:
            raise ConfigError(f"{section}.{f.name} = {value!r} must have {meta['length']} elements")
        if "choices" in meta and value not in meta["choices"]:
            raise ConfigError(f"{section}.{f.name} = {value!r}; one of {', '.join(map(repr, meta['choices']))}")
        bounds = {k: meta[k] for k in ("min", "max", "gt") if k in meta}
        if not bounds:
            continue
        items = value if isinstance(value, tuple) else (value,)
        for v in items:
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise ConfigError(f"{section}.{f.name} = {value!r} must be numeric")
            bad = (
                not math.isfinite(v)
                or ("min" in bounds and v < bounds["min"])
                or ("max" in bounds and v > bounds["max"])
                or ("gt" in bounds and v <= bounds["gt"])
            )
            if bad:
                rng = ", ".join(f"{k} {b}" for k, b in bounds.items())
                raise ConfigError(
                    f"{section}.{f.name} = {value!r} is out of range ({rng}; per element for lists); "
                    f"default {f.default!r}"
                )


def _as_float_tuple(obj: Any, name: str, n: int, section: str) -> None:
    value = getattr(obj, name)
    try:
        t = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise ConfigError(f"{section}.{name} = {value!r} must be a sequence of {n} numbers") from None
    if len(t) != n:
        raise ConfigError(f"{section}.{name} = {value!r} must have {n} elements, got {len(t)}")
    object.__setattr__(obj, name, t)


def _as_int_tuple(obj: Any, name: str, section: str) -> None:
    value = getattr(obj, name)
    try:
        t = tuple(int(v) for v in value)
    except (TypeError, ValueError):
        raise ConfigError(f"{section}.{name} = {value!r} must be a list of integers") from None
    object.__setattr__(obj, name, t)


@dataclass(frozen=True)
class FixtureBox:
    """A static box in the world frame (a tray wall, a block): the fields of the planner's workspace
    boxes, so one list can describe both."""

    name: str
    size_m: tuple[float, float, float] = field(metadata={"gt": 0.0, "length": 3})  # full edge lengths
    position_m: tuple[float, float, float] = field(metadata={"length": 3})  # centre
    rpy_deg: tuple[float, float, float] = field(default=(0.0, 0.0, 0.0), metadata={"length": 3})
    rgba: tuple[float, float, float, float] = field(
        default=(0.55, 0.55, 0.6, 1.0), metadata={"min": 0.0, "max": 1.0, "length": 4}
    )

    def __post_init__(self) -> None:
        where = f"sim.fixtures[{self.name}]"
        _as_float_tuple(self, "size_m", 3, where)
        _as_float_tuple(self, "position_m", 3, where)
        _as_float_tuple(self, "rpy_deg", 3, where)
        _as_float_tuple(self, "rgba", 4, where)
        _check_ranges(self, where)
        if min(self.size_m) <= 0.0:
            raise ConfigError(f"{where}.size_m = {self.size_m} must be positive")


def tray_fixtures(
    center_xy_m: tuple[float, float], inner_m: float = 0.16, wall_m: float = 0.01, height_m: float = 0.04
) -> tuple[FixtureBox, ...]:
    """A square tray (floor plate and four walls) standing on the table: a place target."""
    cx, cy = center_xy_m
    half = inner_m / 2 + wall_m / 2
    outer = inner_m + 2 * wall_m
    colour = (0.25, 0.45, 0.3, 1.0)
    return (
        FixtureBox("tray_floor", (outer, outer, 0.005), (cx, cy, 0.0025), rgba=colour),
        FixtureBox("tray_wall_n", (wall_m, outer, height_m), (cx + half, cy, height_m / 2), rgba=colour),
        FixtureBox("tray_wall_s", (wall_m, outer, height_m), (cx - half, cy, height_m / 2), rgba=colour),
        FixtureBox("tray_wall_e", (inner_m, wall_m, height_m), (cx, cy + half, height_m / 2), rgba=colour),
        FixtureBox("tray_wall_w", (inner_m, wall_m, height_m), (cx, cy - half, height_m / 2), rgba=colour),
    )


@dataclass(frozen=True)
class SimWorldSpec:
    """The simulated table, tripod camera, fixtures and physics (the `sim:` section).

    World frame = robot base frame: x away from the robot towards the camera, z up, the base standing
    on the table top at `table_top_z_m`.
    """

    table_center_xy_m: tuple[float, float] = field(
        default=(0.35, 0.0), metadata={"min": -2.0, "max": 2.0, "length": 2}
    )
    table_size_m: tuple[float, float] = field(default=(1.6, 1.2), metadata={"min": 0.2, "max": 5.0, "length": 2})
    table_thickness_m: float = field(default=0.05, metadata={"min": 0.005, "max": 0.2})
    table_top_z_m: float = field(default=0.0, metadata={"min": -0.5, "max": 0.5})
    table_friction: float = field(default=0.6, metadata={"min": 0.05, "max": 2.0})
    timestep_s: float = field(default=0.002, metadata={"min": 1e-4, "max": 0.01})
    camera_position_m: tuple[float, float, float] = field(
        default=_CAMERA_POSITION_M, metadata={"min": -3.0, "max": 3.0, "length": 3}
    )
    camera_look_at_m: tuple[float, float, float] = field(
        default=_WORKSPACE_CENTRE_M, metadata={"min": -3.0, "max": 3.0, "length": 3}
    )
    # (x_min, y_min, x_max, y_max) on the table where scenes put objects: inside the camera's view and
    # reachable with a top-down grasp.
    scene_region_m: tuple[float, float, float, float] = field(
        default=(0.3, -0.24, 0.62, 0.24), metadata={"min": -2.0, "max": 2.0, "length": 4}
    )
    fixtures: tuple[FixtureBox, ...] = ()  # e.g. tray_fixtures((0.18, -0.42)); table top z is 0
    # Arm configuration the world starts in (the cell's usual home, -30 20 90 -20 90 0 deg): TCP above
    # the base side of the table, gripper pointing down, out of the camera's view.
    initial_arm_q_rad: tuple[float, ...] = field(
        default=tuple(math.radians(a) for a in (-30.0, 20.0, 90.0, -20.0, 90.0, 0.0)),
        metadata={"min": -math.pi, "max": math.pi, "length": 6},
    )
    # Physics. An elliptic cone with a high impratio and a few noslip iterations keep a squeezed object
    # from creeping out of the fingers (MuJoCo's regularised friction otherwise lets it slide slowly).
    cone: str = field(default="elliptic", metadata={"choices": ("elliptic", "pyramidal")})
    impratio: float = field(default=10.0, metadata={"min": 1.0, "max": 100.0})
    noslip_iterations: int = field(default=4, metadata={"min": 0, "max": 50})
    solver_iterations: int = field(default=50, metadata={"min": 1, "max": 1000})
    settle_s: float = field(default=0.3, metadata={"min": 0.0, "max": 5.0})  # physics run after reset()

    def __post_init__(self) -> None:
        _as_float_tuple(self, "table_center_xy_m", 2, "sim")
        _as_float_tuple(self, "table_size_m", 2, "sim")
        _as_float_tuple(self, "camera_position_m", 3, "sim")
        _as_float_tuple(self, "camera_look_at_m", 3, "sim")
        _as_float_tuple(self, "scene_region_m", 4, "sim")
        _as_float_tuple(self, "initial_arm_q_rad", 6, "sim")
        fixtures = []
        for i, fx in enumerate(self.fixtures):
            if isinstance(fx, FixtureBox):
                fixtures.append(fx)
            elif isinstance(fx, dict):
                try:
                    fixtures.append(FixtureBox(**{"name": f"fixture_{i}", **fx}))
                except TypeError as e:
                    raise ConfigError(
                        f"sim.fixtures[{i}] = {fx!r}: {e}; fields: name, size_m, position_m, rpy_deg, rgba"
                    ) from None
            else:
                raise ConfigError(f"sim.fixtures[{i}] = {fx!r} must be a mapping with size_m and position_m")
        object.__setattr__(self, "fixtures", tuple(fixtures))
        _check_ranges(self, "sim")
        x0, y0, x1, y1 = self.scene_region_m
        if not (x0 < x1 and y0 < y1):
            raise ConfigError(f"sim.scene_region_m = {self.scene_region_m} must be (x_min, y_min, x_max, y_max)")
        tx, ty = self.table_center_xy_m
        sx, sy = self.table_size_m
        if x0 < tx - sx / 2 or x1 > tx + sx / 2 or y0 < ty - sy / 2 or y1 > ty + sy / 2:
            raise ConfigError(f"sim.scene_region_m = {self.scene_region_m} must lie on the table")
        d = np.subtract(self.camera_look_at_m, self.camera_position_m)
        if np.linalg.norm(d) < 1e-3 or np.linalg.norm(d[:2]) < 1e-6:
            raise ConfigError(
                f"sim.camera_look_at_m = {self.camera_look_at_m} must differ from camera_position_m and not "
                "be straight below it (the image's up direction would be undefined)"
            )


def depression_angle_deg(spec: SimWorldSpec) -> float:
    """Angle of the camera's optical axis below the horizontal, degrees."""
    d = np.subtract(spec.camera_look_at_m, spec.camera_position_m)
    return float(math.degrees(math.atan2(-d[2], math.hypot(d[0], d[1]))))


def camera_pose(spec: SimWorldSpec) -> np.ndarray:
    """T_world_camera of the tripod camera, OpenCV convention (x right, y down, z forward). # (4, 4)

    The image's x axis is kept horizontal, so the robot appears at the top edge of the image.
    """
    z = np.subtract(spec.camera_look_at_m, spec.camera_position_m).astype(float)
    z /= np.linalg.norm(z)
    x = np.cross(z, (0.0, 0.0, 1.0))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, y, z])
    T[:3, 3] = spec.camera_position_m
    return T


@dataclass(frozen=True)
class SimCameraConfig:
    """The simulated RGB-D camera (the `camera:` section, type `sim`): a RealSense-D435-like colour
    stream with depth aligned to it."""

    width_px: int = field(default=640, metadata={"min": 16, "max": 2048})
    height_px: int = field(default=480, metadata={"min": 16, "max": 2048})
    fovy_deg: float = field(default=58.0, metadata={"min": 10.0, "max": 150.0})
    depth_noise_std_m: float = field(default=0.001, metadata={"min": 0.0, "max": 0.1})
    depth_unit_m: float = field(default=0.001, metadata={"min": 0.0, "max": 0.01})  # quantisation, 0 = none
    hole_fraction: float = field(default=0.005, metadata={"min": 0.0, "max": 0.5})  # random NaN pixels
    edge_holes: bool = True  # NaN where depth jumps by more than `edge_jump_m` (stereo shadow at edges)
    edge_jump_m: float = field(default=0.02, metadata={"min": 0.001, "max": 1.0})
    min_range_m: float = field(default=0.28, metadata={"min": 0.0, "max": 10.0})
    max_range_m: float = field(default=3.0, metadata={"min": 0.1, "max": 20.0})
    seed: int = field(default=0, metadata={"min": 0})
    # Render quality: shadows from the key light, multisample anti-aliasing (each costs render time).
    shadows: bool = True
    antialias_samples: int = field(default=0, metadata={"min": 0, "max": 16})
    # Fault injection: 0-based capture indices (counted since connect()) that raise a timeout
    # DeviceError, and "every n-th capture is dropped" (0 = never).
    fail_on_capture: tuple[int, ...] = ()
    drop_every: int = field(default=0, metadata={"min": 0})

    def __post_init__(self) -> None:
        _as_int_tuple(self, "fail_on_capture", "camera")
        _check_ranges(self, "camera")
        if self.min_range_m >= self.max_range_m:
            raise ConfigError(
                f"devices.camera.min_range_m = {self.min_range_m} must be below max_range_m = {self.max_range_m}"
            )


@dataclass(frozen=True)
class SimArmConfig:
    """The simulated arm's joint servos and faults (the `arm:` section, type `sim`).

    Each joint is driven by a position servo with velocity feed-forward (kp, kv) on top of gravity
    compensation; the rotor inertia reflected through the gearbox is the joint's armature.
    """

    kp_nm_per_rad: tuple[float, ...] = field(
        default=(3.0e4, 3.0e4, 2.0e4, 6.0e3, 6.0e3, 4.0e3), metadata={"min": 1.0, "max": 1e7, "length": 6}
    )
    kv_nms_per_rad: tuple[float, ...] = field(
        default=(1.2e3, 1.2e3, 8.0e2, 1.5e2, 1.5e2, 1.0e2), metadata={"min": 0.0, "max": 1e6, "length": 6}
    )
    armature_kgm2: tuple[float, ...] = field(
        default=(0.6, 0.6, 0.3, 0.08, 0.08, 0.05), metadata={"min": 0.0, "max": 100.0, "length": 6}
    )
    max_torque_nm: tuple[float, ...] = field(
        default=(400.0, 400.0, 300.0, 120.0, 120.0, 80.0), metadata={"min": 1.0, "max": 1e5, "length": 6}
    )
    # A trajectory must start this close to the measured position (a real controller refuses a jump).
    start_tolerance_rad: float = field(default=0.02, metadata={"min": 0.0, "max": 1.0})
    # Tracking error above this means the arm hit something: the controller enters ProtectiveStop,
    # as the real one does on a collision. 0 disables the check.
    collision_error_rad: float = field(default=0.05, metadata={"min": 0.0, "max": 1.0})
    pace_realtime: bool = False  # sleep so that execution takes wall time (viewing); tests leave it off
    # Fault injection, in seconds of sim time: the controller enters ProtectiveStop / drops the
    # connection once sim time passes these while executing (None = never).
    protective_stop_at_s: float | None = field(default=None, metadata={"min": 0.0})
    lose_connection_at_s: float | None = field(default=None, metadata={"min": 0.0})

    def __post_init__(self) -> None:
        for name in ("kp_nm_per_rad", "kv_nms_per_rad", "armature_kgm2", "max_torque_nm"):
            _as_float_tuple(self, name, 6, "arm")
        _check_ranges(self, "arm")


@dataclass(frozen=True)
class SimGripperConfig:
    """The simulated parallel-plate gripper (the `gripper:` section, type `sim`)."""

    max_force_n: float = field(default=100.0, metadata={"min": 1.0, "max": 1000.0})  # per jaw, force_frac=1
    speed_m_s: float = field(default=0.12, metadata={"min": 0.005, "max": 1.0})  # jaw opening rate
    pad_friction: float = field(default=1.2, metadata={"min": 0.1, "max": 3.0})  # rubber pads
    timeout_s: float = field(default=3.0, metadata={"min": 0.1, "max": 60.0})  # sim time per open/close
    min_holding_width_m: float = field(default=0.002, metadata={"min": 0.0, "max": 0.05})
    # Fault injection: 0-based close() indices (since connect()) that fault the gripper.
    fault_on_close: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        _as_int_tuple(self, "fault_on_close", "gripper")
        _check_ranges(self, "gripper")
