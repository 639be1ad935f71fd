"""The planning model of the arm: Pinocchio kinematics plus coal collision geometry.

Built from the robot description (the same one the simulator uses). The gripper fingers are locked
open for planning: the arm has 6 degrees of freedom here, and collision checking is conservative.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import coal
import numpy as np
import pinocchio as pin

from cell.core.errors import PlanningError
from cell.core.geometry import rpy_matrix
from cell.robot.config import RobotConfig, WorkspaceConfig
from cell.robot.description import Capsule, RobotDescription, aubo_i5
from cell.robot.urdf import capsule_frame, to_urdf

__all__ = [
    "Collision",
    "HeightMap",
    "RobotModel",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Collision:
    first: str
    second: str

    def __str__(self) -> str:
        return f"{self.first} <-> {self.second}"


@dataclass(frozen=True)
class HeightMap:
    """Heights above the table on a grid of square cells, base frame: cell (j, i) spans
    x in [x0 + i * cell, x0 + (i + 1) * cell), y likewise with j."""

    origin_xy_m: tuple[float, float]  # (x0, y0), the grid's minimum corner
    cell_m: float
    heights_m: np.ndarray  # (ny, nx) metres above `table_z_m`, 0 = free
    table_z_m: float = 0.0

    def coal_shape(self) -> tuple[coal.HeightFieldAABB, pin.SE3]:
        """A coal height field covering every cell and its placement in the base frame. coal's surface
        runs straight between vertices, so a vertex sits at every cell corner at the height of the
        highest cell touching it: no cell dips below its height, and an obstacle's flank slopes down
        within one cell around it."""
        h = np.asarray(self.heights_m, float)
        ny, nx = h.shape
        v = np.zeros((ny + 1, nx + 1))
        for dj in (0, 1):
            for di in (0, 1):
                v[dj:dj + ny, di:di + nx] = np.maximum(v[dj:dj + ny, di:di + nx], h)
        x_dim, y_dim = nx * self.cell_m, ny * self.cell_m
        # coal's row 0 lies at +y/2, ours at the minimum y.
        field = coal.HeightFieldAABB(x_dim, y_dim, np.ascontiguousarray(v[::-1]), -0.01)
        x0, y0 = self.origin_xy_m
        return field, pin.SE3(np.eye(3), np.array([x0 + x_dim / 2, y0 + y_dim / 2, self.table_z_m]))


class RobotModel:
    """Forward kinematics, Jacobians and collision checks of the 6-axis arm with its gripper."""

    def __init__(
        self,
        description: RobotDescription,
        *,
        lower_rad: np.ndarray,
        upper_rad: np.ndarray,
        workspace: WorkspaceConfig | None = None,
        collision_margin_m: float = 0.0,
    ) -> None:
        self.description = description
        self.urdf = to_urdf(description)
        full = pin.buildModelFromXML(self.urdf)
        finger_ids = [full.getJointId(j.name) for j in description.joints if j.type == "prismatic"]
        q_ref = pin.neutral(full)
        for j in description.joints:
            if j.type == "prismatic":
                q_ref[full.joints[full.getJointId(j.name)].idx_q] = j.upper  # fingers fully open
        self.model = pin.buildReducedModel(full, finger_ids, q_ref)
        self.data = self.model.createData()
        if self.model.nq != 6:
            raise PlanningError(f"expected a 6-axis arm after locking the fingers, got nq={self.model.nq}")
        self.lower_rad = np.asarray(lower_rad, float)  # (6,)
        self.upper_rad = np.asarray(upper_rad, float)  # (6,)
        self.tcp_frame = self.model.getFrameId(description.tcp_link)
        self.flange_frame = self.model.getFrameId(description.flange_link)
        # TCP in the flange frame: a fixed offset along the flange z axis.
        self.T_flange_tcp = pin.SE3(np.eye(3), np.array([0.0, 0.0, description.gripper.tcp_offset_m]))
        self.collision_margin_m = float(collision_margin_m)
        self.geom_model = pin.GeometryModel()
        self._link_of: list[str] = []
        self._add_robot_geometry()
        self._n_robot_geoms = len(self._link_of)
        self._add_workspace(workspace)
        self._fixed_geoms = [(o.name, o.parentJoint, o.placement, o.geometry) for o in self.geom_model.geometryObjects]
        self._fixed_links = list(self._link_of)
        self.n_obstacles = 0
        self._obstacle_exempt: frozenset[str] = frozenset()
        self._add_pairs()
        self.geom_data = pin.GeometryData(self.geom_model)
        self._set_margins()

    def set_obstacles(self, height_map: HeightMap | None = None, exempt_links: tuple[str, ...] = ()) -> None:
        """Replace the scene's obstacles (what the camera sees on the table besides the target) with
        `height_map`, one coal height field; None clears them. The table and the fixtures stay.
        `exempt_links` are not checked against the height map (the fingers, whose descent the grasp
        planner checks against the depth itself, without the margins a height map needs)."""
        self._obstacle_exempt = frozenset(exempt_links)
        self.geom_model = pin.GeometryModel()
        self._link_of = []
        for (name, joint, placement, shape), link in zip(self._fixed_geoms, self._fixed_links, strict=True):
            self._add_shape(name, link, joint, placement, shape)
        self.n_obstacles = 0
        if height_map is not None and np.any(height_map.heights_m > 0):
            shape, placement = height_map.coal_shape()
            self._add_shape("obstacle/height_map", "obstacle/height_map", 0, placement, shape)
            self.n_obstacles = 1
        self._add_pairs()
        self.geom_data = pin.GeometryData(self.geom_model)
        self._set_margins()

    # ------------------------------------------------------------------------------------ factory
    @classmethod
    def from_config(cls, robot: RobotConfig, workspace: WorkspaceConfig | None, margin_m: float = 0.0) -> RobotModel:
        desc = aubo_i5(robot.gripper.geometry(), robot.lower_rad, robot.upper_rad, robot.max_velocity_rad_s)
        return cls(desc, lower_rad=robot.lower_rad, upper_rad=robot.upper_rad, workspace=workspace,
                   collision_margin_m=margin_m)

    # ----------------------------------------------------------------------------------- geometry
    def _add_shape(self, name: str, link: str, parent_joint: int, placement: pin.SE3, shape) -> None:
        obj = pin.GeometryObject(name, parent_joint, placement, shape)
        self.geom_model.addGeometryObject(obj)
        self._link_of.append(link)

    def _add_robot_geometry(self) -> None:
        for link in self.description.links:
            if not link.shapes:
                continue
            frame = self.model.frames[self.model.getFrameId(link.name)]
            for i, s in enumerate(link.shapes):
                if isinstance(s, Capsule):
                    centre, R, length = capsule_frame(s)
                    local = pin.SE3(R, centre)
                    shape = coal.Capsule(s.radius_m, length)
                else:
                    local = pin.SE3(np.eye(3), np.asarray(s.center_m, float))
                    shape = coal.Box(*s.size_m)
                self._add_shape(f"{link.name}/{i}", link.name, frame.parentJoint, frame.placement * local, shape)

    def _add_workspace(self, ws: WorkspaceConfig | None) -> None:
        if ws is None:
            return
        cx, cy = ws.table_center_xy_m
        sx, sy = ws.table_size_m
        top = ws.table_top_z_m
        self._add_shape(
            "table", "table", 0, pin.SE3(np.eye(3), np.array([cx, cy, top - ws.table_thickness_m / 2])),
            coal.Box(sx, sy, ws.table_thickness_m),
        )
        for fx in ws.fixtures:
            R = rpy_matrix(np.radians(fx.rpy_deg))
            self._add_shape(f"fixture/{fx.name}", fx.name, 0, pin.SE3(R, np.asarray(fx.position_m, float)),
                            coal.Box(*fx.size_m))

    def _add_pairs(self) -> None:
        allowed = self.description.allowed_contacts
        mounted = {"base_link", "shoulder_Link"}  # stand on the table by construction
        n = len(self._link_of)
        self._env_pair = []
        for i in range(n):
            for j in range(i + 1, n):
                a, b = self._link_of[i], self._link_of[j]
                robot_i, robot_j = i < self._n_robot_geoms, j < self._n_robot_geoms
                if not robot_i and not robot_j:
                    continue  # two obstacles
                if robot_i and robot_j and (a == b or frozenset((a, b)) in allowed):
                    continue
                if robot_i != robot_j and (a in mounted or b in mounted) and (
                    "table" in (a, b) or a.startswith("obstacle/") or b.startswith("obstacle/")
                ):
                    continue
                if robot_i != robot_j and (a in self._obstacle_exempt or b in self._obstacle_exempt) and (
                    a.startswith("obstacle/") or b.startswith("obstacle/")
                ):
                    continue
                self.geom_model.addCollisionPair(pin.CollisionPair(i, j))
                self._env_pair.append(not (robot_i and robot_j))

    def _set_margins(self) -> None:
        for k, env in enumerate(self._env_pair):
            req = self.geom_data.collisionRequests[k]
            req.security_margin = self.collision_margin_m if env else 0.0

    @property
    def n_collision_pairs(self) -> int:
        return len(self.geom_model.collisionPairs)

    # --------------------------------------------------------------------------------- kinematics
    def _check_q(self, q_rad: np.ndarray) -> np.ndarray:
        q = np.asarray(q_rad, dtype=float)
        if q.shape != (6,) or not np.all(np.isfinite(q)):
            raise PlanningError(f"joint configuration must be 6 finite values in rad, got {q!r}")
        return q

    def fk(self, q_rad: np.ndarray, frame: str = "tcp") -> pin.SE3:
        """Pose of `frame` ("tcp" or "flange") in the base frame."""
        q = self._check_q(q_rad)
        fid = self.tcp_frame if frame == "tcp" else self.flange_frame
        pin.forwardKinematics(self.model, self.data, q)
        return pin.updateFramePlacement(self.model, self.data, fid).copy()

    def jacobian(self, q_rad: np.ndarray, frame: str = "tcp") -> np.ndarray:
        """Geometric Jacobian of `frame`, expressed in the base frame's axes at the frame origin. # (6, 6)"""
        q = self._check_q(q_rad)
        fid = self.tcp_frame if frame == "tcp" else self.flange_frame
        return pin.computeFrameJacobian(self.model, self.data, q, fid, pin.LOCAL_WORLD_ALIGNED).copy()

    def within_limits(self, q_rad: np.ndarray, tol_rad: float = 1e-9) -> bool:
        q = np.asarray(q_rad, float)
        return bool(np.all(q >= self.lower_rad - tol_rad) and np.all(q <= self.upper_rad + tol_rad))

    # ---------------------------------------------------------------------------------- collision
    def collisions(self, q_rad: np.ndarray, first_only: bool = True) -> list[Collision]:
        """Colliding geometry pairs at `q_rad` (empty when free)."""
        q = self._check_q(q_rad)
        hit = pin.computeCollisions(self.model, self.data, self.geom_model, self.geom_data, q, first_only)
        if not hit:
            return []
        out = []
        for k, res in enumerate(self.geom_data.collisionResults):
            if res.isCollision():
                cp = self.geom_model.collisionPairs[k]
                out.append(Collision(self.geom_model.geometryObjects[cp.first].name,
                                     self.geom_model.geometryObjects[cp.second].name))
                if first_only:
                    break
        return out

    def in_collision(self, q_rad: np.ndarray) -> bool:
        q = self._check_q(q_rad)
        return bool(pin.computeCollisions(self.model, self.data, self.geom_model, self.geom_data, q, True))
