"""Build the cell's devices from config: drivers by registered type, the arm behind the safety envelope."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

from cell.config import CellConfig
from cell.robot.description import RobotDescription, aubo_i5
from cell.robot.model import RobotModel
from cell.safety import SafeArm, SafetyEnvelope
from drivers import registry
from drivers.base import Arm, Camera, Gripper

__all__ = ["Devices", "DriverContext", "build_devices", "build_robot_model", "description_of"]

log = logging.getLogger(__name__)


@dataclass
class DriverContext:
    """What factories may use besides their own settings (the simulator shares one world through it)."""

    config: CellConfig
    description: RobotDescription
    sim: Any = None
    shared: dict[str, Any] = field(default_factory=dict)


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


def build_devices(cfg: CellConfig, model: RobotModel | None = None) -> Devices:
    """Construct (not connect) the three devices of `cfg`."""
    model = model or build_robot_model(cfg)
    ctx = DriverContext(cfg, model.description, cfg.sim)
    built = {kind: registry.build(kind, d.type, d.settings, ctx) for kind, d in cfg.devices.items()}
    arm = SafeArm(built["arm"], SafetyEnvelope(cfg.robot, cfg.safety, model))
    return Devices(arm, built["gripper"], built["camera"], ctx)
