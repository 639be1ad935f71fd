"""Scene obstacles as one coal height field: every cell covered at its height, nothing far outside,
exempt links not checked against it."""

import coal
import numpy as np

from cell.robot.config import RobotConfig, WorkspaceConfig
from cell.robot.model import HeightMap, RobotModel


def _hits(field, placement, x, y, z):
    box = coal.Box(0.0004, 0.0004, 0.0004)
    return coal.collide(field, coal.Transform3s(placement.rotation, placement.translation), box,
                        coal.Transform3s(np.eye(3), np.array([x, y, z])), coal.CollisionRequest(),
                        coal.CollisionResult()) > 0


def test_height_field_covers_each_cell_at_its_height():
    """Points just inside a cell's corners below its height collide; points a cell and a half away do not."""
    h = np.zeros((10, 12))
    h[4, 6] = 0.05  # x in [0.26, 0.27), y in [-0.06, -0.05) with the origin below
    field, placement = HeightMap((0.2, -0.1), 0.01, h).coal_shape()
    for x in (0.2602, 0.2698):
        for y in (-0.0598, -0.0502):
            assert _hits(field, placement, x, y, 0.048)
    assert not _hits(field, placement, 0.265, -0.055, 0.055)  # above it
    assert not _hits(field, placement, 0.285, -0.055, 0.01)  # 1.5 cells beside it


def test_exempt_links_are_not_checked_against_the_height_map():
    """With the fingers exempt, fewer pairs involve the height map, and clearing it restores the count."""
    m = RobotModel.from_config(RobotConfig(), WorkspaceConfig(), 0.005)
    base = m.n_collision_pairs
    h = np.zeros((20, 20))
    h[5:8, 5:8] = 0.04
    m.set_obstacles(HeightMap((0.3, -0.1), 0.01, h))
    full = m.n_collision_pairs
    m.set_obstacles(HeightMap((0.3, -0.1), 0.01, h), ("finger_left", "finger_right"))
    assert base < m.n_collision_pairs == full - 2
    m.set_obstacles(None)
    assert m.n_collision_pairs == base
