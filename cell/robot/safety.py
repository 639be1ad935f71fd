"""The safety envelope: every trajectory is checked here before any sample leaves the process.

`drivers.safety.SafeArm` wraps any `Arm` driver with it; the wiring always hands tasks the wrapped
arm, so a trajectory outside the joint limits, too fast, leaving the TCP workspace box or jumping
between samples is refused with a `SafetyError` and never reaches the controller.
"""

from __future__ import annotations

import logging

import numpy as np

from cell.core.errors import SafetyError
from cell.robot.config import RobotConfig, SafetyConfig
from cell.robot.model import RobotModel
from cell.robot.trajectory import JointTrajectory

__all__ = ["SafetyEnvelope"]

log = logging.getLogger(__name__)


class SafetyEnvelope:
    """Joint limits, velocity and acceleration limits, a TCP box and the largest streamed step."""

    def __init__(self, robot: RobotConfig, safety: SafetyConfig, model: RobotModel) -> None:
        self.model = model
        self.lower = np.asarray(robot.lower_rad)
        self.upper = np.asarray(robot.upper_rad)
        self.vmax = np.asarray(robot.max_velocity_rad_s) * safety.limit_tolerance
        self.amax = np.asarray(robot.max_acceleration_rad_s2) * safety.limit_tolerance
        self.tcp_min = np.asarray(safety.tcp_min_m)
        self.tcp_max = np.asarray(safety.tcp_max_m)
        self.max_step = safety.max_step_rad

    def check(self, traj: JointTrajectory, q_measured: np.ndarray | None = None) -> None:
        """Raise `SafetyError` naming the first violation; return quietly when the trajectory is safe."""
        q, qd, qdd = traj.q_rad, traj.qd_rad_s, traj.qdd_rad_s2
        name = traj.label or "trajectory"
        if q.shape[1] != 6:
            raise SafetyError(f"{name}: expected 6 joints per sample, got {q.shape[1]}")
        for arr, what in ((q, "positions"), (qd, "velocities"), (qdd, "accelerations"), (traj.t_s[:, None], "times")):
            if not np.all(np.isfinite(arr)):
                raise SafetyError(f"{name}: non-finite {what}; refusing to send it")
        if len(traj.t_s) > 1 and np.any(np.diff(traj.t_s) <= 0):
            raise SafetyError(f"{name}: sample times must increase strictly")
        self._bound(name, q, self.lower, self.upper, "position", "rad", "robot.joint_*_deg")
        self._bound(name, np.abs(qd), None, self.vmax, "velocity", "rad/s", "robot.max_velocity_rad_s")
        self._bound(name, np.abs(qdd), None, self.amax, "acceleration", "rad/s^2", "robot.max_acceleration_rad_s2")
        seq = q if q_measured is None else np.vstack([np.asarray(q_measured, float)[None], q])
        steps = np.abs(np.diff(seq, axis=0))  # (N - 1 or N, 6)
        if steps.size and steps.max() > self.max_step:
            i, j = np.unravel_index(int(np.argmax(steps)), steps.shape)
            if q_measured is not None:
                where = "from the measured position to sample 0" if i == 0 else f"between samples {i - 1} and {i}"
            else:
                where = f"between samples {i} and {i + 1}"
            raise SafetyError(
                f"{name}: joint {j + 1} steps {steps[i, j]:.3f} rad {where}, more than safety.max_step_rad "
                f"({self.max_step})"
            )
        for k in range(len(q)):
            p = self.model.fk(q[k]).translation
            if np.any(p < self.tcp_min) or np.any(p > self.tcp_max):
                raise SafetyError(
                    f"{name}: TCP leaves the workspace box at sample {k}: ({p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f}) m "
                    f"not within safety.tcp_min_m {tuple(map(float, self.tcp_min))} .. "
                    f"safety.tcp_max_m {tuple(map(float, self.tcp_max))}"
                )

    @staticmethod
    def _bound(name, values, lo, hi, what, unit, key) -> None:
        over = values > hi
        under = values < lo if lo is not None else np.zeros_like(over)
        bad = over | under
        if bad.any():
            i, j = np.argwhere(bad)[0]
            limit = hi[j] if over[i, j] else lo[j]
            raise SafetyError(
                f"{name}: joint {j + 1} {what} {values[i, j]:.4f} {unit} at sample {i} exceeds the limit "
                f"{limit:.4f} {unit} ({key})"
            )
