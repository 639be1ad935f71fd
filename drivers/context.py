"""What a driver factory may use besides its own settings.

The roof's wiring builds one `DriverContext` per cell: the robot's config section (the joint limits the
planner and the safety envelope use) and its description, and for a simulated cell the one `SimWorld` that
the simulated camera, arm and gripper share (built before any of them, with the calibration board already
on its flange when calibrating).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from cell.core.errors import ConfigError

if TYPE_CHECKING:
    from cell.robot.config import RobotConfig
    from cell.robot.description import RobotDescription
    from drivers.sim.world import SimWorld

__all__ = ["DriverContext", "sim_world_of"]


@dataclass(frozen=True)
class DriverContext:
    robot: RobotConfig | None = None
    description: RobotDescription | None = None
    sim_world: SimWorld | None = None  # None for a real cell


def sim_world_of(context: DriverContext | None) -> SimWorld:
    """The shared simulated world a sim driver runs in; `ConfigError` when the context has none."""
    world = context.sim_world if context is not None else None
    if world is None:
        raise ConfigError(
            "sim drivers need the cell's simulated world in their build context (DriverContext.sim_world); "
            "cell.wiring.build_devices builds it for a config with a `sim:` section"
        )
    return world
