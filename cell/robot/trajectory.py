"""The joint trajectory: what the planner produces, the safety envelope checks and an arm executes."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["JointTrajectory"]


@dataclass(frozen=True)
class JointTrajectory:
    """A time-parameterised joint trajectory sampled at a fixed controller period."""

    t_s: np.ndarray  # (N,) seconds from the start, t_s[0] == 0
    q_rad: np.ndarray  # (N, 6)
    qd_rad_s: np.ndarray  # (N, 6)
    qdd_rad_s2: np.ndarray  # (N, 6)
    period_s: float
    label: str = ""

    def __post_init__(self) -> None:
        n = len(self.t_s)
        for nm in ("q_rad", "qd_rad_s", "qdd_rad_s2"):
            a = getattr(self, nm)
            if a.ndim != 2 or a.shape[0] != n:
                raise ValueError(f"JointTrajectory.{nm} must have shape ({n}, dof), got {a.shape}")
        if n == 0:
            raise ValueError("JointTrajectory needs at least one sample")

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1])

    def __len__(self) -> int:
        return len(self.t_s)

    @staticmethod
    def concatenate(parts: list[JointTrajectory], label: str = "") -> JointTrajectory:
        """Join trajectories end to start (each must start where the previous one ended)."""
        if not parts:
            raise ValueError("nothing to concatenate")
        period = parts[0].period_s
        ts, qs, qds, qdds = [], [], [], []
        offset = 0.0
        for i, p in enumerate(parts):
            skip = 1 if i else 0  # the first sample of a part repeats the last one of the previous part
            ts.append(p.t_s[skip:] + offset)
            qs.append(p.q_rad[skip:])
            qds.append(p.qd_rad_s[skip:])
            qdds.append(p.qdd_rad_s2[skip:])
            offset += p.duration_s
        return JointTrajectory(
            np.concatenate(ts), np.concatenate(qs), np.concatenate(qds), np.concatenate(qdds), period, label
        )
