"""The simulated RGB-D camera on the tripod: MuJoCo renders, plus a RealSense-like depth model
(noise, quantisation, range limits, holes at depth edges and scattered dropouts)."""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

import numpy as np

from cell.core.errors import DeviceError
from drivers.base import Camera, Frame, Intrinsics
from drivers.context import sim_world_of
from drivers.sim.config import SimCameraConfig
from drivers.sim.render import intrinsics_from_fovy

if TYPE_CHECKING:
    from drivers.context import DriverContext
    from drivers.sim.world import SimWorld

__all__ = ["SimCamera", "apply_depth_model", "build_sim_camera", "intrinsics_from_fovy"]

log = logging.getLogger(__name__)


def apply_depth_model(depth_m: np.ndarray, cfg: SimCameraConfig, rng: np.random.Generator) -> np.ndarray:
    """Clean planar depth -> what a stereo depth camera reports: Gaussian noise, quantisation, NaN
    outside [min_range_m, max_range_m], at depth discontinuities and at `hole_fraction` random pixels.
    # (H, W) float32"""
    d = depth_m.astype(np.float32, copy=True)
    invalid = (d < cfg.min_range_m) | (d > cfg.max_range_m) | ~np.isfinite(d)
    if cfg.edge_holes:
        # A stereo matcher loses pixels where one view is occluded: both sides of a depth jump.
        jump = np.zeros(d.shape, bool)
        dx = np.abs(np.diff(d, axis=1)) > cfg.edge_jump_m
        dy = np.abs(np.diff(d, axis=0)) > cfg.edge_jump_m
        jump[:, 1:] |= dx
        jump[:, :-1] |= dx
        jump[1:, :] |= dy
        jump[:-1, :] |= dy
        invalid |= jump
    if cfg.hole_fraction > 0:
        invalid |= rng.random(d.shape, dtype=np.float32) < cfg.hole_fraction
    if cfg.depth_noise_std_m > 0:
        d += rng.standard_normal(d.shape, dtype=np.float32) * np.float32(cfg.depth_noise_std_m)
    if cfg.depth_unit_m > 0:
        d = np.round(d / np.float32(cfg.depth_unit_m)) * np.float32(cfg.depth_unit_m)
    d[invalid] = np.nan
    return d


class SimCamera(Camera):
    """The tripod camera of a `SimWorld`. `capture()` renders the current physics state; it does not
    advance time (the arm and gripper do), so the timestamp is the world's sim time."""

    name = "sim camera"

    def __init__(self, config: SimCameraConfig, world: SimWorld) -> None:
        self.config = config
        self.world = world
        self._connected = False
        self._captures = 0
        self._rng = np.random.default_rng(config.seed)
        self._intrinsics = intrinsics_from_fovy(config.width_px, config.height_px, config.fovy_deg)
        world.set_camera_fovy(config.fovy_deg)
        world.set_render_quality(config.shadows, config.antialias_samples)

    def connect(self) -> None:
        if not self._connected:
            self._connected = True
            self._captures = 0
            log.info("sim camera connected: %dx%d, fovy %.1f deg", self.config.width_px, self.config.height_px,
                     self.config.fovy_deg)

    def disconnect(self) -> None:
        self._connected = False

    @property
    def is_connected(self) -> bool:
        return self._connected

    @property
    def intrinsics(self) -> Intrinsics:
        self._require_connected()
        return self._intrinsics

    @property
    def T_world_camera(self) -> np.ndarray:
        """Ground-truth camera pose in the world (= robot base) frame, OpenCV convention. # (4, 4)"""
        return self.world.camera_pose()

    def capture(self, timeout_s: float | None = None) -> Frame:
        self._require_connected()
        index = self._captures
        self._captures += 1
        if index in self.config.fail_on_capture:
            raise DeviceError(
                f"sim camera: capture {index} timed out after {timeout_s if timeout_s is not None else 'the default'}"
                " s (fault injected by devices.camera.fail_on_capture)"
            )
        if self.config.drop_every and (index + 1) % self.config.drop_every == 0:
            raise DeviceError(
                f"sim camera: frame {index} dropped "
                f"(fault injected by devices.camera.drop_every = {self.config.drop_every})"
            )
        out = self.world.render(self.config.width_px, self.config.height_px, rgb=True, depth=True)
        if out.rgb is None or out.depth_m is None:
            raise DeviceError("sim camera: the renderer returned no colour or depth image")
        depth = apply_depth_model(out.depth_m, self.config, self._rng)
        return Frame(out.rgb, depth, self._intrinsics, out.timestamp_s)


def build_sim_camera(config: SimCameraConfig, context: DriverContext | None) -> SimCamera:
    """Construct (not connect) the camera of the cell's shared simulated world."""
    return SimCamera(config, sim_world_of(context))
