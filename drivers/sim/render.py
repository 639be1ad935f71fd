"""Offscreen rendering of the tripod camera: colour and depth from one pass, per-pixel geom ids from a
second (segmentation) pass, in an OpenGL context of its own.

The backend is `MUJOCO_GL`'s choice first, then EGL, then OSMesa, so a headless machine renders without
a display. `SimWorld` owns one renderer per image size and calls it under its lock.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from cell.core.errors import DeviceError
from drivers.base import Intrinsics
from drivers.sim._mujoco import load_mujoco
from drivers.sim.mjcf import HIDDEN_GROUP

if TYPE_CHECKING:
    import mujoco

__all__ = ["OffscreenRenderer", "RenderOutput", "SceneMasks", "intrinsics_from_fovy"]

log = logging.getLogger(__name__)

_MAX_GEOMS = 2000  # of one abstract scene: the cell with a crowded table stays well below


@dataclass(frozen=True)
class SceneMasks:
    """Ground-truth segmentation of one view (scoring and dataset generation only)."""

    instance_id: np.ndarray  # (H, W) int32: 0 = background, k = 1 + index of the object in the scene
    class_id: np.ndarray  # (H, W) uint8: index into OBJECT_CLASSES, 0 = background
    instance_names: tuple[str, ...]  # instance_names[k] names instance k; [0] == "background"


@dataclass(frozen=True)
class RenderOutput:
    """What one render of the tripod camera gave; depth is clean (the camera adds sensor effects)."""

    rgb: np.ndarray | None  # (H, W, 3) uint8
    depth_m: np.ndarray | None  # (H, W) float32, planar depth along the optical axis
    masks: SceneMasks | None
    timestamp_s: float


def intrinsics_from_fovy(width_px: int, height_px: int, fovy_deg: float) -> Intrinsics:
    """Pinhole intrinsics of a MuJoCo camera: square pixels, principal point at the image centre in the
    OpenCV convention (pixel centres at integer coordinates)."""
    fy = (height_px / 2.0) / math.tan(math.radians(fovy_deg) / 2.0)
    return Intrinsics(width_px, height_px, fy, fy, (width_px - 1) / 2.0, (height_px - 1) / 2.0)


def _gl_context(width_px: int, height_px: int) -> Any:
    """An offscreen OpenGL context: MUJOCO_GL's choice first, then EGL, then OSMesa."""
    wanted = os.environ.get("MUJOCO_GL", "egl").lower().strip()
    order = [wanted] + [b for b in ("egl", "osmesa") if b != wanted]
    errors = []
    for backend in order:
        try:
            if backend == "egl":
                from mujoco.egl import GLContext
            elif backend == "osmesa":
                from mujoco.osmesa import GLContext
            elif backend == "glfw":
                from mujoco.glfw import GLContext
            else:
                continue
            ctx = GLContext(width_px, height_px)
            log.debug("sim renderer uses the %s OpenGL backend", backend)
            return ctx
        except Exception as e:  # each backend fails in its own way (ImportError, RuntimeError, OSError)
            errors.append(f"{backend}: {e}")
    raise DeviceError(
        "no OpenGL backend for offscreen rendering (" + "; ".join(errors) + "); install Mesa EGL (libegl1) "
        "and set MUJOCO_GL=egl, or libosmesa6 and MUJOCO_GL=osmesa"
    )


class OffscreenRenderer:
    """RGB and depth from one pass, segmentation from a second; usable from any thread (the caller
    holds the world's lock, and the GL context is made current only for the duration of a call)."""

    def __init__(
        self, model: mujoco.MjModel, width_px: int, height_px: int, camera_id: int,
        texture_keys: dict[int, Any] | None = None,
    ) -> None:
        """`texture_keys`: what each texture of `model` holds (see `sync`); the context starts with them."""
        mujoco = load_mujoco()
        self.texture_keys: dict[int, Any] = dict(texture_keys or {})
        self.width_px, self.height_px = width_px, height_px
        self._gl = _gl_context(width_px, height_px)
        with self._current():
            self._con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100)
            mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._con)
            self._con.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self._scene = mujoco.MjvScene(model, maxgeom=_MAX_GEOMS)
        self._opt = mujoco.MjvOption()
        self._opt.geomgroup[HIDDEN_GROUP] = 0
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._cam.fixedcamid = camera_id
        self._rect = mujoco.MjrRect(0, 0, width_px, height_px)
        near = model.vis.map.znear * model.stat.extent
        far = model.vis.map.zfar * model.stat.extent
        # Undo the (reversed-z) perspective projection, in the precision OpenGL used.
        zf, zn = np.float32(far), np.float32(near)
        c = -(zf + zn) / (zf - zn)
        d = -(np.float32(2) * zf * zn) / (zf - zn)
        self._c = float(np.float32(-0.5) * c - np.float32(0.5))
        self._d = float(np.float32(-0.5) * d)
        self._rgb = np.empty((height_px, width_px, 3), np.uint8)
        self._depth = np.empty((height_px, width_px), np.float32)
        self._seg = np.empty((height_px, width_px, 3), np.uint8)

    def rebind(self, model: mujoco.MjModel, texture_keys: dict[int, Any]) -> None:
        """Render `model` (a recompiled cell with the same texture and mesh layout) from now on: a new
        abstract scene, the context's copy of the materials refreshed, the textures synced; the OpenGL
        context and its buffers are kept (making them again is the slow part)."""
        mujoco = load_mujoco()
        self._scene = mujoco.MjvScene(model, maxgeom=_MAX_GEOMS)
        self.sync(model, texture_keys)

    def sync(self, model: mujoco.MjModel, texture_keys: dict[int, Any]) -> None:
        """Bring the context up to `model`'s materials and textures: `texture_keys` names what each
        texture of `model.tex_data` holds; those this context holds otherwise are uploaded."""
        mujoco = load_mujoco()
        n = model.nmat
        con = self._con
        con.mat_texid[: n * model.mat_texid.shape[1]] = model.mat_texid.reshape(-1)
        con.mat_texuniform[:n] = model.mat_texuniform
        con.mat_texrepeat[: 2 * n] = model.mat_texrepeat.reshape(-1)
        stale = [t for t, key in texture_keys.items() if self.texture_keys.get(t) != key]
        if stale:
            with self._current():
                for t in stale:
                    mujoco.mjr_uploadTexture(model, con, int(t))
                    self.texture_keys[t] = texture_keys[t]

    def _current(self) -> Any:
        if hasattr(self._gl, "as_current"):
            return self._gl.as_current()
        self._gl.make_current()
        return contextlib.nullcontext()

    def render(
        self, model: mujoco.MjModel, data: mujoco.MjData, rgb: bool, depth: bool, seg: bool
    ) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None]:
        """(rgb (H, W, 3) uint8, depth (H, W) float32 metres, geom id per pixel (H, W) int32, -1 = none)."""
        mujoco = load_mujoco()
        mujoco.mjv_updateScene(model, data, self._opt, None, self._cam, mujoco.mjtCatBit.mjCAT_ALL, self._scene)
        out_rgb = out_depth = out_geom = None
        with self._current():
            if rgb or depth:
                mujoco.mjr_render(self._rect, self._scene, self._con)
                mujoco.mjr_readPixels(self._rgb if rgb else None, self._depth if depth else None, self._rect, self._con)
                if rgb:
                    out_rgb = np.flipud(self._rgb).copy()
                if depth:
                    z = self._depth.astype(np.float64)
                    out_depth = np.flipud((self._d / (z + self._c)).astype(np.float32)).copy()
            if seg:
                flags = self._scene.flags
                old_seg, old_id = flags[mujoco.mjtRndFlag.mjRND_SEGMENT], flags[mujoco.mjtRndFlag.mjRND_IDCOLOR]
                flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = 1
                flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 1
                try:
                    mujoco.mjr_render(self._rect, self._scene, self._con)
                    mujoco.mjr_readPixels(self._seg, None, self._rect, self._con)
                finally:
                    flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = old_seg
                    flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = old_id
                s = self._seg.astype(np.int32)
                segid = np.flipud(s[..., 0] | (s[..., 1] << 8) | (s[..., 2] << 16))
                n = self._scene.ngeom
                lut = np.full(n + 1, -1, np.int32)  # segment id 0 = nothing drawn
                for g in self._scene.geoms[:n]:
                    if g.segid >= 0 and g.objtype == mujoco.mjtObj.mjOBJ_GEOM:
                        lut[g.segid + 1] = g.objid
                out_geom = lut[np.clip(segid, 0, n)]
        return out_rgb, out_depth, out_geom

    def close(self) -> None:
        if self._gl is None:
            return
        with self._current():
            self._con.free()
        self._gl.free()
        self._gl = None
