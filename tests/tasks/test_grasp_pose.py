"""Projecting a grasp into the image: the inverse of the ray-plane intersection `grasp_pose` uses, lens
distortion included, so that the executed grasp is drawn on the captured image where the arm goes."""

from __future__ import annotations

import numpy as np
import pytest

from cell.core.errors import PlanningError
from drivers.base import Intrinsics
from tasks.grasp_pose import _on_plane, grasp_outline_px, project_to_image

K_DISTORTED = Intrinsics(640, 480, 433.0, 431.0, 321.5, 238.0, (-0.04, 0.012, 0.0006, -0.0004, 0.0))
K_PINHOLE = Intrinsics(640, 480, 433.0, 431.0, 321.5, 238.0)


def _camera_looking_down(tilt_deg: float = 10.0) -> np.ndarray:
    """T_base_camera of a camera 0.6 m above the table looking down, tilted about base y. # (4, 4)"""
    a = np.radians(tilt_deg)
    R = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # x_cam = base y, z_cam = down
    tilt = np.array([[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]])
    T = np.eye(4)
    T[:3, :3] = tilt @ R
    T[:3, 3] = (0.55, 0.0, 0.6)
    return T


@pytest.mark.parametrize("K", [K_PINHOLE, K_DISTORTED], ids=["pinhole", "distorted"])
def test_projection_inverts_the_ray_plane_intersection(K):
    """A pixel's ray met with a plane, projected back, is the same pixel (to a thousandth of a pixel)."""
    T = _camera_looking_down()
    uv = np.array([[321.5, 238.0], [40.0, 30.0], [600.0, 450.0], [200.0, 400.0]])
    pts = np.array([_on_plane(u, v, 0.05, K, T) for u, v in uv])
    assert np.abs(project_to_image(pts, K, T) - uv).max() < 1e-3


def test_grasp_outline_is_the_opening_long_and_the_pads_wide():
    """The outline's corners, back on the grasp plane, span the opening along the TCP's y axis and the pad
    width along its x axis, centred on the grasp point."""
    K, T_bc = K_DISTORTED, _camera_looking_down()
    yaw = np.radians(30.0)
    T = np.eye(4)
    T[:3, 0] = (np.cos(yaw), np.sin(yaw), 0.0)
    T[:3, 1] = (np.sin(yaw), -np.cos(yaw), 0.0)
    T[:3, 2] = (0.0, 0.0, -1.0)
    T[:3, 3] = (0.5, 0.05, 0.03)
    outline = grasp_outline_px(T, 0.06, 0.022, K, T_bc)
    assert outline.shape == (5, 2) and np.allclose(outline[0], outline[-1])
    pts = np.array([_on_plane(u, v, 0.03, K, T_bc) for u, v in outline[:4]])
    assert np.allclose(pts.mean(axis=0), T[:3, 3], atol=1e-6)
    assert np.allclose(pts[1] - pts[0], 0.06 * T[:3, 1], atol=1e-6)
    assert np.allclose(pts[2] - pts[1], 0.022 * T[:3, 0], atol=1e-6)


def test_a_point_behind_the_camera_is_refused():
    """Projecting a point behind the camera is a PlanningError naming the calibration, not a wrong pixel."""
    with pytest.raises(PlanningError, match="behind the camera"):
        project_to_image(np.array([[0.55, 0.0, 1.0]]), K_PINHOLE, _camera_looking_down())
