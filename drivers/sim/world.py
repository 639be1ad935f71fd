"""The simulated cell: one MuJoCo model of the table, the robot (built from its description), the tripod
camera and the Table V objects, stepped and rendered under one lock.

One `SimWorld` is shared by the simulated camera, arm and gripper of a cell: the roof's wiring builds it
before any device and hands it to their factories in the `DriverContext`. The MJCF text comes from
`drivers.sim.mjcf`, images from `drivers.sim.render`; MuJoCo itself is imported when the first world is
built (`drivers.sim._mujoco`).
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
from drivers.sim.mjcf import (
    CAMERA_NAME,
    GRIPPER_ACTUATOR,
    GRIPPER_TENDON,
    OBJECT_PREFIX,
    PAD_LEFT,
    PAD_RIGHT,
    PARK_ORIGIN_M,
    PARK_SPACING_M,
    TCP_SITE,
    FlangeBoard,
    build_mjcf,
    quat_from_matrix,
)
from drivers.sim.objects import OBJECT_CLASSES, OBJECTS
from drivers.sim.render import OffscreenRenderer, RenderOutput, SceneMasks, intrinsics_from_fovy

if TYPE_CHECKING:
    from cell.robot.description import RobotDescription
    from drivers.sim.scene import Scene

__all__ = ["GRIPPER_CLOSE_OVERTRAVEL_M", "FlangeBoard", "RenderOutput", "SceneMasks", "SimWorld"]

log = logging.getLogger(__name__)

# The gripper servo drives the tendon (mean finger travel); its target during close() lies this far
# beyond fully closed so that the force limit, not the position error, sets the squeeze.
GRIPPER_CLOSE_OVERTRAVEL_M = 0.03


class SimWorld:
    """The MuJoCo cell. All methods are thread-safe (one re-entrant lock around physics and rendering)."""

    def __init__(
        self, description: RobotDescription, spec: SimWorldSpec | None = None, board: FlangeBoard | None = None
    ) -> None:
        mujoco = load_mujoco()
        self.description = description
        self.spec = spec or SimWorldSpec()
        self.board = board
        self.lock = threading.RLock()
        arm_defaults = SimArmConfig()
        self.xml = build_mjcf(description, self.spec, arm_defaults, board)
        try:
            self.model = mujoco.MjModel.from_xml_string(self.xml)
        except ValueError as e:
            raise ConfigError(f"the sim model does not compile: {e}") from None
        self.data = mujoco.MjData(self.model)
        m = self.model
        if board is not None:
            tex = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_TEXTURE, "calibration_board")
            adr, n = m.tex_adr[tex], m.tex_width[tex] * m.tex_height[tex] * m.tex_nchannel[tex]
            m.tex_data[adr : adr + n] = np.repeat(board.texture[..., None], m.tex_nchannel[tex], axis=2).reshape(-1)
        self._renderers: dict[tuple[int, int], OffscreenRenderer] = {}
        self._casts_shadow = m.light_castshadow.copy().astype(bool)
        self._camera_id = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, CAMERA_NAME)

        jid = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in description.arm_joints]
        self._arm_qpos = np.array([m.jnt_qposadr[j] for j in jid])
        self._arm_dof = np.array([m.jnt_dofadr[j] for j in jid])
        self._arm_act = np.array(
            [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, "servo/" + n) for n in description.arm_joints]
        )
        self.arm_lower_rad = np.array([m.jnt_range[j, 0] for j in jid])
        self.arm_upper_rad = np.array([m.jnt_range[j, 1] for j in jid])
        self._kp = np.array(arm_defaults.kp_nm_per_rad)
        self._kv = np.array(arm_defaults.kv_nms_per_rad)

        self._grip_act = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, GRIPPER_ACTUATOR)
        self._grip_tendon = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_TENDON, GRIPPER_TENDON)
        fingers = [j for j in description.joints if j.type == "prismatic"]
        self._finger_qpos = np.array(
            [m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j.name)] for j in fingers]
        )
        self.finger_travel_m = float(max(j.upper for j in fingers))  # each finger, 0 = closed
        self._pad_left = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, PAD_LEFT)
        self._pad_right = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, PAD_RIGHT)
        self._tcp_site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, TCP_SITE)

        self._obj_body: dict[str, int] = {}
        self._obj_qpos: dict[str, int] = {}
        self._obj_dof: dict[str, int] = {}
        self._obj_geoms: dict[str, np.ndarray] = {}
        self._body_object = np.full(m.nbody, -1, np.int32)  # body id -> index into OBJECT_CLASSES (minus 1)
        for k, name in enumerate(OBJECTS):
            b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, OBJECT_PREFIX + name)
            j = m.body_jntadr[b]
            self._obj_body[name] = b
            self._obj_qpos[name] = int(m.jnt_qposadr[j])
            self._obj_dof[name] = int(m.jnt_dofadr[j])
            self._obj_geoms[name] = np.arange(m.body_geomadr[b], m.body_geomadr[b] + m.body_geomnum[b])
            self._body_object[b] = k
        self._geom_contype = m.geom_contype.copy()
        self._geom_conaffinity = m.geom_conaffinity.copy()
        # The broad phase also filters by per-body masks (the union of the body's geoms).
        self._body_contype = m.body_contype.copy()
        self._body_conaffinity = m.body_conaffinity.copy()
        self._geom_class = np.zeros(m.ngeom + 1, np.uint8)  # index -1 (last) = no geom
        self._geom_instance = np.zeros(m.ngeom + 1, np.int32)
        for name, geoms in self._obj_geoms.items():
            self._geom_class[geoms] = OBJECT_CLASSES.index(name)

        self._scene: Scene | None = None
        self._active: tuple[str, ...] = ()
        with self.lock:
            for name in OBJECTS:
                self._park(name)
            self._teleport_arm(np.asarray(self.spec.initial_arm_q_rad, float))
            self.set_gripper_target(self.finger_travel_m)
            self.data.qpos[self._finger_qpos] = self.finger_travel_m
            mujoco.mj_forward(m, self.data)
        log.info("sim world built: %d bodies, %d geoms, timestep %.4f s", m.nbody, m.ngeom, m.opt.timestep)

    # ------------------------------------------------------------------ configuration by the devices

    def configure_arm(self, cfg: SimArmConfig) -> None:
        """Apply the arm's servo gains, torque limits and armature (called by `SimArm`)."""
        mujoco = load_mujoco()
        m = self.model
        with self.lock:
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
            for g in (self._pad_left, self._pad_right):
                self.model.geom_friction[g, 0] = friction

    def set_camera_fovy(self, fovy_deg: float) -> None:
        with self.lock:
            self.model.cam_fovy[self._camera_id] = fovy_deg

    def set_render_quality(self, shadows: bool, antialias_samples: int) -> None:
        """Shadows of the lights that cast them in the model, and multisampling; a change rebuilds the
        renderers."""
        m = self.model
        with self.lock:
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

    def _park(self, name: str) -> None:
        m, d = self.model, self.data
        k = list(OBJECTS).index(name)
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
        """Put `scene`'s objects on the table (all others parked), optionally move the arm to
        `arm_q_rad` at once, then let physics settle for `settle_s` (spec.settle_s when None)."""
        mujoco = load_mujoco()
        names = [p.name for p in scene.objects]
        if len(set(names)) != len(names):
            raise ConfigError(f"a sim scene holds each object at most once, got {names}")
        for n in names:
            if n not in OBJECTS:
                raise ConfigError(f"unknown sim object {n!r}; one of {', '.join(OBJECTS)}")
        with self.lock:
            for name in OBJECTS:
                self._park(name)
            for p in scene.objects:
                self._place(p.name, np.asarray(p.T_world_object, float))
            self._geom_instance[:] = 0
            for k, name in enumerate(names, start=1):
                self._geom_instance[self._obj_geoms[name]] = k
            self._active = tuple(names)
            self._scene = scene
            if arm_q_rad is not None:
                self._teleport_arm(np.asarray(arm_q_rad, float))
            self.data.qacc_warmstart[:] = 0.0
            mujoco.mj_forward(self.model, self.data)
            settle = self.spec.settle_s if settle_s is None else settle_s
            self.step(round(settle / self.model.opt.timestep))

    def step(self, n: int = 1) -> None:
        """Advance physics by `n` timesteps with the current actuator targets."""
        mujoco = load_mujoco()
        if n <= 0:
            return
        with self.lock:
            mujoco.mj_step(self.model, self.data, nstep=n)

    def set_object_tint(self, name: str, rgb_scale: tuple[float, float, float]) -> None:
        """Multiply an object's colours by `rgb_scale` (relative to its own; (1, 1, 1) restores them)."""
        if name not in self._obj_geoms:
            raise ConfigError(f"unknown sim object {name!r}; one of {', '.join(OBJECTS)}")
        m = self.model
        if not hasattr(self, "_rgba0"):
            self._rgba0 = (m.geom_rgba.copy(), m.mat_rgba.copy())
        geom0, mat0 = self._rgba0
        scale = np.asarray(rgb_scale, float)
        with self.lock:
            for g in self._obj_geoms[name]:
                mat = m.geom_matid[g]
                if mat >= 0:
                    m.mat_rgba[mat, :3] = np.clip(mat0[mat, :3] * scale, 0.0, 1.0)
                m.geom_rgba[g, :3] = np.clip(geom0[g, :3] * scale, 0.0, 1.0)

    def object_poses(self) -> dict[str, np.ndarray]:
        """T_world_object of every object of the current scene. {name: (4, 4)}"""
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
        return b != 0 and self._body_object[b] < 0 and self.model.geom_contype[g] != 0

    # -------------------------------------------------------------------------------------- gripper

    def set_gripper_target(self, finger_m: float) -> None:
        """Target of the gripper servo: each finger's distance from the centre line, metres."""
        with self.lock:
            self.data.ctrl[self._grip_act] = finger_m

    def set_gripper_force_limit(self, squeeze_n: float) -> None:
        """Limit the gripper servo so that each jaw presses with at most `squeeze_n` newtons."""
        with self.lock:
            # The servo drives the mean of the two fingers (coefficients 1/2): its force splits in half.
            self.model.actuator_forcerange[self._grip_act] = (-2.0 * squeeze_n, 2.0 * squeeze_n)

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
        d = self.data
        names = list(OBJECTS)
        with self.lock:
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
        """T_world_camera of the tripod camera (OpenCV convention). # (4, 4)"""
        return camera_pose(self.spec)

    def camera_fovy_deg(self) -> float:
        with self.lock:
            return float(self.model.cam_fovy[self._camera_id])

    def intrinsics(self, width_px: int = 640, height_px: int = 480) -> Intrinsics:
        """Intrinsics of the tripod camera rendered at `width_px` x `height_px`."""
        return intrinsics_from_fovy(width_px, height_px, self.camera_fovy_deg())

    def _renderer(self, width_px: int, height_px: int) -> OffscreenRenderer:
        key = (width_px, height_px)
        r = self._renderers.get(key)
        if r is None:
            g = self.model.vis.global_
            g.offwidth = max(g.offwidth, width_px)
            g.offheight = max(g.offheight, height_px)
            r = OffscreenRenderer(self.model, width_px, height_px, self._camera_id)
            self._renderers[key] = r
        return r

    def render(
        self, width_px: int = 640, height_px: int = 480, *, rgb: bool = True, depth: bool = True, masks: bool = False
    ) -> RenderOutput:
        """Render the tripod camera's view of the current state (no physics step)."""
        with self.lock:
            r = self._renderer(width_px, height_px)
            out_rgb, out_depth, geom = r.render(self.model, self.data, rgb, depth, masks)
            scene_masks = None
            if geom is not None:
                scene_masks = SceneMasks(
                    instance_id=self._geom_instance[geom],
                    class_id=self._geom_class[geom],
                    instance_names=("background", *self._active),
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
