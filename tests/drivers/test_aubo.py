"""The AUBO JSON-RPC driver against the fake ARCS controller on loopback."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest

from cell.core.errors import ConfigError, DeviceError, DeviceNotConnectedError, SafetyError
from cell.robot.trajectory import JointTrajectory
from drivers import registry
from drivers.aubo import AuboArm, AuboConfig, TrajectoryInterruptedError
from drivers.aubo_fake import FakeAuboController
from drivers.base import SafetyMode

PASSWORD = "Zq7-unlikely-s3cret"
Q0 = np.array([0.1, -0.2, 0.3, -0.4, 0.5, -0.6])
PERIOD_S = 0.001


def _config(port: int, **overrides: object) -> AuboConfig:
    settings: dict[str, object] = {
        "host": "127.0.0.1",
        "port": port,
        "servo_period_s": PERIOD_S,
        "call_timeout_s": 1.0,
        "reconnect_backoff_s": 0.01,
        "poll_period_s": 0.002,
    }
    settings.update(overrides)
    return AuboConfig(**settings)  # type: ignore[arg-type]


def _trajectory(q_from: np.ndarray, q_to: np.ndarray, n: int, label: str = "test") -> JointTrajectory:
    """A smooth (cosine) joint path from q_from to q_to in n samples at PERIOD_S."""
    t = np.arange(n) * PERIOD_S
    s = 0.5 - 0.5 * np.cos(np.pi * np.linspace(0.0, 1.0, n))  # (N,)
    q = q_from + s[:, None] * (q_to - q_from)  # (N, 6)
    qd = np.gradient(q, PERIOD_S, axis=0)
    qdd = np.gradient(qd, PERIOD_S, axis=0)
    return JointTrajectory(t, q, qd, qdd, PERIOD_S, label)


@pytest.fixture
def password_env(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CELL_AUBO_PASSWORD", PASSWORD)


@pytest.fixture
def fake() -> Iterator[FakeAuboController]:
    with FakeAuboController(password=PASSWORD, q0_rad=Q0) as controller:
        yield controller


@pytest.fixture
def arm(fake: FakeAuboController, password_env: None) -> Iterator[AuboArm]:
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


def test_connect_logs_in(fake: FakeAuboController, password_env: None) -> None:
    """connect() logs in with the configured user and env password; disconnect() closes."""
    arm = AuboArm(_config(fake.port))
    assert not arm.is_connected
    with arm:
        assert arm.is_connected
        assert fake.login_count == 1
        arm.connect()  # idempotent
        assert fake.login_count == 1
    assert not arm.is_connected
    arm.disconnect()  # idempotent


def test_wrong_password_refused(fake: FakeAuboController, monkeypatch: pytest.MonkeyPatch) -> None:
    """A wrong password is refused with a DeviceError that does not echo it."""
    monkeypatch.setenv("CELL_AUBO_PASSWORD", "not-the-password")
    arm = AuboArm(_config(fake.port))
    with pytest.raises(DeviceError, match="login") as info:
        arm.connect()
    assert "not-the-password" not in str(info.value)
    assert not arm.is_connected
    assert fake.login_count == 0


def test_missing_host_and_password_name_the_fix(monkeypatch: pytest.MonkeyPatch) -> None:
    """An empty host or an unset password variable fails at connect() naming the setting."""
    with pytest.raises(DeviceError, match=r"arm\.host"):
        AuboArm(AuboConfig()).connect()
    monkeypatch.delenv("CELL_AUBO_EMPTY_TEST", raising=False)
    with pytest.raises(DeviceError, match="CELL_AUBO_EMPTY_TEST"):
        AuboArm(AuboConfig(host="127.0.0.1", password_env="CELL_AUBO_EMPTY_TEST")).connect()


def test_config_ranges_and_registry() -> None:
    """Out-of-range settings raise ConfigError; the registry builds an AuboArm from type 'aubo'."""
    with pytest.raises(ConfigError, match=r"arm\.port"):
        AuboConfig(host="127.0.0.1", port=0)
    with pytest.raises(ConfigError, match=r"arm\.call_timeout_s"):
        AuboConfig(host="127.0.0.1", call_timeout_s=0.0)
    spec = registry.get("arm", "aubo")
    assert spec.config_cls is AuboConfig
    assert isinstance(registry.build("arm", "aubo", AuboConfig(host="127.0.0.1")), AuboArm)


def test_joint_positions_round_trip(arm: AuboArm) -> None:
    """joint_positions() returns the controller's joint state exactly."""
    q = arm.joint_positions()
    assert q.shape == (6,)
    np.testing.assert_array_equal(q, Q0)
    assert arm.safety_mode() is SafetyMode.NORMAL


def test_move_joint_completes(arm: AuboArm, fake: FakeAuboController) -> None:
    """move_joint waits for getExecId to go -1 and ends at the goal."""
    goal = Q0 + np.array([0.1, -0.05, 0.05, 0.0, 0.02, 0.1])
    result = arm.move_joint(goal, acc_rad_s2=5.0, vel_rad_s=2.0)
    assert result.completed
    assert result.samples_sent == 1
    np.testing.assert_allclose(result.final_q_rad, goal, atol=1e-9)
    assert "rob1.MotionControl.moveJoint" in fake.method_log
    assert fake.method_log.count("rob1.MotionControl.getExecId") >= 2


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


def test_execute_streams_all_points_in_order(arm: AuboArm, fake: FakeAuboController) -> None:
    """execute sends every sample in order at the period, ends at the goal and leaves servo mode."""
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
    assert log.index("rob1.MotionControl.setServoMode") < log.index("rob1.MotionControl.servoJoint")
    assert log[-2:] == ["rob1.MotionControl.setServoMode", "rob1.RobotState.getJointPositions"]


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
    with pytest.raises(TrajectoryInterruptedError, match=r"-13.*not in servo mode") as info:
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
    assert "rob1.MotionControl.setServoMode" not in fake.method_log


def test_malformed_trajectories_refused(arm: AuboArm, fake: FakeAuboController) -> None:
    """Non-finite values, wrong column counts and too-fast samples never reach the controller."""
    good = _trajectory(Q0, Q0 + 0.1, 20)
    q_nan = good.q_rad.copy()
    q_nan[7, 3] = np.nan
    with pytest.raises(DeviceError, match="non-finite"):
        arm.execute(JointTrajectory(good.t_s, q_nan, good.qd_rad_s, good.qdd_rad_s2, PERIOD_S))
    five = good.q_rad[:, :5]
    with pytest.raises(DeviceError, match="6 joint columns"):
        arm.execute(JointTrajectory(good.t_s, five, five, five, PERIOD_S))
    with pytest.raises(SafetyError, match="max_joint_speed_rad_s"):
        arm.execute(_trajectory(Q0, Q0 + 0.5, 20))
    with pytest.raises(SafetyError, match="joint_limit_rad"):
        arm.move_joint(np.full(6, 3.1), acc_rad_s2=1.0, vel_rad_s=1.0)
    assert fake.received_servo_points == []
    assert "rob1.MotionControl.moveJoint" not in fake.method_log


def test_call_timeout(fake: FakeAuboController, password_env: None) -> None:
    """A reply slower than call_timeout_s raises DeviceError naming the method; the late one is dropped."""
    with AuboArm(_config(fake.port, call_timeout_s=0.1)) as arm:
        fake.delay_s = 0.3
        with pytest.raises(DeviceError, match=r"rob1\.RobotState\.getJointPositions timed out"):
            arm.joint_positions()
        fake.delay_s = 0.0
        time.sleep(0.35)  # let the late reply arrive before the next call
        np.testing.assert_array_equal(arm.joint_positions(), Q0)


def test_unknown_method_names_it(fake: FakeAuboController, password_env: None) -> None:
    """A method the controller does not know raises a DeviceError naming the method."""
    pattern = r"rob2\.RobotState\.getJointPositions.*Method not found"
    with AuboArm(_config(fake.port, robot_name="rob2")) as arm, pytest.raises(DeviceError, match=pattern):
        arm.joint_positions()


def test_reconnect_after_dropped_connection(arm: AuboArm, fake: FakeAuboController) -> None:
    """After the controller drops the connection, the next read reconnects, logs in again and succeeds."""
    assert fake.connection_count == 1
    fake.drop_connection()
    np.testing.assert_array_equal(arm.joint_positions(), Q0)
    assert fake.connection_count == 2
    assert fake.login_count == 2
    assert arm.is_connected


def test_reconnect_gives_up(fake: FakeAuboController, password_env: None) -> None:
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


def test_password_never_logged(
    fake: FakeAuboController, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    """Neither a good nor a wrong password appears in any log record, through reconnects and failures."""
    caplog.set_level(logging.DEBUG)
    monkeypatch.setenv("CELL_AUBO_PASSWORD", "wrong-" + PASSWORD)
    with pytest.raises(DeviceError):
        AuboArm(_config(fake.port)).connect()
    monkeypatch.setenv("CELL_AUBO_PASSWORD", PASSWORD)
    with AuboArm(_config(fake.port)) as arm:
        arm.joint_positions()
        fake.drop_connection()
        arm.joint_positions()
        fake.trigger_protective_stop(after_servo_points=3)
        with pytest.raises(DeviceError):
            arm.execute(_trajectory(Q0, Q0 + 0.05, 30))
    assert caplog.records, "expected the driver to log something"
    for record in caplog.records:
        assert PASSWORD not in record.getMessage()
        assert PASSWORD not in repr(record.args)
    assert PASSWORD not in caplog.text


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
    assert 30 <= sent < len(trajectory)
    np.testing.assert_array_equal(
        fake.received_servo_q_rad, trajectory.q_rad[: len(fake.received_servo_points)]
    )
    assert len(fake.received_servo_points) in (sent, sent + 1)  # the unanswered one may have arrived
    assert not fake.servo_mode
    assert arm.is_connected
    np.testing.assert_array_equal(arm.joint_positions(), fake.q_rad)
