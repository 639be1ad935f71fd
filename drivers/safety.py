"""`SafeArm`: any `Arm` driver behind the robot's safety envelope.

The wiring always hands tasks the wrapped arm, so a refused trajectory never reaches the controller.
"""

from __future__ import annotations

import numpy as np

from cell.robot.safety import SafetyEnvelope
from cell.robot.trajectory import JointTrajectory
from drivers.base import Arm, ExecutionResult, SafetyMode

__all__ = ["SafeArm"]


class SafeArm(Arm):
    """An `Arm` whose every trajectory passes the `SafetyEnvelope` first."""

    def __init__(self, arm: Arm, envelope: SafetyEnvelope) -> None:
        self.inner = arm
        self.envelope = envelope
        self.name = arm.name

    def connect(self) -> None:
        self.inner.connect()

    def disconnect(self) -> None:
        self.inner.disconnect()

    @property
    def is_connected(self) -> bool:
        return self.inner.is_connected

    def joint_positions(self) -> np.ndarray:
        return self.inner.joint_positions()

    def execute(self, trajectory: JointTrajectory) -> ExecutionResult:
        self.envelope.check(trajectory, self.inner.joint_positions())
        return self.inner.execute(trajectory)

    def abort(self) -> None:
        self.inner.abort()

    def stop(self) -> None:
        self.inner.stop()

    def safety_mode(self) -> SafetyMode:
        return self.inner.safety_mode()
