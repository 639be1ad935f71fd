"""AUBO i5 arm on an ARCS controller, spoken to over JSON-RPC 2.0 on TCP port 30004.

Method names (`rob1.RobotState.getJointPositions`, `rob1.MotionControl.servoJoint`, ...) and their
return codes come from the vendor's public SDK description. How messages are framed on the wire and how
a client logs in are not publicly documented: both live in `_JsonRpcTransport` alone, so confirming the
real framing changes one small class and nothing else.

The password is read from the environment variable named by `AuboConfig.password_env` at connect time,
handed to the login call and dropped; it is never stored, logged or put into an error message.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import json
import logging
import math
import os
import select
import socket
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cell.core.errors import ConfigError, DeviceError, DeviceNotConnectedError, SafetyError
from cell.robot.trajectory import JointTrajectory
from drivers.base import Arm, ExecutionResult, SafetyMode

__all__ = ["AuboArm", "AuboConfig", "TrajectoryInterruptedError"]

log = logging.getLogger(__name__)

DOF = 6

# SafetyModeType as numbered by the ARCS SDK (0 = Undefined has no SafetyMode: it means "not known yet").
_SAFETY_MODE_CODES: dict[int, SafetyMode] = {
    1: SafetyMode.NORMAL,
    2: SafetyMode.REDUCED,
    3: SafetyMode.RECOVERY,
    4: SafetyMode.VIOLATION,
    5: SafetyMode.PROTECTIVE_STOP,
    6: SafetyMode.SAFEGUARD_STOP,
    7: SafetyMode.SYSTEM_EMERGENCY_STOP,
    8: SafetyMode.ROBOT_EMERGENCY_STOP,
    9: SafetyMode.FAULT,
}

_OK = 0
_NOT_IN_SERVO_MODE = -13  # servoJoint's answer when servo mode is off
_NO_MOTION = -1  # getExecId's answer when nothing is executing
_SERVO_IGNORED = 0.0  # servoJoint's a and v: ARCS uses only q and t in servo mode


@dataclass(frozen=True)
class AuboConfig:
    """Connection, streaming and safety settings of an AUBO arm (the `arm:` section, type `aubo`)."""

    host: str = ""  # controller address; deliberately no default: every cell has its own
    port: int = field(default=30004, metadata={"min": 1, "max": 65535})
    user: str = "aubo"
    password_env: str = "CELL_AUBO_PASSWORD"  # name of the environment variable holding the password
    robot_name: str = "rob1"  # namespace of the controller's methods
    call_timeout_s: float = field(default=2.0, metadata={"min": 1e-3})
    servo_period_s: float = field(default=0.005, metadata={"min": 1e-4, "max": 1.0})  # shortest accepted
    servo_lookahead_s: float = field(default=0.1, metadata={"min": 0.0, "max": 1.0})
    servo_gain: float = field(default=200.0, metadata={"min": 0.0})
    reconnect_attempts: int = field(default=3, metadata={"min": 0, "max": 100})
    reconnect_backoff_s: float = field(default=0.2, metadata={"min": 0.0, "max": 60.0})  # doubles per try
    safety_poll_every: int = field(default=10, metadata={"min": 1})  # streamed samples between polls
    start_tolerance_rad: float = field(default=0.01, metadata={"min": 0.0, "max": 0.5})
    goal_tolerance_rad: float = field(default=0.01, metadata={"min": 0.0, "max": 0.5})
    move_start_timeout_s: float = field(default=0.5, metadata={"min": 1e-3})
    move_timeout_s: float = field(default=60.0, metadata={"min": 1e-3})
    settle_timeout_s: float = field(default=2.0, metadata={"min": 1e-3})
    poll_period_s: float = field(default=0.01, metadata={"min": 1e-4, "max": 1.0})
    stop_acc_rad_s2: float = field(default=10.0, metadata={"min": 0.1})
    joint_limit_rad: float = field(default=math.radians(175.0), metadata={"min": 0.0, "max": math.pi})
    max_joint_speed_rad_s: float = field(default=2.6, metadata={"min": 1e-3, "max": 3.1})
    max_joint_acc_rad_s2: float = field(default=25.0, metadata={"min": 1e-3, "max": 30.0})

    def __post_init__(self) -> None:
        # The config loader checks the same metadata; checking here too keeps direct construction safe.
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            lo, hi = f.metadata.get("min"), f.metadata.get("max")
            if lo is None and hi is None:
                continue
            if isinstance(value, float) and not math.isfinite(value):
                raise ConfigError(f"devices.arm.{f.name} = {value!r} must be a finite number")
            if (lo is not None and value < lo) or (hi is not None and value > hi):
                raise ConfigError(
                    f"devices.arm.{f.name} = {value!r} is out of range [{lo}, {hi if hi is not None else 'inf'}]; "
                    f"default {f.default!r}"
                )


class TrajectoryInterruptedError(DeviceError):
    """`execute` stopped before the end; `.result` says how far it got."""

    def __init__(self, message: str, result: ExecutionResult) -> None:
        super().__init__(message)
        self.result = result


class _ConnectionLostError(DeviceError):
    """The TCP connection closed or broke under a call (the arm decides whether to reconnect)."""


class _JsonRpcTransport:
    """JSON-RPC 2.0 over one TCP connection: the only place that knows framing and login.

    Framing (assumed, not publicly documented): one JSON object per message, UTF-8, terminated by a
    newline. Login (assumed): a `login` call with params `[user, password]` whose result is not `false`.
    Replies are matched by id, so a late reply to a call that timed out is discarded, not mistaken for
    the answer to the next call. Not thread-safe: the arm serialises calls.
    """

    DELIMITER = b"\n"
    LOGIN_METHOD = "login"
    MAX_MESSAGE_BYTES = 1 << 20

    def __init__(self, host: str, port: int, timeout_s: float) -> None:
        self._host = host
        self._port = port
        self._timeout_s = timeout_s
        self._sock: socket.socket | None = None
        self._buffer = bytearray()
        self._ids = itertools.count(1)

    @property
    def address(self) -> str:
        return f"{self._host}:{self._port}"

    @property
    def is_open(self) -> bool:
        return self._sock is not None

    def open(self) -> None:
        self.close()
        try:
            sock = socket.create_connection((self._host, self._port), timeout=self._timeout_s)
        except OSError as exc:
            raise DeviceError(
                f"cannot connect to the AUBO controller at {self.address}: {exc}; check devices.arm.host and "
                f"devices.arm.port, and that the controller is powered and reachable"
            ) from exc
        # servoJoint is a small request per period: Nagle's delay would wreck the stream's timing.
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._sock = sock
        self._buffer.clear()

    def close(self) -> None:
        sock, self._sock = self._sock, None
        self._buffer.clear()
        if sock is None:
            return
        with contextlib.suppress(OSError):  # already reset by the peer: closing is all that is left
            sock.shutdown(socket.SHUT_RDWR)
        sock.close()

    def is_alive(self) -> bool:
        """False when the peer has closed the connection (checked without blocking or consuming)."""
        sock = self._sock
        if sock is None:
            return False
        try:
            readable, _, _ = select.select([sock], [], [], 0.0)
            if not readable:
                return True
            return sock.recv(1, socket.MSG_PEEK) != b""
        except (OSError, ValueError):
            return False

    def login(self, user: str, password: str) -> None:
        try:
            result = self.call(self.LOGIN_METHOD, [user, password])
        except _ConnectionLostError:
            raise
        except DeviceError as exc:
            message = str(exc).replace(password, "***") if password else str(exc)
            raise DeviceError(
                f"login to the AUBO controller at {self.address} as user {user!r} was refused ({message}); "
                f"check devices.arm.user and the password in the environment variable named by devices.arm.password_env"
            ) from None
        if result is False:
            raise DeviceError(
                f"login to the AUBO controller at {self.address} as user {user!r} was refused; check "
                f"devices.arm.user and the password in the environment variable named by devices.arm.password_env"
            )

    def call(self, method: str, params: list[Any], timeout_s: float | None = None) -> Any:
        """Send one request and wait for its reply; errors and timeouts raise `DeviceError`."""
        sock = self._sock
        if sock is None:
            raise _ConnectionLostError(f"{method}: no connection to the AUBO controller at {self.address}")
        timeout_s = self._timeout_s if timeout_s is None else timeout_s
        request_id = next(self._ids)
        try:
            payload = json.dumps(
                {"jsonrpc": "2.0", "id": request_id, "method": method, "params": params},
                separators=(",", ":"),
                allow_nan=False,
            ).encode()
        except (TypeError, ValueError) as exc:
            raise DeviceError(f"{method}: parameters cannot be sent as JSON ({exc})") from None
        deadline = time.monotonic() + timeout_s
        try:
            sock.settimeout(timeout_s)
            sock.sendall(payload + self.DELIMITER)
        except OSError as exc:
            # Includes a send timeout: a partly written message leaves the stream unusable.
            self.close()
            raise _ConnectionLostError(f"{method}: sending to {self.address} failed ({exc})") from exc
        while True:
            reply = self._read_message(sock, method, deadline, timeout_s)
            if reply.get("id") != request_id:
                if reply.get("id") is None and "error" in reply:
                    log.warning(
                        "controller reported an error for an unidentified request: %s", reply["error"]
                    )
                else:
                    log.debug(
                        "discarding a reply to request %s while waiting for %s", reply.get("id"), method
                    )
                continue
            if "error" in reply:
                err = reply["error"] if isinstance(reply["error"], dict) else {"message": reply["error"]}
                raise DeviceError(
                    f"{method} failed on the controller: {err.get('message', 'no message')} "
                    f"(JSON-RPC error {err.get('code', '?')})"
                )
            if "result" not in reply:
                raise DeviceError(f"{method}: the controller's reply has neither result nor error: {reply}")
            return reply["result"]

    def _read_message(self, sock: socket.socket, method: str, deadline: float, timeout_s: float) -> dict:
        while True:
            end = self._buffer.find(self.DELIMITER)
            if end >= 0:
                line = bytes(self._buffer[:end])
                del self._buffer[: end + len(self.DELIMITER)]
                if not line.strip():
                    continue
                try:
                    message = json.loads(line)
                except ValueError:
                    raise DeviceError(
                        f"{method}: the controller sent a message that is not JSON ({line[:80]!r}); the "
                        f"framing assumed by drivers.aubo may not match this controller"
                    ) from None
                if not isinstance(message, dict):
                    raise DeviceError(f"{method}: the controller sent a non-object message {line[:80]!r}")
                return message
            if len(self._buffer) > self.MAX_MESSAGE_BYTES:
                self.close()
                raise DeviceError(
                    f"{method}: no message delimiter within {self.MAX_MESSAGE_BYTES} bytes from the "
                    f"controller; the framing assumed by drivers.aubo may not match this controller"
                )
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise DeviceError(f"{method} timed out after {timeout_s} s (devices.arm.call_timeout_s)")
            try:
                sock.settimeout(remaining)
                chunk = sock.recv(65536)
            except TimeoutError:
                raise DeviceError(f"{method} timed out after {timeout_s} s (devices.arm.call_timeout_s)") from None
            except OSError as exc:
                self.close()
                raise _ConnectionLostError(
                    f"{method}: the connection to {self.address} broke ({exc})"
                ) from exc
            if not chunk:
                self.close()
                raise _ConnectionLostError(
                    f"{method}: the controller at {self.address} closed the connection"
                )
            self._buffer += chunk


def _parse_safety_mode(raw: Any) -> SafetyMode:
    if isinstance(raw, bool):
        raise DeviceError(f"getSafetyModeType returned {raw!r}, expected a SafetyModeType")
    if isinstance(raw, int):
        if raw in _SAFETY_MODE_CODES:
            return _SAFETY_MODE_CODES[raw]
        raise DeviceError(
            f"controller reports safety mode code {raw} ({'Undefined' if raw == 0 else 'unknown'}); "
            f"known codes: {sorted(_SAFETY_MODE_CODES)}"
        )
    if isinstance(raw, str):
        name = raw.rsplit(".", 1)[-1]  # the SDK prints enums as "SafetyModeType.Normal"
        try:
            return SafetyMode(name)
        except ValueError:
            raise DeviceError(
                f"controller reports safety mode {raw!r}; known: {', '.join(m.value for m in SafetyMode)}"
            ) from None
    raise DeviceError(f"getSafetyModeType returned {raw!r}, expected a SafetyModeType")


class AuboArm(Arm):
    """An AUBO i5 driven through the ARCS JSON-RPC interface.

    Point-to-point moves go through `moveJoint`; trajectories are streamed point by point with
    `servoJoint` at the trajectory's period. Every limit in `AuboConfig` is checked before a command
    leaves this process.
    """

    name = "aubo arm"

    def __init__(self, config: AuboConfig) -> None:
        self._config = config
        self._transport: _JsonRpcTransport | None = None
        self._io_lock = threading.RLock()
        self._abort = threading.Event()
        self._session = 0  # counts (re)connections: a servo stream must not span two of them

    @property
    def config(self) -> AuboConfig:
        return self._config

    # ------------------------------------------------------------------------------------ connection

    def connect(self) -> None:
        with self._io_lock:
            if self.is_connected:
                return
            cfg = self._config
            if not cfg.host:
                raise DeviceError(
                    "devices.arm.host is not set: set `devices.arm.host` to the AUBO controller's IP address "
                    f"(JSON-RPC port devices.arm.port, default {AuboConfig.port})"
                )
            transport = _JsonRpcTransport(cfg.host, cfg.port, cfg.call_timeout_s)
            self._open_and_login(transport)
            self._transport = transport
            self._session += 1
            log.info("connected to the AUBO controller at %s as %r", transport.address, cfg.user)

    def disconnect(self) -> None:
        self._abort.set()
        with self._io_lock:
            transport, self._transport = self._transport, None
            if transport is not None:
                transport.close()
                log.info("disconnected from the AUBO controller at %s", transport.address)

    @property
    def is_connected(self) -> bool:
        # The socket may be down between a drop and the reconnect that the next call makes.
        return self._transport is not None

    def _password(self) -> str:
        password = os.environ.get(self._config.password_env)
        if password is None:
            raise DeviceError(
                f"environment variable {self._config.password_env} is not set: export it with the "
                f"controller password of user {self._config.user!r} (devices.arm.password_env names the variable)"
            )
        return password

    def _open_and_login(self, transport: _JsonRpcTransport) -> None:
        password = self._password()
        transport.open()
        try:
            transport.login(self._config.user, password)
        except DeviceError:
            transport.close()
            raise

    def _reconnect(self, method: str, cause: Exception | str) -> None:
        cfg = self._config
        transport = self._transport
        if transport is None:
            raise DeviceNotConnectedError(f"{self.name} is not connected: call connect() first")
        transport.close()
        log.warning("connection to %s lost during %s (%s); reconnecting", transport.address, method, cause)
        last: Exception | str = cause
        for attempt in range(cfg.reconnect_attempts):
            time.sleep(cfg.reconnect_backoff_s * 2**attempt)
            try:
                self._open_and_login(transport)
            except DeviceError as exc:
                last = exc
                log.warning("reconnect attempt %d/%d failed: %s", attempt + 1, cfg.reconnect_attempts, exc)
                continue
            self._session += 1
            log.warning("reconnected to %s (attempt %d)", transport.address, attempt + 1)
            return
        self._transport = None
        raise DeviceError(
            f"lost the connection to the AUBO controller at {transport.address} during {method} and "
            f"{cfg.reconnect_attempts} reconnect attempts failed (last: {last}); check the network and "
            f"the controller, then call connect() again"
        )

    def _call(self, method: str, params: list[Any], *, repeatable: bool, reconnect: bool = True) -> Any:
        """Call `<robot_name>.<method>`; reconnect on a dropped connection unless `reconnect` is False.

        A read (`repeatable`) is sent again after reconnecting. A command is not: it may already have
        reached the controller, and moving twice is worse than failing once.
        """
        full = f"{self._config.robot_name}.{method}"
        with self._io_lock:
            self._require_connected()
            transport = self._transport
            assert transport is not None  # _require_connected holds the lock's invariant
            if not transport.is_alive():
                if not reconnect:
                    transport.close()
                    raise _ConnectionLostError(f"{full}: the controller closed the connection")
                self._reconnect(full, "the controller closed the connection")  # nothing sent yet: safe
            try:
                return transport.call(full, params)
            except _ConnectionLostError as exc:
                if not reconnect:
                    raise
                self._reconnect(full, exc)
                if not repeatable:
                    raise DeviceError(
                        f"the connection dropped during {full}; reconnected, but the command was not "
                        f"repeated because it may already have reached the controller"
                    ) from exc
            try:
                return transport.call(full, params)
            except _ConnectionLostError as exc:
                self._transport = None
                raise DeviceError(
                    f"the connection dropped again during {full} right after reconnecting; call connect()"
                ) from exc

    def _query(self, method: str, *params: Any) -> Any:
        return self._call(method, list(params), repeatable=True)

    def _command(self, method: str, *params: Any) -> Any:
        return self._call(method, list(params), repeatable=False)

    def _best_effort(self, what: str, method: str, *params: Any) -> Exception | None:
        """A clean-up command whose failure must not hide the error that made it necessary."""
        try:
            code = self._command(method, *params)
        except DeviceError as exc:
            log.warning("%s failed: %s", what, exc)
            return exc
        if code != _OK:
            log.warning("%s: %s returned %s", what, method, code)
            return DeviceError(f"{what}: {method} returned {code}")
        return None

    # ---------------------------------------------------------------------------------------- reads

    def joint_positions(self) -> np.ndarray:
        """Measured joint positions, rad. # (6,)"""
        raw = self._query("RobotState.getJointPositions")
        try:
            q = np.asarray(raw, dtype=float)
        except (TypeError, ValueError):
            q = np.empty(0)
        if q.shape != (DOF,) or not np.all(np.isfinite(q)):
            raise DeviceError(f"getJointPositions returned {raw!r}, expected {DOF} finite angles in rad")
        return q

    def safety_mode(self) -> SafetyMode:
        return _parse_safety_mode(self._query("RobotState.getSafetyModeType"))

    def is_steady(self) -> bool:
        """True when the controller reports the arm at standstill."""
        return bool(self._query("RobotState.isSteady"))

    def _safety_note(self) -> str:
        try:
            return f"safety mode {self.safety_mode().value}"
        except DeviceError as exc:
            return f"safety mode unknown ({exc})"

    def _require_can_move(self, what: str) -> None:
        mode = self.safety_mode()
        if not mode.can_move:
            raise DeviceError(
                f"cannot {what}: the controller is in safety mode {mode.value}; clear it at the pendant "
                f"(unlock_protective_stop() clears a ProtectiveStop)"
            )

    # ------------------------------------------------------------------------------------- commands

    def abort(self) -> None:
        """Ask a running `execute` or `move_joint` to stop as soon as possible (thread-safe, no I/O)."""
        self._abort.set()

    def stop(self) -> None:
        """Decelerate to standstill now at `devices.arm.stop_acc_rad_s2`; also ends a running `execute`."""
        self._abort.set()
        code = self._command("MotionControl.stopJoint", self._config.stop_acc_rad_s2)
        if code != _OK:
            raise DeviceError(f"stopJoint returned {code} ({self._safety_note()})")

    def unlock_protective_stop(self) -> SafetyMode:
        """Clear a protective stop; returns the safety mode afterwards."""
        code = self._command("RobotManage.setUnlockProtectiveStop")
        if code != _OK:
            raise DeviceError(f"setUnlockProtectiveStop returned {code} ({self._safety_note()})")
        return self.safety_mode()

    def move_joint(self, q_rad: np.ndarray, acc_rad_s2: float, vel_rad_s: float) -> ExecutionResult:
        """Point-to-point joint move to `q_rad` # (6,), blocking until it ends.

        Returns `samples_sent=1` (the one moveJoint command) and the measured final position; ends
        early with `completed=False, reason="aborted"` after `abort()`/`stop()`. Raises `DeviceError`
        when the move is refused, times out or ends away from the goal (the message names the mode).
        """
        self._require_connected()
        cfg = self._config
        q = self._check_positions(np.asarray(q_rad, dtype=float).reshape(1, -1), "move_joint target")[0]
        for label, value, limit, cfg_name in (
            ("acc_rad_s2", acc_rad_s2, cfg.max_joint_acc_rad_s2, "max_joint_acc_rad_s2"),
            ("vel_rad_s", vel_rad_s, cfg.max_joint_speed_rad_s, "max_joint_speed_rad_s"),
        ):
            if not (math.isfinite(value) and 0.0 < value <= limit):
                raise SafetyError(f"move_joint {label} = {value!r} must be in (0, {limit}] (devices.arm.{cfg_name})")
        self._abort.clear()
        self._require_can_move("move_joint")
        t0 = time.monotonic()
        code = self._command(
            "MotionControl.moveJoint", q.tolist(), float(acc_rad_s2), float(vel_rad_s), 0.0, 0.0
        )
        if code != _OK:
            raise DeviceError(f"moveJoint refused with code {code} ({self._safety_note()})")
        aborted = self._wait_motion(q, t0)
        final = self.joint_positions()
        duration = time.monotonic() - t0
        if aborted:
            return ExecutionResult(False, 1, duration, final, "aborted")
        error = np.abs(final - q)
        if error.max() > cfg.goal_tolerance_rad:
            raise DeviceError(
                f"moveJoint ended {error.max():.4f} rad from the goal at joint {int(error.argmax()) + 1} "
                f"(devices.arm.goal_tolerance_rad = {cfg.goal_tolerance_rad}); {self._safety_note()}"
            )
        return ExecutionResult(True, 1, duration, final)

    def _wait_motion(self, goal: np.ndarray, t0: float) -> bool:
        """Poll getExecId until the move has run and ended; True when aborted."""
        cfg = self._config
        started = False
        while True:
            if self._abort.is_set():
                self._best_effort("stopping an aborted move", "MotionControl.stopJoint", cfg.stop_acc_rad_s2)
                return True
            exec_id = self._query("MotionControl.getExecId")
            now = time.monotonic()
            if exec_id != _NO_MOTION:
                started = True
            elif started:
                return False
            elif np.abs(self.joint_positions() - goal).max() <= cfg.goal_tolerance_rad:
                return False  # so short that it ended between two polls
            elif now - t0 > cfg.move_start_timeout_s:
                raise DeviceError(
                    f"moveJoint was accepted but did not start within {cfg.move_start_timeout_s} s "
                    f"(devices.arm.move_start_timeout_s); {self._safety_note()}"
                )
            if now - t0 > cfg.move_timeout_s:
                self._best_effort(
                    "stopping a move that timed out", "MotionControl.stopJoint", cfg.stop_acc_rad_s2
                )
                raise DeviceError(
                    f"moveJoint did not finish within {cfg.move_timeout_s} s (devices.arm.move_timeout_s); "
                    f"sent stopJoint"
                )
            time.sleep(cfg.poll_period_s)

    # ---------------------------------------------------------------------------------- trajectories

    def _check_positions(self, q: np.ndarray, what: str) -> np.ndarray:
        if q.ndim != 2 or q.shape[1] != DOF:
            raise DeviceError(f"{what} must have {DOF} joint columns, got shape {q.shape}")
        if not np.all(np.isfinite(q)):
            row = int(np.argwhere(~np.isfinite(q))[0, 0])
            raise DeviceError(f"{what} holds a non-finite joint value at sample {row}")
        limit = self._config.joint_limit_rad
        if np.abs(q).max() > limit:
            row, col = np.unravel_index(int(np.abs(q).argmax()), q.shape)
            raise SafetyError(
                f"{what}: joint {col + 1} at sample {row} is {q[row, col]:.4f} rad, beyond the limit "
                f"+-{limit:.4f} rad (devices.arm.joint_limit_rad)"
            )
        return q

    def _check_trajectory(self, trajectory: JointTrajectory) -> np.ndarray:
        cfg = self._config
        what = f"trajectory {trajectory.label!r}"
        q = self._check_positions(np.asarray(trajectory.q_rad, dtype=float), what)  # (N, 6)
        period = float(trajectory.period_s)
        # A small relative slack absorbs rounding of periods written as decimals in config files.
        if not (math.isfinite(period) and period >= cfg.servo_period_s * (1 - 1e-9)):
            raise DeviceError(
                f"{what}: period {period} s is shorter than devices.arm.servo_period_s = {cfg.servo_period_s} s; "
                f"resample the trajectory or lower devices.arm.servo_period_s"
            )
        t = np.asarray(trajectory.t_s, dtype=float)
        if len(t) > 1 and not np.allclose(np.diff(t), period, rtol=1e-3, atol=1e-9):
            raise DeviceError(f"{what}: t_s is not sampled uniformly at its period {period} s")
        if len(q) > 1:
            speed = np.abs(np.diff(q, axis=0)) / period  # (N-1, 6)
            if speed.max() > cfg.max_joint_speed_rad_s * (1 + 1e-9):
                row, col = np.unravel_index(int(speed.argmax()), speed.shape)
                raise SafetyError(
                    f"{what}: joint {col + 1} moves at {speed[row, col]:.3f} rad/s between samples {row} "
                    f"and {row + 1}, above devices.arm.max_joint_speed_rad_s = {cfg.max_joint_speed_rad_s}"
                )
        return q

    def execute(self, trajectory: JointTrajectory) -> ExecutionResult:
        """Stream `trajectory` with servoJoint at its period, blocking until done.

        The result counts the samples the controller accepted (servoJoint returned 0). `abort()`
        ends it with `completed=False, reason="aborted"`; a safety stop, a rejected sample, a timeout
        or a lost connection raises `TrajectoryInterruptedError` (a `DeviceError`) naming the cause,
        with `.result` filled in. Servo mode is always left before returning.
        """
        self._require_connected()
        cfg = self._config
        q_traj = self._check_trajectory(trajectory)  # (N, 6)
        n = len(q_traj)
        label = trajectory.label
        period = float(trajectory.period_s)
        self._abort.clear()
        self._require_can_move("execute a trajectory")
        offset = np.abs(self.joint_positions() - q_traj[0])
        if offset.max() > cfg.start_tolerance_rad:
            raise SafetyError(
                f"trajectory {label!r} starts {offset.max():.4f} rad from the measured position at joint "
                f"{int(offset.argmax()) + 1} (devices.arm.start_tolerance_rad = {cfg.start_tolerance_rad}); plan "
                f"it from joint_positions()"
            )
        code = self._command("MotionControl.setServoMode", True)
        if code != _OK:
            raise DeviceError(f"setServoMode(true) returned {code} ({self._safety_note()})")
        session = self._session
        log.info("streaming trajectory %r: %d samples every %.4f s", label, n, period)
        sent = 0
        reason = ""
        failure: DeviceError | None = None
        finished = False
        t0 = time.monotonic()
        try:
            for i in range(n):
                if self._abort.is_set():
                    reason = "aborted"
                    break
                if i and i % cfg.safety_poll_every == 0:
                    mode = self.safety_mode()
                    if not mode.can_move:
                        raise DeviceError(f"the controller entered safety mode {mode.value}")
                delay = t0 + i * period - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                if self._session != session:
                    raise DeviceError("the connection dropped and was re-established mid-stream")
                # No reconnect inside the stream: the controller may have left servo mode meanwhile.
                code = self._call(
                    "MotionControl.servoJoint",
                    [
                        q_traj[i].tolist(),
                        _SERVO_IGNORED,
                        _SERVO_IGNORED,
                        period,
                        cfg.servo_lookahead_s,
                        cfg.servo_gain,
                    ],
                    repeatable=False,
                    reconnect=False,
                )
                if code != _OK:
                    raise DeviceError(self._servo_rejection(code, i))
                sent += 1
            else:
                self._wait_steady()
                finished = True
        except DeviceError as exc:
            failure = exc
        finally:
            if not finished:
                self._best_effort(
                    "stopping an interrupted trajectory", "MotionControl.stopJoint", cfg.stop_acc_rad_s2
                )
            leave_error = self._best_effort("leaving servo mode", "MotionControl.setServoMode", False)
        final_q = self._final_positions()
        duration = time.monotonic() - t0
        if failure is not None:
            reason = str(failure)
            result = ExecutionResult(False, sent, duration, final_q, reason)
            log.warning("trajectory %r interrupted after %d of %d samples: %s", label, sent, n, reason)
            raise TrajectoryInterruptedError(
                f"trajectory {label!r}: {reason}; {sent} of {n} samples reached the controller", result
            ) from failure
        if leave_error is not None:
            raise DeviceError(
                f"trajectory {label!r} ran ({sent} of {n} samples) but leaving servo mode failed: "
                f"{leave_error}"
            )
        log.info(
            "trajectory %r: %d of %d samples in %.3f s %s", label, sent, n, duration, reason or "completed"
        )
        return ExecutionResult(finished, sent, duration, final_q, reason)

    def _servo_rejection(self, code: int, sample: int) -> str:
        try:
            mode: SafetyMode | None = self.safety_mode()
        except DeviceError:
            mode = None
        if mode is not None and not mode.can_move:
            return (
                f"the controller entered safety mode {mode.value} "
                f"(servoJoint returned {code} at sample {sample})"
            )
        if code == _NOT_IN_SERVO_MODE:
            return f"servoJoint returned {code} at sample {sample}: the controller is not in servo mode"
        note = f"safety mode {mode.value}" if mode is not None else "safety mode unknown"
        return f"servoJoint rejected sample {sample} with code {code} ({note})"

    def _wait_steady(self) -> None:
        cfg = self._config
        deadline = time.monotonic() + cfg.settle_timeout_s
        while not self.is_steady():
            if time.monotonic() > deadline:
                raise DeviceError(
                    f"the arm was not steady {cfg.settle_timeout_s} s after the last sample "
                    f"(devices.arm.settle_timeout_s); {self._safety_note()}"
                )
            time.sleep(cfg.poll_period_s)

    def _final_positions(self) -> np.ndarray:
        try:
            return self.joint_positions()
        except DeviceError as exc:
            log.warning("could not read the final joint positions: %s", exc)
            return np.full(DOF, np.nan)  # unknown, and said so, rather than a guess


def build_aubo(config: AuboConfig, context: Any = None) -> AuboArm:
    return AuboArm(config)
