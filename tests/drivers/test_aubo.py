"""The AUBO JSON-RPC driver against the fake ARCS controller on loopback, against raw scripted peers
(framing), and both against request/response pairs recorded in AUBO's documented form (fixtures)."""

from __future__ import annotations

import json
import logging
import re
import socket
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from cell.config import load_config, shipped_config_path
from cell.core.errors import ConfigError, DeviceError, DeviceNotConnectedError, SafetyError
from cell.robot.config import RobotConfig
from cell.robot.trajectory import JointTrajectory
from cell.wiring import build_devices
from drivers import registry
from drivers.aubo import (
    AuboArm,
    AuboConfig,
    JsonRpcError,
    TrajectoryInterruptedError,
    _JsonRpcTransport,
    _parse_safety_mode,
)
from drivers.aubo_fake import FakeAuboController
from drivers.base import SafetyMode

FIXTURES = Path(__file__).parent / "fixtures"
PASSWORD = "Zq7-unlikely-s3cret"
PASSWORD_ENV = "CELL_AUBO_TEST_PASSWORD"
Q0 = np.array([0.1, -0.2, 0.3, -0.4, 0.5, -0.6])
PERIOD_S = 0.001


def _config(port: int, **overrides: object) -> AuboConfig:
    settings: dict[str, object] = {
        "host": "127.0.0.1",
        "port": port,
        "password_env": PASSWORD_ENV,
        "servo_period_s": PERIOD_S,
        "call_timeout_s": 1.0,
        "reconnect_backoff_s": 0.01,
        "poll_period_s": 0.002,
    }
    settings.update(overrides)
    return AuboConfig(**settings)  # type: ignore[arg-type]


def _trajectory(
    q_from: np.ndarray, q_to: np.ndarray, n: int, label: str = "test", period_s: float = PERIOD_S
) -> JointTrajectory:
    """A smooth (cosine) joint path from q_from to q_to in n samples at period_s."""
    t = np.arange(n) * period_s
    s = 0.5 - 0.5 * np.cos(np.pi * np.linspace(0.0, 1.0, n))  # (N,)
    q = q_from + s[:, None] * (q_to - q_from)  # (N, 6)
    qd = np.gradient(q, period_s, axis=0)
    qdd = np.gradient(qd, period_s, axis=0)
    return JointTrajectory(t, q, qd, qdd, period_s, label)


def _fixture(name: str) -> dict:
    return json.loads((FIXTURES / f"aubo_{name}.json").read_text())


def _same_json(a: object, b: object) -> bool:
    """Equal as parsed JSON, types included: true is not 1, 0 is not 0.0."""
    if type(a) is not type(b):
        return False
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same_json(a[k], b[k]) for k in a)  # type: ignore[union-attr]
    if isinstance(a, list):
        return len(a) == len(b) and all(_same_json(x, y) for x, y in zip(a, b, strict=True))  # type: ignore[arg-type]
    return a == b


@pytest.fixture
def password_env(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(PASSWORD_ENV, PASSWORD)


@pytest.fixture
def fake() -> Iterator[FakeAuboController]:
    with FakeAuboController(q0_rad=Q0) as controller:
        yield controller


@pytest.fixture
def arm(fake: FakeAuboController) -> Iterator[AuboArm]:
    driver = AuboArm(_config(fake.port))
    driver.connect()
    yield driver
    driver.disconnect()


def _wait_for(condition, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError("condition not reached in time")
        time.sleep(0.001)


@contextmanager
def scripted_peer(script: Callable[[dict, socket.socket], None]) -> Iterator[int]:
    """A one-connection TCP peer on loopback: reads bare JSON requests and lets `script(request, conn)`
    write whatever bytes it wants back. Yields the port."""
    listener = socket.create_server(("127.0.0.1", 0))
    port = listener.getsockname()[1]
    stop = threading.Event()

    def serve() -> None:
        conn, _ = listener.accept()
        decoder, text = json.JSONDecoder(), ""
        with conn:
            while not stop.is_set():
                chunk = conn.recv(65536)
                if not chunk:
                    return
                text += chunk.decode()
                while text.strip():
                    try:
                        request, end = decoder.raw_decode(text.lstrip())
                    except json.JSONDecodeError:
                        break
                    text = text.lstrip()[end:]
                    script(request, conn)

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        yield port
    finally:
        stop.set()
        listener.close()
        thread.join(timeout=2.0)


def _answers(fake: FakeAuboController, method: str) -> list[object]:
    """The results the fake gave to `rob1.<method>`, in order (errors left out)."""
    return [
        ex.reply["result"]
        for ex in fake.exchanges
        if ex.request["method"] == f"rob1.{method}" and ex.reply is not None and "result" in ex.reply
    ]


def _servo_mode_answers(fake: FakeAuboController) -> list[object]:
    return _answers(fake, "MotionControl.getServoModeSelect")


def _methods_after(fake: FakeAuboController, method: str, params: list | None = None) -> list[tuple[str, object]]:
    """(method, result) of every exchange after the last call of `method` (with `params`, if given)."""
    exchanges = fake.exchanges
    at = max(
        i for i, ex in enumerate(exchanges)
        if ex.request["method"] == method and (params is None or ex.request["params"] == params)
    )
    return [(ex.request["method"], (ex.reply or {}).get("result")) for ex in exchanges[at + 1 :]]


def _reply(request_id: int, result: object) -> bytes:
    return json.dumps({"id": request_id, "jsonrpc": "2.0", "result": result}).encode()


# ------------------------------------------------------------------------------ documented wire form


def test_driver_requests_match_the_documented_form(fake: FakeAuboController) -> None:
    """Every request the driver sends equals the recorded documented one (types included, any id) and
    goes out as bare JSON: no newline, no length prefix, nothing around the object."""
    servo_fx = _fixture("servo_joint")
    move_fx = _fixture("move_joint")
    with AuboArm(_config(fake.port)) as arm:
        arm.joint_positions()
        arm.safety_mode()
        arm.execute(_trajectory(Q0, Q0 + 0.01, 10, period_s=servo_fx["request"]["params"][3]))
        q_goal, acc, vel = move_fx["request"]["params"][:3]
        arm.move_joint(np.array(q_goal), acc_rad_s2=acc, vel_rad_s=vel)
    exchanges = fake.exchanges
    for ex in exchanges:
        assert ex.raw == ex.raw.strip() and not ex.raw.endswith(b"\n")
        assert json.loads(ex.raw) == ex.request
        assert isinstance(ex.request["id"], int) and not isinstance(ex.request["id"], bool)
    first = {}
    for ex in exchanges:
        first.setdefault(ex.request["method"], ex.request)
    for name in (
        "get_robot_names",
        "get_joint_positions",
        "get_safety_mode_type",
        "set_servo_mode_select",
        "get_servo_mode_select",
        "servo_joint",
        "move_joint",
        "get_exec_id_idle",
    ):
        documented = _fixture(name)["request"]
        sent = first[documented["method"]]
        assert _same_json({**sent, "id": documented["id"]}, documented), name
    assert exchanges[0].request["method"] == "getRobotNames"
    leave = [ex.request for ex in exchanges if ex.request["method"].endswith("setServoModeSelect")][-1]
    assert _same_json(leave["params"], [0])


def _fixture_setup(fake: FakeAuboController, name: str, send: Callable[[dict], dict]) -> None:
    """Put the fake in the state the recorded answer was given in."""
    if name in ("servo_joint", "servo_joint_queue_full", "is_servo_mode_enabled"):
        send(_fixture("set_servo_mode_select")["request"])
        time.sleep(0.05)  # isServoModeEnabled turns true a moment after the request
    if name == "servo_joint_queue_full":
        fake.inject_queue_full(1)


@pytest.mark.parametrize(
    "name",
    [
        "get_robot_names",
        "get_joint_positions",
        "get_safety_mode_type",
        "move_joint",
        "get_exec_id_idle",
        "set_servo_mode_select",
        "get_servo_mode_select",
        "is_servo_mode_enabled",
        "servo_joint",
        "servo_joint_queue_full",
        "login_method_not_found",
    ],
)
def test_fake_answers_match_the_documented_form(fake: FakeAuboController, name: str) -> None:
    """The fake answers each recorded request with exactly the recorded response (types and id included)."""
    fx = _fixture(name)
    with socket.create_connection((fake.host, fake.port), timeout=2.0) as sock:
        decoder, text = json.JSONDecoder(), ""

        def send(request: dict) -> dict:
            nonlocal text
            sock.sendall(json.dumps(request).encode())
            while True:
                try:
                    reply, end = decoder.raw_decode(text)
                    text = text[end:].lstrip()
                    return reply
                except json.JSONDecodeError:
                    text += sock.recv(65536).decode()

        _fixture_setup(fake, name, send)
        assert _same_json(send(fx["request"]), fx["response"])


# ------------------------------------------------------------------------------------------ framing


@pytest.mark.parametrize(
    ("newline", "chunk_bytes"),
    [(False, 0), (True, 0), (False, 3), (True, 1)],
    ids=["bare", "newline", "split", "split-newline"],
)
def test_driver_reads_bare_newline_and_split_replies(newline: bool, chunk_bytes: int) -> None:
    """Replies with or without a trailing newline, whole or split over many recvs, all work end to end."""
    fake = FakeAuboController(q0_rad=Q0, reply_newline=newline, reply_chunk_bytes=chunk_bytes)
    with fake, AuboArm(_config(fake.port)) as arm:
        np.testing.assert_array_equal(arm.joint_positions(), Q0)
        assert arm.safety_mode() is SafetyMode.NORMAL
        result = arm.execute(_trajectory(Q0, Q0 + 0.01, 5, period_s=0.005))
        assert result.completed and result.samples_sent == 5


def test_several_objects_in_one_recv_are_matched_by_id() -> None:
    """A notification, a stale reply and two answers arriving in one recv: each call gets its own answer."""

    def script(request: dict, conn: socket.socket) -> None:
        if request["id"] == 1:  # answer this call and the next one (ids are sequential) in one write
            conn.sendall(
                b'{"jsonrpc":"2.0","method":"rob1.event","params":[]}\n'
                b'{"id":999,"jsonrpc":"2.0","result":"late"} '
                + _reply(1, ["rob1"])
                + b"\r\n"
                + _reply(2, [0.0] * 6)
            )

    with scripted_peer(script) as port:
        transport = _JsonRpcTransport("127.0.0.1", port, 1.0)
        transport.open()
        try:
            assert transport.call("getRobotNames", []) == ["rob1"]
            assert transport.call("rob1.RobotState.getJointPositions", []) == [0.0] * 6
        finally:
            transport.close()


def test_one_object_split_inside_a_multibyte_character() -> None:
    """A reply arriving one byte at a time, split inside a UTF-8 character, decodes whole."""

    def script(request: dict, conn: socket.socket) -> None:
        payload = json.dumps({"id": request["id"], "jsonrpc": "2.0", "result": "Grüße"}, ensure_ascii=False).encode()
        for i in range(len(payload)):
            conn.sendall(payload[i : i + 1])
            time.sleep(0.001)

    with scripted_peer(script) as port:
        transport = _JsonRpcTransport("127.0.0.1", port, 2.0)
        transport.open()
        try:
            assert transport.call("anything", []) == "Grüße"
        finally:
            transport.close()


@pytest.mark.parametrize(
    ("answer", "pattern"),
    [
        (b"HTTP/1.1 400 Bad Request\r\n\r\n", r"not a JSON-RPC object.*devices\.arm\.port"),
        (b'{"id":1,"jsonrpc":"2.0","result":]}', "malformed JSON"),
        (b'{"id":null,"jsonrpc":"2.0","error":{"code":-32700,"message":"Parse error"}}', r"Parse error.*-32700"),
    ],
    ids=["not-json", "malformed", "parse-error-id-null"],
)
def test_bad_answers_fail_at_once_naming_the_problem(answer: bytes, pattern: str) -> None:
    """Non-JSON, malformed JSON and an id-less error fail the call right away (no wait for the timeout)."""
    with scripted_peer(lambda request, conn: conn.sendall(answer)) as port:
        transport = _JsonRpcTransport("127.0.0.1", port, 5.0)
        transport.open()
        t0 = time.monotonic()
        try:
            with pytest.raises(DeviceError, match=pattern):
                transport.call("getRobotNames", [])
        finally:
            transport.close()
        assert time.monotonic() - t0 < 2.0


# ------------------------------------------------------------------------------------ session, login


def test_session_is_set_up_with_get_robot_names_and_no_login(
    fake: FakeAuboController, monkeypatch: pytest.MonkeyPatch
) -> None:
    """By default connect() sends getRobotNames only, needs no password variable, and disconnects cleanly."""
    monkeypatch.delenv(PASSWORD_ENV, raising=False)
    arm = AuboArm(_config(fake.port))
    assert not arm.is_connected
    with arm:
        assert arm.is_connected
        arm.connect()  # idempotent
    assert not arm.is_connected
    arm.disconnect()  # idempotent
    assert [ex.request["method"] for ex in fake.exchanges] == ["getRobotNames"]
    assert fake.login_count == 0


def test_unknown_robot_name_is_refused_naming_the_key(fake: FakeAuboController) -> None:
    """A robot_name the controller does not list fails connect() naming the key and the names it has."""
    arm = AuboArm(_config(fake.port, robot_name="rob2"))
    with pytest.raises(DeviceError, match=r"no robot 'rob2'.*\['rob1'\].*devices\.arm\.robot_name"):
        arm.connect()
    assert not arm.is_connected


def test_configured_login_answered_method_not_found_is_not_a_refusal(
    fake: FakeAuboController, password_env: None
) -> None:
    """With login: true, a controller without a login method (-32601) still connects."""
    with AuboArm(_config(fake.port, login=True)) as arm:
        np.testing.assert_array_equal(arm.joint_positions(), Q0)
    login = fake.exchanges[0]
    assert login.request["method"] == "login"
    assert login.reply is not None and login.reply["error"]["code"] == -32601
    assert fake.exchanges[1].request["method"] == "getRobotNames"


def test_configured_login_with_the_right_password(password_env: None) -> None:
    """A controller that requires a login accepts the configured user and the password from the env."""
    with FakeAuboController(password=PASSWORD, require_login=True, q0_rad=Q0) as fake:
        with AuboArm(_config(fake.port, login=True)) as arm:
            np.testing.assert_array_equal(arm.joint_positions(), Q0)
        assert fake.login_count == 1


def test_wrong_password_refused_without_echoing_it(monkeypatch: pytest.MonkeyPatch) -> None:
    """A wrong password is refused with a DeviceError naming the keys, not the password."""
    monkeypatch.setenv(PASSWORD_ENV, "not-the-password")
    with FakeAuboController(password=PASSWORD, require_login=True) as fake:
        arm = AuboArm(_config(fake.port, login=True))
        with pytest.raises(DeviceError, match=r"refused.*devices\.arm\.password_env") as info:
            arm.connect()
        assert "not-the-password" not in str(info.value)
        assert not arm.is_connected
        assert fake.login_count == 0


def test_missing_host_and_password_name_the_fix(monkeypatch: pytest.MonkeyPatch) -> None:
    """An empty host, or an unset password variable when login is on, fails at connect() naming the setting."""
    with pytest.raises(DeviceError, match=r"arm\.host"):
        AuboArm(AuboConfig()).connect()
    monkeypatch.delenv("CELL_AUBO_EMPTY_TEST", raising=False)
    with pytest.raises(DeviceError, match="CELL_AUBO_EMPTY_TEST"):
        AuboArm(AuboConfig(host="127.0.0.1", login=True, password_env="CELL_AUBO_EMPTY_TEST")).connect()


def test_password_never_logged(monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture) -> None:
    """Neither a good nor a wrong password appears in any log record, through reconnects and failures."""
    caplog.set_level(logging.DEBUG)
    with FakeAuboController(password=PASSWORD, require_login=True, q0_rad=Q0) as fake:
        monkeypatch.setenv(PASSWORD_ENV, "wrong-" + PASSWORD)
        with pytest.raises(DeviceError):
            AuboArm(_config(fake.port, login=True)).connect()
        monkeypatch.setenv(PASSWORD_ENV, PASSWORD)
        with AuboArm(_config(fake.port, login=True)) as arm:
            arm.joint_positions()
            fake.drop_connection()
            arm.joint_positions()
            fake.trigger_protective_stop(after_servo_points=3)
            with pytest.raises(TrajectoryInterruptedError, match="ProtectiveStop"):
                arm.execute(_trajectory(Q0, Q0 + 0.05, 300))
        assert fake.login_count == 2
    assert caplog.records, "expected the driver to log something"
    for record in caplog.records:
        assert PASSWORD not in record.getMessage()
        assert PASSWORD not in repr(record.args)
    assert PASSWORD not in caplog.text


# ------------------------------------------------------------------------------------- config, limits


def test_config_messages_name_key_range_and_value() -> None:
    """Out-of-range settings raise ConfigError naming devices.arm.<key>, the range and the value found."""
    with pytest.raises(ConfigError, match=r"^devices\.arm\.port: expected a value >= 1 and <= 65535, found 0$"):
        AuboConfig(host="127.0.0.1", port=0)
    with pytest.raises(ConfigError, match=r"devices\.arm\.call_timeout_s: expected a value > 0\.0 .*found 0\.0"):
        AuboConfig(host="127.0.0.1", call_timeout_s=0.0)
    with pytest.raises(ConfigError, match=r"devices\.arm\.password_env.*devices\.arm\.login"):
        AuboConfig(login=True, password_env="")
    with pytest.raises(ConfigError, match=r"devices\.arm\.move_start_timeout_s.*move_timeout_s"):
        AuboConfig(move_start_timeout_s=5.0, move_timeout_s=1.0)
    spec = registry.get("arm", "aubo")
    assert spec.config_cls is AuboConfig
    assert isinstance(registry.build("arm", "aubo", AuboConfig(host="127.0.0.1")), AuboArm)


def test_servo_settings_follow_the_sdk_ranges(fake: FakeAuboController) -> None:
    """servo_mode takes setServoModeSelect's 0..7 but not 0 (it leaves servo mode); lookahead and gain take
    servoJoint's documented [0.03, 0.2] s and [100, 200]; defaults stay 1, 0.1 s and 200."""
    defaults = AuboConfig()
    assert (defaults.servo_mode, defaults.servo_lookahead_s, defaults.servo_gain) == (1, 0.1, 200.0)
    edges = AuboConfig(servo_mode=7, servo_lookahead_s=0.03, servo_gain=100.0)
    assert (edges.servo_mode, edges.servo_lookahead_s, edges.servo_gain) == (7, 0.03, 100.0)
    assert AuboConfig(servo_lookahead_s=0.2, servo_gain=200.0).servo_lookahead_s == 0.2
    for overrides, message in (
        ({"servo_mode": 8}, r"^devices\.arm\.servo_mode: expected a value >= 0 and <= 7, found 8$"),
        ({"servo_mode": 0}, r"^devices\.arm\.servo_mode: expected a streaming mode 1\.\.7, found 0, .*leave servo"),
        (
            {"servo_lookahead_s": 0.02},
            r"^devices\.arm\.servo_lookahead_s: expected a value >= 0\.03 and <= 0\.2, found 0\.02$",
        ),
        ({"servo_lookahead_s": 0.25}, r"^devices\.arm\.servo_lookahead_s: .*found 0\.25$"),
        ({"servo_gain": 99.0}, r"^devices\.arm\.servo_gain: expected a value >= 100\.0 and <= 200\.0, found 99\.0$"),
        ({"servo_gain": 201.0}, r"^devices\.arm\.servo_gain: .*found 201\.0$"),
    ):
        with pytest.raises(ConfigError, match=message):
            AuboConfig(**overrides)  # type: ignore[arg-type]
    with AuboArm(_config(fake.port, servo_mode=7, servo_lookahead_s=0.03, servo_gain=100.0)) as arm:
        assert arm.execute(_trajectory(Q0, Q0 + 0.01, 10)).completed
    select = [ex.request["params"] for ex in fake.exchanges if ex.request["method"].endswith("setServoModeSelect")]
    assert select == [[7], [0]]
    assert {(p.lookahead_s, p.gain) for p in fake.received_servo_points} == {(0.03, 100.0)}


def test_speed_limits_come_from_the_robot_config(fake: FakeAuboController) -> None:
    """The per-joint velocity limit is the robot config's: a wrist at 2.9 rad/s passes the default
    (3.1 rad/s), and a tighter robot config refuses the same trajectory naming its key."""
    dq = np.zeros(6)
    dq[4] = 0.3692  # the cosine profile's largest step over 20 samples of 10 ms is then 2.9 rad/s
    fast_wrist = _trajectory(Q0, Q0 + dq, 21, period_s=0.01)
    assert np.abs(np.diff(fast_wrist.q_rad, axis=0)).max() / 0.01 > 2.6
    with AuboArm(_config(fake.port)) as arm:
        assert arm.execute(fast_wrist).completed
    slow = RobotConfig(max_velocity_rad_s=(2.6, 2.6, 2.6, 2.6, 2.0, 2.6))
    with fake_at(Q0) as other, AuboArm(_config(other.port), slow) as arm:
        with pytest.raises(SafetyError, match=r"joint 5 .*robot\.max_velocity_rad_s\[4\] = 2\.0"):
            arm.execute(fast_wrist)
        with pytest.raises(SafetyError, match=r"vel_rad_s = 2\.5 .*\(0, 2\.0\].*robot\.max_velocity_rad_s"):
            arm.move_joint(Q0, acc_rad_s2=1.0, vel_rad_s=2.5)
        assert other.received_servo_points == []


@contextmanager
def fake_at(q0: np.ndarray) -> Iterator[FakeAuboController]:
    with FakeAuboController(q0_rad=q0) as controller:
        yield controller


def test_wiring_hands_the_driver_the_cell_robot_limits() -> None:
    """An AUBO arm built from a cell config checks against that config's robot limits, not a copy."""
    cfg = load_config(
        shipped_config_path("aubo-real.yaml"),
        ["devices.arm.host=127.0.0.1", "robot.max_velocity_rad_s=[1.0, 1.1, 1.2, 1.3, 1.4, 1.5]"],
    )
    devices = build_devices(cfg)
    inner = devices.arm.inner
    assert isinstance(inner, AuboArm)
    np.testing.assert_array_equal(inner._limits.velocity_rad_s, [1.0, 1.1, 1.2, 1.3, 1.4, 1.5])
    np.testing.assert_allclose(inner._limits.upper_rad, cfg.robot.upper_rad)


# --------------------------------------------------------------------------------------- reads, moves


def test_joint_positions_and_safety_mode_round_trip(arm: AuboArm, fake: FakeAuboController) -> None:
    """joint_positions() returns the controller's joint state exactly; safety modes parse from their names."""
    q = arm.joint_positions()
    assert q.shape == (6,)
    np.testing.assert_array_equal(q, Q0)
    assert arm.safety_mode() is SafetyMode.NORMAL
    fake.set_safety_mode("ReducedMode")
    assert arm.safety_mode() is SafetyMode.REDUCED
    fake.set_safety_mode("SafeguardStop")
    assert arm.safety_mode() is SafetyMode.SAFEGUARD_STOP


def test_undefined_safety_mode_is_a_mode_that_cannot_move(arm: AuboArm, fake: FakeAuboController) -> None:
    """SafetyModeType 0, "Undefined", parses as a mode (not an unknown answer) in which nothing moves:
    move_joint and execute refuse it with a message that says to wait, and send no motion."""
    assert _parse_safety_mode("Undefined") is SafetyMode.UNDEFINED
    assert not SafetyMode.UNDEFINED.can_move
    fake.set_safety_mode("Undefined")
    assert arm.safety_mode() is SafetyMode.UNDEFINED
    with pytest.raises(DeviceError, match=r"cannot move_joint: .*safety mode Undefined .*not determined yet.*wait"):
        arm.move_joint(Q0 + 0.1, acc_rad_s2=5.0, vel_rad_s=2.0)
    with pytest.raises(DeviceError, match=r"safety mode Undefined"):
        arm.execute(_trajectory(Q0, Q0 + 0.01, 10))
    assert "rob1.MotionControl.moveJoint" not in fake.method_log
    assert "rob1.MotionControl.setServoModeSelect" not in fake.method_log
    assert fake.received_servo_points == []


@pytest.mark.parametrize("raw", ["normal", "SafetyModeType.Normal", 1, None, True])
def test_unknown_safety_mode_answers_are_clear_errors(raw: object) -> None:
    """Anything but a documented SafetyModeType name is refused with the list of known names."""
    assert _parse_safety_mode("ProtectiveStop") is SafetyMode.PROTECTIVE_STOP
    with pytest.raises(DeviceError, match=r"getSafetyModeType returned .*expected one of .*Normal, ReducedMode"):
        _parse_safety_mode(raw)


def test_move_joint_waits_for_exec_id_to_start_and_to_end(password_env: None) -> None:
    """moveJoint completion waits while getExecId is still -1 after the command, then until -1 again."""
    goal = np.array(_fixture("move_joint")["request"]["params"][0])
    with FakeAuboController(q0_rad=Q0, exec_start_delay_s=0.15) as fake, AuboArm(_config(fake.port)) as arm:
        t0 = time.monotonic()
        result = arm.move_joint(goal, acc_rad_s2=5.0, vel_rad_s=2.0)
        assert time.monotonic() - t0 >= 0.15
        assert result.completed and result.samples_sent == 1
        np.testing.assert_allclose(result.final_q_rad, goal, atol=1e-12)
        exec_ids = [ex.reply["result"] for ex in fake.exchanges if ex.request["method"].endswith("getExecId")]
        first_busy = next(i for i, e in enumerate(exec_ids) if e != -1)
        assert first_busy >= 1 and exec_ids[-1] == -1
        assert all(e != -1 for e in exec_ids[first_busy:-1])
        assert fake.method_log[-2:] == ["rob1.RobotState.isSteady", "rob1.RobotState.getJointPositions"]


def test_move_joint_waits_for_is_steady_after_exec_id(password_env: None) -> None:
    """After getExecId is -1 again, move_joint polls isSteady until the arm has settled."""
    # 1.5 s: the first isSteady poll must fall inside the settling time even on a loaded machine.
    with FakeAuboController(q0_rad=Q0, settle_s=1.5) as fake, AuboArm(_config(fake.port)) as arm:
        result = arm.move_joint(Q0 + 0.01, acc_rad_s2=5.0, vel_rad_s=2.0)
        assert result.completed
        steady = [ex.reply["result"] for ex in fake.exchanges if ex.request["method"].endswith("isSteady")]
        assert steady[0] is False and steady[-1] is True


def test_short_move_missed_between_polls_still_waits_for_is_steady(password_env: None) -> None:
    """A move that starts and ends between two getExecId polls, the arm still settling at the goal after the
    start timeout, is a completed move once isSteady says so, not one that never started."""
    # The move runs from 0.05 s for about 0.09 s; the polls come at 0 and 0.3 s, after the 0.2 s start timeout.
    with FakeAuboController(q0_rad=Q0, settle_s=1.0, exec_start_delay_s=0.05) as fake, \
            AuboArm(_config(fake.port, poll_period_s=0.3, move_start_timeout_s=0.2)) as arm:
        result = arm.move_joint(Q0 + 0.01, acc_rad_s2=5.0, vel_rad_s=2.0)
        assert result.completed and np.abs(result.final_q_rad - (Q0 + 0.01)).max() < 1e-6
        exec_ids = [ex.reply["result"] for ex in fake.exchanges if ex.request["method"].endswith("getExecId")]
        assert set(exec_ids) == {-1}  # the move was never seen running
        steady = [ex.reply["result"] for ex in fake.exchanges if ex.request["method"].endswith("isSteady")]
        assert steady[0] is False and steady[-1] is True


def test_move_joint_that_never_starts_times_out(password_env: None) -> None:
    """A moveJoint accepted but never executing (getExecId stays -1) raises naming the timeout key."""
    fake = FakeAuboController(q0_rad=Q0, exec_start_delay_s=30.0)
    pattern = r"getExecId stayed -1.*devices\.arm\.move_start_timeout_s"
    with fake, AuboArm(_config(fake.port, move_start_timeout_s=0.1)) as arm, pytest.raises(DeviceError, match=pattern):
        arm.move_joint(Q0 + 0.1, acc_rad_s2=5.0, vel_rad_s=2.0)


def test_move_joint_ignored_at_the_goal_is_already_there(arm: AuboArm, fake: FakeAuboController) -> None:
    """moveJoint's 13 (AUBO_REQUEST_IGNORE, "too short to need") to where the arm stands is success with
    nothing executed: completed, samples_sent 0, the measured position, no wait for getExecId."""
    result = arm.move_joint(Q0, acc_rad_s2=5.0, vel_rad_s=2.0)
    assert _answers(fake, "MotionControl.moveJoint") == [13]
    assert result.completed and result.samples_sent == 0 and result.reason == ""
    np.testing.assert_array_equal(result.final_q_rad, Q0)
    assert "rob1.MotionControl.getExecId" not in fake.method_log


def test_move_joint_ignored_away_from_the_goal_fails_naming_the_code(arm: AuboArm, fake: FakeAuboController) -> None:
    """A 13 while the arm is beyond goal_tolerance_rad from the goal is a failure naming the code, the
    distance, the joint and the key."""
    fake.inject_move_code(13)
    pattern = (
        r"moveJoint answered 13 \(AUBO_REQUEST_IGNORE: .*\), but the arm is 0\.1000 rad from the goal at "
        r"joint 1 \(devices\.arm\.goal_tolerance_rad = 0\.01\)"
    )
    with pytest.raises(DeviceError, match=pattern):
        arm.move_joint(Q0 + np.array([0.1, 0, 0, 0, 0, 0]), acc_rad_s2=5.0, vel_rad_s=2.0)
    np.testing.assert_array_equal(fake.q_rad, Q0)


def test_move_joint_warning_code_is_logged_and_the_move_awaited(
    arm: AuboArm, fake: FakeAuboController, caplog: pytest.LogCaptureFixture
) -> None:
    """A positive code other than 1, 2, 3 and 13 is a warning (motion_control.h): logged with its SDK
    name, and the move is awaited to the goal like an OK."""
    caplog.set_level(logging.WARNING, logger="drivers.aubo")
    fake.inject_move_code(11, moves=True)
    goal = Q0 + 0.02
    result = arm.move_joint(goal, acc_rad_s2=5.0, vel_rad_s=2.0)
    assert _answers(fake, "MotionControl.moveJoint") == [11]
    assert result.completed and result.samples_sent == 1
    np.testing.assert_allclose(result.final_q_rad, goal, atol=1e-9)
    assert any("11 (AUBO_EIO)" in r.getMessage() for r in caplog.records)


def test_move_joint_warning_code_that_never_moves_is_named_when_the_wait_gives_up(fake: FakeAuboController) -> None:
    """A warning code after which nothing starts (14, a planning failure) is named in the one-line failure of
    the start wait, so the cause is not lost behind "the move never started"."""
    fake.inject_move_code(14, moves=False)
    pattern = r"accepted with warning code 14 \(AUBO_ALGORITHM_PLAN_FAILED\) but getExecId stayed -1"
    with AuboArm(_config(fake.port, move_start_timeout_s=0.1)) as arm, pytest.raises(DeviceError, match=pattern):
        arm.move_joint(Q0 + 0.2, acc_rad_s2=5.0, vel_rad_s=2.0)


@pytest.mark.parametrize(
    ("code", "pattern"),
    [
        (1, r"refused with code 1 \(AUBO_BAD_STATE: safety mode not Normal"),
        (2, r"refused with code 2 \(AUBO_QUEUE_FULL: planning queue full\)"),
        (3, r"refused with code 3 \(AUBO_BUSY: the previous command is still executing\)"),
        (-1, r"failed with error code -1 \(-AUBO_BAD_STATE: robot mode not Running"),
        (-4, r"failed with error code -4 \(-AUBO_TIMEOUT: the call timed out inside the controller\)"),
        (-5, r"failed with error code -5 \(-AUBO_INVL_ARGUMENT: invalid argument"),
        (-13, r"failed with error code -13 \(-AUBO_REQUEST_IGNORE"),
    ],
)
def test_move_joint_refusals_and_errors_fail_at_once_naming_the_code(
    arm: AuboArm, fake: FakeAuboController, code: int, pattern: str
) -> None:
    """Negative codes are errors, and 1, 2, 3 mean the move was not taken: each fails at once with the
    SDK's name for it and the safety mode, without waiting for a move that will not come."""
    fake.inject_move_code(code)
    with pytest.raises(DeviceError, match=rf"moveJoint {pattern}.*safety mode Normal"):
        arm.move_joint(Q0 + 0.1, acc_rad_s2=5.0, vel_rad_s=2.0)
    assert "rob1.MotionControl.getExecId" not in fake.method_log


def test_move_joint_stopped_from_another_thread(arm: AuboArm, fake: FakeAuboController) -> None:
    """stop() from another thread ends a move_joint early with reason 'aborted'."""
    goal = Q0 + 1.0
    stopper = threading.Timer(0.05, arm.stop)
    stopper.start()
    result = arm.move_joint(goal, acc_rad_s2=5.0, vel_rad_s=0.5)  # 2 s if left alone
    stopper.join()
    assert not result.completed
    assert result.reason == "aborted"
    assert np.abs(result.final_q_rad - goal).max() > 0.1
    assert "rob1.MotionControl.stopJoint" in fake.method_log


# ------------------------------------------------------------------------------------------- streaming


def test_execute_streams_all_points_in_order(arm: AuboArm, fake: FakeAuboController) -> None:
    """execute selects servo mode, waits until getServoModeSelect reads it, sends every sample in order at
    the period, ends at the goal, leaves servo mode with setServoModeSelect(0) and confirms it reads 0."""
    goal = Q0 + np.array([0.2, 0.1, -0.1, 0.05, -0.05, 0.15])
    trajectory = _trajectory(Q0, goal, 300)
    result = arm.execute(trajectory)
    assert result.completed
    assert result.reason == ""
    assert result.samples_sent == len(trajectory)
    np.testing.assert_array_equal(fake.received_servo_q_rad, trajectory.q_rad)
    assert all(p.t_s == PERIOD_S for p in fake.received_servo_points)
    np.testing.assert_allclose(result.final_q_rad, goal, atol=1e-12)
    assert result.duration_s >= (len(trajectory) - 1) * PERIOD_S
    assert not fake.servo_mode
    log = fake.method_log
    select_at = log.index("rob1.MotionControl.setServoModeSelect")
    assert select_at < log.index("rob1.MotionControl.getServoModeSelect") < log.index("rob1.MotionControl.servoJoint")
    assert "rob1.MotionControl.setServoMode" not in log
    assert "rob1.MotionControl.isServoModeEnabled" not in log
    assert log[-3:] == [
        "rob1.MotionControl.setServoModeSelect",
        "rob1.MotionControl.getServoModeSelect",
        "rob1.RobotState.getJointPositions",
    ]
    modes = _servo_mode_answers(fake)
    assert 1 in modes and modes[-1] == 0  # polled until on, and read 0 after leaving


def test_controller_without_servo_mode_select_falls_back_to_set_servo_mode(password_env: None) -> None:
    """Only a 'method not found' for setServoModeSelect makes the driver use setServoMode(true/false)."""
    with FakeAuboController(q0_rad=Q0, servo_mode_select=False) as fake, AuboArm(_config(fake.port)) as arm:
        for _ in range(2):
            result = arm.execute(_trajectory(arm.joint_positions(), Q0 + 0.05, 50))
            assert result.completed and result.samples_sent == 50
        calls = [ex.request for ex in fake.exchanges if ex.request["method"].endswith("setServoMode")]
        assert [c["params"] for c in calls] == [[True], [False], [True], [False]]
        assert sum(ex.request["method"].endswith("setServoModeSelect") for ex in fake.exchanges) == 1
        assert not fake.servo_mode


def test_servo_mode_is_polled_with_get_servo_mode_select_and_falls_back_only_when_unknown(
    password_env: None,
) -> None:
    """getServoModeSelect is what the driver polls; only a controller answering it "method not found"
    (-32601) gets the deprecated isServoModeEnabled, asked once and remembered, on entering and leaving."""
    with FakeAuboController(q0_rad=Q0, servo_mode_query=False) as fake, AuboArm(_config(fake.port)) as arm:
        for _ in range(2):
            result = arm.execute(_trajectory(arm.joint_positions(), Q0 + 0.05, 50))
            assert result.completed and result.samples_sent == 50
            assert not fake.servo_mode
        log = fake.method_log
        asked = [ex for ex in fake.exchanges if ex.request["method"].endswith("getServoModeSelect")]
        assert len(asked) == 1 and asked[0].reply["error"]["code"] == -32601
        enabled = _answers(fake, "MotionControl.isServoModeEnabled")
        assert True in enabled and enabled[-1] is False  # on before streaming, off after leaving
        assert log.count("rob1.MotionControl.setServoModeSelect") == 4  # the set API is not the fallback's
        documented = _fixture("is_servo_mode_enabled")["request"]
        sent = next(ex.request for ex in fake.exchanges if ex.request["method"] == documented["method"])
        assert _same_json({**sent, "id": documented["id"]}, documented)


def test_leaving_servo_mode_waits_until_it_reads_zero(password_env: None) -> None:
    """After setServoModeSelect(0) the driver polls getServoModeSelect until it reads 0 before returning."""
    # The delay is long against one poll even on a loaded machine, short against servo_enable_timeout_s (1 s).
    with FakeAuboController(q0_rad=Q0, servo_disable_delay_s=0.3) as fake, AuboArm(_config(fake.port)) as arm:
        assert arm.execute(_trajectory(Q0, Q0 + 0.01, 10)).completed
        assert not fake.servo_mode
        after = _methods_after(fake, "rob1.MotionControl.setServoModeSelect", [0])
        modes = [result for method, result in after if method.endswith("getServoModeSelect")]
        assert modes[0] == 1 and modes[-1] == 0 and set(modes) == {0, 1}


@pytest.mark.parametrize("ending", ["completed", "rejected"])
def test_servo_mode_that_is_never_left_fails_naming_it(password_env: None, ending: str) -> None:
    """A mode that still reads non-zero servo_enable_timeout_s after setServoModeSelect(0) is a DeviceError
    naming the request, the reading and the key, whether the stream completed or was cut short."""
    fake = FakeAuboController(q0_rad=Q0, servo_disable_delay_s=30.0)
    pattern = (
        r"setServoModeSelect\(0\) was accepted but getServoModeSelect read 1, not 0, for 0\.1 s "
        r"\(devices\.arm\.servo_enable_timeout_s\); the controller may still be in servo mode"
    )
    with fake, AuboArm(_config(fake.port, servo_enable_timeout_s=0.1)) as arm:
        if ending == "rejected":
            fake.inject_servo_code(3, after_servo_points=4)
        with pytest.raises(DeviceError, match=pattern) as info:
            arm.execute(_trajectory(Q0, Q0 + 0.01, 10))
        if ending == "rejected":
            assert isinstance(info.value, TrajectoryInterruptedError)
            assert re.search(r"code 3 \(AUBO_BUSY.*leaving servo mode failed too", str(info.value))
        else:
            assert re.search(r"ran \(10 of 10 samples\) but leaving servo mode failed", str(info.value))


def test_interrupted_stream_waits_for_steady_before_leaving_servo_mode(password_env: None) -> None:
    """A stream cut short sends stopJoint, polls isSteady until true, and only then setServoModeSelect(0)."""
    # settle_s is long against the few calls between the rejection and the first isSteady, short against
    # settle_timeout_s (2 s).
    with FakeAuboController(q0_rad=Q0, settle_s=0.3) as fake, AuboArm(_config(fake.port)) as arm:
        fake.inject_servo_code(1, after_servo_points=10)
        with pytest.raises(TrajectoryInterruptedError, match=r"code 1 \(AUBO_BAD_STATE"):
            arm.execute(_trajectory(Q0, Q0 + 0.05, 100))
        after_stop = _methods_after(fake, "rob1.MotionControl.stopJoint")
        leave_at = after_stop.index(("rob1.MotionControl.setServoModeSelect", 0))
        steady = [result for method, result in after_stop[:leave_at] if method.endswith("isSteady")]
        assert steady[0] is False and steady[-1] is True
        assert not fake.servo_mode


def test_interrupted_stream_that_never_settles_says_so_and_still_leaves_servo_mode(password_env: None) -> None:
    """If isSteady stays false after stopJoint, the error says so naming the key, and servo mode is left."""
    with FakeAuboController(q0_rad=Q0, settle_s=30.0) as fake, \
            AuboArm(_config(fake.port, settle_timeout_s=0.05)) as arm:
        fake.inject_servo_code(1, after_servo_points=10)
        pattern = r"after stopJoint: the arm was not steady 0\.05 s after stopJoint .*devices\.arm\.settle_timeout_s"
        with pytest.raises(TrajectoryInterruptedError, match=pattern):
            arm.execute(_trajectory(Q0, Q0 + 0.05, 100))
        assert not fake.servo_mode


def test_servo_mode_that_never_enables_fails_before_any_point(password_env: None) -> None:
    """If getServoModeSelect never reads the mode, execute fails naming the timeout key and streams nothing."""
    fake = FakeAuboController(q0_rad=Q0, servo_enable_delay_s=30.0)
    with fake, AuboArm(_config(fake.port, servo_enable_timeout_s=0.05)) as arm:
        pattern = r"setServoModeSelect\(1\) was accepted but getServoModeSelect read 0, not 1,.*servo_enable_timeout_s"
        with pytest.raises(TrajectoryInterruptedError, match=pattern):
            arm.execute(_trajectory(Q0, Q0 + 0.05, 200))
        assert "rob1.MotionControl.servoJoint" not in fake.method_log
        assert not fake.servo_mode


def test_queue_full_resends_the_same_point(arm: AuboArm, fake: FakeAuboController) -> None:
    """servoJoint's 2 (QUEUE_FULL) is not a failure: the same point is sent again and the stream goes on."""
    trajectory = _trajectory(Q0, Q0 + 0.1, 100)
    fake.inject_queue_full(4, after_servo_points=30)
    result = arm.execute(trajectory)
    assert result.completed and result.samples_sent == 100
    np.testing.assert_array_equal(fake.received_servo_q_rad, trajectory.q_rad)
    assert fake.queue_full_answers == 4
    assert arm.queue_full_resends == 4
    servo = [ex.request["params"][0] for ex in fake.exchanges if ex.request["method"].endswith("servoJoint")]
    assert servo[30:35] == [trajectory.q_rad[30].tolist()] * 5


def test_queue_full_retries_are_bounded(password_env: None) -> None:
    """A queue that never drains ends the stream after queue_full_retries resends, naming the keys."""
    with FakeAuboController(q0_rad=Q0) as fake:
        with AuboArm(_config(fake.port, queue_full_retries=5, queue_full_wait_s=0.001)) as arm:
            fake.inject_queue_full(10**6, after_servo_points=3)
            pattern = r"2 \(AUBO_QUEUE_FULL: planning queue full\).*6 times.*queue_full_retries"
            with pytest.raises(TrajectoryInterruptedError, match=pattern) as info:
                arm.execute(_trajectory(Q0, Q0 + 0.05, 200))
        assert info.value.result.samples_sent == 3
        assert fake.queue_full_answers == 6
        assert not fake.servo_mode


@pytest.mark.parametrize(
    ("code", "name"),
    [
        (1, r"AUBO_BAD_STATE: safety mode not Normal, ReducedMode or Recovery"),
        (3, r"AUBO_BUSY: the previous command is still executing"),
        (7, r"AUBO_NO_ACCESS"),
        (-1, r"-AUBO_BAD_STATE: robot mode not Running"),
        (-5, r"-AUBO_INVL_ARGUMENT: invalid argument"),
    ],
)
def test_other_servo_codes_fail_naming_code_and_meaning(
    arm: AuboArm, fake: FakeAuboController, code: int, name: str
) -> None:
    """Any non-zero servoJoint code other than QUEUE_FULL ends the stream, naming the code and its meaning."""
    fake.inject_servo_code(code, after_servo_points=4)
    with pytest.raises(TrajectoryInterruptedError, match=rf"code {code} \({name}") as info:
        arm.execute(_trajectory(Q0, Q0 + 0.05, 40))
    assert info.value.result.samples_sent == 4
    assert not fake.servo_mode


def test_protective_stop_mid_trajectory(arm: AuboArm, fake: FakeAuboController) -> None:
    """A protective stop mid-stream raises a DeviceError naming ProtectiveStop with how far it got."""
    trajectory = _trajectory(Q0, Q0 + 0.2, 400)
    fake.trigger_protective_stop(after_servo_points=57)
    with pytest.raises(TrajectoryInterruptedError, match="ProtectiveStop") as info:
        arm.execute(trajectory)
    assert isinstance(info.value, DeviceError)
    result = info.value.result
    assert not result.completed
    assert result.samples_sent == 57
    assert "57 of 400" in str(info.value)
    np.testing.assert_array_equal(fake.received_servo_q_rad, trajectory.q_rad[:57])
    np.testing.assert_array_equal(result.final_q_rad, trajectory.q_rad[56])
    assert not fake.servo_mode
    assert arm.safety_mode() is SafetyMode.PROTECTIVE_STOP


def test_leaving_servo_mode_mid_stream_raises(arm: AuboArm, fake: FakeAuboController) -> None:
    """servoJoint's -13 (not in servo mode) ends execute with a DeviceError saying so."""
    fake.exit_servo_mode(after_servo_points=5)
    with pytest.raises(TrajectoryInterruptedError, match=r"-13 \(-AUBO_REQUEST_IGNORE: .*not in servo mode\)") as info:
        arm.execute(_trajectory(Q0, Q0 + 0.1, 100))
    assert info.value.result.samples_sent == 5


def test_unlock_protective_stop(arm: AuboArm, fake: FakeAuboController) -> None:
    """A protective stop refuses motion until unlock_protective_stop() clears it."""
    fake.trigger_protective_stop()
    assert arm.safety_mode() is SafetyMode.PROTECTIVE_STOP
    with pytest.raises(DeviceError, match="ProtectiveStop"):
        arm.move_joint(Q0 + 0.1, acc_rad_s2=5.0, vel_rad_s=2.0)
    assert arm.unlock_protective_stop() is SafetyMode.NORMAL
    assert arm.move_joint(Q0 + 0.1, acc_rad_s2=5.0, vel_rad_s=2.0).completed


def test_abort_from_another_thread(arm: AuboArm, fake: FakeAuboController) -> None:
    """abort() from another thread ends execute early with completed=False and reason 'aborted'."""
    trajectory = _trajectory(Q0, Q0 + 0.5, 3000)

    def abort_after_some_points() -> None:
        _wait_for(lambda: len(fake.received_servo_points) >= 20)
        arm.abort()

    aborter = threading.Thread(target=abort_after_some_points)
    aborter.start()
    result = arm.execute(trajectory)
    aborter.join()
    assert not result.completed
    assert result.reason == "aborted"
    assert 20 <= result.samples_sent < len(trajectory)
    assert result.samples_sent == len(fake.received_servo_points)
    assert "rob1.MotionControl.stopJoint" in fake.method_log
    assert not fake.servo_mode


def test_trajectory_far_from_start_refused(arm: AuboArm, fake: FakeAuboController) -> None:
    """A trajectory that does not start at the measured position is refused before servo mode."""
    with pytest.raises(SafetyError, match="start_tolerance_rad"):
        arm.execute(_trajectory(Q0 + 0.05, Q0 + 0.2, 500))
    assert fake.received_servo_points == []
    assert "rob1.MotionControl.setServoModeSelect" not in fake.method_log


def test_malformed_trajectories_refused(arm: AuboArm, fake: FakeAuboController) -> None:
    """Non-finite values, wrong column counts, too-fast samples and joints past their limits never reach
    the controller."""
    good = _trajectory(Q0, Q0 + 0.1, 20)
    q_nan = good.q_rad.copy()
    q_nan[7, 3] = np.nan
    with pytest.raises(DeviceError, match="non-finite"):
        arm.execute(JointTrajectory(good.t_s, q_nan, good.qd_rad_s, good.qdd_rad_s2, PERIOD_S))
    five = good.q_rad[:, :5]
    with pytest.raises(DeviceError, match="6 joint columns"):
        arm.execute(JointTrajectory(good.t_s, five, five, five, PERIOD_S))
    with pytest.raises(SafetyError, match=r"robot\.max_velocity_rad_s\[\d\]"):
        arm.execute(_trajectory(Q0, Q0 + 0.5, 20))
    with pytest.raises(SafetyError, match=r"joint 1 .*robot\.joint_upper_deg\[0\] = 175\.0 deg"):
        arm.move_joint(np.full(6, 3.1), acc_rad_s2=1.0, vel_rad_s=1.0)
    with pytest.raises(SafetyError, match=r"robot\.joint_lower_deg\[2\]"):
        arm.move_joint(np.array([0.0, 0.0, -3.1, 0.0, 0.0, 0.0]), acc_rad_s2=1.0, vel_rad_s=1.0)
    assert fake.received_servo_points == []
    assert "rob1.MotionControl.moveJoint" not in fake.method_log


# ----------------------------------------------------------------------------- timeouts, connections


def test_call_timeout(fake: FakeAuboController) -> None:
    """A reply slower than call_timeout_s raises DeviceError naming the method; the late one is dropped."""
    with AuboArm(_config(fake.port, call_timeout_s=0.1)) as arm:
        fake.delay_s = 0.3
        with pytest.raises(DeviceError, match=r"rob1\.RobotState\.getJointPositions timed out"):
            arm.joint_positions()
        fake.delay_s = 0.0
        time.sleep(0.35)  # let the late reply arrive before the next call
        np.testing.assert_array_equal(arm.joint_positions(), Q0)


def test_unknown_method_names_it(arm: AuboArm) -> None:
    """A method the controller does not know raises JsonRpcError naming the method and code -32601."""
    with pytest.raises(JsonRpcError, match=r"rob1\.RobotState\.noSuchMethod.*Method not found.*-32601") as info:
        arm._query("RobotState.noSuchMethod")
    assert info.value.code == -32601


def test_reconnect_after_dropped_connection(arm: AuboArm, fake: FakeAuboController) -> None:
    """After the controller drops the connection, the next read reconnects, sets the session up again
    with getRobotNames, and succeeds."""
    assert fake.connection_count == 1
    fake.drop_connection()
    np.testing.assert_array_equal(arm.joint_positions(), Q0)
    assert fake.connection_count == 2
    assert fake.method_log.count("getRobotNames") == 2
    assert arm.is_connected


def test_reconnect_gives_up(fake: FakeAuboController) -> None:
    """When the controller stays away, reconnecting stops after reconnect_attempts with a DeviceError."""
    arm = AuboArm(_config(fake.port, reconnect_attempts=2))
    arm.connect()
    fake.stop()
    with pytest.raises(DeviceError, match="2 reconnect attempts failed"):
        arm.joint_positions()
    assert not arm.is_connected
    with pytest.raises(DeviceNotConnectedError):
        arm.joint_positions()


def test_disconnected_calls_raise(fake: FakeAuboController) -> None:
    """Every call on a disconnected arm raises DeviceNotConnectedError saying to call connect()."""
    arm = AuboArm(_config(fake.port))
    calls = [
        arm.joint_positions,
        arm.safety_mode,
        arm.stop,
        arm.unlock_protective_stop,
        lambda: arm.move_joint(Q0, acc_rad_s2=1.0, vel_rad_s=1.0),
        lambda: arm.execute(_trajectory(Q0, Q0, 2)),
    ]
    for call in calls:
        with pytest.raises(DeviceNotConnectedError, match=r"connect\(\)"):
            call()
    assert fake.connection_count == 0


def test_dropped_connection_mid_stream(arm: AuboArm, fake: FakeAuboController) -> None:
    """A drop mid-trajectory interrupts execute (no resumed stream); the next call reconnects."""
    trajectory = _trajectory(Q0, Q0 + 0.5, 3000)

    def drop_after_some_points() -> None:
        _wait_for(lambda: len(fake.received_servo_points) >= 30)
        fake.drop_connection()

    dropper = threading.Thread(target=drop_after_some_points)
    dropper.start()
    with pytest.raises(TrajectoryInterruptedError, match="connection") as info:
        arm.execute(trajectory)
    dropper.join()
    sent = info.value.result.samples_sent
    assert 29 <= sent < len(trajectory)  # the 30th point may have arrived without its answer getting back
    np.testing.assert_array_equal(
        fake.received_servo_q_rad, trajectory.q_rad[: len(fake.received_servo_points)]
    )
    assert len(fake.received_servo_points) in (sent, sent + 1)  # the unanswered one may have arrived
    assert not fake.servo_mode  # left after reconnecting: nothing had been sent on the new connection
    assert arm.is_connected
    np.testing.assert_array_equal(arm.joint_positions(), fake.q_rad)
