"""The simulated AUBO i5: joint servos in MuJoCo that play a trajectory sample by sample.

Between two samples the set-point follows the cubic through both samples' positions and velocities,
one physics step at a time, as a real controller interpolates its servo stream. The servos regulate what
the encoders read, and the encoders are not the URDF's: each has a zero offset (the body stands at the
reading plus `joint_zero_offset_rad`) and reads with noise (`encoder_noise_std_rad`); the arm is never
exactly its nominal kinematics. A tracking error beyond
`collision_error_rad` means the arm ran into something: the controller enters ProtectiveStop, like
the real one on a collision. Faults can be injected at given sim times (see `SimArmConfig`).
"""

from __future__ import annotations

import logging
import threading
import time
from typing import TYPE_CHECKING

import numpy as np

from cell.core.errors import DeviceError, SafetyError
from cell.core.geometry import hermite_segment
from cell.robot.trajectory import JointTrajectory
from drivers.base import Arm, ExecutionResult, SafetyMode
from drivers.context import sim_world_of
from drivers.sim.config import SimArmConfig

if TYPE_CHECKING:
    from drivers.context import DriverContext
    from drivers.sim.world import SimWorld

__all__ = ["ArmStoppedError", "SimArm", "build_sim_arm"]

log = logging.getLogger(__name__)

DOF = 6
_STOP_TIME_S = 0.15  # stop(): the servos hold the measured position this long to come to rest
_SETTLE_MAX_S = 0.2  # after the last sample: time allowed for the servos to reach it
_SETTLE_SPEED_RAD_S = 1e-3


class ArmStoppedError(DeviceError):
    """`execute` ended early because the controller stopped the arm; `.result` says how far it got."""

    def __init__(self, message: str, result: ExecutionResult) -> None:
        super().__init__(message)
        self.result = result


class SimArm(Arm):
    """A `SimWorld`'s arm behind the `Arm` contract."""

    name = "sim arm"

    def __init__(self, config: SimArmConfig, world: SimWorld) -> None:
        self.config = config
        self.world = world
        self._connected = False
        self._mode = SafetyMode.NORMAL
        self._abort = threading.Event()
        self._protective_stop_fired = False
        self._connection_loss_fired = False
        self.last_max_tracking_error_rad = 0.0  # largest joint error of the last execute(), at samples
        self._zero_offset_rad = np.array(config.joint_zero_offset_rad, float)  # (6,) body - encoder
        self._rng = np.random.default_rng(config.seed)
        self._reading: tuple[bytes, np.ndarray] | None = None  # (physical state, the angles read in it)
        world.configure_arm(config)

    # ---------------------------------------------------------------------------------- lifecycle

    def connect(self) -> None:
        if self._connected:
            return
        if self._connection_loss_fired:
            log.info("sim arm reconnected after an injected connection loss")
        # Power-cycling the controller clears a latched protective stop, as on the real arm.
        self._mode = SafetyMode.NORMAL
        self._connected = True

    def disconnect(self) -> None:
        self._connected = False

    @property
    def is_connected(self) -> bool:
        return self._connected

    # -------------------------------------------------------------------------------------- reads

    def joint_positions(self) -> np.ndarray:
        self._require_connected()
        return self._read()

    def _encoder_q(self) -> np.ndarray:
        """The encoder angles without their noise: what the servos regulate. # (6,)"""
        return self.world.arm_q() - self._zero_offset_rad

    def _read(self) -> np.ndarray:
        """One noisy reading of the encoders, the same while the physical state stays the same. # (6,)"""
        w = self.world
        with w.lock:
            q_body = w.arm_q()
            key = np.float64(w.time_s).tobytes() + q_body.tobytes()
        if self._reading is None or self._reading[0] != key:
            q = q_body - self._zero_offset_rad
            if self.config.encoder_noise_std_rad > 0:
                q = q + self._rng.normal(0.0, self.config.encoder_noise_std_rad, DOF)
            self._reading = (key, q)
        return self._reading[1].copy()

    def safety_mode(self) -> SafetyMode:
        self._require_connected()
        return self._mode

    # ----------------------------------------------------------------------------------- commands

    def abort(self) -> None:
        self._abort.set()

    def stop(self) -> None:
        self._require_connected()
        self._abort.set()
        self._hold()

    def _hold(self) -> None:
        w = self.world
        with w.lock:
            w.set_arm_targets(w.arm_q(), np.zeros(DOF))
            w.step(round(_STOP_TIME_S / w.model.opt.timestep))
            w.set_arm_targets(w.arm_q(), np.zeros(DOF))

    def _result(self, completed: bool, sent: int, t0: float, reason: str = "") -> ExecutionResult:
        return ExecutionResult(completed, sent, self.world.time_s - t0, self._read(), reason)

    def _check_faults(self, sent: int, t0: float) -> None:
        cfg, now = self.config, self.world.time_s
        if cfg.lose_connection_at_s is not None and not self._connection_loss_fired and now >= cfg.lose_connection_at_s:
            self._connection_loss_fired = True
            self._hold()
            self._connected = False
            raise ArmStoppedError(
                f"sim arm: connection lost at t = {now:.3f} s (fault injected by devices.arm.lose_connection_at_s); "
                "call connect() again",
                self._result(False, sent, t0, "connection lost"),
            )
        if cfg.protective_stop_at_s is not None and not self._protective_stop_fired and now >= cfg.protective_stop_at_s:
            self._protective_stop_fired = True
            self._enter_protective_stop(sent, t0, f"injected by devices.arm.protective_stop_at_s at t = {now:.3f} s")

    def _enter_protective_stop(self, sent: int, t0: float, why: str) -> None:
        self._mode = SafetyMode.PROTECTIVE_STOP
        self._hold()
        log.warning("sim arm: %s (%s)", SafetyMode.PROTECTIVE_STOP.value, why)
        raise ArmStoppedError(
            f"sim arm entered {SafetyMode.PROTECTIVE_STOP.value} ({why}); reconnect the arm to unlock it",
            self._result(False, sent, t0, f"{SafetyMode.PROTECTIVE_STOP.value}: {why}"),
        )

    def _validate(self, traj: JointTrajectory) -> None:
        q = traj.q_rad
        if q.shape[1] != DOF:
            raise SafetyError(f"sim arm: trajectory must have {DOF} joints per sample, got {q.shape[1]}")
        if not np.all(np.isfinite(q)) or not np.all(np.isfinite(traj.qd_rad_s)):
            raise SafetyError(f"sim arm: trajectory {traj.label!r} holds non-finite values")
        lo, hi = self.world.arm_lower_rad, self.world.arm_upper_rad
        bad = np.argwhere((q < lo) | (q > hi))
        if len(bad):
            i, j = bad[0]
            raise SafetyError(
                f"sim arm: sample {i} of trajectory {traj.label!r} puts joint {j + 1} at {q[i, j]:.4f} rad, "
                f"outside its limits [{lo[j]:.4f}, {hi[j]:.4f}]"
            )
        if traj.period_s <= 0:
            raise SafetyError(f"sim arm: trajectory period_s = {traj.period_s} must be positive")
        err = np.abs(q[0] - self._read())
        if err.max() > self.config.start_tolerance_rad:
            j = int(err.argmax())
            raise SafetyError(
                f"sim arm: trajectory {traj.label!r} starts {err[j]:.4f} rad away from the measured position of "
                f"joint {j + 1} (tolerance devices.arm.start_tolerance_rad = {self.config.start_tolerance_rad}); "
                "plan from joint_positions()"
            )

    def execute(self, trajectory: JointTrajectory) -> ExecutionResult:
        self._require_connected()
        if not self._mode.can_move:
            raise DeviceError(f"sim arm is in {self._mode.value}: reconnect the arm to unlock it before moving")
        self._validate(trajectory)
        self._abort.clear()
        w = self.world
        dt = float(w.model.opt.timestep)
        n_sub = max(1, round(trajectory.period_s / dt))
        h = n_sub * dt  # the period the sim realises (a whole number of physics steps)
        # The set-point of a step is the reference at the step's start: the servo force acts on the
        # position at the start of the step, and the step then carries the arm to the next one. Set-points
        # are body angles: the reference plus the encoders' zero offsets.
        s = np.arange(n_sub) / n_sub
        q, qd = trajectory.q_rad, trajectory.qd_rad_s
        if not np.any(qd) and len(q) > 1 and np.ptp(q, axis=0).max() > 0:
            qd = np.gradient(q, h, axis=0)  # positions only: derive the velocities the cubic needs
        t0 = w.time_s
        wall0 = time.perf_counter()
        max_err = 0.0
        sent = 1
        cd = self.config.collision_error_rad
        offset = self._zero_offset_rad
        for i in range(len(q) - 1):
            if self._abort.is_set():
                self._hold()
                self.last_max_tracking_error_rad = max_err
                return self._result(False, sent, t0, "aborted")
            self._check_faults(sent, t0)
            qs, qds, qdds = hermite_segment(q[i], qd[i], q[i + 1], qd[i + 1], h, s)
            w.track(qs + offset, qds, qdds)
            sent = i + 2
            err = float(np.abs(self._encoder_q() - q[i + 1]).max())
            max_err = max(max_err, err)
            if cd > 0 and err > cd:
                self.last_max_tracking_error_rad = max_err
                contacts = ", ".join(f"{a}-{b}" for a, b in w.arm_contacts()[:4]) or "no contact seen"
                self._enter_protective_stop(
                    sent, t0, f"tracking error {err:.3f} rad > devices.arm.collision_error_rad = {cd} ({contacts})"
                )
            if self.config.pace_realtime:
                ahead = (w.time_s - t0) - (time.perf_counter() - wall0)
                if ahead > 0:
                    time.sleep(ahead)
        w.set_arm_targets(q[-1] + offset, np.zeros(DOF))
        settle_steps = round(_SETTLE_MAX_S / dt)
        for _ in range(0, settle_steps, n_sub):
            if np.abs(w.arm_qd()).max() < _SETTLE_SPEED_RAD_S:
                break
            w.step(n_sub)
        self.last_max_tracking_error_rad = max(max_err, float(np.abs(self._encoder_q() - q[-1]).max()))
        return self._result(True, len(q), t0)


def build_sim_arm(config: SimArmConfig, context: DriverContext | None) -> SimArm:
    """Construct (not connect) the arm of the cell's shared simulated world."""
    return SimArm(config, sim_world_of(context))
