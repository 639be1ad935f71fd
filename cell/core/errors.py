"""The exception tree of the project.

Every error a user can cause derives from `CellError`; the CLI turns any of them into one line on
stderr and a non-zero exit. This module imports nothing, so every room (drivers, calibration,
perception, tasks) may import it without pulling in the rest of `cell`.
"""

__all__ = [
    "CalibrationError",
    "CellError",
    "ConfigError",
    "DeviceError",
    "DeviceNotConnectedError",
    "PerceptionError",
    "PlanningError",
    "SafetyError",
]


class CellError(Exception):
    """Root of all errors raised on purpose by the project."""


class ConfigError(CellError):
    """A configuration file or override is missing, malformed or out of range."""


class DeviceError(CellError):
    """A device failed, timed out, faulted or refused a command."""


class DeviceNotConnectedError(DeviceError):
    """A device method was called before `connect()`."""


class SafetyError(DeviceError):
    """A command was refused before reaching hardware because it violates the safety envelope."""


class CalibrationError(CellError):
    """A calibration could not be computed, loaded or trusted."""


class PlanningError(CellError):
    """No valid IK solution or collision-free motion exists for a request."""


class PerceptionError(CellError):
    """The network, a checkpoint or a dataset is unusable."""
