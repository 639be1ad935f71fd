"""IK: round trips, limits, nearest solution, and clear errors for bad goals."""

import numpy as np
import pinocchio as pin
import pytest

from cell.core.errors import PlanningError
from cell.robot.description import dh_flange_pose
from cell.robot.ik import IkSolver, closed_form_flange
from tests.robot.conftest import random_free_q


def test_closed_form_branches_are_exact():
    """Every closed-form branch reproduces the flange pose, and one of them is the original q."""
    rng = np.random.default_rng(3)
    for _ in range(200):
        q = rng.uniform(-3.0, 3.0, 6)
        T = dh_flange_pose(q)
        sols = closed_form_flange(T)
        assert sols
        for s in sols:
            assert np.abs(dh_flange_pose(s) - T).max() < 1e-9
        wrapped = [np.abs((s - q + np.pi) % (2 * np.pi) - np.pi).max() for s in sols]
        assert min(wrapped) < 1e-7


def test_ik_round_trip_random_reachable_poses(model, planner):
    """IK of FK(q) for random collision-free q lands on the same TCP pose, within the limits."""
    rng = np.random.default_rng(4)
    home = np.asarray(planner.home_rad)
    for _ in range(200):
        T = model.fk(random_free_q(model, rng))
        q = planner.ik.solve(T, home)
        assert model.within_limits(q)
        assert not model.in_collision(q)
        err = pin.log6(model.fk(q).actInv(T)).vector
        assert np.linalg.norm(err[:3]) < 1e-5 and np.linalg.norm(err[3:]) < 1e-4


def test_ik_prefers_solution_nearest_current(model, planner):
    """From a configuration, IK of its own pose returns that configuration."""
    rng = np.random.default_rng(5)
    for _ in range(30):
        q = random_free_q(model, rng)
        sol = planner.ik.solve(model.fk(q), q)
        assert np.abs(sol - q).max() < 1e-4


def test_ik_enforces_joint_limits(model, robot_cfg):
    """With tightened limits, IK never returns a configuration outside them."""
    from cell.robot.model import RobotModel

    lo = np.radians([-90, -90, -90, -90, -90, -90])
    hi = -lo
    tight = RobotModel(model.description, lower_rad=lo, upper_rad=hi)
    ik = IkSolver(tight)
    rng = np.random.default_rng(6)
    solved = 0
    for _ in range(100):
        T = model.fk(rng.uniform(model.lower_rad, model.upper_rad))
        try:
            q = ik.solve(T, np.zeros(6), check_collisions=False)
        except PlanningError:
            continue
        solved += 1
        assert np.all(q >= lo - 1e-9) and np.all(q <= hi + 1e-9)
    assert solved > 0


def test_unreachable_goal_raises_planning_error(planner):
    """A pose beyond the arm's reach is a PlanningError saying it is unreachable and how far off."""
    T = pin.SE3(np.diag([1.0, -1.0, -1.0]), np.array([1.5, 0.0, 0.3]))
    with pytest.raises(PlanningError, match=r"unreachable.*away"):
        planner.ik.solve(T, np.asarray(planner.home_rad))


def test_colliding_goal_raises_planning_error(planner):
    """A TCP goal inside the table gives a PlanningError naming the collision."""
    T = pin.SE3(np.diag([1.0, -1.0, -1.0]), np.array([0.45, 0.0, -0.02]))
    with pytest.raises(PlanningError, match=r"collides.*table"):
        planner.ik.solve(T, np.asarray(planner.home_rad))


@pytest.mark.parametrize(
    ("T", "match"),
    [
        (np.full((4, 4), np.nan), "NaN"),
        (np.diag([2.0, 1.0, 1.0, 1.0]), "not a rigid transform"),
        (np.diag([1.0, 1.0, -1.0, 1.0]), "not a rigid transform"),
        (np.eye(3), "4x4"),
    ],
)
def test_bad_pose_refused(planner, T, match):
    """NaN, scaled, mirrored or wrongly shaped poses are refused with a clear error."""
    with pytest.raises(PlanningError, match=match):
        planner.ik.solve(T, np.asarray(planner.home_rad))
