"""A fake ARCS controller: the AUBO JSON-RPC peer for tests and dry-runs, on loopback only.

It speaks the framing and login that `drivers.aubo` assumes, keeps a joint state, simulates moveJoint
in time (linear interpolation at the requested speed), accepts servoJoint in servo mode, and offers
fault injection: protective stops after k streamed points, leaving servo mode, dropped connections and
slow replies. Every servoJoint point it accepts is recorded so a test can prove what reached it.

It binds 127.0.0.1 and nothing else: it is never reachable from another machine.
"""

from __future__ import annotations

import contextlib
import json
import logging
import socket
import threading
import time
from dataclasses import dataclass
from typing import Any, Self

import numpy as np

from drivers.aubo import _JsonRpcTransport
from drivers.base import SafetyMode

__all__ = ["FakeAuboController", "ServoPoint"]

log = logging.getLogger(__name__)

HOST = "127.0.0.1"
DOF = 6

_OK = 0
_BAD_STATE = -1
_NOT_IN_SERVO_MODE = -13
_NO_MOTION = -1

# JSON-RPC 2.0 error codes (the spec's, plus two of ours in its server-error range).
_PARSE_ERROR = -32700
_INVALID_REQUEST = -32600
_METHOD_NOT_FOUND = -32601
_INVALID_PARAMS = -32602
_LOGIN_REFUSED = -32001
_NOT_LOGGED_IN = -32002

# SafetyModeType numbering of the ARCS SDK.
_SAFETY_CODES: dict[SafetyMode, int] = {
    SafetyMode.NORMAL: 1,
    SafetyMode.REDUCED: 2,
    SafetyMode.RECOVERY: 3,
    SafetyMode.VIOLATION: 4,
    SafetyMode.PROTECTIVE_STOP: 5,
    SafetyMode.SAFEGUARD_STOP: 6,
    SafetyMode.SYSTEM_EMERGENCY_STOP: 7,
    SafetyMode.ROBOT_EMERGENCY_STOP: 8,
    SafetyMode.FAULT: 9,
}

_ACCEPT_POLL_S = 0.05  # how often the accept loop looks at the stop flag


@dataclass(frozen=True)
class ServoPoint:
    """One servoJoint call as the controller received it."""

    q_rad: np.ndarray  # (6,)
    a: float
    v: float
    t_s: float
    lookahead_s: float
    gain: float


@dataclass
class _Motion:
    q_from: np.ndarray  # (6,)
    q_to: np.ndarray  # (6,)
    t0_s: float
    duration_s: float
    exec_id: int

    def at(self, now_s: float) -> np.ndarray:
        if self.duration_s <= 0.0:
            return self.q_to.copy()
        s = min(max((now_s - self.t0_s) / self.duration_s, 0.0), 1.0)
        return self.q_from + s * (self.q_to - self.q_from)

    def done(self, now_s: float) -> bool:
        return now_s >= self.t0_s + self.duration_s


class _RpcError(Exception):
    def __init__(self, code: int, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.message = message


class FakeAuboController:
    """A threaded JSON-RPC server acting as an ARCS controller on 127.0.0.1.

    Use as a context manager (`with FakeAuboController(password=...) as ctl: ctl.port`). `delay_s`
    delays every reply (for timeouts); the `trigger_*`, `exit_servo_mode` and `drop_connection`
    methods inject faults.
    """

    def __init__(
        self,
        *,
        password: str,
        user: str = "aubo",
        robot_name: str = "rob1",
        port: int = 0,
        q0_rad: np.ndarray | None = None,
    ) -> None:
        self._user = user
        self._password = password
        self._robot = robot_name
        self._requested_port = port
        self._port: int | None = None
        self.delay_s = 0.0
        self._lock = threading.Lock()
        self._stopping = threading.Event()
        self._listener: socket.socket | None = None
        self._threads: list[threading.Thread] = []
        self._clients: set[socket.socket] = set()
        self._q = np.zeros(DOF) if q0_rad is None else np.asarray(q0_rad, dtype=float).reshape(DOF).copy()
        self._motion: _Motion | None = None
        self._exec_ids = 0
        self._servo_mode = False
        self._safety = SafetyMode.NORMAL
        self._pstop_after: int | None = None
        self._servo_exit_after: int | None = None
        self._servo_points: list[ServoPoint] = []
        self._method_log: list[str] = []
        self._logins = 0
        self._connections = 0
        self._methods = {
            f"{robot_name}.RobotState.getJointPositions": self._get_joint_positions,
            f"{robot_name}.RobotState.getSafetyModeType": self._get_safety_mode_type,
            f"{robot_name}.RobotState.isSteady": self._is_steady,
            f"{robot_name}.MotionControl.moveJoint": self._move_joint,
            f"{robot_name}.MotionControl.getExecId": self._get_exec_id,
            f"{robot_name}.MotionControl.setServoMode": self._set_servo_mode,
            f"{robot_name}.MotionControl.servoJoint": self._servo_joint,
            f"{robot_name}.MotionControl.stopJoint": self._stop_joint,
            f"{robot_name}.RobotManage.setUnlockProtectiveStop": self._unlock_protective_stop,
        }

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
        delimiter = _JsonRpcTransport.DELIMITER
        buffer = bytearray()
        session = {"logged_in": False}
        try:
            while not self._stopping.is_set():
                try:
                    chunk = conn.recv(65536)
                except OSError:
                    return
                if not chunk:
                    return
                buffer += chunk
                while (end := buffer.find(delimiter)) >= 0:
                    line = bytes(buffer[:end])
                    del buffer[: end + len(delimiter)]
                    if not line.strip():
                        continue
                    if self.delay_s > 0 and self._stopping.wait(self.delay_s):
                        return
                    reply = self._handle(line, session)
                    if reply is None:
                        continue
                    try:
                        conn.sendall(json.dumps(reply, separators=(",", ":")).encode() + delimiter)
                    except OSError:
                        return
        finally:
            with self._lock:
                self._clients.discard(conn)
            conn.close()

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
                self._enter_safety_mode(SafetyMode.PROTECTIVE_STOP)
            else:
                self._pstop_after = after_servo_points

    def exit_servo_mode(self, after_servo_points: int = 0) -> None:
        """Leave servo mode (safety stays Normal) now or after `after_servo_points` more points."""
        with self._lock:
            if after_servo_points <= 0:
                self._servo_mode = False
            else:
                self._servo_exit_after = after_servo_points

    def set_safety_mode(self, mode: SafetyMode) -> None:
        """Force a safety mode; a mode that cannot move also stops motion and leaves servo mode."""
        with self._lock:
            self._enter_safety_mode(SafetyMode(mode))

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
    def method_log(self) -> list[str]:
        """Names of every method called after login, in order (the password is never recorded)."""
        with self._lock:
            return list(self._method_log)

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
        with self._lock:
            return self._servo_mode

    @property
    def safety_mode(self) -> SafetyMode:
        with self._lock:
            return self._safety

    # -------------------------------------------------------------------------------------- protocol

    def _handle(self, line: bytes, session: dict[str, bool]) -> dict | None:
        try:
            request = json.loads(line)
        except ValueError:
            return _error(None, _PARSE_ERROR, "Parse error")
        if not isinstance(request, dict) or request.get("jsonrpc") != "2.0" or "method" not in request:
            return _error(
                request.get("id") if isinstance(request, dict) else None, _INVALID_REQUEST, "Invalid Request"
            )
        request_id = request.get("id")
        method = request["method"]
        params = request.get("params", [])
        try:
            if not isinstance(params, list):
                raise _RpcError(_INVALID_PARAMS, f"Invalid params: {method} takes a list")
            if method == _JsonRpcTransport.LOGIN_METHOD:
                result = self._login(params, session)
            elif not session["logged_in"]:
                raise _RpcError(_NOT_LOGGED_IN, "not logged in: call login first")
            else:
                handler = self._methods.get(method)
                if handler is None:
                    raise _RpcError(_METHOD_NOT_FOUND, f"Method not found: {method}")
                with self._lock:
                    self._method_log.append(method)
                    result = handler(params, time.monotonic())
        except _RpcError as exc:
            return None if request_id is None else _error(request_id, exc.code, exc.message)
        if request_id is None:
            return None  # a notification gets no reply
        return {"jsonrpc": "2.0", "id": request_id, "result": result}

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
        if self._motion is not None:
            self._q = self._motion.at(now_s)
            if self._motion.done(now_s):
                self._motion = None
        return self._q.copy()

    def _enter_safety_mode(self, mode: SafetyMode) -> None:
        self._safety = mode
        if not mode.can_move:
            self._current_q(time.monotonic())
            self._motion = None  # the fake stops instantly; a real arm brakes along its path
            self._servo_mode = False
            self._pstop_after = None
        log.debug("fake AUBO controller safety mode -> %s", mode.value)

    def _get_joint_positions(self, params: list, now_s: float) -> list[float]:
        _arity(params, 0, "getJointPositions")
        return self._current_q(now_s).tolist()

    def _get_safety_mode_type(self, params: list, now_s: float) -> int:
        _arity(params, 0, "getSafetyModeType")
        return _SAFETY_CODES[self._safety]

    def _is_steady(self, params: list, now_s: float) -> bool:
        _arity(params, 0, "isSteady")
        self._current_q(now_s)
        return self._motion is None

    def _move_joint(self, params: list, now_s: float) -> int:
        _arity(params, 5, "moveJoint [q, a, v, blend_radius, duration]")
        q_to = _joints(params[0], "moveJoint q")
        a, v, _blend, duration = (_number(x, "moveJoint a, v, blend, duration") for x in params[1:])
        if a <= 0 or v <= 0 or duration < 0:
            raise _RpcError(_INVALID_PARAMS, "Invalid params: moveJoint needs a > 0, v > 0, duration >= 0")
        if not self._safety.can_move or self._servo_mode:
            return _BAD_STATE
        q_from = self._current_q(now_s)
        if duration <= 0:
            duration = float(np.abs(q_to - q_from).max()) / v
        self._exec_ids += 1
        self._motion = _Motion(q_from, q_to, now_s, duration, self._exec_ids)
        return _OK

    def _get_exec_id(self, params: list, now_s: float) -> int:
        _arity(params, 0, "getExecId")
        self._current_q(now_s)
        return self._motion.exec_id if self._motion is not None else _NO_MOTION

    def _set_servo_mode(self, params: list, now_s: float) -> int:
        _arity(params, 1, "setServoMode [enable]")
        if not isinstance(params[0], bool):
            raise _RpcError(_INVALID_PARAMS, "Invalid params: setServoMode takes a bool")
        if params[0]:
            self._current_q(now_s)
            if not self._safety.can_move or self._motion is not None:
                return _BAD_STATE
        self._servo_mode = params[0]
        return _OK

    def _servo_joint(self, params: list, now_s: float) -> int:
        _arity(params, 6, "servoJoint [q, a, v, t, lookahead_time, gain]")
        q = _joints(params[0], "servoJoint q")
        a, v, t, lookahead, gain = (
            _number(x, "servoJoint a, v, t, lookahead_time, gain") for x in params[1:]
        )
        if t <= 0:
            raise _RpcError(_INVALID_PARAMS, "Invalid params: servoJoint needs t > 0")
        if not self._servo_mode:
            return _NOT_IN_SERVO_MODE
        self._servo_points.append(ServoPoint(q, a, v, t, lookahead, gain))
        self._q = q.copy()
        if self._pstop_after is not None:
            self._pstop_after -= 1
            if self._pstop_after <= 0:
                self._enter_safety_mode(SafetyMode.PROTECTIVE_STOP)
        if self._servo_exit_after is not None:
            self._servo_exit_after -= 1
            if self._servo_exit_after <= 0:
                self._servo_exit_after = None
                self._servo_mode = False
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
        if self._safety is SafetyMode.PROTECTIVE_STOP:
            self._safety = SafetyMode.NORMAL
        return _OK


def _error(request_id: Any, code: int, message: str) -> dict:
    return {"jsonrpc": "2.0", "id": request_id, "error": {"code": code, "message": message}}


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
