"""The simulated cell: one MuJoCo model of the table, the robot (built from its description), the tripod
camera and the Table V objects, stepped and rendered under one lock.

One `SimWorld` is shared by the simulated camera, arm and gripper of a cell: the roof's wiring builds it
before any device and hands it to their factories in the `DriverContext`. The MJCF text comes from
`drivers.sim.mjcf`, images from `drivers.sim.render`; MuJoCo itself is imported when the first world is
built (`drivers.sim._mujoco`).

A scene of other objects than the model holds (family instances, clutter) recompiles the model on
`reset` (about 15 ms): the robot's state and every setting the devices made (servo gains, pad
friction, field of view, force limit, render quality, tints) carry over, and the renderers keep their
OpenGL contexts (`OffscreenRenderer.rebind`). A scene of the same objects, as with the fixed models,
only moves bodies. Randomised looks (table texture, lights, camera jitter) are written into the compiled
model, no recompilation needed.
"""

from __future__ import annotations

import logging
import threading
from typing import TYPE_CHECKING

import numpy as np

from cell.core.errors import ConfigError, DeviceError
from drivers.base import Intrinsics
from drivers.sim._mujoco import load_mujoco
from drivers.sim.config import SimArmConfig, SimWorldSpec, camera_pose
from drivers.sim.looks import LIGHT_SLOTS, jittered_camera_pose
from drivers.sim.mjcf import (
    CAMERA_NAME,
    CLUTTER_PREFIX,
    GRIPPER_ACTUATOR,
    GRIPPER_TENDON,
    OBJECT_PREFIX,
    OBJECT_TEXTURE_PX,
    PAD_LEFT,
    PAD_RIGHT,
    PARK_ORIGIN_M,
    PARK_SPACING_M,
    TABLE_TEXTURE_PX,
    TCP_SITE,
    FlangeBoard,
    build_mjcf,
    quat_from_matrix,
    texture_name,
)
from drivers.sim.objects import OBJECT_CLASSES, OBJECT_NAMES, OBJECTS, ObjectModel
from drivers.sim.render import OffscreenRenderer, RenderOutput, SceneMasks, intrinsics_from_fovy

if TYPE_CHECKING:
    from cell.robot.description import RobotDescription
    from drivers.sim.looks import SceneLooks
    from drivers.sim.scene import Scene

__all__ = ["GRIPPER_CLOSE_OVERTRAVEL_M", "FlangeBoard", "RenderOutput", "SceneMasks", "SimWorld"]

log = logging.getLogger(__name__)

# The gripper servo drives the tendon (mean finger travel); its target during close() lies this far
# beyond fully closed so that the force limit, not the position error, sets the squeeze.
GRIPPER_CLOSE_OVERTRAVEL_M = 0.03
_CLUTTER_BODY = -2  # `_body_object` of a clutter body (objects: their class index - 1; others: -1)


class SimWorld:
    """The MuJoCo cell. All methods are thread-safe (one re-entrant lock around physics and rendering)."""

    def __init__(
        self, description: RobotDescription, spec: SimWorldSpec | None = None, board: FlangeBoard | None = None
    ) -> None:
        load_mujoco()
        self.description = description
        self.spec = spec or SimWorldSpec()
        self.board = board
        self.lock = threading.RLock()
        self._arm_defaults = SimArmConfig()
        # What the devices set on the model, kept to set again on a recompiled one.
        self._arm_cfg: SimArmConfig | None = None
        self._pad_friction: float | None = None
        self._fovy_deg: float | None = None
        self._shadows = True
        self._offsamples: int | None = None
        self._grip_force_limit: tuple[float, float] | None = None
        self._tints: dict[str, np.ndarray] = {}
        self._renderers: dict[tuple[int, int], OffscreenRenderer] = {}
        # The bodies the model is built with: one model per class, the clutter of the current scene.
        self._models: dict[str, ObjectModel] = dict(OBJECTS)
        self._clutter: tuple[ObjectModel, ...] = ()
        self._looks: SceneLooks | None = None
        self._T_world_camera = camera_pose(self.spec)
        self._intrinsics_jitter: tuple[float, float, float, float] | None = None
        self._scene: Scene | None = None
        self._active: tuple[str, ...] = ()
        self.model = self.data = None
        self._compile()
        mujoco = load_mujoco()
        with self.lock:
            for name in OBJECTS:
                self._park(name)
            self._teleport_arm(np.asarray(self.spec.initial_arm_q_rad, float))
            self.set_gripper_target(self.finger_travel_m)
            self.data.qpos[self._finger_qpos] = self.finger_travel_m
            mujoco.mj_forward(self.model, self.data)
        m = self.model
        log.info("sim world built: %d bodies, %d geoms, timestep %.4f s", m.nbody, m.ngeom, m.opt.timestep)

    # -------------------------------------------------------------------------- building the model

    def _compile(self) -> None:
        """(Re)build the model for `_models` and `_clutter`, carrying the robot's state, the devices'
        settings and the renderers over to it."""
        mujoco = load_mujoco()
        xml = build_mjcf(self.description, self.spec, self._arm_defaults, self.board, self._models, self._clutter)
        try:
            model = mujoco.MjModel.from_xml_string(xml)
        except ValueError as e:
            raise ConfigError(f"the sim model does not compile: {e}") from None
        data = mujoco.MjData(model)
        old = self.data
        self.xml, self.model, self.data = xml, model, data
        self._bind()
        if old is not None:
            # The robot's joints come first in the model (the objects' free joints after them).
            nq, nv = self._robot_nq, self._robot_nv
            data.qpos[:nq], data.qvel[:nv] = old.qpos[:nq], old.qvel[:nv]
            data.ctrl[:], data.act[:], data.time = old.ctrl, old.act, old.time
        self._tex_keys: dict[int, object] = {t: ("compiled", t) for t in range(model.ntex)}
        self._write_textures()
        self._defaults = self._read_look_defaults()
        self._apply_device_settings()
        for r in self._renderers.values():
            r.rebind(model, self._tex_keys)

    def _bind(self) -> None:
        """Look up the ids `SimWorld` uses in the current model."""
        mujoco = load_mujoco()
        m = self.model
        obj = mujoco.mjtObj
        self._camera_id = mujoco.mj_name2id(m, obj.mjOBJ_CAMERA, CAMERA_NAME)
        desc = self.description
        jid = [mujoco.mj_name2id(m, obj.mjOBJ_JOINT, n) for n in desc.arm_joints]
        self._arm_qpos = np.array([m.jnt_qposadr[j] for j in jid])
        self._arm_dof = np.array([m.jnt_dofadr[j] for j in jid])
        self._arm_act = np.array([mujoco.mj_name2id(m, obj.mjOBJ_ACTUATOR, "servo/" + n) for n in desc.arm_joints])
        self.arm_lower_rad = np.array([m.jnt_range[j, 0] for j in jid])
        self.arm_upper_rad = np.array([m.jnt_range[j, 1] for j in jid])
        self._kp = np.array(self._arm_defaults.kp_nm_per_rad)
        self._kv = np.array(self._arm_defaults.kv_nms_per_rad)
        self._grip_act = mujoco.mj_name2id(m, obj.mjOBJ_ACTUATOR, GRIPPER_ACTUATOR)
        self._grip_tendon = mujoco.mj_name2id(m, obj.mjOBJ_TENDON, GRIPPER_TENDON)
        fingers = [j for j in desc.joints if j.type == "prismatic"]
        self._finger_qpos = np.array([m.jnt_qposadr[mujoco.mj_name2id(m, obj.mjOBJ_JOINT, j.name)] for j in fingers])
        self.finger_travel_m = float(max(j.upper for j in fingers))  # each finger, 0 = closed
        self._pad_left = mujoco.mj_name2id(m, obj.mjOBJ_GEOM, PAD_LEFT)
        self._pad_right = mujoco.mj_name2id(m, obj.mjOBJ_GEOM, PAD_RIGHT)
        self._tcp_site = mujoco.mj_name2id(m, obj.mjOBJ_SITE, TCP_SITE)
        self._robot_bodies = {mujoco.mj_name2id(m, obj.mjOBJ_BODY, lk.name) for lk in desc.links} - {-1}

        self._obj_body: dict[str, int] = {}
        self._obj_qpos: dict[str, int] = {}
        self._obj_dof: dict[str, int] = {}
        self._obj_geoms: dict[str, np.ndarray] = {}
        self._body_object = np.full(m.nbody, -1, np.int32)  # body id -> index into OBJECT_NAMES
        bodies = [(name, OBJECT_PREFIX + name) for name in OBJECT_NAMES]
        bodies += [(c.name, f"{CLUTTER_PREFIX}{k}") for k, c in enumerate(self._clutter)]
        for k, (name, body) in enumerate(bodies):
            b = mujoco.mj_name2id(m, obj.mjOBJ_BODY, body)
            j = m.body_jntadr[b]
            self._obj_body[name] = b
            self._obj_qpos[name] = int(m.jnt_qposadr[j])
            self._obj_dof[name] = int(m.jnt_dofadr[j])
            self._obj_geoms[name] = np.arange(m.body_geomadr[b], m.body_geomadr[b] + m.body_geomnum[b])
            self._body_object[b] = k if k < len(OBJECT_NAMES) else _CLUTTER_BODY
        first = min(self._obj_qpos.values())
        self._robot_nq = first
        self._robot_nv = min(self._obj_dof.values())
        self._geom_contype = m.geom_contype.copy()
        self._geom_conaffinity = m.geom_conaffinity.copy()
        # The broad phase also filters by per-body masks (the union of the body's geoms).
        self._body_contype = m.body_contype.copy()
        self._body_conaffinity = m.body_conaffinity.copy()
        self._geom_class = np.zeros(m.ngeom + 1, np.uint8)  # index -1 (last) = no geom; clutter = 0
        self._geom_instance = np.zeros(m.ngeom + 1, np.int32)
        for name in OBJECT_NAMES:
            self._geom_class[self._obj_geoms[name]] = OBJECT_CLASSES.index(name)
        self._casts_shadow = m.light_castshadow.copy().astype(bool)
        self._lights = [mujoco.mj_name2id(m, obj.mjOBJ_LIGHT, n) for n in LIGHT_SLOTS]
        self._table_tex = mujoco.mj_name2id(m, obj.mjOBJ_TEXTURE, "table")
        self._table_mat = mujoco.mj_name2id(m, obj.mjOBJ_MATERIAL, "table")
        self._rgba0 = (m.geom_rgba.copy(), m.mat_rgba.copy())

    def _texture_view(self, tex_id: int) -> np.ndarray:
        """The pixels of texture `tex_id` in the model, as a writable (H, W, channels) view."""
        m = self.model
        h, w, c = int(m.tex_height[tex_id]), int(m.tex_width[tex_id]), int(m.tex_nchannel[tex_id])
        adr = int(m.tex_adr[tex_id])
        return m.tex_data[adr : adr + h * w * c].reshape(h, w, c)

    def _write_textures(self) -> None:
        """The board's print and the objects' own textures, into their slots of the compiled model."""
        mujoco = load_mujoco()
        m = self.model
        if self.board is not None:
            tex = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_TEXTURE, "calibration_board")
            view = self._texture_view(tex)
            view[:] = self.board.texture[..., None]
            self._tex_keys[tex] = ("board", id(self.board))
        for obj in (*(self._models[n] for n in OBJECT_NAMES), *self._clutter):
            for i, tex in enumerate(obj.textures):
                t = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_TEXTURE, texture_name(obj.name, i))
                self._texture_view(t)[:] = tex.pixels(OBJECT_TEXTURE_PX)[..., : m.tex_nchannel[t]]
                self._tex_keys[t] = ("object", tex)

    def _read_look_defaults(self) -> dict[str, np.ndarray]:
        """The cell's own table, lights and camera, as compiled (what a scene without looks shows)."""
        m, lt, mat = self.model, self._lights, self._table_mat
        return {
            "table_tex": self._texture_view(self._table_tex).copy(),
            "table_mat": np.concatenate(
                [m.mat_texrepeat[mat], [m.mat_texuniform[mat], m.mat_specular[mat], m.mat_shininess[mat]]]
            ),
            "table_rgba": m.mat_rgba[mat].copy(),
            "light_active": m.light_active[lt].copy(),
            "light_pos": m.light_pos[lt].copy(),
            "light_dir": m.light_dir[lt].copy(),
            "light_diffuse": m.light_diffuse[lt].copy(),
            "light_specular": m.light_specular[lt].copy(),
            "light_castshadow": m.light_castshadow[lt].copy().astype(bool),
            "ambient": np.array(m.vis.headlight.ambient),
            "cam_pos": m.cam_pos[self._camera_id].copy(),
            "cam_quat": m.cam_quat[self._camera_id].copy(),
        }

    def _apply_device_settings(self) -> None:
        m = self.model
        if self._arm_cfg is not None:
            self._configure_arm_model(self._arm_cfg)
        if self._pad_friction is not None:
            for g in (self._pad_left, self._pad_right):
                m.geom_friction[g, 0] = self._pad_friction
        if self._fovy_deg is not None:
            m.cam_fovy[self._camera_id] = self._fovy_deg
        m.light_castshadow[:] = self._casts_shadow & self._shadows
        if self._offsamples is not None:
            m.vis.quality.offsamples = self._offsamples
        if self._grip_force_limit is not None:
            m.actuator_forcerange[self._grip_act] = self._grip_force_limit
        for name in self._tints:
            self._apply_tint(name)

    # ------------------------------------------------------------------ configuration by the devices

    def configure_arm(self, cfg: SimArmConfig) -> None:
        """Apply the arm's servo gains, torque limits and armature (called by `SimArm`)."""
        with self.lock:
            self._arm_cfg = cfg
            self._configure_arm_model(cfg)

    def _configure_arm_model(self, cfg: SimArmConfig) -> None:
        mujoco = load_mujoco()
        m = self.model
        self._kp = np.array(cfg.kp_nm_per_rad, float)
        self._kv = np.array(cfg.kv_nms_per_rad, float)
        for i, a in enumerate(self._arm_act):
            m.actuator_gainprm[a, 0] = self._kp[i]
            m.actuator_biasprm[a, 1] = -self._kp[i]
            m.actuator_biasprm[a, 2] = -self._kv[i]
            m.actuator_forcerange[a] = (-cfg.max_torque_nm[i], cfg.max_torque_nm[i])
        m.dof_armature[self._arm_dof] = cfg.armature_kgm2
        # mj_setConst refreshes the constants that depend on armature (constraint scaling); it works
        # on qpos0 and rebuilds the bodies' collision masks, so the state and masks are kept around it.
        d = self.data
        saved = (d.qpos.copy(), d.qvel.copy(), d.act.copy(), d.ctrl.copy(), d.time)
        body_masks = (m.body_contype.copy(), m.body_conaffinity.copy())
        mujoco.mj_setConst(m, d)
        d.qpos[:], d.qvel[:], d.act[:], d.ctrl[:], d.time = saved
        m.body_contype[:], m.body_conaffinity[:] = body_masks
        mujoco.mj_forward(m, d)

    def set_pad_friction(self, friction: float) -> None:
        """Sliding friction of both finger pads (they win every contact by priority)."""
        with self.lock:
            self._pad_friction = float(friction)
            for g in (self._pad_left, self._pad_right):
                self.model.geom_friction[g, 0] = friction

    def set_camera_fovy(self, fovy_deg: float) -> None:
        with self.lock:
            self._fovy_deg = float(fovy_deg)
            self.model.cam_fovy[self._camera_id] = fovy_deg

    def set_render_quality(self, shadows: bool, antialias_samples: int) -> None:
        """Shadows of the lights that cast them in the model, and multisampling; a change rebuilds the
        renderers."""
        m = self.model
        with self.lock:
            self._shadows, self._offsamples = bool(shadows), int(antialias_samples)
            cast = self._casts_shadow & bool(shadows)
            if np.any(m.light_castshadow != cast) or m.vis.quality.offsamples != antialias_samples:
                m.light_castshadow[:] = cast
                m.vis.quality.offsamples = antialias_samples
                self.close()

    # ------------------------------------------------------------------------------ scene and state

    @property
    def time_s(self) -> float:
        """Simulated time since the world was built; monotonic across `reset`."""
        return float(self.data.time)

    @property
    def scene(self) -> Scene | None:
        return self._scene

    def object_model(self, name: str) -> ObjectModel:
        """The model object `name` is in this world now: the scene's family instance, or the fixed
        model (whose grasp frames are the ground truth for this object)."""
        if name not in self._models:
            raise ConfigError(f"unknown sim object {name!r}; one of {', '.join(OBJECTS)}")
        return self._models[name]

    def object_models(self) -> dict[str, ObjectModel]:
        """The models of the current scene's objects, by name (the order of `object_poses`)."""
        return {name: self._models[name] for name in self._active}

    def _park(self, name: str) -> None:
        m, d = self.model, self.data
        k = OBJECT_NAMES.index(name)
        adr, dof = self._obj_qpos[name], self._obj_dof[name]
        d.qpos[adr : adr + 3] = PARK_ORIGIN_M + (k * PARK_SPACING_M, 0.0, 0.0)
        d.qpos[adr + 3 : adr + 7] = (1.0, 0.0, 0.0, 0.0)
        d.qvel[dof : dof + 6] = 0.0
        geoms = self._obj_geoms[name]
        m.geom_contype[geoms] = 0
        m.geom_conaffinity[geoms] = 0
        b = self._obj_body[name]
        m.body_contype[b] = 0
        m.body_conaffinity[b] = 0
        m.body_gravcomp[b] = 1.0

    def _place(self, name: str, T_world_object: np.ndarray) -> None:
        m, d = self.model, self.data
        adr, dof = self._obj_qpos[name], self._obj_dof[name]
        d.qpos[adr : adr + 3] = T_world_object[:3, 3]
        d.qpos[adr + 3 : adr + 7] = quat_from_matrix(T_world_object[:3, :3])
        d.qvel[dof : dof + 6] = 0.0
        geoms = self._obj_geoms[name]
        m.geom_contype[geoms] = self._geom_contype[geoms]
        m.geom_conaffinity[geoms] = self._geom_conaffinity[geoms]
        b = self._obj_body[name]
        m.body_contype[b] = self._body_contype[b]
        m.body_conaffinity[b] = self._body_conaffinity[b]
        m.body_gravcomp[b] = 0.0

    def reset(self, scene: Scene, arm_q_rad: np.ndarray | None = None, settle_s: float | None = None) -> None:
        """Put `scene`'s objects (and clutter) on the table, all others parked, in the scene's looks;
        optionally move the arm to `arm_q_rad` at once, then let physics settle for `settle_s`
        (spec.settle_s when None). Objects other than the model's recompile it first."""
        mujoco = load_mujoco()
        names = [p.name for p in scene.objects]
        if len(set(names)) != len(names):
            raise ConfigError(f"a sim scene holds each object at most once, got {names}")
        for n in names:
            if n not in OBJECTS:
                raise ConfigError(f"unknown sim object {n!r}; one of {', '.join(OBJECTS)}")
        with self.lock:
            wanted = dict(self._models)
            for p in scene.objects:
                wanted[p.name] = p.object
            clutter = tuple(c.object for c in scene.clutter)
            if any(wanted[n].key != self._models[n].key or not wanted[n].key for n in names) or [
                c.key for c in clutter
            ] != [c.key for c in self._clutter]:
                self._models, self._clutter = wanted, clutter
                self._compile()
            self._apply_looks(scene.looks)
            for name in OBJECTS:
                self._park(name)
            for p in (*scene.objects, *scene.clutter):
                self._place(p.name, np.asarray(p.T_world_object, float))
            self._geom_instance[:] = 0
            for k, name in enumerate((*names, *(c.name for c in clutter)), start=1):
                self._geom_instance[self._obj_geoms[name]] = k
            self._active = tuple(names)
            self._scene = scene
            if arm_q_rad is not None:
                self._teleport_arm(np.asarray(arm_q_rad, float))
            self.data.qacc_warmstart[:] = 0.0
            mujoco.mj_forward(self.model, self.data)
            settle = self.spec.settle_s if settle_s is None else settle_s
            self.step(round(settle / self.model.opt.timestep))

    def _apply_looks(self, looks: SceneLooks | None) -> None:
        """Write a scene's table, lights and camera into the model (None fields: the cell's own)."""
        m, dflt = self.model, self._defaults
        previous = self._looks
        self._looks = looks
        table = looks.table if looks is not None else None
        mat = self._table_mat
        if table is not None:
            view = self._texture_view(self._table_tex)
            view[:] = table.pixels(TABLE_TEXTURE_PX)[..., : view.shape[2]]
            m.mat_texrepeat[mat] = (1.0 / looks.table_tile_m, 1.0 / looks.table_tile_m)
            m.mat_texuniform[mat] = 1
            m.mat_specular[mat], m.mat_shininess[mat] = looks.table_specular, looks.table_shininess
            m.mat_rgba[mat] = (1.0, 1.0, 1.0, 1.0)
            self._tex_keys[self._table_tex] = ("table", table)
        elif previous is not None and previous.table is not None:
            self._texture_view(self._table_tex)[:] = dflt["table_tex"]
            t = dflt["table_mat"]
            m.mat_texrepeat[mat], m.mat_texuniform[mat] = t[:2], int(t[2])
            m.mat_specular[mat], m.mat_shininess[mat] = t[3], t[4]
            m.mat_rgba[mat] = dflt["table_rgba"]
            self._tex_keys[self._table_tex] = ("compiled", self._table_tex)
        for r in self._renderers.values():
            r.sync(m, self._tex_keys)  # the table's pixels and material, into every context
        lt = self._lights
        lights = looks.lights if looks is not None else None
        if lights is not None:
            for i, light in zip(lt, lights, strict=True):
                m.light_active[i] = light.active
                m.light_pos[i], m.light_dir[i] = light.pos_m, light.dir
                m.light_diffuse[i], m.light_specular[i] = light.diffuse, light.specular
                self._casts_shadow[i] = light.castshadow
            m.vis.headlight.ambient = looks.ambient
        else:
            m.light_active[lt] = dflt["light_active"]
            m.light_pos[lt], m.light_dir[lt] = dflt["light_pos"], dflt["light_dir"]
            m.light_diffuse[lt], m.light_specular[lt] = dflt["light_diffuse"], dflt["light_specular"]
            self._casts_shadow[lt] = dflt["light_castshadow"]
            m.vis.headlight.ambient = dflt["ambient"]
        m.light_castshadow[:] = self._casts_shadow & self._shadows
        jitter = looks.camera_jitter if looks is not None else None
        c = self._camera_id
        if jitter is not None:
            T = jittered_camera_pose(camera_pose(self.spec), jitter)
            m.cam_pos[c] = T[:3, 3]
            m.cam_quat[c] = quat_from_matrix(T[:3, :3] @ np.diag([1.0, -1.0, -1.0]))  # MuJoCo: -z forward
            self._T_world_camera = T
        else:
            m.cam_pos[c], m.cam_quat[c] = dflt["cam_pos"], dflt["cam_quat"]
            self._T_world_camera = camera_pose(self.spec)
        self._intrinsics_jitter = looks.intrinsics_jitter if looks is not None else None

    def step(self, n: int = 1) -> None:
        """Advance physics by `n` timesteps with the current actuator targets."""
        mujoco = load_mujoco()
        if n <= 0:
            return
        with self.lock:
            mujoco.mj_step(self.model, self.data, nstep=n)

    def set_object_tint(self, name: str, rgb_scale: tuple[float, float, float]) -> None:
        """Multiply an object's colours by `rgb_scale` (relative to its own; (1, 1, 1) restores them).
        The tint stays with the object's class through resets, a recompiled model included."""
        if name not in OBJECTS:
            raise ConfigError(f"unknown sim object {name!r}; one of {', '.join(OBJECTS)}")
        with self.lock:
            self._tints[name] = np.asarray(rgb_scale, float)
            self._apply_tint(name)

    def _apply_tint(self, name: str) -> None:
        m = self.model
        geom0, mat0 = self._rgba0
        scale = self._tints[name]
        for g in self._obj_geoms[name]:
            mat = m.geom_matid[g]
            if mat >= 0:
                m.mat_rgba[mat, :3] = np.clip(mat0[mat, :3] * scale, 0.0, 1.0)
            m.geom_rgba[g, :3] = np.clip(geom0[g, :3] * scale, 0.0, 1.0)

    def object_poses(self) -> dict[str, np.ndarray]:
        """T_world_object of every object of the current scene (not the clutter). {name: (4, 4)}"""
        with self.lock:
            out = {}
            for name in self._active:
                b = self._obj_body[name]
                T = np.eye(4)
                T[:3, :3] = self.data.xmat[b].reshape(3, 3)
                T[:3, 3] = self.data.xpos[b]
                out[name] = T
            return out

    # ------------------------------------------------------------------------------------------ arm

    def _teleport_arm(self, q: np.ndarray) -> None:
        if q.shape != (6,):
            raise ValueError(f"arm configuration must have shape (6,), got {q.shape}")
        self.data.qpos[self._arm_qpos] = q
        self.data.qvel[self._arm_dof] = 0.0
        self.data.ctrl[self._arm_act] = q

    def set_arm_configuration(self, q_rad: np.ndarray) -> None:
        """Put the arm at `q_rad` at once, at rest, with the servos holding it there (tests, datasets)."""
        mujoco = load_mujoco()
        with self.lock:
            self._teleport_arm(np.asarray(q_rad, float))
            mujoco.mj_forward(self.model, self.data)

    def _arm_dynamics(self) -> tuple[np.ndarray, np.ndarray]:
        """Joint-space inertia of the arm joints (armature included) (6, 6) and the velocity-product
        forces on them (6,) -- gravity is compensated separately, by the bodies' gravcomp."""
        mujoco = load_mujoco()
        full = np.zeros((self.model.nv, self.model.nv))
        mujoco.mj_fullM(self.model, self.data, full)
        dof = self._arm_dof
        coriolis = self.data.qfrc_bias[dof] - self.data.qfrc_gravcomp[dof]
        return full[np.ix_(dof, dof)], coriolis

    def _servo_input(self, q: np.ndarray, qd: np.ndarray | None, tau_ff: np.ndarray | None) -> np.ndarray:
        # The servo applies kp (u - q) - kv qd; this u makes it kp (q* - q) + kv (qd* - qd) + tau_ff.
        u = np.array(q, float)
        if qd is not None:
            u += self._kv / self._kp * np.asarray(qd, float)
        if tau_ff is not None:
            u += tau_ff / self._kp
        return u

    def set_arm_targets(
        self, q_rad: np.ndarray, qd_rad_s: np.ndarray | None = None, qdd_rad_s2: np.ndarray | None = None
    ) -> None:
        """Servo set-points: position, with optional velocity and acceleration (inverse-dynamics)
        feed-forward."""
        with self.lock:
            tau = None
            if qdd_rad_s2 is not None:
                M, c = self._arm_dynamics()
                tau = M @ np.asarray(qdd_rad_s2, float) + c
            self.data.ctrl[self._arm_act] = self._servo_input(q_rad, qd_rad_s, tau)

    def track(self, q_rad: np.ndarray, qd_rad_s: np.ndarray, qdd_rad_s2: np.ndarray) -> None:
        """Step once per row of the (n, 6) references, setting the servo set-points before each step
        (feed-forward: inverse dynamics of the references, the inertia taken once per call)."""
        mujoco = load_mujoco()
        with self.lock:
            M, _ = self._arm_dynamics()
            tau = qdd_rad_s2 @ M.T
            ctrl = self.data.ctrl
            dof = self._arm_dof
            for k in range(len(q_rad)):
                c = self.data.qfrc_bias[dof] - self.data.qfrc_gravcomp[dof]
                ctrl[self._arm_act] = self._servo_input(q_rad[k], qd_rad_s[k], tau[k] + c)
                mujoco.mj_step(self.model, self.data)

    def arm_q(self) -> np.ndarray:
        """Measured arm joint positions, rad. # (6,)"""
        with self.lock:
            return self.data.qpos[self._arm_qpos].copy()

    def arm_qd(self) -> np.ndarray:
        """Measured arm joint velocities, rad/s. # (6,)"""
        with self.lock:
            return self.data.qvel[self._arm_dof].copy()

    def tcp_pose(self) -> np.ndarray:
        """T_world_tcp from physics. # (4, 4)"""
        with self.lock:
            T = np.eye(4)
            T[:3, :3] = self.data.site_xmat[self._tcp_site].reshape(3, 3)
            T[:3, 3] = self.data.site_xpos[self._tcp_site]
            return T

    def arm_contacts(self) -> list[tuple[str, str]]:
        """(robot geom, other geom) name pairs of contacts touching the arm or gripper now."""
        m, d = self.model, self.data
        with self.lock:
            out = []
            for i in range(d.ncon):
                g1, g2 = int(d.contact.geom1[i]), int(d.contact.geom2[i])
                for a, b in ((g1, g2), (g2, g1)):
                    if self._is_robot_geom(a):
                        out.append((m.geom(a).name, m.geom(b).name))
                        break
            return out

    def _is_robot_geom(self, g: int) -> bool:
        b = self.model.geom_bodyid[g]
        return b in self._robot_bodies and self.model.geom_contype[g] != 0

    # -------------------------------------------------------------------------------------- gripper

    def set_gripper_target(self, finger_m: float) -> None:
        """Target of the gripper servo: each finger's distance from the centre line, metres."""
        with self.lock:
            self.data.ctrl[self._grip_act] = finger_m

    def set_gripper_force_limit(self, squeeze_n: float) -> None:
        """Limit the gripper servo so that each jaw presses with at most `squeeze_n` newtons."""
        with self.lock:
            # The servo drives the mean of the two fingers (coefficients 1/2): its force splits in half.
            self._grip_force_limit = (-2.0 * squeeze_n, 2.0 * squeeze_n)
            self.model.actuator_forcerange[self._grip_act] = self._grip_force_limit

    def gripper_squeeze_saturated(self) -> bool:
        """True while the gripper servo pushes at its force limit (jaws resting on something)."""
        with self.lock:
            limit = float(self.model.actuator_forcerange[self._grip_act, 1])
            return abs(float(self.data.actuator_force[self._grip_act])) >= 0.95 * limit

    def gripper_width_m(self) -> float:
        """Distance between the two pads' inner faces, metres (clipped to the stroke: the soft end
        stops let the fingers pass them by a fraction of a millimetre)."""
        with self.lock:
            width = float(2.0 * self.data.ten_length[self._grip_tendon])
            return min(max(width, 0.0), 2.0 * self.finger_travel_m)

    def gripper_speed_m_s(self) -> float:
        """Rate of change of the jaw opening, m/s."""
        with self.lock:
            return float(2.0 * self.data.ten_velocity[self._grip_tendon])

    def pad_contacts(self) -> tuple[set[str], set[str]]:
        """Names of the objects touching the left pad and the right pad."""
        names = list(OBJECTS)
        with self.lock:
            d = self.data
            left: set[str] = set()
            right: set[str] = set()
            for i in range(d.ncon):
                g1, g2 = int(d.contact.geom1[i]), int(d.contact.geom2[i])
                for pad, other in ((g1, g2), (g2, g1)):
                    k = self._body_object[self.model.geom_bodyid[other]]
                    if k < 0:
                        continue
                    if pad == self._pad_left:
                        left.add(names[k])
                    elif pad == self._pad_right:
                        right.add(names[k])
            return left, right

    def held_object(self) -> str | None:
        """The object both pads touch, if any."""
        left, right = self.pad_contacts()
        both = sorted(left & right)
        return both[0] if both else None

    # ------------------------------------------------------------------------------------ rendering

    def camera_pose(self) -> np.ndarray:
        """T_world_camera of the tripod camera (OpenCV convention), the scene's jitter included. # (4, 4)"""
        with self.lock:
            return self._T_world_camera.copy()

    def camera_fovy_deg(self) -> float:
        """The camera's vertical field of view before the scene's intrinsics jitter (`intrinsics` has it)."""
        with self.lock:
            return float(self.model.cam_fovy[self._camera_id])

    def intrinsics(self, width_px: int = 640, height_px: int = 480) -> Intrinsics:
        """Intrinsics of the tripod camera rendered at `width_px` x `height_px`, with the scene's
        intrinsics jitter (focal lengths and principal point) when it has one."""
        with self.lock:
            base = intrinsics_from_fovy(width_px, height_px, self.camera_fovy_deg())
            j = self._intrinsics_jitter
            if j is None:
                return base
            sx, sy, dx, dy = j
            return Intrinsics(
                width_px,
                height_px,
                base.fx_px * sx,
                base.fy_px * sy,
                base.cx_px + dx * width_px,
                base.cy_px + dy * height_px,
            )

    def _set_sensor(self, width_px: int, height_px: int, k: Intrinsics | None = None) -> None:
        """Make MuJoCo's camera render through the pinhole intrinsics `k`, or without them
        `intrinsics(width_px, height_px)`: its sensor model, in units of the image height (zero sensor
        size = the plain field-of-view camera)."""
        m, c = self.model, self._camera_id
        if k is None:
            if self._intrinsics_jitter is None:
                m.cam_sensorsize[c] = (0.0, 0.0)
                return
            k = self.intrinsics(width_px, height_px)
        h = float(height_px)
        m.cam_sensorsize[c] = (width_px / h, 1.0)
        # MuJoCo's principal point is an offset from the centre whose positive values move the image
        # content left and up (checked against the projection in tests/drivers/test_sim_families.py).
        m.cam_intrinsic[c] = (
            k.fx_px / h,
            k.fy_px / h,
            -(k.cx_px - (width_px - 1) / 2.0) / h,
            -(k.cy_px - (height_px - 1) / 2.0) / h,
        )

    def _renderer(self, width_px: int, height_px: int) -> OffscreenRenderer:
        key = (width_px, height_px)
        r = self._renderers.get(key)
        if r is None:
            g = self.model.vis.global_
            g.offwidth = max(g.offwidth, width_px)
            g.offheight = max(g.offheight, height_px)
            r = OffscreenRenderer(self.model, width_px, height_px, self._camera_id, self._tex_keys)
            self._renderers[key] = r
        return r

    def render(
        self,
        width_px: int = 640,
        height_px: int = 480,
        *,
        rgb: bool = True,
        depth: bool = True,
        masks: bool = False,
        intrinsics: Intrinsics | None = None,
    ) -> RenderOutput:
        """Render the tripod camera's view of the current state (no physics step): through the scene's
        intrinsics (`intrinsics(width_px, height_px)`), or exactly through the pinhole `intrinsics`
        given (a camera with a lens renders a wider ideal image so, then warps it)."""
        with self.lock:
            r = self._renderer(width_px, height_px)
            self._set_sensor(width_px, height_px, intrinsics)
            out_rgb, out_depth, geom = r.render(self.model, self.data, rgb, depth, masks)
            scene_masks = None
            if geom is not None:
                scene_masks = SceneMasks(
                    instance_id=self._geom_instance[geom],
                    class_id=self._geom_class[geom],
                    instance_names=("background", *self._active, *(c.name for c in self._clutter)),
                )
            return RenderOutput(out_rgb, out_depth, scene_masks, self.time_s)

    def render_masks(self, width_px: int = 640, height_px: int = 480) -> SceneMasks:
        """Ground-truth instance and class masks of the tripod view (scoring and datasets only)."""
        masks = self.render(width_px, height_px, rgb=False, depth=False, masks=True).masks
        if masks is None:
            raise DeviceError("sim world: the segmentation pass returned nothing")
        return masks

    def close(self) -> None:
        """Free the renderers' OpenGL contexts; physics stays usable."""
        with self.lock:
            for r in self._renderers.values():
                r.close()
            self._renderers.clear()
