"""Jerk-limited motion: ruckig joint segments, straight-line TCP segments, and the grasp motion.

Community ruckig would send intermediate waypoints to a remote service, so every motion here is a
chain of state-to-state segments (rest to rest). Joint segments are time-optimal and synchronised by
ruckig; straight-line segments run ruckig on the path length and solve IK at every controller tick,
which keeps the TCP on the line exactly. Every segment is collision-checked at a fine joint step.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin
from ruckig import InputParameter, Result, Ruckig, Trajectory

from cell.core.errors import PlanningError
from cell.core.geometry import hermite_spline
from cell.robot.config import PlanningConfig, RobotConfig, SafetyConfig
from cell.robot.ik import IkSolver, check_pose
from cell.robot.model import RobotModel
from cell.robot.trajectory import JointTrajectory

__all__ = ["GraspPlan", "Limits", "MotionPlanner"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Limits:
    """Per-joint kinematic limits after the speed scale."""

    velocity_rad_s: np.ndarray  # (6,)
    acceleration_rad_s2: np.ndarray  # (6,)
    jerk_rad_s3: np.ndarray  # (6,)
    cartesian_speed_m_s: float
    cartesian_acceleration_m_s2: float
    cartesian_jerk_m_s3: float
    period_s: float

    @classmethod
    def from_config(cls, robot: RobotConfig) -> Limits:
        k = robot.speed_scale
        return cls(
            np.asarray(robot.max_velocity_rad_s) * k,
            np.asarray(robot.max_acceleration_rad_s2) * k,
            np.asarray(robot.max_jerk_rad_s3) * k,
            robot.cartesian_speed_m_s * k,
            robot.cartesian_acceleration_m_s2 * k,
            robot.cartesian_jerk_m_s3 * k,
            robot.controller_period_s,
        )


@dataclass
class GraspPlan:
    """The segments of one grasp motion, in execution order; the gripper closes after `approach`."""

    segments: dict[str, JointTrajectory] = field(default_factory=dict)
    q_pregrasp: np.ndarray | None = None
    q_grasp: np.ndarray | None = None
    q_lift: np.ndarray | None = None
    planning_time_s: float = 0.0

    @property
    def duration_s(self) -> float:
        return sum(t.duration_s for t in self.segments.values())


def _sample_ruckig(traj: Trajectory, dof: int, period_s: float, goal: np.ndarray) -> tuple[np.ndarray, ...]:
    duration = traj.duration
    n = max(1, math.ceil(duration / period_s - 1e-9))
    # Uniform ticks; the last one (at or just after the end) holds the goal.
    t = np.arange(n + 1) * period_s
    q = np.empty((n + 1, dof))
    qd = np.empty((n + 1, dof))
    qdd = np.empty((n + 1, dof))
    for i, ti in enumerate(t):
        p, v, a = traj.at_time(min(float(ti), duration))
        q[i], qd[i], qdd[i] = p, v, a
    # The last sample is the goal itself, at rest: no round-off drift into the next segment.
    q[-1], qd[-1], qdd[-1] = goal, 0.0, 0.0
    return t, q, qd, qdd


class MotionPlanner:
    """Plans collision-checked, limit-respecting trajectories for the arm."""

    def __init__(
        self,
        model: RobotModel,
        robot: RobotConfig,
        planning: PlanningConfig,
        ik: IkSolver | None = None,
        safety: SafetyConfig | None = None,
    ):
        self.robot = model
        # Plans keep the TCP inside the safety box, so that the envelope never refuses a planned motion.
        self.tcp_min_m = None if safety is None else np.asarray(safety.tcp_min_m, float)
        self.tcp_max_m = None if safety is None else np.asarray(safety.tcp_max_m, float)
        self.cfg = planning
        self.limits = Limits.from_config(robot)
        self.ik = ik or IkSolver(model, planning)
        self.home_rad = np.asarray(robot.home_rad, float)
        self._otg6 = Ruckig(6)
        self._otg1 = Ruckig(1)

    # ----------------------------------------------------------------------------- primitives
    def _ruckig(self, otg: Ruckig, start, goal, vmax, amax, jmax) -> Trajectory:
        dof = len(start)
        inp = InputParameter(dof)
        inp.current_position = list(map(float, start))
        inp.current_velocity = [0.0] * dof
        inp.current_acceleration = [0.0] * dof
        inp.target_position = list(map(float, goal))
        inp.target_velocity = [0.0] * dof
        inp.target_acceleration = [0.0] * dof
        inp.max_velocity = list(map(float, vmax))
        inp.max_acceleration = list(map(float, amax))
        inp.max_jerk = list(map(float, jmax))
        traj = Trajectory(dof)
        result = otg.calculate(inp, traj)
        if result not in (Result.Working, Result.Finished):
            raise PlanningError(f"ruckig could not time the segment ({result}); check the limits in config")
        return traj

    def check_path(self, q_path: np.ndarray, label: str) -> None:
        """Collision-check a sampled path: checked configurations are never more than
        `planning.collision_step_rad` apart (consecutive samples further apart are interpolated)."""
        step = self.cfg.collision_step_rad
        last = q_path[0]
        self._free_or_raise(last, label)
        for i in range(1, len(q_path)):
            q = q_path[i]
            if float(np.abs(q - last).max()) < step and i != len(q_path) - 1:
                continue
            prev = q_path[i - 1]
            if prev is not last and float(np.abs(q - last).max()) > step:
                self._free_or_raise(prev, label)
                last = prev
            gap = float(np.abs(q - last).max())
            if gap > step:
                for s in np.linspace(0.0, 1.0, math.ceil(gap / step) + 1)[1:-1]:
                    self._free_or_raise(last + s * (q - last), label)
            self._free_or_raise(q, label)
            last = q

    def _free_or_raise(self, q: np.ndarray, label: str) -> None:
        hit = self.robot.collisions(q)
        if hit:
            raise PlanningError(f"{label}: the motion collides ({hit[0]}) at q = {np.round(q, 3).tolist()} rad")
        if self.tcp_min_m is not None:
            p = self.robot.fk(q).translation
            if np.any(p < self.tcp_min_m) or np.any(p > self.tcp_max_m):
                raise PlanningError(
                    f"{label}: the motion takes the TCP to ({p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f}) m, outside the "
                    f"safety box safety.tcp_min_m .. safety.tcp_max_m"
                )

    def joint_segment(self, q_start: np.ndarray, q_goal: np.ndarray, label: str = "joint") -> JointTrajectory:
        """Time-optimal, jerk-limited rest-to-rest joint motion, collision-checked."""
        q0, q1 = np.asarray(q_start, float), np.asarray(q_goal, float)
        for nm, q in (("start", q0), ("goal", q1)):
            if q.shape != (6,) or not np.all(np.isfinite(q)):
                raise PlanningError(f"{label}: {nm} configuration must be 6 finite values, got {q!r}")
            if not self.robot.within_limits(q):
                raise PlanningError(
                    f"{label}: {nm} configuration {np.round(q, 3).tolist()} is outside the joint limits"
                )
        lim = self.limits
        traj = self._ruckig(self._otg6, q0, q1, lim.velocity_rad_s, lim.acceleration_rad_s2, lim.jerk_rad_s3)
        t, q, qd, qdd = _sample_ruckig(traj, 6, lim.period_s, q1)
        self.check_path(q, label)
        return JointTrajectory(t, q, qd, qdd, lim.period_s, label)

    def line_segment(self, q_start: np.ndarray, T_goal: pin.SE3, label: str = "line") -> JointTrajectory:
        """Move the TCP along a straight line (orientation interpolated) from its pose at `q_start`.

        IK is solved at knots `line_knot_m` apart along the line (each from the previous solution, so the
        branch cannot change, with the joint jump between knots checked); between knots the joint path
        is a cubic Hermite spline whose tangents come from the Jacobian, so positions, velocities and
        accelerations at every controller tick are smooth and the TCP stays on the line.
        """
        T_goal = check_pose(T_goal, f"{label} goal")
        q0 = self.robot._check_q(q_start)
        T0 = self.robot.fk(q0)
        d_m = T_goal.translation - T0.translation  # (3,)
        w = pin.log3(T0.rotation.T @ T_goal.rotation)  # (3,) rotation over the whole line, TCP axes
        dist, angle = float(np.linalg.norm(d_m)), float(np.linalg.norm(w))
        # Path length: rotation counts 0.1 m per rad, so a pure turn still takes time.
        length = max(dist, 0.1 * angle, 1e-6)
        n_knots = max(2, math.ceil(length / self.cfg.line_knot_m))
        u_k = np.linspace(0.0, 1.0, n_knots + 1)  # (K+1,)
        twist_u = np.concatenate([d_m, T0.rotation @ w])  # d(pose)/du, world axes at the TCP
        q_k = np.empty((n_knots + 1, 6))
        dq_k = np.empty((n_knots + 1, 6))
        q_k[0] = q0
        jump_max = self.cfg.max_joint_jump_rad
        for i in range(n_knots + 1):
            if i:
                Ti = pin.SE3(T0.rotation @ pin.exp3(w * u_k[i]), T0.translation + d_m * u_k[i])
                res = self.ik.track(Ti, q_k[i - 1])
                if not self.ik._converged(res, factor=10.0):
                    raise PlanningError(
                        f"{label}: the straight line leaves the reachable workspace at {u_k[i] * 100:.0f}% "
                        f"(IK residual {res.position_error_m * 1000:.1f} mm)"
                    )
                jump = float(np.abs(res.q_rad - q_k[i - 1]).max())
                if jump > jump_max:
                    raise PlanningError(
                        f"{label}: the straight line passes a singularity or joint limit at {u_k[i] * 100:.0f}% "
                        f"(joint jump {jump:.3f} rad between knots > planning.max_joint_jump_rad {jump_max})"
                    )
                q_k[i] = res.q_rad
            J = self.robot.jacobian(q_k[i])
            dq_k[i] = np.linalg.solve(J.T @ J + 1e-9 * np.eye(6), J.T @ twist_u)
        lim = self.limits
        scale = 1.0
        for _attempt in range(8):
            traj = self._ruckig(
                self._otg1, [0.0], [1.0], [lim.cartesian_speed_m_s * scale / length],
                [lim.cartesian_acceleration_m_s2 * scale / length], [lim.cartesian_jerk_m_s3 * scale / length],
            )
            t, u, ud, udd = _sample_ruckig(traj, 1, lim.period_s, np.array([1.0]))
            q, qu, quu = hermite_spline(u_k, q_k, dq_k, u[:, 0])
            qd = qu * ud
            qdd = quu * ud**2 + qu * udd
            q[-1], qd[-1], qdd[-1] = q_k[-1], 0.0, 0.0
            ratio = max(
                float((np.abs(qd) / lim.velocity_rad_s).max()),
                math.sqrt(float((np.abs(qdd) / lim.acceleration_rad_s2).max())),
            )
            if ratio <= 1.0:
                self.check_path(q, label)
                return JointTrajectory(t, q, qd, qdd, lim.period_s, label)
            # Near a singularity a joint would exceed its limit: slow the whole line down and retime.
            scale /= ratio * 1.02
        raise PlanningError(f"{label}: cannot keep the joints within their limits along the straight line")

    # --------------------------------------------------------------------------------- grasping
    def plan_grasp(
        self,
        T_base_grasp: pin.SE3 | np.ndarray,
        q_current: np.ndarray,
        q_place: np.ndarray | None = None,
    ) -> GraspPlan:
        """home -> pre-grasp -> straight approach -> grasp | close | lift straight up -> place or home."""
        import time

        t0 = time.perf_counter()
        T_grasp = check_pose(T_base_grasp, "grasp pose")
        approach = T_grasp.rotation[:, 2]
        T_pre = pin.SE3(T_grasp.rotation, T_grasp.translation - self.cfg.pregrasp_offset_m * approach)
        T_lift = pin.SE3(T_grasp.rotation, T_grasp.translation + np.array([0.0, 0.0, self.cfg.lift_m]))
        qc = np.asarray(q_current, float)
        plan = GraspPlan()
        try:
            plan.q_grasp = self.ik.solve(T_grasp, qc)
        except PlanningError as e:
            raise PlanningError(f"grasp pose: {e}") from None
        try:
            # The pre-grasp branch must match the grasp branch, so seed it from the grasp solution.
            plan.q_pregrasp = self.ik.solve(T_pre, plan.q_grasp)
        except PlanningError as e:
            raise PlanningError(f"pre-grasp pose: {e}") from None
        plan.segments["to_pregrasp"] = self.joint_segment(qc, plan.q_pregrasp, "to_pregrasp")
        plan.segments["approach"] = self.line_segment(plan.q_pregrasp, T_grasp, "approach")
        plan.q_grasp = plan.segments["approach"].q_rad[-1].copy()
        plan.segments["lift"] = self.line_segment(plan.q_grasp, T_lift, "lift")
        plan.q_lift = plan.segments["lift"].q_rad[-1].copy()
        goal = self.home_rad if q_place is None else np.asarray(q_place, float)
        plan.segments["retreat"] = self.joint_segment(plan.q_lift, goal, "retreat")
        plan.planning_time_s = time.perf_counter() - t0
        return plan
