"""The task room's config section: what `cell run` grasps, how often, and its limits."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar, Literal

from cell.core.validate import ConfigSection

__all__ = ["TaskConfig"]


@dataclass(frozen=True)
class TaskConfig(ConfigSection):
    SECTION: ClassVar[str] = "task"

    target: str = "cup"
    trials: int = field(default=10, metadata={"min": 1, "max": 100000})
    scene: Literal["single", "multi"] = "single"
    seed: int = 0
    grasp_force: float = field(default=0.6, metadata={"gt": 0.0, "max": 1.0})
    max_attempts: int = field(default=2, metadata={"min": 1, "max": 10})
    state_timeout_s: float = field(default=60.0, metadata={"gt": 0.0})
