"""A fake ARCS controller: the AUBO JSON-RPC peer for tests and dry-runs, on loopback only.

It is written from AUBO's public documentation, not from `drivers.aubo` (it imports nothing from it),
so that a mistake in the driver shows up as a failing test instead of being mirrored here:
- bare JSON-RPC 2.0 objects both ways, read with an incremental decoder (no delimiter, no length prefix);
  replies look like the guide's `{"id":1,"jsonrpc":"2.0","result":["rob1"]}`, optionally followed by a
  newline (`reply_newline`) or sent in small pieces (`reply_chunk_bytes`) to exercise a client's reader;
- `getRobotNames` sets up a session; `login` exists only when the fake is given a `password` (the wire
  protocol documents none), otherwise it is answered "method not found" (-32601) like any unknown method;
- `RobotState.getSafetyModeType` answers the mode's name as a string ("Undefined", "Normal",
  "ProtectiveStop", ...: SafetyModeType's names, Undefined being its 0);
- `getExecId` is -1 until a `moveJoint` has started (after `exec_start_delay_s`) and -1 again once it ends;
  `moveJoint` to where the arm already stands answers 13 (AUBO_REQUEST_IGNORE: "too short, no need to stop
  at that point") and moves nothing;
- `setServoModeSelect(mode)` (modes 0..7, 0 leaves) / deprecated `setServoMode(bool)`; `getServoModeSelect`
  (and the deprecated `isServoModeEnabled`) reports the mode `servo_enable_delay_s` after the request, and
  `servoJoint` before that answers -13; after `setServoModeSelect(0)` the mode reads 0 once
  `servo_disable_delay_s` has passed;
- `servoJoint` codes 0 OK, 1 BAD_STATE, 2 QUEUE_FULL, 3 BUSY, -13 not in servo mode.

Fault injection: protective stops after k streamed points, QUEUE_FULL answers, one-off servoJoint and
moveJoint codes, leaving servo mode, dropped connections, slow replies, a controller without
`setServoModeSelect` (and `getServoModeSelect`), one without `getServoModeSelect` alone. Every servoJoint
point it accepts and every request it reads (raw bytes and parsed) is recorded so a test can prove what
reached it.

It binds 127.0.0.1 and nothing else: it is never reachable from another machine.
"""

from __future__ import annotations

import codecs
import contextlib
import json
import logging
import socket
import threading
import time
from dataclasses import dataclass
from typing import Any, Self

import numpy as np

__all__ = ["SAFETY_MODES", "Exchange", "FakeAuboController", "ServoPoint"]

log = logging.getLogger(__name__)

HOST = "127.0.0.1"
DOF = 6

# Return codes as the SDK documents them (AuboErrorCodes; -13 from servoJoint's description).
_OK = 0
_BAD_STATE = 1
_QUEUE_FULL = 2
_BUSY = 3
_REQUEST_IGNORE = 13
_NOT_IN_SERVO_MODE = -13
_NO_EXEC = -1  # getExecId when nothing executes
_SERVO_MODES = range(8)  # setServoModeSelect's modes, 0 = leave servo mode
# How close a moveJoint goal must be to the current position for the fake to answer 13 ("too short"):
# ARCS documents the answer, not its threshold.
_IGNORE_MOVE_BELOW_RAD = 1e-6

# JSON-RPC 2.0 error codes (the specification's, plus one of ours in its server-error range).
_PARSE_ERROR = -32700
_INVALID_REQUEST = -32600
_METHOD_NOT_FOUND = -32601
_INVALID_PARAMS = -32602
_LOGIN_REFUSED = -32001

# SafetyModeType names, as RobotState.getSafetyModeType answers them.
SAFETY_MODES = (
    "Undefined",
    "Normal",
    "ReducedMode",
    "Recovery",
    "Violation",
    "ProtectiveStop",
    "SafeguardStop",
    "SystemEmergencyStop",
    "RobotEmergencyStop",
    "Fault",
)
_CAN_MOVE = ("Normal", "ReducedMode")
_PROTECTIVE_STOP = "ProtectiveStop"

_ACCEPT_POLL_S = 0.05  # how often the accept loop looks at the stop flag
_MAX_REQUEST_CHARS = 1 << 20
_CHUNK_PAUSE_S = 0.002  # between the pieces of a reply sent in chunks, so they arrive in separate recvs


@dataclass(frozen=True)
class ServoPoint:
    """One servoJoint call as the controller received it."""

    q_rad: np.ndarray  # (6,)
    a: float
    v: float
    t_s: float
    lookahead_s: float
    gain: float


@dataclass(frozen=True)
class Exchange:
    """One request as read off the wire and the reply sent to it (None for a notification)."""

    raw: bytes  # everything read since the previous request ended, this request's text included
    request: Any  # the parsed request
    reply: dict | None


@dataclass
class _Motion:
    q_from: np.ndarray  # (6,)
    q_to: np.ndarray  # (6,)
    t0_s: float  # when it starts moving (getExecId turns from -1 to its id then)
    duration_s: float
    exec_id: int

    def at(self, now_s: float) -> np.ndarray:
        if self.duration_s <= 0.0:
            return self.q_to.copy() if now_s >= self.t0_s else self.q_from.copy()
        s = min(max((now_s - self.t0_s) / self.duration_s, 0.0), 1.0)
        return self.q_from + s * (self.q_to - self.q_from)

    def started(self, now_s: float) -> bool:
        return now_s >= self.t0_s

    def done(self, now_s: float) -> bool:
        return now_s >= self.t0_s + self.duration_s


class _RpcError(Exception):
    def __init__(self, code: int, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.message = message


class FakeAuboController:
    """A threaded JSON-RPC server acting as an ARCS controller on 127.0.0.1.

    Use as a context manager (`with FakeAuboController(q0_rad=...) as ctl: ctl.port`). `delay_s`
    delays every reply (for timeouts); the `trigger_*`, `inject_*`, `exit_servo_mode` and
    `drop_connection` methods inject faults.
    """

    def __init__(
        self,
        *,
        password: str | None = None,
        user: str = "aubo",
        require_login: bool = False,
        robot_name: str = "rob1",
        port: int = 0,
        q0_rad: np.ndarray | None = None,
        reply_newline: bool = False,
        reply_chunk_bytes: int = 0,
        servo_mode_select: bool = True,
        servo_mode_query: bool = True,
        exec_start_delay_s: float = 0.01,
        servo_enable_delay_s: float = 0.005,
        servo_disable_delay_s: float = 0.0,
        settle_s: float = 0.0,
    ) -> None:
        """`password`: the controller offers a `login [user, password]` method checking it (None: no
        login method at all); `require_login`: other methods are refused until a login succeeded.
        `servo_mode_select=False` plays an older controller that only knows `setServoMode(bool)` and
        `isServoModeEnabled`; `servo_mode_query=False` one that knows `setServoModeSelect` but answers
        `getServoModeSelect` "method not found" (-32601). `servo_disable_delay_s`: how long servo mode
        still reads on after `setServoModeSelect(0)`."""
        if require_login and password is None:
            raise ValueError("require_login needs a password")
        self._user = user
        self._password = password
        self._require_login = require_login
        self._robot = robot_name
        self._requested_port = port
        self._port: int | None = None
        self.delay_s = 0.0
        self.reply_newline = reply_newline
        self.reply_chunk_bytes = reply_chunk_bytes
        self._exec_start_delay_s = exec_start_delay_s
        self._servo_enable_delay_s = servo_enable_delay_s
        self._servo_disable_delay_s = servo_disable_delay_s
        self._settle_s = settle_s
        self._lock = threading.Lock()
        self._stopping = threading.Event()
        self._listener: socket.socket | None = None
        self._threads: list[threading.Thread] = []
        self._clients: set[socket.socket] = set()
        self._q = np.zeros(DOF) if q0_rad is None else np.asarray(q0_rad, dtype=float).reshape(DOF).copy()
        self._motion: _Motion | None = None
        self._exec_ids = 0
        self._servo_select = 0  # the mode setServoModeSelect chose; 0 = servo mode off
        self._servo_enabled_at: float | None = None  # when isServoModeEnabled turns true
        self._servo_leaving: tuple[int, float] | None = None  # (mode still reported, until when) after 0
        self._last_motion_s = -1e9  # when the arm last moved (isSteady looks at it)
        self._safety = "Normal"
        self._pstop_after: int | None = None
        self._servo_exit_after: int | None = None
        self._queue_full_pending = 0
        self._queue_full_after = 0
        self._queue_full_answers = 0
        self._servo_code_pending: tuple[int, int] | None = None  # (code, after how many accepted points)
        self._move_code_pending: tuple[int, bool] | None = None  # (code, whether the move still runs)
        self._servo_points: list[ServoPoint] = []
        self._method_log: list[str] = []
        self._exchanges: list[Exchange] = []
        self._logins = 0
        self._connections = 0
        r = robot_name
        self._methods = {
            "getRobotNames": self._get_robot_names,
            f"{r}.RobotState.getJointPositions": self._get_joint_positions,
            f"{r}.RobotState.getSafetyModeType": self._get_safety_mode_type,
            f"{r}.RobotState.isSteady": self._is_steady,
            f"{r}.MotionControl.moveJoint": self._move_joint,
            f"{r}.MotionControl.getExecId": self._get_exec_id,
            f"{r}.MotionControl.setServoMode": self._set_servo_mode,
            f"{r}.MotionControl.isServoModeEnabled": self._is_servo_mode_enabled,
            f"{r}.MotionControl.servoJoint": self._servo_joint,
            f"{r}.MotionControl.stopJoint": self._stop_joint,
            f"{r}.RobotManage.setUnlockProtectiveStop": self._unlock_protective_stop,
        }
        if servo_mode_select:
            self._methods[f"{r}.MotionControl.setServoModeSelect"] = self._set_servo_mode_select
            if servo_mode_query:
                self._methods[f"{r}.MotionControl.getServoModeSelect"] = self._get_servo_mode_select

    # ------------------------------------------------------------------------------------ lifecycle

    @property
    def host(self) -> str:
        return HOST

    @property
    def port(self) -> int:
        if self._port is None:
            raise RuntimeError("FakeAuboController is not started: call start() or use it in a with block")
        return self._port

    def start(self) -> None:
        if self._listener is not None:
            return
        self._stopping.clear()
        listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        listener.bind((HOST, self._requested_port))
        listener.listen(8)
        listener.settimeout(_ACCEPT_POLL_S)
        self._listener = listener
        self._port = listener.getsockname()[1]
        self._spawn(self._accept_loop, "fake-aubo-accept")
        log.debug("fake AUBO controller listening on %s:%d", HOST, self._port)

    def stop(self) -> None:
        self._stopping.set()
        listener, self._listener = self._listener, None
        if listener is not None:
            listener.close()
        self.drop_connection()
        for thread in self._threads:
            thread.join(timeout=2.0)
        self._threads = [t for t in self._threads if t.is_alive()]

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _spawn(self, target: Any, name: str, *args: Any) -> None:
        thread = threading.Thread(target=target, args=args, name=name, daemon=True)
        self._threads.append(thread)
        thread.start()

    def _accept_loop(self) -> None:
        while not self._stopping.is_set():
            listener = self._listener
            if listener is None:
                return
            try:
                conn, _ = listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return  # the listener was closed by stop()
            conn.settimeout(None)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self._lock:
                self._clients.add(conn)
                self._connections += 1
            self._spawn(self._serve, "fake-aubo-client", conn)

    def _serve(self, conn: socket.socket) -> None:
        utf8 = codecs.getincrementaldecoder("utf-8")()
        decoder = json.JSONDecoder()
        text = ""
        session = {"logged_in": False}
        try:
            while not self._stopping.is_set():
                try:
                    chunk = conn.recv(65536)
                except OSError:
                    return
                if not chunk:
                    return
                text += utf8.decode(chunk, final=False)
                while True:
                    body = text.lstrip()
                    if not body:
                        break
                    if body[0] not in "{[":
                        # Nothing in this stream can be resynchronised on: answer and drop it.
                        self._record(text.encode(), None, None)
                        text = ""
                        if not self._send(conn, _error(None, _PARSE_ERROR, "Parse error")):
                            return
                        break
                    try:
                        request, end = decoder.raw_decode(body)
                    except json.JSONDecodeError:
                        if len(body) > _MAX_REQUEST_CHARS:
                            text = ""
                            if not self._send(conn, _error(None, _PARSE_ERROR, "Parse error")):
                                return
                        break  # not whole yet
                    consumed = len(text) - len(body) + end
                    raw, text = text[:consumed].encode(), text[consumed:]
                    if self.delay_s > 0 and self._stopping.wait(self.delay_s):
                        return
                    reply = self._handle(request, session)
                    self._record(raw, request, reply)
                    if reply is not None and not self._send(conn, reply):
                        return
        finally:
            with self._lock:
                self._clients.discard(conn)
            conn.close()

    def _send(self, conn: socket.socket, reply: dict) -> bool:
        payload = json.dumps(reply, separators=(",", ":")).encode()
        if self.reply_newline:
            payload += b"\n"
        step = self.reply_chunk_bytes if self.reply_chunk_bytes > 0 else len(payload)
        try:
            for i in range(0, len(payload), step):
                if i:
                    time.sleep(_CHUNK_PAUSE_S)
                conn.sendall(payload[i : i + step])
        except OSError:
            return False
        return True

    def _record(self, raw: bytes, request: Any, reply: dict | None) -> None:
        with self._lock:
            self._exchanges.append(Exchange(raw, request, reply))

    # -------------------------------------------------------------------------------- fault injection

    def drop_connection(self) -> None:
        """Close every client connection now (the server keeps listening, so clients can reconnect)."""
        with self._lock:
            clients = list(self._clients)
        for conn in clients:
            with contextlib.suppress(OSError):  # already gone
                conn.shutdown(socket.SHUT_RDWR)  # wakes the handler blocked in recv
        log.debug("fake AUBO controller dropped %d connection(s)", len(clients))

    def trigger_protective_stop(self, after_servo_points: int = 0) -> None:
        """Enter ProtectiveStop now, or after accepting `after_servo_points` more servoJoint points."""
        with self._lock:
            if after_servo_points <= 0:
                self._enter_safety_mode(_PROTECTIVE_STOP)
            else:
                self._pstop_after = after_servo_points

    def exit_servo_mode(self, after_servo_points: int = 0) -> None:
        """Leave servo mode (safety stays Normal) now or after `after_servo_points` more points."""
        with self._lock:
            if after_servo_points <= 0:
                self._leave_servo()
            else:
                self._servo_exit_after = after_servo_points

    def inject_queue_full(self, count: int, after_servo_points: int = 0) -> None:
        """Answer the next `count` servoJoint calls with 2 (QUEUE_FULL), without taking their points,
        once `after_servo_points` more points have been accepted."""
        with self._lock:
            self._queue_full_pending = count
            self._queue_full_after = after_servo_points

    def inject_servo_code(self, code: int, after_servo_points: int = 0) -> None:
        """Answer one servoJoint call with `code` (e.g. 1 BAD_STATE, 3 BUSY) after accepting
        `after_servo_points` more points; the point is not taken."""
        with self._lock:
            self._servo_code_pending = (code, after_servo_points)

    def inject_move_code(self, code: int, *, moves: bool = False) -> None:
        """Answer the next moveJoint with `code`; `moves=True` still executes the move (a warning code),
        otherwise nothing moves (13 AUBO_REQUEST_IGNORE, a refusal, a negative error)."""
        with self._lock:
            self._move_code_pending = (code, moves)

    def set_safety_mode(self, mode: str) -> None:
        """Force a safety mode by its SafetyModeType name; one that cannot move also stops motion and
        leaves servo mode."""
        with self._lock:
            self._enter_safety_mode(str(mode))

    # ----------------------------------------------------------------------------------- observation

    @property
    def received_servo_points(self) -> list[ServoPoint]:
        with self._lock:
            return list(self._servo_points)

    @property
    def received_servo_q_rad(self) -> np.ndarray:
        """Every accepted servoJoint target in order. # (K, 6)"""
        with self._lock:
            return np.array([p.q_rad for p in self._servo_points]).reshape(-1, DOF)

    @property
    def exchanges(self) -> list[Exchange]:
        """Every request read (raw and parsed) with its reply, in order, across connections."""
        with self._lock:
            return list(self._exchanges)

    @property
    def method_log(self) -> list[str]:
        """Names of every method called (parameters, and so passwords, are not in it), in order."""
        with self._lock:
            return list(self._method_log)

    @property
    def queue_full_answers(self) -> int:
        with self._lock:
            return self._queue_full_answers

    @property
    def login_count(self) -> int:
        with self._lock:
            return self._logins

    @property
    def connection_count(self) -> int:
        with self._lock:
            return self._connections

    @property
    def q_rad(self) -> np.ndarray:
        with self._lock:
            return self._current_q(time.monotonic())

    @property
    def servo_mode(self) -> bool:
        """True while servo mode is requested (it is enabled a moment later) or still being left."""
        with self._lock:
            return self._servo_select != 0 or self._reported_servo_mode(time.monotonic()) != 0

    @property
    def safety_mode(self) -> str:
        with self._lock:
            return self._safety

    # -------------------------------------------------------------------------------------- protocol

    def _handle(self, request: Any, session: dict[str, bool]) -> dict | None:
        if not isinstance(request, dict) or request.get("jsonrpc") != "2.0" or not isinstance(
            request.get("method"), str
        ):
            request_id = request.get("id") if isinstance(request, dict) else None
            return _error(request_id, _INVALID_REQUEST, "Invalid Request")
        request_id = request.get("id")
        method = request["method"]
        params = request.get("params", [])
        try:
            if not isinstance(params, list):
                raise _RpcError(_INVALID_PARAMS, f"Invalid params: {method} takes a list")
            if method == "login" and self._password is not None:
                result: Any = self._login(params, session)
            elif self._require_login and not session["logged_in"] and method != "getRobotNames":
                raise _RpcError(_LOGIN_REFUSED, "not logged in")
            else:
                handler = self._methods.get(method)
                if handler is None:
                    raise _RpcError(_METHOD_NOT_FOUND, "Method not found")
                with self._lock:
                    self._method_log.append(method)
                    result = handler(params, time.monotonic())
        except _RpcError as exc:
            return None if request_id is None else _error(request_id, exc.code, exc.message)
        if request_id is None:
            return None  # a notification gets no reply
        return {"id": request_id, "jsonrpc": "2.0", "result": result}

    def _login(self, params: list, session: dict[str, bool]) -> bool:
        if len(params) != 2:
            raise _RpcError(_INVALID_PARAMS, "Invalid params: login takes [user, password]")
        if params[0] != self._user or params[1] != self._password:
            raise _RpcError(_LOGIN_REFUSED, "login refused: invalid user or password")
        session["logged_in"] = True
        with self._lock:
            self._logins += 1
        return True

    # The handlers below run with self._lock held.

    def _current_q(self, now_s: float) -> np.ndarray:
        motion = self._motion
        if motion is not None:
            if motion.started(now_s):
                self._q = motion.at(now_s)
                self._last_motion_s = min(now_s, motion.t0_s + motion.duration_s)
            if motion.done(now_s):
                self._motion = None
        return self._q.copy()

    def _servo_enabled(self, now_s: float) -> bool:
        return self._servo_enabled_at is not None and now_s >= self._servo_enabled_at

    def _reported_servo_mode(self, now_s: float) -> int:
        """What getServoModeSelect answers: the mode once enabled, the old one while it is being left."""
        if self._servo_leaving is not None:
            mode, until = self._servo_leaving
            if now_s < until:
                return mode
            self._servo_leaving = None
        return self._servo_select if self._servo_enabled(now_s) else 0

    def _leave_servo(self, delay_s: float = 0.0) -> None:
        now = time.monotonic()
        if delay_s > 0 and self._servo_enabled(now):
            self._servo_leaving = (self._servo_select, now + delay_s)
        self._servo_select = 0
        self._servo_enabled_at = None

    def _enter_safety_mode(self, mode: str) -> None:
        if mode not in SAFETY_MODES:
            raise ValueError(f"unknown safety mode {mode!r}; one of {', '.join(SAFETY_MODES)}")
        self._safety = mode
        if mode not in _CAN_MOVE:
            self._current_q(time.monotonic())
            self._motion = None  # the fake stops instantly; a real arm brakes along its path
            self._leave_servo()
            self._pstop_after = None
        log.debug("fake AUBO controller safety mode -> %s", mode)

    def _get_robot_names(self, params: list, now_s: float) -> list[str]:
        _arity(params, 0, "getRobotNames")
        return [self._robot]

    def _get_joint_positions(self, params: list, now_s: float) -> list[float]:
        _arity(params, 0, "getJointPositions")
        return self._current_q(now_s).tolist()

    def _get_safety_mode_type(self, params: list, now_s: float) -> str:
        _arity(params, 0, "getSafetyModeType")
        return self._safety

    def _is_steady(self, params: list, now_s: float) -> bool:
        _arity(params, 0, "isSteady")
        self._current_q(now_s)
        return self._motion is None and now_s - self._last_motion_s >= self._settle_s

    def _move_joint(self, params: list, now_s: float) -> int:
        _arity(params, 5, "moveJoint [q, a, v, blend_radius, duration]")
        q_to = _joints(params[0], "moveJoint q")
        a, v, _blend, duration = (_number(x, "moveJoint a, v, blend_radius, duration") for x in params[1:])
        if a <= 0 or v <= 0 or duration < 0:
            raise _RpcError(_INVALID_PARAMS, "Invalid params: moveJoint needs a > 0, v > 0, duration >= 0")
        pending, self._move_code_pending = self._move_code_pending, None
        if pending is not None and not pending[1]:
            return pending[0]
        if self._safety not in _CAN_MOVE or self._servo_select != 0:
            return _BAD_STATE
        q_from = self._current_q(now_s)
        if self._motion is not None:
            return _BUSY
        if pending is None and float(np.abs(q_to - q_from).max()) <= _IGNORE_MOVE_BELOW_RAD:
            return _REQUEST_IGNORE
        if duration <= 0:
            duration = float(np.abs(q_to - q_from).max()) / v
        self._exec_ids += 1
        self._motion = _Motion(q_from, q_to, now_s + self._exec_start_delay_s, duration, self._exec_ids)
        return _OK if pending is None else pending[0]

    def _get_exec_id(self, params: list, now_s: float) -> int:
        _arity(params, 0, "getExecId")
        self._current_q(now_s)
        motion = self._motion
        return motion.exec_id if motion is not None and motion.started(now_s) else _NO_EXEC

    def _request_servo(self, mode: int, now_s: float) -> int:
        if mode == 0:
            self._leave_servo(self._servo_disable_delay_s)
            return _OK
        self._current_q(now_s)
        if self._safety not in _CAN_MOVE or self._motion is not None:
            return _BAD_STATE
        if self._servo_select == 0:
            self._servo_enabled_at = now_s + self._servo_enable_delay_s
        self._servo_leaving = None
        self._servo_select = mode
        return _OK

    def _set_servo_mode_select(self, params: list, now_s: float) -> int:
        _arity(params, 1, "setServoModeSelect [mode]")
        mode = params[0]
        if isinstance(mode, bool) or not isinstance(mode, int) or mode not in _SERVO_MODES:
            raise _RpcError(_INVALID_PARAMS, "Invalid params: setServoModeSelect takes a mode 0..7")
        return self._request_servo(mode, now_s)

    def _get_servo_mode_select(self, params: list, now_s: float) -> int:
        _arity(params, 0, "getServoModeSelect")
        return self._reported_servo_mode(now_s)

    def _set_servo_mode(self, params: list, now_s: float) -> int:
        _arity(params, 1, "setServoMode [enable]")
        if not isinstance(params[0], bool):
            raise _RpcError(_INVALID_PARAMS, "Invalid params: setServoMode takes a bool")
        return self._request_servo(1 if params[0] else 0, now_s)

    def _is_servo_mode_enabled(self, params: list, now_s: float) -> bool:
        _arity(params, 0, "isServoModeEnabled")
        return self._reported_servo_mode(now_s) != 0

    def _servo_joint(self, params: list, now_s: float) -> int:
        _arity(params, 6, "servoJoint [q, a, v, t, lookahead_time, gain]")
        q = _joints(params[0], "servoJoint q")
        a, v, t, lookahead, gain = (
            _number(x, "servoJoint a, v, t, lookahead_time, gain") for x in params[1:]
        )
        if t <= 0:
            raise _RpcError(_INVALID_PARAMS, "Invalid params: servoJoint needs t > 0")
        if not self._servo_enabled(now_s):
            return _NOT_IN_SERVO_MODE
        if self._queue_full_pending > 0:
            if self._queue_full_after <= 0:
                self._queue_full_pending -= 1
                self._queue_full_answers += 1
                return _QUEUE_FULL
            self._queue_full_after -= 1
        if self._servo_code_pending is not None:
            code, after = self._servo_code_pending
            if after <= 0:
                self._servo_code_pending = None
                return code
            self._servo_code_pending = (code, after - 1)
        self._servo_points.append(ServoPoint(q, a, v, t, lookahead, gain))
        self._q = q.copy()
        self._last_motion_s = now_s
        if self._pstop_after is not None:
            self._pstop_after -= 1
            if self._pstop_after <= 0:
                self._enter_safety_mode(_PROTECTIVE_STOP)
        if self._servo_exit_after is not None:
            self._servo_exit_after -= 1
            if self._servo_exit_after <= 0:
                self._servo_exit_after = None
                self._leave_servo()
        return _OK

    def _stop_joint(self, params: list, now_s: float) -> int:
        _arity(params, 1, "stopJoint [acc]")
        if _number(params[0], "stopJoint acc") <= 0:
            raise _RpcError(_INVALID_PARAMS, "Invalid params: stopJoint needs acc > 0")
        self._current_q(now_s)
        self._motion = None
        return _OK

    def _unlock_protective_stop(self, params: list, now_s: float) -> int:
        _arity(params, 0, "setUnlockProtectiveStop")
        if self._safety == _PROTECTIVE_STOP:
            self._safety = "Normal"
        return _OK


def _error(request_id: Any, code: int, message: str) -> dict:
    return {"id": request_id, "jsonrpc": "2.0", "error": {"code": code, "message": message}}


def _arity(params: list, n: int, signature: str) -> None:
    if len(params) != n:
        raise _RpcError(_INVALID_PARAMS, f"Invalid params: {signature} takes {n} params, got {len(params)}")


def _number(x: Any, what: str) -> float:
    if isinstance(x, bool) or not isinstance(x, int | float) or not np.isfinite(x):
        raise _RpcError(_INVALID_PARAMS, f"Invalid params: {what} must be finite numbers")
    return float(x)


def _joints(x: Any, what: str) -> np.ndarray:
    if not isinstance(x, list) or len(x) != DOF:
        raise _RpcError(_INVALID_PARAMS, f"Invalid params: {what} must be a list of {DOF} numbers")
    return np.array([_number(v, what) for v in x])
