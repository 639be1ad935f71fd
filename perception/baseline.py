"""A no-learning grasp baseline: the ground-truth mask's centroid, closing across the mask's short axis.

It shows how much of an accuracy figure is the network's own: on single-object scenes a mask alone
already places a fair grasp, so a network must beat this clearly before its figure means much.

The grasp (`mask_grasp`): centre at the mask's centroid; the closing direction along the mask's minor
principal axis (the eigenvector of the pixel coordinates' covariance with the smaller eigenvalue, PCA);
the opening the mask's extent along that axis (the 2nd to 98th percentile of its pixels' projections,
so a stray pixel does not widen it) times `OPENING_FACTOR`, as a gripper opens wider than the object;
the plates `JAW_FACTOR` of the opening wide. Only the mask is read: no image, no depth, no training.
"""

from __future__ import annotations

import numpy as np

from perception.grasp import GraspRect

__all__ = ["JAW_FACTOR", "OPENING_FACTOR", "mask_grasp"]

OPENING_FACTOR = 1.3  # the jaws open this much wider than the mask is across
JAW_FACTOR = 0.5  # plate width as a share of the opening
_EXTENT_PERCENTILES = (2.0, 98.0)


def mask_grasp(mask: np.ndarray) -> GraspRect | None:
    """The baseline grasp of one object's (H, W) bool mask (see the module docstring); None for an empty mask."""
    ys, xs = np.nonzero(np.asarray(mask))
    if xs.size == 0:
        return None
    pts = np.stack([xs, ys], axis=1).astype(np.float64)  # (N, 2) as (x, y)
    centre = pts.mean(axis=0)
    rel = pts - centre
    if xs.size < 2:
        across = np.array([1.0, 0.0])
    else:
        _, vecs = np.linalg.eigh(rel.T @ rel)  # eigenvalues ascending: column 0 is the minor axis
        across = vecs[:, 0]
    proj = rel @ across
    lo, hi = np.percentile(proj, _EXTENT_PERCENTILES)
    # A pixel is a unit square: the extent of n pixels in a row is n, not n - 1.
    opening = (float(hi - lo) + 1.0) * OPENING_FACTOR
    # GraspRect angles are counter-clockwise on screen, image y points down.
    angle = float(np.arctan2(-across[1], across[0]))
    return GraspRect(float(centre[0]), float(centre[1]), angle, opening, opening * JAW_FACTOR)
