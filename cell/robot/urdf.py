"""Write a `RobotDescription` as URDF.

URDF has no capsule, so each capsule is written as a cylinder with two end spheres; Pinocchio's
collision model is built from the description directly (with real capsules), not from this text.
"""

from __future__ import annotations

import math
from xml.sax.saxutils import quoteattr

import numpy as np

from cell.robot.description import Box, Capsule, LinkSpec, RobotDescription

__all__ = ["capsule_frame", "to_urdf"]


def _f(v: float) -> str:
    return repr(float(v))


def _vec(v) -> str:
    return " ".join(_f(x) for x in v)


def capsule_frame(c: Capsule) -> tuple[np.ndarray, np.ndarray, float]:
    """Centre (3,), rotation (3, 3) taking z onto the capsule axis, and cylinder length in metres."""
    p0, p1 = np.asarray(c.p0_m, float), np.asarray(c.p1_m, float)
    d = p1 - p0
    length = float(np.linalg.norm(d))
    z = d / length if length > 1e-12 else np.array([0.0, 0.0, 1.0])
    # Any orthonormal completion works for a body of revolution.
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return (p0 + p1) / 2, np.column_stack([x, y, z]), length


def _rpy_of(R: np.ndarray) -> tuple[float, float, float]:
    pitch = math.atan2(-R[2, 0], math.hypot(R[0, 0], R[1, 0]))
    if abs(math.cos(pitch)) < 1e-9:
        return (math.atan2(-R[1, 2], R[1, 1]), pitch, 0.0)
    return (math.atan2(R[2, 1], R[2, 2]), pitch, math.atan2(R[1, 0], R[0, 0]))


def _shape_xml(s: Capsule | Box, tag: str) -> list[str]:
    if isinstance(s, Box):
        return [
            f'    <{tag}><origin xyz="{_vec(s.center_m)}" rpy="0 0 0"/>'
            f'<geometry><box size="{_vec(s.size_m)}"/></geometry></{tag}>'
        ]
    centre, R, length = capsule_frame(s)
    out = [
        f'    <{tag}><origin xyz="{_vec(centre)}" rpy="{_vec(_rpy_of(R))}"/>'
        f'<geometry><cylinder radius="{_f(s.radius_m)}" length="{_f(length)}"/></geometry></{tag}>'
    ]
    for p in (s.p0_m, s.p1_m):
        out.append(
            f'    <{tag}><origin xyz="{_vec(p)}" rpy="0 0 0"/>'
            f'<geometry><sphere radius="{_f(s.radius_m)}"/></geometry></{tag}>'
        )
    return out


def _inertia(link: LinkSpec) -> str:
    # A solid sphere of 5 cm radius per kilogram is coarse, but positive definite and harmless:
    # kinematics ignore it and the simulator uses its own actuator gains.
    i = 0.4 * max(link.mass_kg, 1e-4) * 0.05**2
    return (
        f'    <inertial><origin xyz="{_vec(link.com_m)}" rpy="0 0 0"/><mass value="{_f(max(link.mass_kg, 1e-4))}"/>'
        f'<inertia ixx="{_f(i)}" iyy="{_f(i)}" izz="{_f(i)}" ixy="0" ixz="0" iyz="0"/></inertial>'
    )


def to_urdf(desc: RobotDescription) -> str:
    """The URDF text of `desc` (visual and collision from the same primitives)."""
    lines = ['<?xml version="1.0"?>', f"<robot name={quoteattr(desc.name)}>"]
    for link in desc.links:
        lines.append(f"  <link name={quoteattr(link.name)}>")
        lines.append(_inertia(link))
        for s in link.shapes:
            lines += _shape_xml(s, "visual")
            lines += _shape_xml(s, "collision")
        lines.append("  </link>")
    for j in desc.joints:
        lines.append(f"  <joint name={quoteattr(j.name)} type={quoteattr(j.type)}>")
        lines.append(f"    <parent link={quoteattr(j.parent)}/><child link={quoteattr(j.child)}/>")
        lines.append(f'    <origin xyz="{_vec(j.xyz_m)}" rpy="{_vec(j.rpy_rad)}"/>')
        if j.type != "fixed":
            lines.append(f'    <axis xyz="{_vec(j.axis)}"/>')
            lines.append(
                f'    <limit lower="{_f(j.lower)}" upper="{_f(j.upper)}" '
                f'velocity="{_f(j.velocity)}" effort="{_f(j.effort)}"/>'
            )
        if j.mimic:
            lines.append(f'    <mimic joint={quoteattr(j.mimic)} multiplier="1" offset="0"/>')
        lines.append("  </joint>")
    lines.append("</robot>")
    return "\n".join(lines) + "\n"
