"""AUBO i5 arm on an ARCS controller, spoken to over JSON-RPC 2.0 on TCP port 30004.

What this follows, and where it comes from (the README's AUBO table lists every method used):
- Wire form (AUBO's JSON-RPC API guide, the SDK's `rpc.h`): bare JSON-RPC 2.0 objects on TCP 30004,
  e.g. `{"jsonrpc":"2.0","method":"getRobotNames","params":[],"id":1}`; no delimiter and no length prefix
  is documented, so replies are read with an incremental JSON decoder until one object is whole (a
  trailing newline or other whitespace is skipped if a controller sends one).
- Session: AUBO's own clients set a session up with `getRobotNames`; no login method is documented on the
  wire, so none is sent unless `devices.arm.login` asks for one (and a "method not found" answer to it is
  not a refusal).
- Methods are namespaced by robot (`rob1.RobotState.getJointPositions`, `rob1.MotionControl.servoJoint`);
  their return codes are the SDK's AuboErrorCodes (`type_def.h`): positive values are warnings, negative
  ones errors (the negated name, e.g. -13 = -AUBO_REQUEST_IGNORE, servoJoint's "not in servo mode").
- Streaming (SDK, AUBO's ROS 2 driver): `setServoModeSelect(mode)` (the deprecated `setServoMode(true)`
  only where the controller does not know the former), then `getServoModeSelect` polled until it reads
  the mode (the deprecated `isServoModeEnabled` only where the controller does not know it), `servoJoint`
  per sample; QUEUE_FULL means "wait ~5 ms and send the same point again". Leaving: `stopJoint` and an
  `isSteady` wait if the stream was cut short, `setServoModeSelect(0)`, then the mode must read 0.
- Completion of `moveJoint`: `getExecId` is polled until it is no longer -1, then until it is -1 again;
  `isSteady` is the settle check. Its 13 (AUBO_REQUEST_IGNORE: "too short, no need to stop there") is
  success only where the arm already stands at the goal.

None of this has run against a real controller yet; see the README.

A password (only with `devices.arm.login: true`) is read from the environment variable named by
`devices.arm.password_env` at connect time, handed to the login call and dropped; it is never stored,
logged or put into an error message.
"""

from __future__ import annotations

import codecs
import contextlib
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
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from cell.core.errors import ConfigError, DeviceError, DeviceNotConnectedError, SafetyError
from cell.core.validate import ConfigSection
from cell.robot.config import RobotConfig
from cell.robot.trajectory import JointTrajectory
from drivers.base import Arm, ExecutionResult, SafetyMode

if TYPE_CHECKING:
    from drivers.context import DriverContext

__all__ = ["AuboArm", "AuboConfig", "JsonRpcError", "TrajectoryInterruptedError"]

log = logging.getLogger(__name__)

DOF = 6

# Return codes: the SDK's AuboErrorCodes (`type_def.h`: "positive values are warnings, negative values
# errors, 0 neither"). The API headers write the errors as negated names: -AUBO_BAD_STATE (-1),
# -AUBO_TIMEOUT (-4), -AUBO_INVL_ARGUMENT (-5), -AUBO_REQUEST_IGNORE (-13, servoJoint's "not in servo
# mode"). The names keep the SDK's spelling (IMPLETEMENT, UNKOWN) so that they can be searched for.
OK = 0
BAD_STATE = 1
QUEUE_FULL = 2
BUSY = 3
REQUEST_IGNORE = 13
NOT_IN_SERVO_MODE = -REQUEST_IGNORE
_AUBO_ERROR_CODES: dict[int, str] = {
    0: "AUBO_OK",
    1: "AUBO_BAD_STATE",
    2: "AUBO_QUEUE_FULL",
    3: "AUBO_BUSY",
    4: "AUBO_TIMEOUT",
    5: "AUBO_INVL_ARGUMENT",
    6: "AUBO_NOT_IMPLETEMENT",
    7: "AUBO_NO_ACCESS",
    8: "AUBO_CONN_REFUSED",
    9: "AUBO_CONN_RESET",
    10: "AUBO_INPROGRESS",
    11: "AUBO_EIO",
    12: "AUBO_NOBUFFS",
    13: "AUBO_REQUEST_IGNORE",
    14: "AUBO_ALGORITHM_PLAN_FAILED",
    15: "AUBO_VERSION_INCOMPAT",
    16: "AUBO_DIMENSION_ERR",
    17: "AUBO_SINGULAR_ERR",
    18: "AUBO_POS_BOUND_ERR",
    19: "AUBO_INIT_POS_ERR",
    20: "AUBO_ELP_SETTING_ERR",
    21: "AUBO_TRAJ_GEN_FAIL",
    22: "AUBO_TRAJ_SELF_COLLISION",
    23: "AUBO_IK_NO_CONVERGE",
    24: "AUBO_IK_OUT_OF_RANGE",
    25: "AUBO_IK_CONFIG_DISMATCH",
    26: "AUBO_IK_JACOBIAN_FAILED",
    27: "AUBO_IK_NO_SOLU",
    28: "AUBO_IK_UNKOWN_ERROR",
    99999: "AUBO_ERR_UNKOWN",
}
CODE_NAMES: dict[int, str] = {
    **_AUBO_ERROR_CODES,
    **{-code: f"-{name}" for code, name in _AUBO_ERROR_CODES.items() if code},
}
# What motion_control.h says a code means where moveJoint and servoJoint document it.
CODE_MEANINGS: dict[int, str] = {
    1: "safety mode not Normal, ReducedMode or Recovery",
    2: "planning queue full",
    3: "the previous command is still executing",
    13: "request ignored: the move is too short to need",
    -1: "robot mode not Running, or the controller's motion thread is gone",
    -4: "the call timed out inside the controller",
    -5: "invalid argument: q too short, or a position or speed beyond its limit",
    -13: "request ignored; from servoJoint: not in servo mode",
}
# moveJoint's positive codes that the header files as warnings but describes as reasons the move was not
# taken: awaiting it would only time out, or (BUSY) wait out the previous move and report a wrong goal.
_MOVE_NOT_TAKEN = (BAD_STATE, QUEUE_FULL, BUSY)

NO_MOTION = -1  # getExecId's answer when nothing is executing
SERVO_MODE_OFF = 0  # setServoModeSelect's argument that leaves servo mode
SERVO_IGNORED = 0.0  # servoJoint's a and v: ARCS uses only q and t in servo mode
METHOD_NOT_FOUND = -32601  # JSON-RPC 2.0
LOGIN_METHOD = "login"  # not documented on the wire; sent only when devices.arm.login is true


def _unless_unknown(call: Any, method: str, *args: Any) -> tuple[bool, Any]:
    """(True, answer) of `call(method, *args)`, or (False, None) when the controller answers "method not
    found" (a controller older or newer than the method: the caller falls back); other errors raise."""
    try:
        return True, call(method, *args)
    except JsonRpcError as exc:
        if exc.code != METHOD_NOT_FOUND:
            raise
        return False, None


def describe_code(code: Any) -> str:
    """`2 (AUBO_QUEUE_FULL: planning queue full)`: a return code with its SDK name and documented meaning."""
    if isinstance(code, bool) or not isinstance(code, int):
        return f"{code} (not a code)"
    name = CODE_NAMES.get(code, "unknown code")
    meaning = CODE_MEANINGS.get(code)
    return f"{code} ({name}: {meaning})" if meaning else f"{code} ({name})"


@dataclass(frozen=True)
class AuboConfig(ConfigSection):
    """Connection, streaming and timing settings of an AUBO arm (`devices.arm`, type `aubo`).

    Joint position, velocity and acceleration limits are not here: the driver takes them from the robot
    config (`robot.joint_lower_deg`, `robot.max_velocity_rad_s`, ...), the same numbers the planner and
    the safety envelope use.
    """

    SECTION: ClassVar[str] = "devices.arm"

    host: str = ""  # controller address; deliberately no default: every cell has its own
    port: int = field(default=30004, metadata={"min": 1, "max": 65535})
    robot_name: str = field(default="rob1", metadata={"nonempty": True})  # one of getRobotNames' answer
    login: bool = False  # send `login [user, password]` after connecting (not documented on the wire)
    user: str = "aubo"  # used only with login: true
    password_env: str = "CELL_AUBO_PASSWORD"  # name of the environment variable holding the password
    call_timeout_s: float = field(default=2.0, metadata={"gt": 0.0, "max": 60.0})
    # setServoModeSelect's mode, the SDK's 0..7 (1 and 6 truncating planned servo, 2..4 pass-through, 5 and
    # 7 planned through every point); 0 leaves servo mode, so validate() refuses it as a streaming mode.
    servo_mode: int = field(default=1, metadata={"min": 0, "max": 7})
    # Bounds the wait for getServoModeSelect to read the requested mode, on entering and on leaving.
    servo_enable_timeout_s: float = field(default=1.0, metadata={"gt": 0.0, "max": 30.0})
    servo_period_s: float = field(default=0.005, metadata={"min": 1e-4, "max": 1.0})  # shortest accepted
    # servoJoint's lookahead_time and gain, within the ranges its header documents.
    servo_lookahead_s: float = field(default=0.1, metadata={"min": 0.03, "max": 0.2})
    servo_gain: float = field(default=200.0, metadata={"min": 100.0, "max": 200.0})
    queue_full_wait_s: float = field(default=0.005, metadata={"gt": 0.0, "max": 0.1})
    queue_full_retries: int = field(default=200, metadata={"min": 0, "max": 100000})  # per sample
    reconnect_attempts: int = field(default=3, metadata={"min": 0, "max": 100})
    reconnect_backoff_s: float = field(default=0.2, metadata={"min": 0.0, "max": 60.0})  # doubles per try
    safety_poll_every: int = field(default=10, metadata={"min": 1, "max": 100000})  # samples between polls
    start_tolerance_rad: float = field(default=0.01, metadata={"min": 0.0, "max": 0.5})
    goal_tolerance_rad: float = field(default=0.01, metadata={"min": 0.0, "max": 0.5})
    move_start_timeout_s: float = field(default=0.5, metadata={"gt": 0.0, "max": 60.0})
    move_timeout_s: float = field(default=60.0, metadata={"gt": 0.0, "max": 3600.0})
    settle_timeout_s: float = field(default=2.0, metadata={"gt": 0.0, "max": 60.0})
    poll_period_s: float = field(default=0.01, metadata={"min": 1e-4, "max": 1.0})
    stop_acc_rad_s2: float = field(default=10.0, metadata={"min": 0.1, "max": 100.0})

    def validate(self) -> None:
        if self.servo_mode == SERVO_MODE_OFF:
            raise ConfigError(
                f"devices.arm.servo_mode: expected a streaming mode 1..7, found {SERVO_MODE_OFF}, which is "
                f"setServoModeSelect's 'leave servo mode'; the default is {AuboConfig.servo_mode}"
            )
        if self.login and not self.password_env.strip():
            raise ConfigError(
                "devices.arm.password_env: expected the name of an environment variable when "
                "devices.arm.login is true, found ''"
            )
        if self.move_start_timeout_s > self.move_timeout_s:
            raise ConfigError(
                f"devices.arm.move_start_timeout_s: expected a value <= devices.arm.move_timeout_s "
                f"({self.move_timeout_s}), found {self.move_start_timeout_s}"
            )


class TrajectoryInterruptedError(DeviceError):
    """`execute` stopped before the end; `.result` says how far it got."""

    def __init__(self, message: str, result: ExecutionResult) -> None:
        super().__init__(message)
        self.result = result


class JsonRpcError(DeviceError):
    """The controller answered a call with a JSON-RPC error object (`.code`, `.remote_message`)."""

    def __init__(self, method: str, code: Any, remote_message: str) -> None:
        self.method = method
        self.code = code
        self.remote_message = remote_message
        super().__init__(f"{method} failed on the controller: {remote_message} (JSON-RPC error {code})")


class _ConnectionLostError(DeviceError):
    """The TCP connection closed or broke under a call (the arm decides whether to reconnect)."""


def _end_of_first_value(text: str, start: int) -> int | None:
    """Index just past the bracket closing the object or array opened at `text[start]`; None while open.

    Only used to tell "not whole yet" from "malformed" when the JSON decoder fails on a partial buffer.
    """
    depth = 0
    in_string = False
    escaped = False
    for i in range(start, len(text)):
        c = text[i]
        if in_string:
            if escaped:
                escaped = False
            elif c == "\\":
                escaped = True
            elif c == '"':
                in_string = False
        elif c == '"':
            in_string = True
        elif c in "{[":
            depth += 1
        elif c in "}]":
            depth -= 1
            if depth == 0:
                return i + 1
    return None


class _JsonRpcTransport:
    """JSON-RPC 2.0 over one TCP connection: the only place that knows the framing.

    Requests go out as bare compact JSON objects. Replies are decoded incrementally from a buffer: one
    `recv` may hold several objects, or a part of one; whitespace between objects is skipped. Replies
    are matched by id, so a late reply to a call that timed out is discarded, not mistaken for the
    answer to the next call. Not thread-safe: the arm serialises calls.
    """

    MAX_MESSAGE_CHARS = 1 << 20

    def __init__(self, host: str, port: int, timeout_s: float) -> None:
        self._host = host
        self._port = port
        self._timeout_s = timeout_s
        self._sock: socket.socket | None = None
        self._text = ""
        self._utf8 = codecs.getincrementaldecoder("utf-8")()
        self._json = json.JSONDecoder()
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
        self._reset_buffer()

    def close(self) -> None:
        sock, self._sock = self._sock, None
        self._reset_buffer()
        if sock is None:
            return
        with contextlib.suppress(OSError):  # already reset by the peer: closing is all that is left
            sock.shutdown(socket.SHUT_RDWR)
        sock.close()

    def _reset_buffer(self) -> None:
        self._text = ""
        self._utf8.reset()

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

    def call(self, method: str, params: list[Any], timeout_s: float | None = None) -> Any:
        """Send one request and wait for its reply; errors and timeouts raise `DeviceError`.

        A JSON-RPC error answer raises `JsonRpcError`; a broken connection `_ConnectionLostError`.
        """
        sock = self._sock
        if sock is None:
            raise _ConnectionLostError(f"{method}: no connection to the AUBO controller at {self.address}")
        timeout_s = self._timeout_s if timeout_s is None else timeout_s
        request_id = next(self._ids)
        try:
            payload = json.dumps(
                {"jsonrpc": "2.0", "method": method, "params": params, "id": request_id},
                separators=(",", ":"),
                allow_nan=False,
            ).encode()
        except (TypeError, ValueError) as exc:
            raise DeviceError(f"{method}: parameters cannot be sent as JSON ({exc})") from None
        deadline = time.monotonic() + timeout_s
        try:
            sock.settimeout(timeout_s)
            sock.sendall(payload)
        except OSError as exc:
            # Includes a send timeout: a partly written message leaves the stream unusable.
            self.close()
            raise _ConnectionLostError(f"{method}: sending to {self.address} failed ({exc})") from exc
        while True:
            reply = self._read_message(sock, method, deadline, timeout_s)
            reply_id = reply.get("id")
            if reply_id is None and "error" in reply:
                # Only a request the controller could not read gets an error with id null, and this
                # client has exactly one request outstanding: this one.
                raise self._error(method, reply["error"])
            if reply_id != request_id:
                log.debug("discarding a message with id %r while waiting for %s", reply_id, method)
                continue
            if "error" in reply:
                raise self._error(method, reply["error"])
            if "result" not in reply:
                raise DeviceError(f"{method}: the controller's reply has neither result nor error: {reply}")
            return reply["result"]

    @staticmethod
    def _error(method: str, error: Any) -> JsonRpcError:
        err = error if isinstance(error, dict) else {"message": error}
        return JsonRpcError(method, err.get("code", "?"), str(err.get("message", "no message")))

    def _next_buffered(self, method: str) -> dict | None:
        """The next whole message in the buffer, removed from it; None until one has fully arrived."""
        text = self._text.lstrip()
        self._text = text
        if not text:
            return None
        if text[0] not in "{[":
            self.close()
            raise DeviceError(
                f"{method}: the controller sent {text[:80]!r}, which is not a JSON-RPC object; is "
                f"{self.address} the ARCS JSON-RPC port (devices.arm.port, 30004)?"
            )
        try:
            message, end = self._json.raw_decode(text)
        except json.JSONDecodeError as exc:
            if _end_of_first_value(text, 0) is None:
                if len(text) > self.MAX_MESSAGE_CHARS:
                    self.close()
                    raise DeviceError(
                        f"{method}: no complete JSON object within {self.MAX_MESSAGE_CHARS} characters from "
                        f"the controller"
                    ) from None
                return None  # not whole yet: wait for more
            self.close()
            raise DeviceError(
                f"{method}: the controller sent malformed JSON ({exc.msg} at character {exc.pos}): "
                f"{text[:80]!r}"
            ) from None
        self._text = text[end:]
        if not isinstance(message, dict):
            raise DeviceError(f"{method}: the controller sent {str(message)[:80]!r}, not a JSON-RPC object")
        return message

    def _read_message(self, sock: socket.socket, method: str, deadline: float, timeout_s: float) -> dict:
        timeout_text = f"{method} timed out after {timeout_s} s (devices.arm.call_timeout_s)"
        while True:
            message = self._next_buffered(method)
            if message is not None:
                return message
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise DeviceError(timeout_text)
            try:
                sock.settimeout(remaining)
                chunk = sock.recv(65536)
            except TimeoutError:
                raise DeviceError(timeout_text) from None
            except OSError as exc:
                self.close()
                raise _ConnectionLostError(f"{method}: the connection to {self.address} broke ({exc})") from exc
            if not chunk:
                self.close()
                raise _ConnectionLostError(f"{method}: the controller at {self.address} closed the connection")
            try:
                # The incremental decoder keeps a multi-byte character split across recvs for the next one.
                self._text += self._utf8.decode(chunk)
            except UnicodeDecodeError as exc:
                self.close()
                raise DeviceError(f"{method}: the controller sent bytes that are not UTF-8 ({exc})") from None


def _parse_safety_mode(raw: Any) -> SafetyMode:
    """`RobotState.getSafetyModeType` answers the mode's name as a string, e.g. "Normal"."""
    if isinstance(raw, str):
        try:
            return SafetyMode(raw)
        except ValueError:
            pass
    raise DeviceError(
        f"getSafetyModeType returned {raw!r}; expected one of the SafetyModeType names "
        f"{', '.join(m.value for m in SafetyMode)}"
    )


def _expect_bool(method: str, raw: Any) -> bool:
    if not isinstance(raw, bool):
        raise DeviceError(f"{method} returned {raw!r}, expected true or false")
    return raw


def _expect_code(method: str, raw: Any) -> int:
    if isinstance(raw, bool) or not isinstance(raw, int):
        raise DeviceError(f"{method} returned {raw!r}, expected an integer return code")
    return raw


@dataclass(frozen=True)
class _Limits:
    """Joint limits from the robot config, with the keys that set them (for messages)."""

    lower_rad: np.ndarray  # (6,)
    upper_rad: np.ndarray  # (6,)
    velocity_rad_s: np.ndarray  # (6,)
    acceleration_rad_s2: np.ndarray  # (6,)

    @classmethod
    def of(cls, robot: RobotConfig) -> _Limits:
        return cls(
            np.asarray(robot.lower_rad, dtype=float),
            np.asarray(robot.upper_rad, dtype=float),
            np.asarray(robot.max_velocity_rad_s, dtype=float),
            np.asarray(robot.max_acceleration_rad_s2, dtype=float),
        )


class AuboArm(Arm):
    """An AUBO i5 driven through the ARCS JSON-RPC interface.

    Point-to-point moves go through `moveJoint`; trajectories are streamed point by point with
    `servoJoint` at the trajectory's period. Joint, velocity and acceleration limits come from `robot`
    (the robot config; its defaults when None) and are checked before a command leaves this process.
    """

    name = "aubo arm"

    def __init__(self, config: AuboConfig, robot: RobotConfig | None = None) -> None:
        self._config = config
        self._limits = _Limits.of(robot if robot is not None else RobotConfig())
        self._transport: _JsonRpcTransport | None = None
        self._io_lock = threading.RLock()
        self._abort = threading.Event()
        self._session = 0  # counts (re)connections: a servo stream must not span two of them
        self._legacy_servo_api = False  # this controller knows setServoMode but not setServoModeSelect
        self._legacy_servo_query = False  # it knows isServoModeEnabled but not getServoModeSelect
        self.queue_full_resends = 0  # servoJoint points sent again after QUEUE_FULL, since construction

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
            self._open_session(transport)
            self._transport = transport
            self._session += 1
            log.info("connected to the AUBO controller at %s (robot %r)", transport.address, cfg.robot_name)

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
                f"controller password of user {self._config.user!r} (devices.arm.password_env names the "
                f"variable), or set devices.arm.login: false"
            )
        return password

    def _open_session(self, transport: _JsonRpcTransport) -> None:
        """Connect, log in if configured, and check that the configured robot exists."""
        cfg = self._config
        password = self._password() if cfg.login else ""
        transport.open()
        try:
            if cfg.login:
                self._login(transport, password)
            names = transport.call("getRobotNames", [])
            if not (isinstance(names, list) and all(isinstance(n, str) for n in names)):
                raise DeviceError(f"getRobotNames returned {names!r}, expected a list of robot names")
            if cfg.robot_name not in names:
                raise DeviceError(
                    f"the controller at {transport.address} has no robot {cfg.robot_name!r} (getRobotNames: "
                    f"{names}); set devices.arm.robot_name to one of them"
                )
        except DeviceError:
            transport.close()
            raise

    def _login(self, transport: _JsonRpcTransport, password: str) -> None:
        cfg = self._config
        refused = (
            f"login to the AUBO controller at {transport.address} as user {cfg.user!r} was refused"
        )
        fix = (
            "check devices.arm.user and the password in the environment variable named by "
            "devices.arm.password_env, or set devices.arm.login: false"
        )
        try:
            result = transport.call(LOGIN_METHOD, [cfg.user, password])
        except JsonRpcError as exc:
            if exc.code == METHOD_NOT_FOUND:
                log.info(
                    "the controller at %s has no %r method (JSON-RPC %d); going on without a login, as "
                    "AUBO's own clients do", transport.address, LOGIN_METHOD, METHOD_NOT_FOUND,
                )
                return
            message = exc.remote_message.replace(password, "***") if password else exc.remote_message
            raise DeviceError(f"{refused} ({message}, JSON-RPC error {exc.code}); {fix}") from None
        if result is False or (isinstance(result, int) and not isinstance(result, bool) and result != OK):
            raise DeviceError(f"{refused} (answer {result!r}); {fix}")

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
                self._open_session(transport)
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

    def _command(self, method: str, *params: Any) -> int:
        return _expect_code(method, self._call(method, list(params), repeatable=False))

    def _best_effort(self, what: str, method: str, *params: Any) -> Exception | None:
        """A clean-up command whose failure must not hide the error that made it necessary."""
        try:
            code = self._command(method, *params)
        except DeviceError as exc:
            log.warning("%s failed: %s", what, exc)
            return exc
        if code != OK:
            log.warning("%s: %s returned %s", what, method, describe_code(code))
            return DeviceError(f"{what}: {method} returned {describe_code(code)}")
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
        return _expect_bool("isSteady", self._query("RobotState.isSteady"))

    def _safety_note(self) -> str:
        try:
            return f"safety mode {self.safety_mode().value}"
        except DeviceError as exc:
            return f"safety mode unknown ({exc})"

    def _require_can_move(self, what: str) -> None:
        mode = self.safety_mode()
        if mode is SafetyMode.UNDEFINED:
            raise DeviceError(
                f"cannot {what}: the controller reports safety mode {mode.value} (its safety state is not "
                f"determined yet, e.g. while it starts up); wait until the pendant shows Normal, then retry"
            )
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
        if code != OK:
            raise DeviceError(f"stopJoint returned {describe_code(code)} ({self._safety_note()})")

    def unlock_protective_stop(self) -> SafetyMode:
        """Clear a protective stop; returns the safety mode afterwards."""
        code = self._command("RobotManage.setUnlockProtectiveStop")
        if code != OK:
            raise DeviceError(f"setUnlockProtectiveStop returned {describe_code(code)} ({self._safety_note()})")
        return self.safety_mode()

    def move_joint(self, q_rad: np.ndarray, acc_rad_s2: float, vel_rad_s: float) -> ExecutionResult:
        """Point-to-point joint move to `q_rad` # (6,), blocking until it has ended and settled.

        `acc_rad_s2` and `vel_rad_s` bound the leading joint, so they must not exceed the smallest joint
        limit in the robot config. Returns `samples_sent=1` (the one moveJoint command) and the measured
        final position; ends early with `completed=False, reason="aborted"` after `abort()`/`stop()`.

        Return codes (motion_control.h: positive warnings, negative errors): 13 (AUBO_REQUEST_IGNORE, a
        move too short to need) is success with `samples_sent=0` when the arm already stands within
        `devices.arm.goal_tolerance_rad` of the goal; 1, 2 and 3 (BAD_STATE, QUEUE_FULL, BUSY) mean the
        move was not taken; other positive codes are logged as warnings and the move is awaited.
        Raises `DeviceError` when the move is refused, ignored away from the goal, fails with a negative
        code, times out or ends away from the goal.
        """
        self._require_connected()
        cfg = self._config
        lim = self._limits
        q = self._check_positions(np.asarray(q_rad, dtype=float).reshape(1, -1), "move_joint target")[0]
        for label, value, limits, key in (
            ("acc_rad_s2", acc_rad_s2, lim.acceleration_rad_s2, "robot.max_acceleration_rad_s2"),
            ("vel_rad_s", vel_rad_s, lim.velocity_rad_s, "robot.max_velocity_rad_s"),
        ):
            limit = float(limits.min())
            if not (math.isfinite(value) and 0.0 < value <= limit):
                raise SafetyError(
                    f"move_joint {label} = {value!r} must be in (0, {limit}] (the smallest of {key}, since "
                    f"it bounds whichever joint leads)"
                )
        self._abort.clear()
        self._require_can_move("move_joint")
        t0 = time.monotonic()
        code = self._command(
            "MotionControl.moveJoint", q.tolist(), float(acc_rad_s2), float(vel_rad_s), 0.0, 0.0
        )
        if code == REQUEST_IGNORE:
            return self._ignored_move(q, t0)
        if code < 0:
            raise DeviceError(f"moveJoint failed with error code {describe_code(code)} ({self._safety_note()})")
        if code in _MOVE_NOT_TAKEN:
            raise DeviceError(f"moveJoint refused with code {describe_code(code)} ({self._safety_note()})")
        if code != OK:
            log.warning("moveJoint answered warning code %s; awaiting the move", describe_code(code))
        aborted = self._wait_motion(q, t0, code)
        if not aborted:
            self._wait_steady("the end of moveJoint")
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

    def _ignored_move(self, goal: np.ndarray, t0: float) -> ExecutionResult:
        """moveJoint answered 13: fine where the arm already stands at the goal, a failure anywhere else."""
        cfg = self._config
        final = self.joint_positions()
        error = np.abs(final - goal)
        if error.max() > cfg.goal_tolerance_rad:
            raise DeviceError(
                f"moveJoint answered {describe_code(REQUEST_IGNORE)}, but the arm is {error.max():.4f} rad from "
                f"the goal at joint {int(error.argmax()) + 1} (devices.arm.goal_tolerance_rad = "
                f"{cfg.goal_tolerance_rad}): the controller did not move it; move through an intermediate "
                f"point or raise devices.arm.goal_tolerance_rad ({self._safety_note()})"
            )
        log.info(
            "moveJoint answered %s: the arm is already %.4f rad from the goal", describe_code(REQUEST_IGNORE),
            error.max(),
        )
        return ExecutionResult(True, 0, time.monotonic() - t0, final)

    def _exec_id(self) -> int:
        return _expect_code("getExecId", self._query("MotionControl.getExecId"))

    def _stop_for(self, what: str) -> None:
        self._best_effort(what, "MotionControl.stopJoint", self._config.stop_acc_rad_s2)

    def _wait_motion(self, goal: np.ndarray, t0: float, code: int = OK) -> bool:
        """Poll getExecId until it is no longer -1 (the move started), then until it is -1 again (it
        ended); True when aborted meanwhile. `code`: moveJoint's answer, named if the move never starts (a
        warning code such as a planning or IK failure is then the likely reason)."""
        cfg = self._config
        while self._exec_id() == NO_MOTION:
            if self._abort.is_set():
                self._stop_for("stopping an aborted move")
                return True
            if time.monotonic() - t0 > cfg.move_start_timeout_s:
                # A move short enough to start and end between two polls leaves the arm at the goal, perhaps
                # still settling: the caller's isSteady wait follows.
                if np.abs(self.joint_positions() - goal).max() <= cfg.goal_tolerance_rad:
                    return False
                answered = "" if code == OK else f" with warning code {describe_code(code)}"
                raise DeviceError(
                    f"moveJoint was accepted{answered} but getExecId stayed -1 for {cfg.move_start_timeout_s} s "
                    f"(devices.arm.move_start_timeout_s): the move never started; {self._safety_note()}"
                )
            time.sleep(cfg.poll_period_s)
        while self._exec_id() != NO_MOTION:
            if self._abort.is_set():
                self._stop_for("stopping an aborted move")
                return True
            if time.monotonic() - t0 > cfg.move_timeout_s:
                self._stop_for("stopping a move that timed out")
                raise DeviceError(
                    f"moveJoint did not finish within {cfg.move_timeout_s} s (devices.arm.move_timeout_s); "
                    f"sent stopJoint"
                )
            time.sleep(cfg.poll_period_s)
        # stop() from another thread sends stopJoint itself, which ends the move early: still an abort.
        return self._abort.is_set()

    # ---------------------------------------------------------------------------------- trajectories

    def _check_positions(self, q: np.ndarray, what: str) -> np.ndarray:
        if q.ndim != 2 or q.shape[1] != DOF:
            raise DeviceError(f"{what} must have {DOF} joint columns, got shape {q.shape}")
        if not np.all(np.isfinite(q)):
            row = int(np.argwhere(~np.isfinite(q))[0, 0])
            raise DeviceError(f"{what} holds a non-finite joint value at sample {row}")
        lim = self._limits
        for bound, outside, key in (
            (lim.lower_rad, q < lim.lower_rad, "robot.joint_lower_deg"),
            (lim.upper_rad, q > lim.upper_rad, "robot.joint_upper_deg"),
        ):
            if outside.any():
                row, col = (int(i) for i in np.argwhere(outside)[0])
                raise SafetyError(
                    f"{what}: joint {col + 1} at sample {row} is {q[row, col]:.4f} rad, beyond its limit "
                    f"{bound[col]:.4f} rad ({key}[{col}] = {math.degrees(bound[col]):.1f} deg)"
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
            vmax = self._limits.velocity_rad_s  # (6,)
            excess = np.abs(np.diff(q, axis=0)) / period / vmax  # (N-1, 6), 1.0 = at the limit
            if excess.max() > 1 + 1e-9:
                row, col = np.unravel_index(int(excess.argmax()), excess.shape)
                raise SafetyError(
                    f"{what}: joint {col + 1} moves at {excess[row, col] * vmax[col]:.3f} rad/s between samples "
                    f"{row} and {row + 1}, above robot.max_velocity_rad_s[{col}] = {vmax[col]}"
                )
        return q

    def execute(self, trajectory: JointTrajectory) -> ExecutionResult:
        """Stream `trajectory` with servoJoint at its period, blocking until done.

        The result counts the samples the controller accepted (servoJoint returned 0; a point answered
        with QUEUE_FULL is sent again after `devices.arm.queue_full_wait_s`, up to
        `devices.arm.queue_full_retries` times). `abort()` ends it with `completed=False,
        reason="aborted"`; a safety stop, a rejected sample, a timeout or a lost connection raises
        `TrajectoryInterruptedError` (a `DeviceError`) naming the cause, with `.result` filled in. Servo
        mode is always left before returning.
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
        session = self._session
        sent = 0
        resends_before = self.queue_full_resends
        reason = ""
        failure: DeviceError | None = None
        finished = False
        settle_error: Exception | None = None
        leave_error: Exception | None = None
        t0 = time.monotonic()
        try:
            self._enter_servo_mode()
            log.info("streaming trajectory %r: %d samples every %.4f s", label, n, period)
            t0 = time.monotonic()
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
                if not self._servo_point(q_traj[i], period, i):
                    reason = "aborted"
                    break
                sent += 1
            else:
                self._wait_steady("the last sample")
                finished = True
        except DeviceError as exc:
            failure = exc
        finally:
            if not finished:
                self._stop_for("stopping an interrupted trajectory")
                # Servo mode is left only once the arm stands: the stop ramp still runs in it.
                settle_error = self._settle_after_stop()
            leave_error = self._leave_servo_mode()
        final_q = self._final_positions()
        duration = time.monotonic() - t0
        resends = self.queue_full_resends - resends_before
        cleanup = "".join(
            f"; {what}: {error}"
            for what, error in (("after stopJoint", settle_error), ("leaving servo mode failed too", leave_error))
            if error is not None
        )
        if failure is not None:
            reason = str(failure)
            result = ExecutionResult(False, sent, duration, final_q, reason)
            log.warning("trajectory %r interrupted after %d of %d samples: %s", label, sent, n, reason)
            raise TrajectoryInterruptedError(
                f"trajectory {label!r}: {reason}; {sent} of {n} samples reached the controller{cleanup}", result
            ) from failure
        if leave_error is not None:
            raise DeviceError(
                f"trajectory {label!r} ran ({sent} of {n} samples) but leaving servo mode failed: "
                f"{leave_error}"
            )
        if settle_error is not None:
            raise DeviceError(
                f"trajectory {label!r} was {reason or 'stopped'} after {sent} of {n} samples, but {settle_error}"
            )
        log.info(
            "trajectory %r: %d of %d samples in %.3f s (%d resent after QUEUE_FULL) %s",
            label, sent, n, duration, resends, reason or "completed",
        )
        return ExecutionResult(finished, sent, duration, final_q, reason)

    def _enter_servo_mode(self) -> None:
        """setServoModeSelect(mode) (setServoMode(true) on a controller without it), then wait until the
        controller reports the mode: a point sent before that is answered -13."""
        cfg = self._config
        request = f"setServoModeSelect({cfg.servo_mode})"
        known, code = (False, None) if self._legacy_servo_api else _unless_unknown(
            self._command, "MotionControl.setServoModeSelect", cfg.servo_mode
        )
        if not known:
            if not self._legacy_servo_api:
                log.warning(
                    "the controller does not know setServoModeSelect; using the deprecated setServoMode(true)"
                )
                self._legacy_servo_api = True
            request, code = "setServoMode(true)", self._command("MotionControl.setServoMode", True)
        if code != OK:
            raise DeviceError(f"{request} returned {describe_code(code)} ({self._safety_note()})")
        self._wait_servo_mode(on=True, request=request)

    def _leave_servo_mode(self) -> Exception | None:
        """setServoModeSelect(0) (setServoMode(false) on a controller without it), then wait until the
        controller reports servo mode off; the error, logged, or None. Never raises: it runs in clean-up."""
        if self._legacy_servo_api:
            request, method, arg = "setServoMode(false)", "MotionControl.setServoMode", False
        else:
            request, method, arg = (
                f"setServoModeSelect({SERVO_MODE_OFF})", "MotionControl.setServoModeSelect", SERVO_MODE_OFF
            )
        error = self._best_effort("leaving servo mode", method, arg)
        if error is not None:
            return error
        try:
            self._wait_servo_mode(on=False, request=request)
        except DeviceError as exc:
            log.warning("leaving servo mode: %s", exc)
            return exc
        return None

    def _read_servo_mode(self) -> int | bool:
        """getServoModeSelect's mode number; isServoModeEnabled's bool on a controller without the former
        (the header marks isServoModeEnabled deprecated in favour of getServoModeSelect)."""
        if not self._legacy_servo_query:
            known, raw = _unless_unknown(self._query, "MotionControl.getServoModeSelect")
            if known:
                return _expect_code("getServoModeSelect", raw)
            log.warning("the controller does not know getServoModeSelect; polling the deprecated isServoModeEnabled")
            self._legacy_servo_query = True
        return _expect_bool("isServoModeEnabled", self._query("MotionControl.isServoModeEnabled"))

    def _wait_servo_mode(self, *, on: bool, request: str) -> None:
        """Poll until the controller reports servo mode on (the configured mode) or off (0), at most
        `devices.arm.servo_enable_timeout_s`; raise `DeviceError` naming what it read otherwise."""
        cfg = self._config
        if not on:
            wanted: int | None = SERVO_MODE_OFF
        elif self._legacy_servo_api:
            wanted = None  # setServoMode(true) picks the mode itself: any mode but 0 will do
        else:
            wanted = cfg.servo_mode
        deadline = time.monotonic() + cfg.servo_enable_timeout_s
        while True:
            raw = self._read_servo_mode()
            if isinstance(raw, bool):
                reached = raw == on
                reading = f"isServoModeEnabled read {str(raw).lower()}, not {str(on).lower()},"
            else:
                reached = raw == wanted if wanted is not None else raw != SERVO_MODE_OFF
                expected = wanted if wanted is not None else f"a mode other than {SERVO_MODE_OFF}"
                reading = f"getServoModeSelect read {raw}, not {expected},"
            if reached:
                return
            if time.monotonic() > deadline:
                consequence = (
                    "no point was sent"
                    if on
                    else "the controller may still be in servo mode: check the pendant before moving the arm"
                )
                raise DeviceError(
                    f"{request} was accepted but {reading} for {cfg.servo_enable_timeout_s} s "
                    f"(devices.arm.servo_enable_timeout_s); {consequence} ({self._safety_note()})"
                )
            time.sleep(cfg.poll_period_s)

    def _settle_after_stop(self) -> Exception | None:
        """Wait for isSteady after stopJoint (at most `devices.arm.settle_timeout_s`); the error or None."""
        try:
            self._wait_steady("stopJoint on the interrupted trajectory")
        except DeviceError as exc:
            log.warning("after stopping an interrupted trajectory: %s", exc)
            return exc
        return None

    def _servo_point(self, q: np.ndarray, period_s: float, index: int) -> bool:
        """Send one sample, again after each QUEUE_FULL; False when aborted while waiting for the queue."""
        cfg = self._config
        params = [q.tolist(), SERVO_IGNORED, SERVO_IGNORED, period_s, cfg.servo_lookahead_s, cfg.servo_gain]
        for attempt in range(cfg.queue_full_retries + 1):
            if attempt:
                if self._abort.is_set():
                    return False
                time.sleep(cfg.queue_full_wait_s)
                self.queue_full_resends += 1
            # No reconnect inside the stream: the controller may have left servo mode meanwhile.
            code = _expect_code(
                "servoJoint",
                self._call("MotionControl.servoJoint", params, repeatable=False, reconnect=False),
            )
            if code == OK:
                return True
            if code != QUEUE_FULL:
                raise DeviceError(self._servo_rejection(code, index))
        raise DeviceError(
            f"servoJoint answered {describe_code(QUEUE_FULL)} for sample {index} {cfg.queue_full_retries + 1} "
            f"times in a row, {cfg.queue_full_wait_s} s apart (devices.arm.queue_full_retries, "
            f"devices.arm.queue_full_wait_s): the controller's queue never drained"
        )

    def _servo_rejection(self, code: int, sample: int) -> str:
        try:
            mode: SafetyMode | None = self.safety_mode()
        except DeviceError:
            mode = None
        if mode is not None and not mode.can_move:
            return (
                f"the controller entered safety mode {mode.value} "
                f"(servoJoint returned {describe_code(code)} at sample {sample})"
            )
        note = f"safety mode {mode.value}" if mode is not None else "safety mode unknown"
        return f"servoJoint rejected sample {sample} with code {describe_code(code)} ({note})"

    def _wait_steady(self, after: str) -> None:
        cfg = self._config
        deadline = time.monotonic() + cfg.settle_timeout_s
        while not self.is_steady():
            if time.monotonic() > deadline:
                raise DeviceError(
                    f"the arm was not steady {cfg.settle_timeout_s} s after {after} "
                    f"(devices.arm.settle_timeout_s); {self._safety_note()}"
                )
            time.sleep(cfg.poll_period_s)

    def _final_positions(self) -> np.ndarray:
        try:
            return self.joint_positions()
        except DeviceError as exc:
            log.warning("could not read the final joint positions: %s", exc)
            return np.full(DOF, np.nan)  # unknown, and said so, rather than a guess


def build_aubo(config: AuboConfig, context: DriverContext | None = None) -> AuboArm:
    """Construct (not connect) an AUBO arm that checks commands against the cell's robot limits
    (`context.robot`, the numbers the planner and the safety envelope use; the defaults without one)."""
    return AuboArm(config, context.robot if context is not None else None)
