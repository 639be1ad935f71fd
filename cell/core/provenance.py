"""What produced a result: the versions recorded beside every run folder, checkpoint and calibration."""

from __future__ import annotations

import platform
from importlib import metadata

__all__ = ["PACKAGES", "versions"]

PACKAGES = ("cell", "torch", "numpy", "opencv-python-headless", "pin", "ruckig", "rerun-sdk", "mujoco",
            "transitions", "pymodbus", "pyyaml")


def versions(packages: tuple[str, ...] = PACKAGES) -> dict[str, str]:
    """Python, platform and the installed versions of `packages` ("not installed" where absent)."""
    out = {"python": platform.python_version(), "platform": platform.platform()}
    for name in packages:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out
