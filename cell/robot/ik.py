"""Inverse kinematics of the TCP: damped least squares with joint limits, several seeds.

Seeds, in order: the caller's current configuration, then the closed-form branches of the arm's
geometry (three parallel middle axes and a spherical-offset wrist, as on the AUBO i5: up to eight
exact solutions), then seeded random configurations. Every seed is polished by the same damped
least-squares loop, which enforces the joint limits by clamping. Among converged, in-limit solutions
the one nearest the current configuration that is collision-free wins.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from cell.core.errors import PlanningError
from cell.robot.config import PlanningConfig
from cell.robot.description import DH_TABLE
from cell.robot.model import RobotModel

__all__ = ["IkSolver", "check_pose", "closed_form_flange"]

TWO_PI = 2.0 * math.pi


def check_pose(T: pin.SE3 | np.ndarray, what: str = "target pose") -> pin.SE3:
    """Refuse NaN, infinite or non-rigid poses with a clear error."""
    M = np.asarray(T.homogeneous if isinstance(T, pin.SE3) else T, dtype=float)
    if M.shape != (4, 4):
        raise PlanningError(f"{what} must be a 4x4 transform, got shape {M.shape}")
    if not np.all(np.isfinite(M)):
        raise PlanningError(f"{what} contains NaN or infinite values")
    R = M[:3, :3]
    ortho = np.abs(R.T @ R - np.eye(3)).max()
    if ortho > 1e-6 or np.linalg.det(R) < 0 or np.abs(M[3] - (0, 0, 0, 1)).max() > 1e-9:
        raise PlanningError(
            f"{what} is not a rigid transform (rotation off orthonormal by {ortho:.2g}, "
            f"det {np.linalg.det(R):.3f}); pass a proper SE3"
        )
    return pin.SE3(R, M[:3, 3].copy())


def _rot_z(t: float) -> np.ndarray:
    c, s = math.cos(t), math.sin(t)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def _dh(alpha: float, a: float, d: float, theta: float) -> np.ndarray:
    ca, sa, ct, st = math.cos(alpha), math.sin(alpha), math.cos(theta), math.sin(theta)
    return np.array(
        [[ct, -st, 0.0, a], [st * ca, ct * ca, -sa, -sa * d], [st * sa, ct * sa, ca, ca * d], [0, 0, 0, 1.0]]
    )


def _inv(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


_ROTX_PLUS_HALF_PI = np.array([[1, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1.0]])  # RotX(+pi/2)


def _dh_inv_pair(al4: float, d5: float, th5: float, al5: float, d6: float, th6: float) -> np.ndarray:
    """inv(T45 @ T56) for the wrist rows of the DH table."""
    return _inv(_dh(al4, 0.0, d5, th5) @ _dh(al5, 0.0, d6, th6))


def closed_form_flange(T_base_flange: np.ndarray) -> list[np.ndarray]:
    """All exact joint solutions (wrapped to [-pi, pi)) placing the flange at `T_base_flange`.

    Derived from `DH_TABLE`: O5 = flange - d6 z6 lies in the plane at offset d2 along joint 2's axis
    (theta1); z6 . y1 = cos(theta5); the flange axes projected on y1 give theta6; the rest is a planar
    three-joint chain (theta2, -theta3, theta4) at height d2.
    """
    (_, _, d1, o1), (_, _, d2, o2), (_, a2, _, o3), (_, a3, _, o4), (al4, _, d5, o5), (al5, _, d6, o6) = DH_TABLE
    R = T_base_flange[:3, :3]
    p = T_base_flange[:3, 3]
    x6, y6, z6 = R[:, 0], R[:, 1], R[:, 2]
    p5 = p - d6 * z6
    r = math.hypot(p5[0], p5[1])
    if r < abs(d2) - 1e-12:
        return []
    phi = math.atan2(p5[1], p5[0])
    s = max(-1.0, min(1.0, d2 / r))
    offsets = (o1, o2, o3, o4, o5, o6)
    out = []
    for th1 in (phi - math.asin(s), phi - math.pi + math.asin(s)):
        c1, s1 = math.cos(th1), math.sin(th1)
        # Rows 0 and 1 of RotX(pi/2) @ inv(T01) @ T_base_flange: inv(T01) = TransZ(-d1) RotZ(-th1).
        A = np.empty((2, 4))
        A[0] = c1 * T_base_flange[0] + s1 * T_base_flange[1]
        A[1] = -T_base_flange[2]
        A[1, 3] += d1
        c5 = max(-1.0, min(1.0, -s1 * z6[0] + c1 * z6[1]))
        x6y1, y6y1 = -s1 * x6[0] + c1 * x6[1], -s1 * y6[0] + c1 * y6[1]
        for th5 in (math.acos(c5), -math.acos(c5)):
            s5 = math.sin(th5)
            # At the wrist singularity any theta6 works with a matching theta4.
            th6 = 0.0 if abs(s5) < 1e-9 else math.atan2(y6y1 / s5, -x6y1 / s5)
            M = A @ _dh_inv_pair(al4, d5, th5, al5, d6, th6)[:, (0, 3)]  # (2, 2): columns x axis, origin
            x, y = M[0, 1], M[1, 1]
            cb = (x * x + y * y - a2 * a2 - a3 * a3) / (2 * a2 * a3)
            if abs(cb) > 1.0 + 1e-9:
                continue
            cb = max(-1.0, min(1.0, cb))
            phi234 = math.atan2(M[1, 0], M[0, 0])
            for beta in (math.acos(cb), -math.acos(cb)):
                th2 = math.atan2(y, x) - math.atan2(a3 * math.sin(beta), a2 + a3 * math.cos(beta))
                th = (th1, th2, -beta, phi234 - th2 - beta, th5, th6)
                out.append(np.array([(t - o + math.pi) % TWO_PI - math.pi for t, o in zip(th, offsets, strict=True)]))
    return out


@dataclass(frozen=True)
class IkResult:
    q_rad: np.ndarray  # (6,)
    position_error_m: float
    rotation_error_rad: float
    iterations: int


class IkSolver:
    """TCP pose in the base frame -> joint configuration."""

    def __init__(self, model: RobotModel, cfg: PlanningConfig | None = None, seed: int = 0) -> None:
        self.robot = model
        self.cfg = cfg or PlanningConfig()
        self._rng = np.random.default_rng(seed)
        self._T_tcp_flange = model.T_flange_tcp.inverse()
        self._closed_form = model.description.name == "aubo_i5"
        self._eye6 = np.eye(6)

    # ----------------------------------------------------------------------------- local polish
    def polish(self, T_target: pin.SE3, q0: np.ndarray, max_iterations: int | None = None) -> IkResult:
        """Damped least squares from `q0`, clamped to the joint limits each step."""
        m, d, fid = self.robot.model, self.robot.data, self.robot.tcp_frame
        lo, hi = self.robot.lower_rad, self.robot.upper_rad
        tol_m, tol_r, lam = self.cfg.ik_tolerance_m, self.cfg.ik_tolerance_rad, self.cfg.ik_damping
        q = np.clip(np.asarray(q0, float), lo, hi)
        n = self.cfg.ik_max_iterations if max_iterations is None else max_iterations
        err = np.full(6, np.inf)
        for it in range(n + 1):
            pin.forwardKinematics(m, d, q)
            dM = pin.updateFramePlacement(m, d, fid).actInv(T_target)
            err = pin.log6(dM).vector
            if np.linalg.norm(err[:3]) < tol_m and np.linalg.norm(err[3:]) < tol_r:
                return IkResult(q, float(np.linalg.norm(err[:3])), float(np.linalg.norm(err[3:])), it)
            if it == n:
                break
            J = pin.Jlog6(dM) @ pin.computeFrameJacobian(m, d, q, fid, pin.LOCAL)
            dq = J.T @ np.linalg.solve(J @ J.T + lam * self._eye6, err)
            q = np.clip(q + dq, lo, hi)
        return IkResult(q, float(np.linalg.norm(err[:3])), float(np.linalg.norm(err[3:])), n)

    # ------------------------------------------------------------------------------------- solve
    def _candidates(self, T: pin.SE3, qc: np.ndarray) -> tuple[list[np.ndarray], float]:
        """Converged in-limit solutions (unsorted) and the smallest residual reached (m + rad)."""
        lo, hi = self.robot.lower_rad, self.robot.upper_rad
        tol_m, tol_r = self.cfg.ik_tolerance_m, self.cfg.ik_tolerance_rad
        sols: list[np.ndarray] = []
        best = math.inf

        def take(res: IkResult) -> None:
            nonlocal best
            best = min(best, res.position_error_m + res.rotation_error_rad)
            converged = res.position_error_m < tol_m and res.rotation_error_rad < tol_r
            new = all(np.abs(res.q_rad - s).max() > 1e-3 for s in sols)
            if converged and new and self.robot.within_limits(res.q_rad):
                sols.append(res.q_rad)

        if self._closed_form:
            # Exact branches only need a confirming step; those outside the limits are dropped, not
            # clamped, since clamping would move them off the goal.
            for q in closed_form_flange((T * self._T_tcp_flange).homogeneous):
                if self.robot.within_limits(q):
                    take(self.polish(T, q, max_iterations=2))
        if not sols:
            # Local descent from the current configuration, then from random seeds.
            take(self.polish(T, qc))
            for _ in range(self.cfg.ik_random_seeds):
                take(self.polish(T, self._rng.uniform(lo, hi)))
        return sols, best

    def solve_all(self, T_base_tcp: pin.SE3 | np.ndarray, q_current: np.ndarray) -> list[np.ndarray]:
        """Distinct in-limit solutions, nearest to `q_current` first (max joint difference)."""
        T = check_pose(T_base_tcp)
        qc = self.robot._check_q(q_current)
        sols, _ = self._candidates(T, qc)
        sols.sort(key=lambda q: float(np.abs(q - qc).max()))
        return sols

    def solve(
        self, T_base_tcp: pin.SE3 | np.ndarray, q_current: np.ndarray, check_collisions: bool = True
    ) -> np.ndarray:
        """The in-limit, collision-free solution nearest `q_current`; `PlanningError` says why not."""
        T = check_pose(T_base_tcp)
        qc = self.robot._check_q(q_current)
        hits: list[str] = []
        tried = 0
        if self._closed_form:
            # Exact branches, nearest first; each confirmed by the polish before it is accepted.
            exact = closed_form_flange((T * self._T_tcp_flange).homogeneous)
            branches = [q for q in exact if self.robot.within_limits(q)]
            branches.sort(key=lambda q: float(np.abs(q - qc).max()))
            for q in branches:
                res = self.polish(T, q, max_iterations=2)
                if not self._converged(res):
                    continue
                if not self.robot.within_limits(res.q_rad):
                    continue
                tried += 1
                c = self.robot.collisions(res.q_rad) if check_collisions else []
                if not c:
                    return res.q_rad
                hits.append(str(c[0]))
        if not tried:
            sols, best = self._candidates(T, qc)
            sols.sort(key=lambda q: float(np.abs(q - qc).max()))
            if not sols:
                xyz = T.translation
                raise PlanningError(
                    f"unreachable TCP pose at ({xyz[0]:.3f}, {xyz[1]:.3f}, {xyz[2]:.3f}) m within the joint "
                    f"limits: the best attempt stayed {best:.4f} (m + rad) away"
                )
            for q in sols:
                c = self.robot.collisions(q) if check_collisions else []
                if not c:
                    return q
                hits.append(str(c[0]))
        raise PlanningError(f"every IK solution ({len(hits)}) of the TCP pose collides; nearest: {hits[0]}")

    def _converged(self, res: IkResult, factor: float = 1.0) -> bool:
        return (
            res.position_error_m < self.cfg.ik_tolerance_m * factor
            and res.rotation_error_rad < self.cfg.ik_tolerance_rad * factor
        )

    def track(self, T_base_tcp: pin.SE3, q_previous: np.ndarray) -> IkResult:
        """One step of a continuous path: descend from the previous sample's solution only."""
        return self.polish(T_base_tcp, q_previous, max_iterations=10)
