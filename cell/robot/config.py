"""The robot floor's config sections: robot limits and gripper geometry, planning, workspace, safety.

Each section validates itself on construction (`cell.core.validate.ConfigSection`); the roof's
`CellConfig` composes them from one YAML file.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import ClassVar, Literal

from cell.core.errors import ConfigError
from cell.core.validate import ConfigSection
from cell.robot.description import GripperGeometry

__all__ = [
    "BoxConfig",
    "GripperConfig",
    "PlanningConfig",
    "RobotConfig",
    "SafetyConfig",
    "WorkspaceConfig",
]

SIX = {"length": 6}


def _deg6(values: tuple[float, ...]) -> tuple[float, ...]:
    return tuple(math.radians(v) for v in values)


@dataclass(frozen=True)
class GripperConfig(ConfigSection):
    """Geometry of the parallel-plate gripper (the driver's settings live under `devices.gripper`)."""

    SECTION: ClassVar[str] = "robot.gripper"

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
class RobotConfig(ConfigSection):
    SECTION: ClassVar[str] = "robot"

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
class PlanningConfig(ConfigSection):
    SECTION: ClassVar[str] = "planning"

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
class BoxConfig(ConfigSection):
    SECTION: ClassVar[str] = "workspace.fixtures[]"

    name: str
    size_m: tuple[float, float, float] = field(metadata={"gt": 0.0})
    position_m: tuple[float, float, float]
    rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class WorkspaceConfig(ConfigSection):
    """What the planner must avoid, in the robot base frame (the base stands on the table top)."""

    SECTION: ClassVar[str] = "workspace"

    table_size_m: tuple[float, float] = field(default=(1.6, 1.2), metadata={"gt": 0.0})
    table_center_xy_m: tuple[float, float] = (0.35, 0.0)
    table_thickness_m: float = field(default=0.05, metadata={"gt": 0.0})
    table_top_z_m: float = 0.0
    fixtures: tuple[BoxConfig, ...] = ()


@dataclass(frozen=True)
class SafetyConfig(ConfigSection):
    """Checked before any command leaves the process."""

    SECTION: ClassVar[str] = "safety"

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
