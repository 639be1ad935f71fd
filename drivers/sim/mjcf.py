"""The MJCF text of the simulated cell: the table, the robot built from its description (with the
calibration board on the flange while calibrating), the tripod camera and the Table V objects.

Every object class has one body in the model (the fixed model, or the family instance a scene uses);
objects a scene does not use are parked far away (see `PARK_ORIGIN_M`), so a new scene of the same
models needs no recompilation. Clutter bodies follow the objects. The layout of textures is the same
whatever the objects: two texture slots per class and per possible clutter body, and the table's, whose
pixels `SimWorld` writes after compiling; so a recompiled model renders in the same OpenGL context.
The names below are how `SimWorld` finds the bodies, joints and actuators again in the compiled model.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any
from xml.sax.saxutils import quoteattr

import numpy as np

from cell.core.errors import ConfigError
from cell.core.geometry import rpy_matrix
from drivers.sim._mujoco import load_mujoco
from drivers.sim.config import MAX_CLUTTER, SimArmConfig, SimCameraConfig, SimWorldSpec, camera_pose
from drivers.sim.looks import LIGHT_SLOTS
from drivers.sim.objects import MAX_OBJECT_TEXTURES, OBJECT_NAMES, OBJECTS, ObjectModel

if TYPE_CHECKING:
    from collections.abc import Mapping, Sequence

    from cell.robot.description import RobotDescription

__all__ = [
    "CAMERA_NAME",
    "CLUTTER_PREFIX",
    "GRIPPER_ACTUATOR",
    "GRIPPER_TENDON",
    "HIDDEN_GROUP",
    "OBJECT_PREFIX",
    "OBJECT_TEXTURE_PX",
    "PAD_LEFT",
    "PAD_RIGHT",
    "PARK_ORIGIN_M",
    "PARK_SPACING_M",
    "TABLE_TEXTURE_PX",
    "TCP_SITE",
    "FlangeBoard",
    "build_mjcf",
    "quat_from_matrix",
    "texture_name",
]

CAMERA_NAME = "tripod"
GRIPPER_TENDON = "gripper"
GRIPPER_ACTUATOR = "gripper"
PAD_LEFT, PAD_RIGHT = "pad_left", "pad_right"
TCP_SITE = "tcp"
OBJECT_PREFIX = "obj_"
CLUTTER_PREFIX = "clutter_"
OBJECT_TEXTURE_PX = 128  # side of each object texture slot
TABLE_TEXTURE_PX = 512
# Parked objects wait here, outside every camera's view, without contacts and with gravity compensated.
PARK_ORIGIN_M = np.array([8.0, 8.0, 2.0])
PARK_SPACING_M = 0.5
# Geoms in this group are left out of the tripod camera's renders.
HIDDEN_GROUP = 3
_GRIPPER_KP_N_PER_M = 1.0e4
_GRIPPER_KV_NS_PER_M = 150.0
_FINGER_ARMATURE_KG = 0.05
# Depth buffer range: near = znear * extent, far = zfar * extent.
_EXTENT_M = 2.0
_ZNEAR_REL, _ZFAR_REL = 0.02, 5.0
# Collision classes as (contype, conaffinity); two geoms touch when either one's contype shares a bit
# with the other's conaffinity. Bit 0: the table, bit 1: robot and objects, bit 2: fixtures.
_CONTACT_TABLE = (1, 0)
_CONTACT_FIXTURE = (4, 0)
_CONTACT_SOLID = (2, 7)
_CONTACT_BITS = {"all": _CONTACT_SOLID, "not_table": (2, 6), "table_only": (0, 1), "none": (0, 0)}


def _f(v: float) -> str:
    return f"{float(v):.9g}"


def _v(vals: Any) -> str:
    return " ".join(_f(x) for x in vals)


def quat_from_matrix(R: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) -> MuJoCo's unit quaternion (w, x, y, z), by MuJoCo's own conversion. # (4,)"""
    q = np.zeros(4)
    load_mujoco().mju_mat2Quat(q, np.ascontiguousarray(R, dtype=float).reshape(9))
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
    quat = _v(quat_from_matrix(T[:3, :3]))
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
        quat = quat_from_matrix(rpy_matrix(joint.rpy_rad))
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


def texture_name(owner: str, slot: int) -> str:
    """The MJCF name of texture slot `slot` of object or clutter `owner` (its model's name)."""
    return f"{owner}/tex{slot}"


def _materials(obj: ObjectModel) -> list[str]:
    """The materials of an object's parts that have one (a texture, or their own specular/shininess)."""
    out = []
    for k, p in enumerate(obj.parts):
        if not p.has_material:
            continue
        tex = ""
        if p.texture == "grain":
            tex = 'texture="grain" '
        elif p.texture is not None:
            tex = f'texture="{texture_name(obj.name, int(p.texture[1:]))}" '
        repeat = (
            'texrepeat="2 2"'
            if p.texrepeat is None
            else f'texrepeat="{_f(p.texrepeat)} {_f(p.texrepeat)}" texuniform="true"'
        )
        spec = 0.2 if p.specular is None else p.specular
        shine = 0.2 if p.shininess is None else p.shininess
        out.append(
            f'<material name="{obj.name}/{k}" {tex}rgba="{_v(p.rgba)}" {repeat} specular="{_f(spec)}" '
            f'shininess="{_f(shine)}"/>'
        )
    return out


def _texture_slots(owner: str) -> list[str]:
    # Pixels are written after compilation (SimWorld); until then a slot is plain white.
    return [
        f'<texture name="{texture_name(owner, i)}" type="2d" builtin="flat" width="{OBJECT_TEXTURE_PX}" '
        f'height="{OBJECT_TEXTURE_PX}" rgb1="1 1 1"/>'
        for i in range(MAX_OBJECT_TEXTURES)
    ]


def _object_body(obj: ObjectModel, park_m: np.ndarray, body_name: str | None = None) -> list[str]:
    total = sum(p.volume_m3 for p in obj.parts if p.has_mass)
    body_name = body_name or OBJECT_PREFIX + obj.name
    lines = [
        f'<body name="{body_name}" pos="{_v(park_m)}">',
        f'<freejoint name="{body_name}"/>',
    ]
    for k, p in enumerate(obj.parts):
        look = f'material="{obj.name}/{k}"' if p.has_material else f'rgba="{_v(p.rgba)}"'
        common = (
            f'name="{obj.name}/{k}" type="{p.shape}" size="{_v(p.size_m)}" pos="{_v(p.pos_m)}" '
            f'quat="{_v(p.quat)}" {look}'
        )
        mass = obj.mass_kg * p.volume_m3 / total if p.has_mass else 0.0
        contact = _contact_attrs(_CONTACT_BITS[p.contact])
        hidden = f' group="{HIDDEN_GROUP}"' if p.contact == "table_only" else ""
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
    q = quat_from_matrix(R_world_cv)
    foot_x = max(spec.table_center_xy_m[0] + spec.table_size_m[0] / 2 + 0.1, cam[0] + 0.3)
    top_z = cam[2] + 0.08
    # Group 3 is hidden in the tripod camera's renders: out of its view anyway, these would only
    # throw a boom-shaped shadow across the table. Viewers of the whole cell still show them.
    grey = f'rgba="0.2 0.2 0.22 1" contype="0" conaffinity="0" mass="0" group="{HIDDEN_GROUP}"'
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
    desc: RobotDescription,
    spec: SimWorldSpec,
    arm: SimArmConfig | None = None,
    board: FlangeBoard | None = None,
    objects: Mapping[str, ObjectModel] | None = None,
    clutter: Sequence[ObjectModel] = (),
) -> str:
    """The MJCF text of the whole cell for robot `desc` in world `spec` (with `board` on the flange),
    one body per object class (`objects` by class name, the fixed models where it names none) and one
    per `clutter` object."""
    arm = arm or SimArmConfig()
    if len(clutter) > MAX_CLUTTER:
        raise ConfigError(f"at most {MAX_CLUTTER} clutter objects, got {len(clutter)}")
    models = [(objects or {}).get(name, OBJECTS[name]) for name in OBJECT_NAMES]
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
        *(line for obj in (*models, *clutter) for line in _materials(obj)),
        *(line for name in OBJECT_NAMES for line in _texture_slots(name)),
        *(line for k in range(MAX_CLUTTER) for line in _texture_slots(f"clutter-{k}")),
        *(_board_assets(board) if board is not None else ()),
        "</asset>",
        "<worldbody>",
        f'<light name="key" type="directional" pos="{_v(light_target + (0.25, 0.35, 1.6))}" '
        f'dir="{_v((-0.25, -0.35, -1.6))}" diffuse="0.5 0.5 0.5" specular="0.1 0.1 0.1" castshadow="true"/>',
        f'<light name="fill" pos="{_v(light_target + (-0.6, -0.5, 1.2))}" dir="{_v((0.6, 0.5, -1.2))}" '
        'diffuse="0.2 0.2 0.2" specular="0 0 0" castshadow="false"/>',
        # Two more lights, off unless a randomised scene switches them on.
        f'<light name="{LIGHT_SLOTS[2]}" type="directional" pos="{_v(light_target + (0.4, -0.4, 1.4))}" '
        'dir="-0.4 0.4 -1.4" diffuse="0.2 0.2 0.2" specular="0 0 0" castshadow="false" active="false"/>',
        f'<light name="{LIGHT_SLOTS[3]}" pos="{_v(light_target + (-0.4, 0.4, 1.4))}" dir="0.4 -0.4 -1.4" '
        'diffuse="0.2 0.2 0.2" specular="0 0 0" castshadow="false" active="false"/>',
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
            f'quat="{_v(quat_from_matrix(rpy_matrix(np.radians(fx.rpy_deg))))}" '
            f'size="{_v(np.divide(fx.size_m, 2))}" rgba="{_v(spec.fixture_rgba)}" {_contact_attrs(_CONTACT_FIXTURE)}/>'
        )
    lines.append(
        f'<camera name="{CAMERA_NAME}" pos="{_v(spec.camera_position_m)}" quat="{_v(quat_from_matrix(R_mj))}" '
        f'fovy="{_f(SimCameraConfig().fovy_deg)}"/>'
    )
    lines += _tripod(spec, T_wc[:3, :3])
    base = [f'<body name="robot_mount" pos="0 0 {_f(top)}">']
    base += _robot_body(desc, roots[0], None, arm, pads, board)
    base.append("</body>")
    lines += base
    for k, obj in enumerate(models):
        lines += _object_body(obj, PARK_ORIGIN_M + (k * PARK_SPACING_M, 0.0, 0.0))
    for k, obj in enumerate(clutter):
        lines += _object_body(obj, PARK_ORIGIN_M + (k * PARK_SPACING_M, PARK_SPACING_M, 0.0), f"{CLUTTER_PREFIX}{k}")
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


