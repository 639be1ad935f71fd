"""Build the cell's devices from config: drivers by registered type, the arm behind the safety envelope.

A simulated cell's one `SimWorld` is built here, before any device, and handed to the sim drivers'
factories in the `DriverContext`.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from cell.config import CellConfig
from cell.core.errors import ConfigError
from cell.robot.description import RobotDescription, aubo_i5
from cell.robot.model import RobotModel
from cell.robot.safety import SafetyEnvelope
from drivers import registry
from drivers.base import Arm, Camera, Gripper
from drivers.context import DriverContext
from drivers.safety import SafeArm

if TYPE_CHECKING:
    from drivers.sim import FlangeBoard, SimWorld, SimWorldSpec

__all__ = [
    "Devices",
    "build_devices",
    "build_planner",
    "build_robot_model",
    "build_sim_world",
    "description_of",
    "flange_board",
    "sim_world_spec",
]

log = logging.getLogger(__name__)


@dataclass
class Devices:
    arm: Arm
    gripper: Gripper
    camera: Camera
    context: DriverContext

    def all(self) -> list[tuple[str, Any]]:
        return [("arm", self.arm), ("gripper", self.gripper), ("camera", self.camera)]

    def disconnect(self) -> None:
        """Disconnect every device, logging (not raising) failures so that each one gets its turn."""
        for name, dev in self.all():
            try:
                dev.disconnect()
            except Exception as e:
                log.warning("disconnecting the %s failed: %s", name, e)


def description_of(cfg: CellConfig) -> RobotDescription:
    r = cfg.robot
    return aubo_i5(r.gripper.geometry(), r.lower_rad, r.upper_rad, r.max_velocity_rad_s)


def build_robot_model(cfg: CellConfig) -> RobotModel:
    return RobotModel(
        description_of(cfg),
        lower_rad=cfg.robot.lower_rad,
        upper_rad=cfg.robot.upper_rad,
        workspace=cfg.workspace,
        collision_margin_m=cfg.planning.collision_margin_m,
    )


def build_planner(cfg: CellConfig, model: RobotModel | None = None):
    """The motion planner of `cfg` (IK, collision checks, ruckig), keeping plans inside the safety box."""
    from cell.robot.motion import MotionPlanner

    return MotionPlanner(model or build_robot_model(cfg), cfg.robot, cfg.planning, safety=cfg.safety)


def sim_world_spec(cfg: CellConfig) -> SimWorldSpec:
    """The simulated world of `cfg`: its `sim` section, with the table, fixtures and start pose taken from
    `workspace` and `robot.home_deg` so that the planner and the simulator see the same cell."""
    ws = cfg.workspace
    return dataclasses.replace(
        cfg.sim,
        table_center_xy_m=ws.table_center_xy_m,
        table_size_m=ws.table_size_m,
        table_thickness_m=ws.table_thickness_m,
        table_top_z_m=ws.table_top_z_m,
        fixtures=ws.fixtures,
        initial_arm_q_rad=tuple(cfg.robot.home_rad),
    )


def flange_board(cfg: CellConfig) -> FlangeBoard:
    """The configured ChArUco board as the simulator's flange-mounted print."""
    from calibration.config import board_spec, nominal_T_flange_board
    from drivers.sim import FlangeBoard

    px_per_m, margin_m = 4000.0, 0.01
    return FlangeBoard(board_spec(cfg.calibration).texture(px_per_m, margin_m), px_per_m, margin_m,
                       nominal_T_flange_board(cfg.calibration))


def build_sim_world(
    cfg: CellConfig, description: RobotDescription | None = None, attach_board: bool = False
) -> SimWorld:
    """The one simulated world of sim config `cfg` (physics and renderer; MuJoCo is imported here), with
    the calibration board on the flange when `attach_board`."""
    from drivers.sim import SimWorld

    if not cfg.is_sim:
        raise ConfigError(f"{cfg.source}: no `sim:` section, so there is no simulated world to build; use --sim")
    board = flange_board(cfg) if attach_board else None
    return SimWorld(description or description_of(cfg), sim_world_spec(cfg), board)


def build_devices(cfg: CellConfig, model: RobotModel | None = None, attach_board: bool = False) -> Devices:
    """Construct (not connect) the three devices of `cfg`; `attach_board` mounts the calibration board
    on the simulated flange (a real cell has it bolted on by the operator)."""
    model = model or build_robot_model(cfg)
    world = build_sim_world(cfg, model.description, attach_board) if cfg.is_sim else None
    ctx = DriverContext(robot=cfg.robot, description=model.description, sim_world=world)
    built = {kind: registry.build(kind, d.type, d.settings, ctx) for kind, d in cfg.devices.items()}
    arm = SafeArm(built["arm"], SafetyEnvelope(cfg.robot, cfg.safety, model))
    return Devices(arm, built["gripper"], built["camera"], ctx)
