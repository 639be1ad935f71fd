"""Trajectories: limits never exceeded, exact goals at rest, straight lines, collision checks."""

import numpy as np
import pinocchio as pin
import pytest

from cell.core.errors import PlanningError
from cell.robot.config import RobotConfig, WorkspaceConfig
from cell.robot.model import RobotModel
from cell.robot.motion import MotionPlanner
from tests.robot.conftest import random_free_q

DOWN = np.diag([1.0, -1.0, -1.0])


def _within_limits(traj, planner, tol=1e-6):
    lim = planner.limits
    assert np.all(np.abs(traj.qd_rad_s) <= lim.velocity_rad_s * (1 + tol) + 1e-9)
    assert np.all(np.abs(traj.qdd_rad_s2) <= lim.acceleration_rad_s2 * (1 + tol) + 1e-9)
    assert np.all(traj.q_rad >= planner.robot.lower_rad - 1e-9)
    assert np.all(traj.q_rad <= planner.robot.upper_rad + 1e-9)


def test_joint_segments_respect_limits_and_end_at_rest(model, planner):
    """Random joint segments never exceed the scaled limits and end exactly at the goal with zero velocity."""
    rng = np.random.default_rng(7)
    done = 0
    while done < 15:
        a, b = random_free_q(model, rng), random_free_q(model, rng)
        try:
            traj = planner.joint_segment(a, b)
        except PlanningError:
            continue  # the straight joint path between two free configurations may cross an obstacle
        done += 1
        _within_limits(traj, planner)
        assert np.array_equal(traj.q_rad[-1], b)
        assert np.all(traj.qd_rad_s[-1] == 0) and np.all(traj.qd_rad_s[0] == 0)
        assert np.allclose(traj.q_rad[0], a)
        assert np.allclose(np.diff(traj.t_s), planner.limits.period_s)


def test_speed_scale_slows_motion(model):
    """Halving the speed scale lengthens the same joint motion."""
    fast = MotionPlanner(model, RobotConfig(speed_scale=1.0), planner_cfg())
    slow = MotionPlanner(model, RobotConfig(speed_scale=0.5), planner_cfg())
    a = np.asarray(RobotConfig().home_rad)
    b = a + np.radians([40, -10, 20, 10, -30, 60])
    assert slow.joint_segment(a, b).duration_s > 1.3 * fast.joint_segment(a, b).duration_s


def planner_cfg():
    from cell.robot.config import PlanningConfig

    return PlanningConfig()


def test_line_segment_stays_on_the_line(model, planner):
    """A straight-line segment keeps the TCP within a micrometre of the line and ends on the goal."""
    q0 = np.asarray(planner.home_rad)
    T0 = model.fk(q0)
    goal = pin.SE3(T0.rotation, T0.translation + np.array([0.12, 0.05, -0.15]))
    traj = planner.line_segment(q0, goal)
    _within_limits(traj, planner)
    d = goal.translation - T0.translation
    d /= np.linalg.norm(d)
    for q in traj.q_rad:
        v = model.fk(q).translation - T0.translation
        assert np.linalg.norm(v - (v @ d) * d) < 1e-6
    assert np.linalg.norm(model.fk(traj.q_rad[-1]).translation - goal.translation) < 1e-5
    assert np.all(traj.qd_rad_s[-1] == 0)


def test_line_velocities_match_positions(planner):
    """The sampled joint velocities of a line are the time derivative of its positions."""
    q0 = np.asarray(planner.home_rad)
    T0 = planner.robot.fk(q0)
    traj = planner.line_segment(q0, pin.SE3(T0.rotation, T0.translation + [0.0, 0.1, -0.1]))
    fd = np.gradient(traj.q_rad, traj.t_s, axis=0)
    assert np.abs(fd[2:-2] - traj.qd_rad_s[2:-2]).max() < 5e-3


def test_grasp_plan_segments_chain_and_respect_limits(model, planner):
    """A grasp plan chains to_pregrasp, approach, lift, retreat; each continues the previous and obeys limits."""
    T = pin.SE3(DOWN @ pin.exp3(np.array([0, 0, 0.4])), np.array([0.45, 0.05, 0.04]))
    plan = planner.plan_grasp(T, np.asarray(planner.home_rad))
    assert list(plan.segments) == ["to_pregrasp", "approach", "lift", "retreat"]
    prev = None
    for seg in plan.segments.values():
        _within_limits(seg, planner)
        if prev is not None:
            assert np.allclose(seg.q_rad[0], prev.q_rad[-1], atol=1e-9)
        prev = seg
    tcp_grasp = model.fk(plan.q_grasp)
    assert np.linalg.norm(tcp_grasp.translation - T.translation) < 1e-5
    lift = model.fk(plan.q_lift).translation - T.translation
    assert lift == pytest.approx([0, 0, planner.cfg.lift_m], abs=1e-5)
    assert np.array_equal(plan.segments["retreat"].q_rad[-1], planner.home_rad)


def test_grasp_through_table_is_refused(planner):
    """A grasp pose whose fingers would enter the table is a PlanningError."""
    T = pin.SE3(DOWN, np.array([0.45, 0.0, 0.0]))
    with pytest.raises(PlanningError, match="table"):
        planner.plan_grasp(T, np.asarray(planner.home_rad))


def test_segment_through_obstacle_is_caught(robot_cfg):
    """A joint motion sweeping through a fixture is caught between its collision-free end points."""
    from cell.robot.config import BoxConfig, PlanningConfig

    ws = WorkspaceConfig(fixtures=(BoxConfig("post", (0.08, 0.08, 1.0), (0.24, 0.24, 0.5)),))
    model = RobotModel.from_config(robot_cfg, ws, margin_m=0.0)
    planner = MotionPlanner(model, robot_cfg, PlanningConfig())
    a = np.asarray(robot_cfg.home_rad)
    b = a.copy()
    b[0] += np.radians(150)  # swing the shoulder past the post
    assert not model.in_collision(a) and not model.in_collision(b)
    with pytest.raises(PlanningError, match="fixture/post"):
        planner.joint_segment(a, b)


def test_known_colliding_configurations(model):
    """Known collisions are caught: the forearm folded onto the upper arm, the arm lowered into the table."""
    folded = {str(c) for c in model.collisions(np.radians([0, 0, 170, 0, 0, 0]), first_only=False)}
    assert "upperArm_Link/0 <-> wrist1_Link/0" in folded  # self-collision of non-adjacent links
    lowered = {str(c) for c in model.collisions(np.radians([0, 100, 60, 0, 0, 0]), first_only=False)}
    assert "upperArm_Link/0 <-> table" in lowered
    assert not model.collisions(np.radians([0, 90, 0, 0, 0, 0]))  # horizontal upper arm clears the table
    assert not model.collisions(np.asarray(RobotConfig().home_rad))


def test_limits_out_of_range_goal_refused(planner):
    """A goal outside the joint limits is refused before any timing."""
    with pytest.raises(PlanningError, match="outside the joint limits"):
        planner.joint_segment(np.asarray(planner.home_rad), np.radians([179, 0, 0, 0, 0, 0]))
