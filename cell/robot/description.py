"""The AUBO i5 with its parallel-plate gripper, as plain data.

This is the single source of truth for the robot's geometry: `cell.robot.urdf` writes it as URDF
(for Pinocchio), and the simulator builds its MuJoCo bodies from it. Joint origins come from the
vendor's public ROS description (equal to the modified-DH table, see `dh_flange_pose`); collision
primitives are capsules and boxes sized like the real links.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "ARM_JOINTS",
    "DH_TABLE",
    "Box",
    "Capsule",
    "GripperGeometry",
    "JointSpec",
    "LinkSpec",
    "RobotDescription",
    "aubo_i5",
    "dh_flange_pose",
]

PI = math.pi

ARM_JOINTS = (
    "shoulder_joint",
    "upperArm_joint",
    "foreArm_joint",
    "wrist1_joint",
    "wrist2_joint",
    "wrist3_joint",
)

# Modified (Craig) DH rows (alpha_{i-1}, a_{i-1}, d_i, theta_offset): the same kinematics as the joint
# origins below, written independently so that tests can check one against the other.
DH_TABLE = (
    (0.0, 0.0, 0.122, PI),
    (-PI / 2, 0.0, 0.1215, -PI / 2),
    (PI, 0.408, 0.0, 0.0),
    (PI, 0.376, 0.0, -PI / 2),
    (-PI / 2, 0.0, 0.1025, 0.0),
    (PI / 2, 0.0, 0.094, 0.0),
)


def _dh_link(alpha: float, a: float, d: float, theta: float) -> np.ndarray:
    ca, sa, ct, st = math.cos(alpha), math.sin(alpha), math.cos(theta), math.sin(theta)
    return np.array(
        [
            [ct, -st, 0.0, a],
            [st * ca, ct * ca, -sa, -sa * d],
            [st * sa, ct * sa, ca, ca * d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def dh_flange_pose(q_rad: np.ndarray) -> np.ndarray:
    """Flange pose in the base frame from the DH table alone (independent of the URDF). # (4, 4)"""
    T = np.eye(4)
    for (alpha, a, d, offset), qi in zip(DH_TABLE, q_rad, strict=True):
        T = T @ _dh_link(alpha, a, d, qi + offset)
    return T


@dataclass(frozen=True)
class Capsule:
    """A capsule between two points of its link's frame, metres."""

    p0_m: tuple[float, float, float]
    p1_m: tuple[float, float, float]
    radius_m: float


@dataclass(frozen=True)
class Box:
    """An axis-aligned box (in its link's frame) centred at `center_m`."""

    center_m: tuple[float, float, float]
    size_m: tuple[float, float, float]


@dataclass(frozen=True)
class LinkSpec:
    name: str
    mass_kg: float
    com_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    shapes: tuple[Capsule | Box, ...] = ()
    rgba: tuple[float, float, float, float] = (0.8, 0.8, 0.8, 1.0)


@dataclass(frozen=True)
class JointSpec:
    name: str
    type: str  # "revolute" | "prismatic" | "fixed"
    parent: str
    child: str
    xyz_m: tuple[float, float, float]
    rpy_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    lower: float = 0.0
    upper: float = 0.0
    velocity: float = 0.0
    effort: float = 0.0
    mimic: str | None = None


@dataclass(frozen=True)
class GripperGeometry:
    """A parallel-plate gripper on the flange. Closing direction = TCP y, approach = TCP z."""

    stroke_m: float = 0.085  # full jaw opening
    body_length_m: float = 0.11  # flange face to the finger roots, adapter included
    body_size_m: tuple[float, float] = (0.075, 0.16)  # body cross-section (x, y)
    finger_length_m: float = 0.05
    finger_thickness_m: float = 0.012  # along the closing direction
    finger_width_m: float = 0.022  # plate width, perpendicular to closing (the paper's w)
    tcp_inset_m: float = 0.012  # TCP sits this far back from the fingertips, mid-pad

    @property
    def tcp_offset_m(self) -> float:
        """Distance from the flange face to the TCP along the flange z axis."""
        return self.body_length_m + self.finger_length_m - self.tcp_inset_m


@dataclass(frozen=True)
class RobotDescription:
    name: str
    links: tuple[LinkSpec, ...]
    joints: tuple[JointSpec, ...]
    arm_joints: tuple[str, ...]
    flange_link: str
    tcp_link: str
    gripper: GripperGeometry
    # Pairs of links that touch by construction and are never checked against each other.
    allowed_contacts: frozenset[frozenset[str]] = field(default_factory=frozenset)

    def link(self, name: str) -> LinkSpec:
        for lk in self.links:
            if lk.name == name:
                return lk
        raise KeyError(name)


def aubo_i5(
    gripper: GripperGeometry | None = None,
    lower_rad: tuple[float, ...] = (-math.radians(175),) * 6,
    upper_rad: tuple[float, ...] = (math.radians(175),) * 6,
    velocity_rad_s: tuple[float, ...] = (2.6, 2.6, 2.6, 3.1, 3.1, 3.1),
) -> RobotDescription:
    """The AUBO i5 arm with `gripper` mounted on its flange."""
    g = gripper or GripperGeometry()
    grey, blue, dark = (0.85, 0.85, 0.87, 1.0), (0.2, 0.35, 0.7, 1.0), (0.15, 0.15, 0.15, 1.0)
    # Link masses are the vendor's approximate figures; only the simulator's dynamics use them.
    links = [
        LinkSpec("base_link", 1.5, (0, 0, 0.04), (Capsule((0, 0, 0.03), (0, 0, 0.09), 0.075),), grey),
        LinkSpec(
            "shoulder_Link",
            5.05,
            (0, 0.01, -0.01),
            (Capsule((0, 0, -0.05), (0, 0, 0.0), 0.066), Capsule((0, 0.02, 0), (0, 0.09, 0), 0.066)),
            blue,
        ),
        LinkSpec(
            "upperArm_Link",
            11.0,
            (0.204, 0, 0.0),
            (Capsule((0.0, 0, 0.0), (0.408, 0, 0.0), 0.06),),
            grey,
        ),
        LinkSpec(
            "foreArm_Link",
            3.1,
            (0.188, 0, 0.01),
            (Capsule((0.0, 0, 0.0), (0.376, 0, 0.0), 0.048),),
            grey,
        ),
        LinkSpec("wrist1_Link", 1.6, (0, 0.04, 0), (Capsule((0, 0, -0.02), (0, 0.07, 0), 0.045),), blue),
        LinkSpec("wrist2_Link", 1.6, (0, -0.04, 0), (Capsule((0, 0, -0.02), (0, -0.06, 0), 0.045),), blue),
        LinkSpec("wrist3_Link", 0.4, (0, 0, -0.015), (Capsule((0, 0, -0.03), (0, 0, -0.005), 0.045),), dark),
        LinkSpec(
            "gripper_body",
            0.9,
            (0, 0, g.body_length_m / 2),
            (
                Capsule((0, 0, 0.005), (0, 0, 0.03), 0.04),
                Box((0, 0, 0.03 + (g.body_length_m - 0.03) / 2), (*g.body_size_m, g.body_length_m - 0.03)),
            ),
            dark,
        ),
        LinkSpec("tcp", 0.0),
    ]
    finger_box = Box(
        (0.0, g.finger_thickness_m / 2, g.finger_length_m / 2),
        (g.finger_width_m, g.finger_thickness_m, g.finger_length_m),
    )
    # The right finger is the left one mirrored: its box sits on the -y side of its joint frame.
    finger_box_r = Box((0.0, -g.finger_thickness_m / 2, g.finger_length_m / 2), finger_box.size_m)
    links.append(LinkSpec("finger_left", 0.08, finger_box.center_m, (finger_box,), grey))
    links.append(LinkSpec("finger_right", 0.08, finger_box_r.center_m, (finger_box_r,), grey))

    arm_origins = (
        ("base_link", "shoulder_Link", (0, 0, 0.122), (0, 0, PI)),
        ("shoulder_Link", "upperArm_Link", (0, 0.1215, 0), (-PI / 2, -PI / 2, 0)),
        ("upperArm_Link", "foreArm_Link", (0.408, 0, 0), (-PI, 0, 0)),
        ("foreArm_Link", "wrist1_Link", (0.376, 0, 0), (PI, 0, PI / 2)),
        ("wrist1_Link", "wrist2_Link", (0, 0.1025, 0), (-PI / 2, 0, 0)),
        ("wrist2_Link", "wrist3_Link", (0, -0.094, 0), (PI / 2, 0, 0)),
    )
    joints = [
        JointSpec(
            name, "revolute", parent, child, xyz, rpy, (0, 0, 1), lo, hi, vel, 100.0 if i < 3 else 30.0
        )
        for i, (name, (parent, child, xyz, rpy), lo, hi, vel) in enumerate(
            zip(ARM_JOINTS, arm_origins, lower_rad, upper_rad, velocity_rad_s, strict=True)
        )
    ]
    half = g.stroke_m / 2
    joints += [
        JointSpec("gripper_mount", "fixed", "wrist3_Link", "gripper_body", (0, 0, 0)),
        JointSpec("tcp_joint", "fixed", "gripper_body", "tcp", (0, 0, g.tcp_offset_m)),
        # Finger joint value = distance of each finger's inner face from the centre line.
        JointSpec(
            "finger_left_joint", "prismatic", "gripper_body", "finger_left",
            (0, 0, g.body_length_m), axis=(0, 1, 0), lower=0.0, upper=half, velocity=0.1, effort=100.0,
        ),
        JointSpec(
            "finger_right_joint", "prismatic", "gripper_body", "finger_right",
            (0, 0, g.body_length_m), axis=(0, -1, 0), lower=0.0, upper=half, velocity=0.1, effort=100.0,
            mimic="finger_left_joint",
        ),
    ]
    pairs = {frozenset((j.parent, j.child)) for j in joints}
    # The wrist links are short: neighbours two apart touch through the housings by design.
    pairs |= {
        frozenset(p)
        for p in (
            ("base_link", "upperArm_Link"),
            ("wrist1_Link", "wrist3_Link"),
            ("wrist2_Link", "gripper_body"),
            ("finger_left", "finger_right"),
            ("wrist3_Link", "finger_left"),
            ("wrist3_Link", "finger_right"),
            ("foreArm_Link", "wrist2_Link"),
        )
    }
    return RobotDescription(
        name="aubo_i5",
        links=tuple(links),
        joints=tuple(joints),
        arm_joints=ARM_JOINTS,
        flange_link="wrist3_Link",
        tcp_link="tcp",
        gripper=g,
        allowed_contacts=frozenset(pairs),
    )
