"""The typed cell configuration, loaded from one YAML file.

A file describes a whole cell: robot (limits, speed scale, home, gripper geometry), planning settings,
the workspace (table and fixtures, for collision checking), the safety envelope, the three devices (each
a `type` registered in `drivers.registry` plus that driver's own settings), the simulated world when the
cell is simulated, paths and task settings.

Paths: `paths.calibration_file` and `paths.checkpoint` are relative to the config file's folder;
`paths.logs_dir` is relative to the directory `cell` runs in.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Literal

import yaml

from cell.errors import ConfigError
from cell.robot.description import GripperGeometry
from cell.schema import closest, from_data, to_data

__all__ = [
    "CellConfig",
    "DeviceConfig",
    "PathsConfig",
    "PlanningConfig",
    "RobotConfig",
    "SafetyConfig",
    "TaskConfig",
    "WorkspaceConfig",
    "apply_override",
    "load_config",
    "read_yaml",
    "shipped_checkpoint_path",
    "shipped_config_path",
]

SIX = {"length": 6}


def _deg6(values: tuple[float, ...]) -> tuple[float, ...]:
    return tuple(math.radians(v) for v in values)


@dataclass(frozen=True)
class GripperConfig:
    """Geometry of the parallel-plate gripper (the driver's settings live under `devices.gripper`)."""

    stroke_m: float = field(default=0.085, metadata={"gt": 0.0, "max": 0.3})
    body_length_m: float = field(default=0.11, metadata={"gt": 0.0, "max": 0.4})
    body_size_m: tuple[float, float] = field(default=(0.075, 0.16), metadata={"gt": 0.0})
    finger_length_m: float = field(default=0.05, metadata={"gt": 0.0, "max": 0.2})
    finger_thickness_m: float = field(default=0.012, metadata={"gt": 0.0, "max": 0.05})
    finger_width_m: float = field(default=0.022, metadata={"gt": 0.0, "max": 0.1})
    tcp_inset_m: float = field(default=0.012, metadata={"min": 0.0, "max": 0.1})

    def geometry(self) -> GripperGeometry:
        return GripperGeometry(**dataclasses.asdict(self))

    def validate(self) -> None:
        if self.tcp_inset_m >= self.finger_length_m:
            raise ConfigError(
                f"gripper.tcp_inset_m ({self.tcp_inset_m}) must be shorter than gripper.finger_length_m "
                f"({self.finger_length_m})"
            )


@dataclass(frozen=True)
class RobotConfig:
    model: Literal["aubo_i5"] = "aubo_i5"
    joint_lower_deg: tuple[float, ...] = field(default=(-175.0,) * 6, metadata={"min": -175.0, **SIX})
    joint_upper_deg: tuple[float, ...] = field(default=(175.0,) * 6, metadata={"max": 175.0, **SIX})
    max_velocity_rad_s: tuple[float, ...] = field(
        default=(2.6, 2.6, 2.6, 3.1, 3.1, 3.1), metadata={"gt": 0.0, "max": 3.2, **SIX}
    )
    max_acceleration_rad_s2: tuple[float, ...] = field(
        default=(30.0, 30.0, 30.0, 25.0, 25.0, 25.0), metadata={"gt": 0.0, "max": 50.0, **SIX}
    )
    max_jerk_rad_s3: tuple[float, ...] = field(default=(300.0,) * 6, metadata={"gt": 0.0, "max": 5000.0, **SIX})
    # Scales velocity, acceleration and jerk limits alike; 1.0 = the full limits above.
    speed_scale: float = field(default=0.5, metadata={"gt": 0.0, "max": 1.0})
    home_deg: tuple[float, ...] = field(default=(-30.0, 20.0, 90.0, -20.0, 90.0, 0.0), metadata=SIX)
    controller_period_s: float = field(default=0.008, metadata={"min": 0.001, "max": 0.1})
    cartesian_speed_m_s: float = field(default=0.15, metadata={"gt": 0.0, "max": 1.0})
    cartesian_acceleration_m_s2: float = field(default=0.6, metadata={"gt": 0.0, "max": 5.0})
    cartesian_jerk_m_s3: float = field(default=6.0, metadata={"gt": 0.0, "max": 100.0})
    gripper: GripperConfig = field(default_factory=GripperConfig)

    @property
    def lower_rad(self) -> tuple[float, ...]:
        return _deg6(self.joint_lower_deg)

    @property
    def upper_rad(self) -> tuple[float, ...]:
        return _deg6(self.joint_upper_deg)

    @property
    def home_rad(self) -> tuple[float, ...]:
        return _deg6(self.home_deg)

    def validate(self) -> None:
        for i, (lo, hi) in enumerate(zip(self.joint_lower_deg, self.joint_upper_deg, strict=True)):
            if lo >= hi:
                raise ConfigError(f"robot.joint_lower_deg[{i}] ({lo}) must be below robot.joint_upper_deg[{i}] ({hi})")
        for i, (h, lo, hi) in enumerate(zip(self.home_deg, self.joint_lower_deg, self.joint_upper_deg, strict=True)):
            if not lo <= h <= hi:
                raise ConfigError(f"robot.home_deg[{i}]: expected a value in [{lo}, {hi}], found {h}")


@dataclass(frozen=True)
class PlanningConfig:
    ik_max_iterations: int = field(default=40, metadata={"min": 1, "max": 1000})
    ik_random_seeds: int = field(default=6, metadata={"min": 0, "max": 100})
    ik_tolerance_m: float = field(default=1e-5, metadata={"gt": 0.0, "max": 0.01})
    ik_tolerance_rad: float = field(default=1e-4, metadata={"gt": 0.0, "max": 0.1})
    ik_damping: float = field(default=1e-6, metadata={"min": 0.0, "max": 1.0})
    # Collision checks along every segment at most this far apart in joint space.
    collision_step_rad: float = field(default=0.02, metadata={"gt": 0.0, "max": 0.5})
    # Robot-to-environment clearance below which a configuration counts as colliding.
    collision_margin_m: float = field(default=0.005, metadata={"min": 0.0, "max": 0.1})
    # Largest joint change allowed between consecutive IK solutions of a straight-line motion.
    max_joint_jump_rad: float = field(default=0.1, metadata={"gt": 0.0, "max": 1.0})
    # Straight-line motions solve IK at knots this far apart and interpolate between them.
    line_knot_m: float = field(default=0.005, metadata={"gt": 0.0, "max": 0.05})
    pregrasp_offset_m: float = field(default=0.10, metadata={"gt": 0.0, "max": 0.5})
    lift_m: float = field(default=0.15, metadata={"gt": 0.0, "max": 0.5})


@dataclass(frozen=True)
class BoxConfig:
    name: str
    size_m: tuple[float, float, float] = field(metadata={"gt": 0.0})
    position_m: tuple[float, float, float]
    rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class WorkspaceConfig:
    """What the planner must avoid, in the robot base frame (the base stands on the table top)."""

    table_size_m: tuple[float, float] = field(default=(1.6, 1.2), metadata={"gt": 0.0})
    table_center_xy_m: tuple[float, float] = (0.35, 0.0)
    table_thickness_m: float = field(default=0.05, metadata={"gt": 0.0})
    table_top_z_m: float = 0.0
    fixtures: tuple[BoxConfig, ...] = ()


@dataclass(frozen=True)
class SafetyConfig:
    """Checked before any command leaves the process."""

    tcp_min_m: tuple[float, float, float] = (-0.30, -0.80, 0.005)
    tcp_max_m: tuple[float, float, float] = (0.90, 0.80, 1.10)
    # Largest joint change between two streamed points, rad.
    max_step_rad: float = field(default=0.05, metadata={"gt": 0.0, "max": 0.5})
    # Commanded velocity/acceleration may not exceed the robot limits times this factor.
    limit_tolerance: float = field(default=1.05, metadata={"min": 1.0, "max": 1.5})

    def validate(self) -> None:
        for i, (lo, hi) in enumerate(zip(self.tcp_min_m, self.tcp_max_m, strict=True)):
            if lo >= hi:
                raise ConfigError(f"safety.tcp_min_m[{i}] ({lo}) must be below safety.tcp_max_m[{i}] ({hi})")


@dataclass(frozen=True)
class PathsConfig:
    calibration_file: str = "calibration.yaml"
    checkpoint: str = ""  # empty: the checkpoint shipped with the package
    logs_dir: str = "logs"


@dataclass(frozen=True)
class TaskConfig:
    target: str = "cup"
    trials: int = field(default=10, metadata={"min": 1, "max": 100000})
    scene: Literal["single", "multi"] = "single"
    seed: int = 0
    grasp_force: float = field(default=0.6, metadata={"gt": 0.0, "max": 1.0})
    max_attempts: int = field(default=2, metadata={"min": 1, "max": 10})
    state_timeout_s: float = field(default=60.0, metadata={"gt": 0.0})


@dataclass(frozen=True)
class BoardConfig:
    """The ChArUco board of the hand-eye calibration."""

    squares_x: int = field(default=7, metadata={"min": 3, "max": 30})
    squares_y: int = field(default=5, metadata={"min": 3, "max": 30})
    square_m: float = field(default=0.03, metadata={"gt": 0.0, "max": 0.2})
    marker_m: float = field(default=0.022, metadata={"gt": 0.0, "max": 0.2})
    dictionary: str = "DICT_5X5_100"

    def validate(self) -> None:
        if self.marker_m >= self.square_m:
            raise ConfigError(f"board.marker_m ({self.marker_m}) must be smaller than board.square_m ({self.square_m})")


@dataclass(frozen=True)
class CalibrationConfig:
    """Eye-to-hand calibration: the board on the flange, the poses to visit, tolerances."""

    board: BoardConfig = field(default_factory=BoardConfig)
    # Nominal pose of the board's centre on the flange (the solve finds the true one). The default plate
    # sits just beyond the fingertips, its printed face looking out along the flange z axis.
    board_center_on_flange_xyz_m: tuple[float, float, float] = (0.0, 0.0, 0.175)
    board_center_on_flange_rpy_deg: tuple[float, float, float] = (180.0, 0.0, 0.0)
    # Where the camera roughly is (a tape measure is enough): used only to choose poses that keep the
    # board in view; the calibration itself never uses it.
    camera_guess_position_m: tuple[float, float, float] = (0.56, 0.0, 0.60)
    camera_guess_look_at_m: tuple[float, float, float] = (0.45, 0.0, 0.0)
    poses: int = field(default=15, metadata={"min": 3, "max": 200})
    min_views: int = field(default=8, metadata={"min": 3, "max": 200})
    view_distance_m: tuple[float, float] = field(default=(0.26, 0.40), metadata={"gt": 0.05, "max": 3.0})
    max_tilt_deg: float = field(default=30.0, metadata={"gt": 0.0, "max": 60.0})
    settle_s: float = field(default=0.4, metadata={"min": 0.0, "max": 10.0})
    candidates: int = field(default=400, metadata={"min": 10, "max": 100000})
    check_poses: int = field(default=4, metadata={"min": 1, "max": 50})
    check_tolerance_mm: float = field(default=5.0, metadata={"gt": 0.0})
    check_tolerance_deg: float = field(default=1.0, metadata={"gt": 0.0})
    seed: int = 0

    def validate(self) -> None:
        lo, hi = self.view_distance_m
        if lo >= hi:
            raise ConfigError(f"calibration.view_distance_m must be (near, far) with near < far, found {lo}, {hi}")
        if self.min_views > self.poses:
            raise ConfigError(f"calibration.min_views ({self.min_views}) exceeds calibration.poses ({self.poses})")


@dataclass(frozen=True)
class DeviceConfig:
    """One device: its registered driver type and that driver's validated settings."""

    kind: str
    type: str
    settings: Any


@dataclass(frozen=True)
class _RawCell:
    name: str = "cell"
    robot: RobotConfig = field(default_factory=RobotConfig)
    planning: PlanningConfig = field(default_factory=PlanningConfig)
    workspace: WorkspaceConfig = field(default_factory=WorkspaceConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    devices: dict[str, Any] = field(default_factory=dict)
    sim: dict[str, Any] | None = None
    paths: PathsConfig = field(default_factory=PathsConfig)
    task: TaskConfig = field(default_factory=TaskConfig)
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)


@dataclass(frozen=True)
class CellConfig:
    name: str
    robot: RobotConfig
    planning: PlanningConfig
    workspace: WorkspaceConfig
    safety: SafetyConfig
    devices: dict[str, DeviceConfig]
    sim: Any  # drivers.sim.config.SimWorldSpec, or None for a real cell
    paths: PathsConfig
    task: TaskConfig
    calibration: CalibrationConfig
    source: Path  # the file this came from
    overrides: tuple[str, ...] = ()

    @property
    def is_sim(self) -> bool:
        return self.sim is not None

    def resolve(self, relative: str) -> Path:
        """A path from the config, relative to the config file's folder."""
        p = Path(relative).expanduser()
        return p if p.is_absolute() else (self.source.parent / p)

    @property
    def calibration_path(self) -> Path:
        return self.resolve(self.paths.calibration_file)

    @property
    def checkpoint_path(self) -> Path:
        """The configured checkpoint, or the one shipped with the package when `paths.checkpoint` is empty."""
        if self.paths.checkpoint:
            return self.resolve(self.paths.checkpoint)
        return shipped_checkpoint_path()

    @property
    def logs_dir(self) -> Path:
        return Path(self.paths.logs_dir).expanduser().absolute()

    def to_data(self) -> dict[str, Any]:
        """Plain data (YAML-able) of the resolved configuration."""
        out = {
            f.name: to_data(getattr(self, f.name))
            for f in dataclasses.fields(self)
            if f.name not in ("devices", "source", "overrides", "sim")
        }
        out["devices"] = {k: {"type": d.type, **to_data(d.settings)} for k, d in self.devices.items()}
        out["sim"] = to_data(self.sim) if self.sim is not None else None
        return out


def shipped_checkpoint_path() -> Path:
    """The grasp network checkpoint installed with the package."""
    return Path(str(resources.files("cell") / "checkpoints" / "light.pt"))


def shipped_config_path(name: str) -> Path:
    """A config file installed with the package (`sim.yaml`, `aubo-real.yaml`)."""
    return Path(str(resources.files("cell") / "configs" / name))


def apply_override(data: dict[str, Any], assignment: str) -> None:
    """Apply one `key.path=value` (value parsed as YAML) to raw config data, in place."""
    if "=" not in assignment:
        raise ConfigError(f"--set {assignment!r}: expected key.path=value, e.g. --set robot.speed_scale=0.3")
    key, _, text = assignment.partition("=")
    parts = [p for p in key.strip().split(".") if p]
    if not parts:
        raise ConfigError(f"--set {assignment!r}: empty key; expected key.path=value")
    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError:
        value = text
    node = data
    for i, p in enumerate(parts[:-1]):
        nxt = node.get(p)
        if nxt is None:
            nxt = node[p] = {}
        if not isinstance(nxt, dict):
            raise ConfigError(f"--set {assignment!r}: {'.'.join(parts[: i + 1])} is not a mapping")
        node = nxt
    node[parts[-1]] = value


def read_yaml(path: Path, what: str = "config") -> dict[str, Any]:
    """A YAML mapping from `path`; `ConfigError` with line and column for syntax errors."""
    if not path.is_file():
        hint = " (a folder, not a file)" if path.is_dir() else ""
        fix = "pass --config FILE or --sim" if what == "config" else f"check the {what} path"
        raise ConfigError(f"{path}: {what} file not found{hint}; {fix}")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"{path}: cannot read config: {e}") from None
    try:
        data = yaml.safe_load(text)
    except yaml.MarkedYAMLError as e:
        mark = e.problem_mark
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else "unknown position"
        raise ConfigError(f"{path}: YAML syntax error at {where}: {e.problem}") from None
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: YAML error: {e}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of sections at the top level, found {type(data).__name__}")
    return data


def _device(where: str, kind: str, data: Any) -> DeviceConfig:
    from drivers import registry

    key = f"devices.{kind}"
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: {key}: expected a mapping with a 'type' key, found {data!r}")
    body = dict(data)
    type_name = body.pop("type", None)
    types = registry.types_of(kind)
    if type_name not in types:
        raise ConfigError(
            f"{where}: {key}.type: expected one of {', '.join(types)}, found {type_name!r}"
            f"{closest(str(type_name), types) if type_name else ''}"
        )
    spec = registry.get(kind, type_name)
    return DeviceConfig(kind, type_name, from_data(spec.config_cls, body, where, key))


def load_config(path: str | Path, overrides: tuple[str, ...] | list[str] = ()) -> CellConfig:
    """Load and validate a cell config; raises `ConfigError` with one fixable line."""
    path = Path(path).expanduser()
    data = read_yaml(path)
    for o in overrides:
        apply_override(data, o)
    where = f"{path} (with --set {', '.join(overrides)})" if overrides else str(path)
    raw = from_data(_RawCell, data, where)
    for k in raw.devices:
        if k not in ("arm", "gripper", "camera"):
            raise ConfigError(f"{where}: devices.{k}: unknown device{closest(k, ['arm', 'gripper', 'camera'])}; "
                              "valid devices: arm, gripper, camera")
    devices = {}
    for kind in ("arm", "gripper", "camera"):
        if kind not in raw.devices:
            raise ConfigError(f"{where}: devices.{kind}: required section is missing (expected a mapping with 'type')")
        devices[kind] = _device(where, kind, raw.devices[kind])
    sim = None
    if raw.sim is not None:
        from drivers.sim.config import SimWorldSpec

        sim = from_data(SimWorldSpec, raw.sim, where, "sim")
    return CellConfig(
        name=raw.name,
        robot=raw.robot,
        planning=raw.planning,
        workspace=raw.workspace,
        safety=raw.safety,
        devices=devices,
        sim=sim,
        paths=raw.paths,
        task=raw.task,
        calibration=raw.calibration,
        source=path.absolute(),
        overrides=tuple(overrides),
    )
