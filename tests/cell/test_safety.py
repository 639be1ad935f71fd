"""The safety envelope refuses bad trajectories before anything reaches the controller."""

import numpy as np
import pytest

from cell.core.errors import SafetyError
from cell.robot.config import PlanningConfig, RobotConfig, SafetyConfig, WorkspaceConfig
from cell.robot.model import RobotModel
from cell.robot.motion import MotionPlanner
from cell.robot.safety import SafetyEnvelope
from cell.robot.trajectory import JointTrajectory
from drivers.aubo import AuboArm, AuboConfig
from drivers.aubo_fake import FakeAuboController
from drivers.safety import SafeArm

ROBOT = RobotConfig(controller_period_s=0.005)


@pytest.fixture(scope="module")
def model():
    return RobotModel.from_config(ROBOT, WorkspaceConfig())


@pytest.fixture(scope="module")
def planner(model):
    return MotionPlanner(model, ROBOT, PlanningConfig())


@pytest.fixture(scope="module")
def envelope(model):
    return SafetyEnvelope(ROBOT, SafetyConfig(), model)


def _good(planner) -> JointTrajectory:
    home = np.asarray(ROBOT.home_rad)
    return planner.joint_segment(home, home + np.radians([10, -5, 5, 0, 10, 20]), "good")


def _with(traj: JointTrajectory, **arrays) -> JointTrajectory:
    fields = {"t_s": traj.t_s, "q_rad": traj.q_rad, "qd_rad_s": traj.qd_rad_s, "qdd_rad_s2": traj.qdd_rad_s2}
    fields.update(arrays)
    return JointTrajectory(**fields, period_s=traj.period_s, label="bad")


def test_planned_trajectory_passes(envelope, planner):
    """A planned trajectory passes the envelope."""
    envelope.check(_good(planner), np.asarray(ROBOT.home_rad))


@pytest.mark.parametrize(
    ("mutate", "match"),
    [
        (lambda t: {"q_rad": np.where(np.arange(6) == 0, np.radians(178), t.q_rad)}, "position"),
        (lambda t: {"qd_rad_s": t.qd_rad_s * 5}, "velocity"),
        (lambda t: {"qdd_rad_s2": t.qdd_rad_s2 * 50}, "acceleration"),
        (lambda t: {"q_rad": np.vstack([t.q_rad[:10], t.q_rad[10:] + 0.2])}, "max_step_rad"),
        (lambda t: {"q_rad": np.where(np.isfinite(t.q_rad), np.nan, 0)}, "non-finite"),
        (lambda t: {"t_s": t.t_s[::-1].copy()}, "increase"),
    ],
)
def test_violations_are_named(envelope, planner, mutate, match):
    """Position, velocity, acceleration, step, NaN and time violations are each refused by name."""
    good = _good(planner)
    with pytest.raises(SafetyError, match=match):
        envelope.check(_with(good, **mutate(good)), np.asarray(ROBOT.home_rad))


def test_workspace_box(model, planner):
    """A trajectory taking the TCP outside the configured box is refused."""
    tight = SafetyEnvelope(ROBOT, SafetyConfig(tcp_max_m=(0.9, 0.8, 0.35)), model)
    with pytest.raises(SafetyError, match="workspace box"):
        tight.check(_good(planner))


def test_start_far_from_measured_position_refused(envelope, planner):
    """The first sample must be within one step of where the arm is."""
    with pytest.raises(SafetyError, match="measured position"):
        envelope.check(_good(planner), np.asarray(ROBOT.home_rad) + 0.3)


def test_bad_trajectory_never_reaches_the_controller(monkeypatch, model, planner, envelope):
    """A refused trajectory sends not a single servo point to the (fake) AUBO controller."""
    monkeypatch.setenv("CELL_AUBO_PASSWORD", "secret")
    home = np.asarray(ROBOT.home_rad)
    with FakeAuboController(password="secret", q0_rad=home) as fake:
        arm = SafeArm(AuboArm(AuboConfig(host="127.0.0.1", port=fake.port)), envelope)
        with arm:
            good = _good(planner)
            bad = _with(good, qd_rad_s=good.qd_rad_s * 5)
            with pytest.raises(SafetyError):
                arm.execute(bad)
            assert len(fake.received_servo_points) == 0
            result = arm.execute(good)
            assert result.completed
            assert len(fake.received_servo_points) == len(good)
