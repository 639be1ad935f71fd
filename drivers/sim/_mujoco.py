"""MuJoCo, imported when a simulated world is first built, never when `drivers.sim` is.

MuJoCo picks its OpenGL backend from `MUJOCO_GL` when it is first imported. So the simulator chooses
headless EGL just before that first import, unless the caller (the CLI, the tests, the user's shell)
has chosen already; importing the package leaves the environment alone, and a real cell never loads
MuJoCo at all.
"""

from __future__ import annotations

import os
import sys
from types import ModuleType

__all__ = ["load_mujoco"]


def load_mujoco() -> ModuleType:
    """The `mujoco` module, imported on first use with `MUJOCO_GL` defaulting to `egl`."""
    if "mujoco" not in sys.modules:
        os.environ.setdefault("MUJOCO_GL", "egl")
    import mujoco

    return mujoco
