"""The perception room: the attention grasp network, its datasets, training, evaluation and `GraspDetector`.

`from perception import GraspDetector, Detection, GraspRect` is the surface the task room uses. The names
load on first use (a module `__getattr__`): importing `perception`, as loading a real cell's config does,
pulls in no torch; `GraspDetector` does.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__all__ = ["Detection", "GraspDetector", "GraspRect"]

# Public name -> the module that defines it.
_LAZY = {
    "Detection": "perception.grasp",
    "GraspRect": "perception.grasp",
    "GraspDetector": "perception.detector",
}

if TYPE_CHECKING:
    from perception.detector import GraspDetector
    from perception.grasp import Detection, GraspRect


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'perception' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
