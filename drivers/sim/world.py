"""The simulated cell: one MuJoCo model of the table, the robot (built from its description), the tripod
camera and the Table V objects, stepped and rendered under one lock.

One `SimWorld` is shared by the simulated camera, arm and gripper of a cell (see `world_from_context`).
Every object class has one body in the model; objects a scene does not use are parked far away with
contacts and gravity off, so a new scene needs no recompilation and the renderer stays valid.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import threading
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any
from xml.sax.saxutils import quoteattr

import numpy as np

from cell.core.errors import ConfigError, DeviceError
from drivers.base import Intrinsics
from drivers.sim._math import rpy_matrix
from drivers.sim.config import SimArmConfig, SimCameraConfig, SimWorldSpec, camera_pose
from drivers.sim.objects import OBJECT_CLASSES, OBJECTS, ObjectModel

# Headless rendering: EGL (Mesa or a GPU driver) unless the caller chose a backend; mujoco reads this at
# import time for its own renderer, and `_OffscreenRenderer` reads it when it creates a context.
os.environ.setdefault("MUJOCO_GL", "egl")
import mujoco

if TYPE_CHECKING:
    from cell.robot.description import RobotDescription
    from drivers.sim.scene import Scene

__all__ = ["RenderOutput", "SceneMasks", "SimWorld", "build_mjcf", "intrinsics_from_fovy", "world_from_context"]

log = logging.getLogger(__name__)

CAMERA_NAME = "tripod"
GRIPPER_TENDON = "gripper"
GRIPPER_ACTUATOR = "gripper"
PAD_LEFT, PAD_RIGHT = "pad_left", "pad_right"
TCP_SITE = "tcp"
_OBJECT_PREFIX = "obj_"
# Parked objects wait here, outside every camera's view, without contacts and with gravity compensated.
_PARK_ORIGIN_M = np.array([8.0, 8.0, 2.0])
_PARK_SPACING_M = 0.5
# The gripper servo drives the tendon (mean finger travel); its target during close() lies this far
# beyond fully closed so that the force limit, not the position error, sets the squeeze.
GRIPPER_CLOSE_OVERTRAVEL_M = 0.03
_GRIPPER_KP_N_PER_M = 1.0e4
_GRIPPER_KV_NS_PER_M = 150.0
_FINGER_ARMATURE_KG = 0.05
# Depth buffer range: near = znear * extent, far = zfar * extent.
_EXTENT_M = 2.0
_HIDDEN_GROUP = 3
# Collision classes as (contype, conaffinity); two geoms touch when either one's contype shares a bit
# with the other's conaffinity. Bit 0: the table, bit 1: robot and objects, bit 2: fixtures.
_CONTACT_TABLE = (1, 0)
_CONTACT_FIXTURE = (4, 0)
_CONTACT_SOLID = (2, 7)
_CONTACT_BITS = {"all": _CONTACT_SOLID, "not_table": (2, 6), "table_only": (0, 1), "none": (0, 0)}
_ZNEAR_REL, _ZFAR_REL = 0.02, 5.0


# ------------------------------------------------------------------------------------------ MJCF text


def _f(v: float) -> str:
    return f"{float(v):.9g}"


def _v(vals: Any) -> str:
    return " ".join(_f(x) for x in vals)


def _mat_quat(R: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=float).reshape(9))
    return q


def _is_capsule(shape: Any) -> bool:
    return hasattr(shape, "radius_m")


def _link_inertia(link: Any) -> str:
    """An explicit inertial: the description's mass and centre of mass, a box-shaped inertia of the
    link's bounding box (the real tensors are not published; only the servo tuning depends on them)."""
    if link.mass_kg <= 0.0:
        return ""
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for s in link.shapes:
        if _is_capsule(s):
            for p in (s.p0_m, s.p1_m):
                lo = np.minimum(lo, np.subtract(p, s.radius_m))
                hi = np.maximum(hi, np.add(p, s.radius_m))
        else:
            lo = np.minimum(lo, np.subtract(s.center_m, np.divide(s.size_m, 2)))
            hi = np.maximum(hi, np.add(s.center_m, np.divide(s.size_m, 2)))
    ext = hi - lo if np.all(np.isfinite(lo)) else np.full(3, 0.05)
    m = link.mass_kg
    diag = (
        m / 12 * (ext[1] ** 2 + ext[2] ** 2),
        m / 12 * (ext[0] ** 2 + ext[2] ** 2),
        m / 12 * (ext[0] ** 2 + ext[1] ** 2),
    )
    diag = tuple(max(d, 1e-6) for d in diag)
    return f'<inertial pos="{_v(link.com_m)}" mass="{_f(m)}" diaginertia="{_v(diag)}"/>'


def _robot_geoms(link: Any, pad_name: str | None) -> list[str]:
    out = []
    rgba = _v(link.rgba)
    for k, s in enumerate(link.shapes):
        name = pad_name if pad_name and k == 0 else f"{link.name}/{k}"
        # Finger pads: rubber. Higher priority makes the pad's friction, condim (torsional friction
        # against the object swinging about the closing axis) and stiff contact parameters win.
        extra = (
            ' priority="1" condim="4" friction="1.2 0.01 0.0001" solref="0.004 1" solimp="0.95 0.99 0.001"'
            if pad_name and k == 0
            else ""
        )
        extra += " " + _contact_attrs(_CONTACT_SOLID)
        if _is_capsule(s):
            out.append(
                f'<geom name={quoteattr(name)} type="capsule" fromto="{_v(s.p0_m)} {_v(s.p1_m)}" '
                f'size="{_f(s.radius_m)}" rgba="{rgba}"{extra}/>'
            )
        else:
            out.append(
                f'<geom name={quoteattr(name)} type="box" pos="{_v(s.center_m)}" '
                f'size="{_v(np.divide(s.size_m, 2))}" rgba="{rgba}"{extra}/>'
            )
    return out


@dataclass(frozen=True, eq=False)
class FlangeBoard:
    """A printed calibration board carried by the flange (only while calibrating).

    `texture` is the grey print (H, W) uint8 whose pixel (u, v) shows the board point
    ((u + 0.5) / px_per_m - margin_m, (v + 0.5) / px_per_m - margin_m) of the board frame (x along the
    columns, y along the rows, z into the board); `T_flange_board` places that frame on the flange.
    """

    texture: np.ndarray  # (H, W) uint8
    px_per_m: float
    margin_m: float
    T_flange_board: np.ndarray  # (4, 4)
    plate_thickness_m: float = 0.004

    @property
    def extent_m(self) -> tuple[float, float, float, float]:
        """(x0, y0, x1, y1) of the printed area in the board frame."""
        h, w = self.texture.shape
        return (-self.margin_m, -self.margin_m, w / self.px_per_m - self.margin_m, h / self.px_per_m - self.margin_m)


def _board_lines(board: FlangeBoard) -> list[str]:
    """Geoms of the board (a textured quad on a thin plate), in the flange body's frame."""
    x0, y0, x1, y1 = board.extent_m
    T = np.asarray(board.T_flange_board, float)
    quat = _v(_mat_quat(T[:3, :3]))
    t = board.plate_thickness_m
    # The print faces -z of the board frame (towards the viewer); the plate sits behind it, at +z.
    return [
        f'<body name="calibration_board" pos="{_v(T[:3, 3])}" quat="{quat}">',
        '<inertial pos="0 0 0" mass="0.05" diaginertia="1e-4 1e-4 1e-4"/>',
        '<geom name="calibration_board/print" type="mesh" mesh="calibration_board" material="calibration_board" '
        'contype="0" conaffinity="0" mass="0"/>',
        f'<geom name="calibration_board/plate" type="box" pos="{_f((x0 + x1) / 2)} {_f((y0 + y1) / 2)} '
        f'{_f(t / 2 + 0.0005)}" size="{_f((x1 - x0) / 2)} {_f((y1 - y0) / 2)} {_f(t / 2)}" rgba="0.3 0.3 0.3 1" '
        'contype="0" conaffinity="0" mass="0"/>',
        "</body>",
    ]


def _board_assets(board: FlangeBoard) -> list[str]:
    x0, y0, x1, y1 = board.extent_m
    h, w = board.texture.shape
    return [
        # Pixels are written into this texture after compilation (see SimWorld.__init__).
        f'<texture name="calibration_board" type="2d" builtin="flat" width="{w}" height="{h}" rgb1="1 1 1"/>',
        '<material name="calibration_board" texture="calibration_board" specular="0" shininess="0"/>',
        f'<mesh name="calibration_board" vertex="{_f(x0)} {_f(y0)} 0 {_f(x1)} {_f(y0)} 0 {_f(x1)} {_f(y1)} 0 '
        f'{_f(x0)} {_f(y1)} 0" face="0 2 1 0 3 2" texcoord="0 0 1 0 1 1 0 1" inertia="shell"/>',
    ]


def _robot_body(
    desc: Any, link_name: str, joint: Any | None, arm: SimArmConfig, pads: dict[str, str],
    board: FlangeBoard | None = None,
) -> list[str]:
    link = desc.link(link_name)
    if joint is None:
        head = f"<body name={quoteattr(link_name)} gravcomp=\"1\">"
    else:
        quat = _mat_quat(rpy_matrix(joint.rpy_rad))
        head = f'<body name={quoteattr(link_name)} pos="{_v(joint.xyz_m)}" quat="{_v(quat)}" gravcomp="1">'
    lines = [head]
    inertial = _link_inertia(link)
    if inertial:
        lines.append(inertial)
    if joint is not None and joint.type in ("revolute", "continuous"):
        i = list(desc.arm_joints).index(joint.name)
        rng = f' range="{_f(joint.lower)} {_f(joint.upper)}"' if joint.type == "revolute" else ""
        lines.append(
            f'<joint name={quoteattr(joint.name)} type="hinge" axis="{_v(joint.axis)}"{rng} '
            f'armature="{_f(arm.armature_kgm2[i])}" damping="0.5"/>'
        )
    elif joint is not None and joint.type == "prismatic":
        lines.append(
            f'<joint name={quoteattr(joint.name)} type="slide" axis="{_v(joint.axis)}" '
            f'range="{_f(joint.lower)} {_f(joint.upper)}" armature="{_f(_FINGER_ARMATURE_KG)}" damping="2" '
            # Stiff end stops: the servo squeezes past fully closed at the full force limit.
            'solreflimit="0.004 1" solimplimit="0.95 0.99 0.001"/>'
        )
    lines += _robot_geoms(link, pads.get(link_name))
    if link_name == desc.tcp_link:
        lines.append(f'<site name="{TCP_SITE}" size="0.004" rgba="1 0 0 0" group="4"/>')
    if board is not None and link_name == desc.flange_link:
        lines += _board_lines(board)
    for child_joint in desc.joints:
        if child_joint.parent == link_name:
            lines += _robot_body(desc, child_joint.child, child_joint, arm, pads, board)
    lines.append("</body>")
    return lines


def _contact_attrs(bits: tuple[int, int]) -> str:
    return f'contype="{bits[0]}" conaffinity="{bits[1]}"'


def _object_body(obj: ObjectModel, park_m: np.ndarray) -> list[str]:
    total = sum(p.volume_m3 for p in obj.parts if p.has_mass)
    lines = [
        f'<body name="{_OBJECT_PREFIX}{obj.name}" pos="{_v(park_m)}">',
        f'<freejoint name="{_OBJECT_PREFIX}{obj.name}"/>',
    ]
    for k, p in enumerate(obj.parts):
        look = f'material="{obj.name}/{k}"' if p.texture else f'rgba="{_v(p.rgba)}"'
        common = (
            f'name="{obj.name}/{k}" type="{p.shape}" size="{_v(p.size_m)}" pos="{_v(p.pos_m)}" '
            f'quat="{_v(p.quat)}" {look}'
        )
        mass = obj.mass_kg * p.volume_m3 / total if p.has_mass else 0.0
        contact = _contact_attrs(_CONTACT_BITS[p.contact])
        hidden = f' group="{_HIDDEN_GROUP}"' if p.contact == "table_only" else ""
        lines.append(
            f'<geom {common} mass="{_f(mass)}" {contact}{hidden} condim="{obj.condim}" '
            f'friction="{_f(obj.friction)} 0.005 0.0002"/>'
        )
    lines.append("</body>")
    return lines


def _tripod(spec: SimWorldSpec, R_world_cv: np.ndarray) -> list[str]:
    """The camera housing and a boom tripod standing beyond the table's far edge (visual only)."""
    cam = np.asarray(spec.camera_position_m)
    housing = cam - 0.016 * R_world_cv[:, 2]  # behind the lens, so it never occludes the view
    q = _mat_quat(R_world_cv)
    foot_x = max(spec.table_center_xy_m[0] + spec.table_size_m[0] / 2 + 0.1, cam[0] + 0.3)
    top_z = cam[2] + 0.08
    # Group 3 is hidden in the tripod camera's renders: out of its view anyway, these would only
    # throw a boom-shaped shadow across the table. Viewers of the whole cell still show them.
    grey = f'rgba="0.2 0.2 0.22 1" contype="0" conaffinity="0" mass="0" group="{_HIDDEN_GROUP}"'
    return [
        f'<geom name="camera_housing" type="box" pos="{_v(housing)}" quat="{_v(q)}" size="0.045 0.0125 0.0125" '
        f'{grey}/>',
        f'<geom name="tripod_pole" type="capsule" fromto="{_f(foot_x)} {_f(cam[1])} -0.75 {_f(foot_x)} {_f(cam[1])} '
        f'{_f(top_z)}" size="0.012" {grey}/>',
        f'<geom name="tripod_boom" type="capsule" fromto="{_f(foot_x)} {_f(cam[1])} {_f(top_z)} {_v(housing[:2])} '
        f'{_f(top_z)}" size="0.01" {grey}/>',
        f'<geom name="tripod_drop" type="capsule" fromto="{_v(housing[:2])} {_f(top_z)} {_v(housing)}" '
        f'size="0.008" {grey}/>',
    ]


def build_mjcf(
    desc: RobotDescription, spec: SimWorldSpec, arm: SimArmConfig | None = None, board: FlangeBoard | None = None
) -> str:
    """The MJCF text of the whole cell for robot `desc` in world `spec` (with `board` on the flange)."""
    arm = arm or SimArmConfig()
    prismatic = [j for j in desc.joints if j.type == "prismatic"]
    if len(prismatic) != 2:
        raise ConfigError(f"the sim gripper needs exactly two prismatic finger joints, found {len(prismatic)}")
    lead = next((j for j in prismatic if not j.mimic), prismatic[0])
    follower = next(j for j in prismatic if j is not lead)
    pads = {lead.child: PAD_LEFT, follower.child: PAD_RIGHT}
    children = {j.child for j in desc.joints}
    roots = [lk.name for lk in desc.links if lk.name not in children]
    if len(roots) != 1:
        raise ConfigError(f"robot description must have one root link, found {roots}")

    T_wc = camera_pose(spec)
    R_mj = T_wc[:3, :3] @ np.diag([1.0, -1.0, -1.0])  # MuJoCo cameras look along -z with y up
    top = spec.table_top_z_m
    tx, ty = spec.table_center_xy_m
    sx, sy = spec.table_size_m
    light_target = np.asarray(spec.camera_look_at_m, float)

    lines = [
        f'<mujoco model="{desc.name}_cell">',
        '<compiler angle="radian" autolimits="true"/>',
        f'<option timestep="{_f(spec.timestep_s)}" integrator="implicitfast" cone="{spec.cone}" '
        f'impratio="{_f(spec.impratio)}" noslip_iterations="{spec.noslip_iterations}" '
        f'iterations="{spec.solver_iterations}"/>',
        f'<statistic extent="{_f(_EXTENT_M)}" center="{_v(light_target)}"/>',
        "<visual>",
        '<global offwidth="640" offheight="480"/>',
        '<quality shadowsize="2048" offsamples="0"/>',
        f'<map znear="{_f(_ZNEAR_REL)}" zfar="{_f(_ZFAR_REL)}"/>',
        '<headlight ambient="0.3 0.3 0.3" diffuse="0.1 0.1 0.1" specular="0.02 0.02 0.02"/>',
        "</visual>",
        "<asset>",
        '<texture name="table" type="2d" builtin="flat" rgb1="0.78 0.76 0.72" rgb2="0.7 0.68 0.64" '
        'mark="random" random="0.08" markrgb="0.62 0.6 0.57" width="512" height="512"/>',
        '<material name="table" texture="table" texrepeat="4 4" specular="0.1" shininess="0.1"/>',
        # Fine grain for matte surfaces (leather, paper, plastic), tinted by each part's colour.
        '<texture name="grain" type="2d" builtin="flat" rgb1="1 1 1" rgb2="1 1 1" mark="random" random="0.2" '
        'markrgb="0.8 0.8 0.8" width="128" height="128"/>',
        *(
            f'<material name="{obj.name}/{k}" texture="{p.texture}" rgba="{_v(p.rgba)}" texrepeat="2 2" '
            'specular="0.2" shininess="0.2"/>'
            for obj in OBJECTS.values()
            for k, p in enumerate(obj.parts)
            if p.texture
        ),
        *(_board_assets(board) if board is not None else ()),
        "</asset>",
        "<worldbody>",
        f'<light name="key" type="directional" pos="{_v(light_target + (0.25, 0.35, 1.6))}" '
        f'dir="{_v((-0.25, -0.35, -1.6))}" diffuse="0.5 0.5 0.5" specular="0.1 0.1 0.1" castshadow="true"/>',
        f'<light name="fill" pos="{_v(light_target + (-0.6, -0.5, 1.2))}" dir="{_v((0.6, 0.5, -1.2))}" '
        'diffuse="0.2 0.2 0.2" specular="0 0 0" castshadow="false"/>',
        # The table top is a plane (its collision is infinite: nothing goes below the table anywhere);
        # the slab below is only for looks.
        f'<geom name="table_top" type="plane" pos="{_f(tx)} {_f(ty)} {_f(top)}" size="{_f(sx / 2)} {_f(sy / 2)} '
        f'0.05" material="table" friction="{_f(spec.table_friction)} 0.005 0.0001" '
        f"{_contact_attrs(_CONTACT_TABLE)}/>",
        # 2 mm below the plane: coplanar faces would z-fight in the image.
        f'<geom name="table_slab" type="box" pos="{_f(tx)} {_f(ty)} {_f(top - 0.002 - spec.table_thickness_m / 2)}" '
        f'size="{_f(sx / 2)} {_f(sy / 2)} {_f(spec.table_thickness_m / 2)}" rgba="0.6 0.55 0.5 1" '
        'contype="0" conaffinity="0"/>',
    ]
    for fx in spec.fixtures:
        lines.append(
            f'<geom name={quoteattr("fixture/" + fx.name)} type="box" pos="{_v(fx.position_m)}" '
            f'quat="{_v(_mat_quat(rpy_matrix(np.radians(fx.rpy_deg))))}" '
            f'size="{_v(np.divide(fx.size_m, 2))}" rgba="{_v(fx.rgba)}" {_contact_attrs(_CONTACT_FIXTURE)}/>'
        )
    lines.append(
        f'<camera name="{CAMERA_NAME}" pos="{_v(spec.camera_position_m)}" quat="{_v(_mat_quat(R_mj))}" '
        f'fovy="{_f(SimCameraConfig().fovy_deg)}"/>'
    )
    lines += _tripod(spec, T_wc[:3, :3])
    base = [f'<body name="robot_mount" pos="0 0 {_f(top)}">']
    base += _robot_body(desc, roots[0], None, arm, pads, board)
    base.append("</body>")
    lines += base
    for k, obj in enumerate(OBJECTS.values()):
        lines += _object_body(obj, _PARK_ORIGIN_M + (k * _PARK_SPACING_M, 0.0, 0.0))
    lines.append("</worldbody>")
    lines += [
        "<tendon>",
        f'<fixed name="{GRIPPER_TENDON}"><joint joint={quoteattr(lead.name)} coef="0.5"/>'
        f'<joint joint={quoteattr(follower.name)} coef="0.5"/></fixed>',
        "</tendon>",
        "<equality>",
        # The fingers are coupled like a real parallel gripper's linkage: one moves as the other.
        f'<joint joint1={quoteattr(follower.name)} joint2={quoteattr(lead.name)} polycoef="0 1 0 0 0" '
        'solref="0.004 1" solimp="0.95 0.99 0.001"/>',
        "</equality>",
        "<actuator>",
    ]
    for i, name in enumerate(desc.arm_joints):
        lines.append(
            f'<position name={quoteattr("servo/" + name)} joint={quoteattr(name)} kp="{_f(arm.kp_nm_per_rad[i])}" '
            f'kv="{_f(arm.kv_nms_per_rad[i])}" forcerange="{_f(-arm.max_torque_nm[i])} {_f(arm.max_torque_nm[i])}"/>'
        )
    lines.append(
        f'<position name="{GRIPPER_ACTUATOR}" tendon="{GRIPPER_TENDON}" kp="{_f(_GRIPPER_KP_N_PER_M)}" '
        f'kv="{_f(_GRIPPER_KV_NS_PER_M)}" forcerange="-100 100"/>'
    )
    lines.append("</actuator>")
    link_names = {lk.name for lk in desc.links}
    excludes = sorted(tuple(sorted(p)) for p in desc.allowed_contacts if len(p) == 2 and set(p) <= link_names)
    lines.append("<contact>")
    for a, b in excludes:
        lines.append(f"<exclude body1={quoteattr(a)} body2={quoteattr(b)}/>")
    lines.append("</contact>")
    lines.append("</mujoco>")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------- rendering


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


class _OffscreenRenderer:
    """RGB and depth from one pass, segmentation from a second; usable from any thread (the caller
    holds the world's lock, and the GL context is made current only for the duration of a call)."""

    def __init__(self, model: mujoco.MjModel, width_px: int, height_px: int, camera_id: int) -> None:
        self.width_px, self.height_px = width_px, height_px
        self._gl = _gl_context(width_px, height_px)
        with self._current():
            self._con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100)
            mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._con)
            self._con.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self._scene = mujoco.MjvScene(model, maxgeom=2000)
        self._opt = mujoco.MjvOption()
        self._opt.geomgroup[_HIDDEN_GROUP] = 0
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

    def _current(self) -> Any:
        if hasattr(self._gl, "as_current"):
            return self._gl.as_current()
        self._gl.make_current()
        return contextlib.nullcontext()

    def render(
        self, model: mujoco.MjModel, data: mujoco.MjData, rgb: bool, depth: bool, seg: bool
    ) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None]:
        """(rgb (H, W, 3) uint8, depth (H, W) float32 metres, geom id per pixel (H, W) int32, -1 = none)."""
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


# -------------------------------------------------------------------------------------------- world


class SimWorld:
    """The MuJoCo cell. All methods are thread-safe (one re-entrant lock around physics and rendering)."""

    def __init__(
        self, description: RobotDescription, spec: SimWorldSpec | None = None, board: FlangeBoard | None = None
    ) -> None:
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
        self._renderers: dict[tuple[int, int], _OffscreenRenderer] = {}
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
            b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, _OBJECT_PREFIX + name)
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
        d.qpos[adr : adr + 3] = _PARK_ORIGIN_M + (k * _PARK_SPACING_M, 0.0, 0.0)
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
        d.qpos[adr + 3 : adr + 7] = _mat_quat(T_world_object[:3, :3])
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
        with self.lock:
            self._teleport_arm(np.asarray(q_rad, float))
            mujoco.mj_forward(self.model, self.data)

    def _arm_dynamics(self) -> tuple[np.ndarray, np.ndarray]:
        """Joint-space inertia of the arm joints (armature included) (6, 6) and the velocity-product
        forces on them (6,) -- gravity is compensated separately, by the bodies' gravcomp."""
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

    def _renderer(self, width_px: int, height_px: int) -> _OffscreenRenderer:
        key = (width_px, height_px)
        r = self._renderers.get(key)
        if r is None:
            g = self.model.vis.global_
            g.offwidth = max(g.offwidth, width_px)
            g.offheight = max(g.offheight, height_px)
            r = _OffscreenRenderer(self.model, width_px, height_px, self._camera_id)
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


_CONTEXT_LOCK = threading.Lock()


def world_from_context(context: Any) -> SimWorld:
    """The one `SimWorld` of a cell, built on first use from `context.description` and `context.sim`
    and kept in `context.shared["sim_world"]` for the camera, arm and gripper to share."""
    if context is None or getattr(context, "description", None) is None:
        raise ConfigError(
            "sim drivers need a build context with the robot description (context.description), the sim "
            "world spec (context.sim) and a shared dict (context.shared); build them through cell.config"
        )
    shared = getattr(context, "shared", None)
    if shared is None:
        raise ConfigError("sim drivers need context.shared (a dict) to share one world between devices")
    with _CONTEXT_LOCK:
        world = shared.get("sim_world")
        if world is None:
            spec = getattr(context, "sim", None) or SimWorldSpec()
            world = SimWorld(context.description, spec, getattr(context, "flange_board", None))
            shared["sim_world"] = world
        return world
