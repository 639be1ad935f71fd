"""The simulated parallel-plate gripper: two coupled fingers on a force-limited position servo.

`close()` moves the jaws at the configured speed until they stall (on an object or fully closed) and
keeps squeezing with `force_frac * max_force_n` per jaw; physics alone decides whether the object then
stays between the pads. `holding` is true when both pads touch the same object and the jaws are not
closed flat.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

from cell.core.errors import DeviceError
from drivers.base import Gripper, GripperState
from drivers.context import sim_world_of
from drivers.sim.config import SimGripperConfig
from drivers.sim.world import GRIPPER_CLOSE_OVERTRAVEL_M

if TYPE_CHECKING:
    from drivers.context import DriverContext
    from drivers.sim.world import SimWorld

__all__ = ["SimGripper", "build_sim_gripper"]

log = logging.getLogger(__name__)

_TICK_S = 0.004  # control period of the jaw ramp
_STALL_SPEED_M_S = 0.002  # slower than this, the jaws count as stopped
_STALL_TIME_S = 0.04  # ... for this long
_REACHED_M = 0.0005  # open(): close enough to the requested width


class SimGripper(Gripper):
    """A `SimWorld`'s gripper behind the `Gripper` contract."""

    name = "sim gripper"

    def __init__(self, config: SimGripperConfig, world: SimWorld) -> None:
        self.config = config
        self.world = world
        self._connected = False
        self._closes = 0
        self._fault = ""
        world.set_pad_friction(config.pad_friction)

    @property
    def stroke_m(self) -> float:
        """Largest jaw opening, metres."""
        return 2.0 * self.world.finger_travel_m

    def connect(self) -> None:
        if not self._connected:
            self._connected = True
            self._closes = 0
            self._fault = ""  # re-initialising the gripper clears a fault, as on the real ones

    def disconnect(self) -> None:
        self._connected = False

    @property
    def is_connected(self) -> bool:
        return self._connected

    def state(self) -> GripperState:
        self._require_connected()
        w = self.world
        with w.lock:
            width = w.gripper_width_m()
            holding = w.held_object() is not None and width > self.config.min_holding_width_m
            moving = abs(w.gripper_speed_m_s()) > _STALL_SPEED_M_S
        return GripperState(width_m=width, holding=holding, fault=self._fault, moving=moving)

    def _require_healthy(self) -> None:
        self._require_connected()
        if self._fault:
            raise DeviceError(f"sim gripper is faulted ({self._fault}); reconnect to re-initialise it")

    def open(self, width_m: float | None = None, timeout_s: float | None = None) -> GripperState:
        self._require_healthy()
        target = self.stroke_m if width_m is None else min(max(float(width_m), 0.0), self.stroke_m)
        self.world.set_gripper_force_limit(self.config.max_force_n)
        self._move(target / 2.0, closing=False, timeout_s=timeout_s)
        return self.state()

    def close(self, force_frac: float = 0.5, timeout_s: float | None = None) -> GripperState:
        self._require_healthy()
        if not 0.0 < force_frac <= 1.0:
            raise DeviceError(f"sim gripper: force_frac = {force_frac} must be in (0, 1]")
        index = self._closes
        self._closes += 1
        if index in self.config.fault_on_close:
            self._fault = f"overcurrent on close {index} (fault injected by devices.gripper.fault_on_close)"
            raise DeviceError(f"sim gripper faulted: {self._fault}")
        self.world.set_gripper_force_limit(force_frac * self.config.max_force_n)
        self._move(-GRIPPER_CLOSE_OVERTRAVEL_M, closing=True, timeout_s=timeout_s)
        return self.state()

    def _move(self, finger_target_m: float, closing: bool, timeout_s: float | None) -> None:
        """Ramp the servo target towards `finger_target_m` at the jaw speed, stepping physics, until the
        fingers get there or stall against something (closing: until they squeeze at the force limit)."""
        w = self.world
        dt = float(w.model.opt.timestep)
        steps = max(1, round(_TICK_S / dt))
        tick = steps * dt
        rate = self.config.speed_m_s / 2.0 * tick  # per finger, per tick
        stalled_below = max(_STALL_SPEED_M_S, 0.1 * self.config.speed_m_s)
        limit = timeout_s if timeout_s is not None else self.config.timeout_s
        with w.lock:
            t_end = w.time_s + limit
            target = w.gripper_width_m() / 2.0
            still = 0.0
            while w.time_s < t_end:
                target += min(max(finger_target_m - target, -rate), rate)
                w.set_gripper_target(target)
                w.step(steps)
                ramp_done = target == finger_target_m
                settled = abs(w.gripper_speed_m_s()) < stalled_below
                reached = abs(w.gripper_width_m() / 2.0 - finger_target_m) < _REACHED_M
                if not closing and ramp_done and reached and settled:
                    return
                still = still + tick if abs(w.gripper_speed_m_s()) < stalled_below else 0.0
                if still >= _STALL_TIME_S and (ramp_done or (closing and w.gripper_squeeze_saturated())):
                    # From here the squeeze is the force limit alone, whatever the object does.
                    w.set_gripper_target(finger_target_m)
                    return
            raise DeviceError(
                f"sim gripper: jaws still moving after {limit:.2f} s of sim time (width "
                f"{w.gripper_width_m() * 1e3:.1f} mm); raise devices.gripper.timeout_s or check for a jam"
            )


def build_sim_gripper(config: SimGripperConfig, context: DriverContext | None) -> SimGripper:
    """Construct (not connect) the gripper of the cell's shared simulated world."""
    return SimGripper(config, sim_world_of(context))
