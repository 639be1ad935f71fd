"""The simulated RGB-D camera on the tripod: MuJoCo renders the ideal pinhole view, the camera warps it
through its lens (Brown-Conrady distortion, reported in its intrinsics), adds colour sensor noise (read
and shot noise) and a RealSense-like depth model (noise, quantisation, range limits, holes at depth edges
and scattered dropouts). Depth stays aligned to colour: both pass through the same lens."""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
from dataclasses import dataclass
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

__all__ = ["LensWarp", "SimCamera", "apply_depth_model", "apply_rgb_noise", "build_sim_camera", "intrinsics_from_fovy",
           "lens_warp"]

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


def apply_rgb_noise(rgb: np.ndarray, cfg: SimCameraConfig, rng: np.random.Generator) -> np.ndarray:
    """Clean colour image -> what the sensor reads: Gaussian read noise of `rgb_read_noise_dn` plus shot
    noise of variance `rgb_shot_noise_gain_dn` * signal, rounded and saturated to 8 bits. # (H, W, 3) uint8

    The draws come from OpenCV's generator (a third of numpy's cost per frame), seeded from `rng` on
    every call, so a camera's frames are reproducible from its seed."""
    import cv2

    read, gain = cfg.rgb_read_noise_dn, cfg.rgb_shot_noise_gain_dn
    if read <= 0 and gain <= 0:
        return rgb
    sigma_of_level = np.sqrt(read * read + gain * np.arange(256)).astype(np.float32)  # (256,) DN
    noise = np.empty(rgb.shape, np.float32)
    cv2.setRNGSeed(int(rng.integers(2**31 - 1)))
    cv2.randn(noise, (0.0,) * 4, (1.0,) * 4)
    cv2.multiply(noise, cv2.LUT(rgb, sigma_of_level), dst=noise)  # sigma of each pixel's own level
    return cv2.add(rgb, noise, dtype=cv2.CV_8U)


def _distort(x: np.ndarray, y: np.ndarray, k: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Brown-Conrady (OpenCV's model) on normalised coordinates: ideal (x, y) -> distorted."""
    k1, k2, p1, p2, k3 = k
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    return (x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
            y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y)


def _undistort(xd: np.ndarray, yd: np.ndarray, k: tuple[float, ...], iterations: int = 8):
    """Inverse of `_distort` by Newton's method (quadratic convergence: a few steps reach 1e-12 for a
    lens that `SimCameraConfig` accepts). Returns ideal (x, y) and the largest residual."""
    k1, k2, p1, p2, k3 = k
    x, y = xd.copy(), yd.copy()
    for _ in range(iterations):
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dradial = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)  # d radial / d r2
        ex = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x) - xd
        ey = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y - yd
        jxx = radial + 2.0 * x * x * dradial + 2.0 * p1 * y + 6.0 * p2 * x
        jyy = radial + 2.0 * y * y * dradial + 6.0 * p1 * y + 2.0 * p2 * x
        jxy = 2.0 * x * y * dradial + 2.0 * p1 * x + 2.0 * p2 * y
        det = jxx * jyy - jxy * jxy
        x = x - (jyy * ex - jxy * ey) / det
        y = y - (jxx * ey - jxy * ex) / det
    ex, ey = _distort(x, y, k)
    return x, y, float(max(np.abs(ex - xd).max(), np.abs(ey - yd).max()))


@dataclass(frozen=True)
class LensWarp:
    """How a distorted image is made from an ideal render: render `render_size_px` through the pinhole
    `render_intrinsics` (the camera's focal lengths, `pad_px` more pixels on each side, so the lens never
    looks outside the render), then `cv2.remap` with these maps (output pixel -> render pixel)."""

    render_size_px: tuple[int, int]  # (width, height)
    render_intrinsics: Intrinsics
    pad_px: tuple[int, int]  # (x, y)
    map_u: np.ndarray  # (H, W) float32
    map_v: np.ndarray  # (H, W) float32


@functools.lru_cache(maxsize=8)
def lens_warp(pinhole: Intrinsics, distortion: tuple[float, ...]) -> LensWarp:
    """The warp of a camera with the `pinhole` intrinsics (its distortion ignored) and Brown-Conrady
    `distortion` (k1, k2, p1, p2, k3). Cached: cameras of one configuration share it, and a scene's
    intrinsics jitter is one new warp per scene."""
    K = pinhole
    width_px, height_px = K.width_px, K.height_px
    v, u = np.mgrid[0:height_px, 0:width_px].astype(np.float64)
    x, y, residual = _undistort((u - K.cx_px) / K.fx_px, (v - K.cy_px) / K.fy_px, tuple(distortion))
    if not residual < 1e-9:
        raise DeviceError(
            f"sim camera: the lens devices.camera.distortion = {list(distortion)} could not be inverted "
            f"(residual {residual:.2g}); use smaller coefficients"
        )
    src_u, src_v = x * K.fx_px + K.cx_px, y * K.fy_px + K.cy_px  # in the unpadded pinhole image
    # Margins so that every source pixel, and its bilinear neighbour, lies inside the render.
    pad_x = max(0, math.ceil(max(-src_u.min(), src_u.max() - (width_px - 1)))) + 1
    pad_y = max(0, math.ceil(max(-src_v.min(), src_v.max() - (height_px - 1)))) + 1
    size = (width_px + 2 * pad_x, height_px + 2 * pad_y)
    render = Intrinsics(size[0], size[1], K.fx_px, K.fy_px, K.cx_px + pad_x, K.cy_px + pad_y)
    return LensWarp(size, render, (pad_x, pad_y),
                    (src_u + pad_x).astype(np.float32), (src_v + pad_y).astype(np.float32))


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
        # Colour noise draws from its own stream, so the depth noise of a seed does not depend on it.
        self._rgb_rng = np.random.default_rng([config.seed, 1])
        self._distortion = tuple(float(c) for c in config.distortion)
        # Fails here, not at the first capture, when the lens cannot be inverted.
        if any(self._distortion):
            lens_warp(intrinsics_from_fovy(config.width_px, config.height_px, config.fovy_deg), self._distortion)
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
        """The intrinsics of the current scene (the world's intrinsics jitter, when it has one) with the
        lens's distortion: what each frame reports."""
        self._require_connected()
        return self._current_intrinsics()

    def _current_intrinsics(self) -> Intrinsics:
        return dataclasses.replace(self._pinhole(), distortion=self._distortion)

    def _pinhole(self) -> Intrinsics:
        """The world's pinhole intrinsics of the current scene at the camera's size (no distortion)."""
        return self.world.intrinsics(self.config.width_px, self.config.height_px)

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
        with self.world.lock:  # the scene, its intrinsics and its render together
            pinhole = self._pinhole()
            rgb, depth_m, timestamp_s = self._render(pinhole)
        depth = apply_depth_model(depth_m, self.config, self._rng)
        rgb = apply_rgb_noise(rgb, self.config, self._rgb_rng)
        return Frame(rgb, depth, dataclasses.replace(pinhole, distortion=self._distortion), timestamp_s)

    def _render(self, pinhole: Intrinsics) -> tuple[np.ndarray, np.ndarray, float]:
        """The clean colour (H, W, 3) and depth (H, W) images through the lens of this camera with the
        scene's `pinhole` intrinsics, and the sim time."""
        cfg = self.config
        warp = lens_warp(pinhole, self._distortion) if any(self._distortion) else None
        if warp is None:
            out = self.world.render(cfg.width_px, cfg.height_px, rgb=True, depth=True)
        else:
            # The padded render has the camera's focal lengths: a wider field for the same pixels.
            out = self.world.render(*warp.render_size_px, rgb=True, depth=True, intrinsics=warp.render_intrinsics)
        if out.rgb is None or out.depth_m is None:
            raise DeviceError("sim camera: the renderer returned no colour or depth image")
        if warp is None:
            return out.rgb, out.depth_m, out.timestamp_s
        import cv2  # only a camera with a lens to warp through needs OpenCV

        rgb = cv2.remap(out.rgb, warp.map_u, warp.map_v, cv2.INTER_LINEAR)
        # Nearest neighbour for depth: blending across an object's edge would invent surfaces in between.
        depth = cv2.remap(out.depth_m, warp.map_u, warp.map_v, cv2.INTER_NEAREST)
        return rgb, depth, out.timestamp_s


def build_sim_camera(config: SimCameraConfig, context: DriverContext | None) -> SimCamera:
    """Construct (not connect) the camera of the cell's shared simulated world."""
    return SimCamera(config, sim_world_of(context))
