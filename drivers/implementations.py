"""Imports every built-in driver module so that each registers itself (SDKs load lazily inside)."""

from drivers import aubo, gripper_modbus, realsense, sim  # noqa: F401
