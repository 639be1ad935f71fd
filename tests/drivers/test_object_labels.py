"""The objects' grasp labels cover each family of good grasps densely (the rectangle metric's truth)."""

import math
from collections import defaultdict

import numpy as np
import pytest

from drivers.sim.objects import LABEL_ANGLE_STEP_DEG, LABEL_SPACING_M, OBJECTS


def _families(name: str):
    """Labels grouped as line families (closing across the long axis x, centres along it, one
    height) and angle families (same centre, several closing directions)."""
    lines, fans = defaultdict(list), defaultdict(list)
    for g in OBJECTS[name].grasps:
        T = g.T_object_grasp
        closing = T[:3, 1]
        angle = math.degrees(math.atan2(closing[1], closing[0])) % 180.0
        centre = tuple(np.round(T[:3, 3], 4))
        fans[centre].append(angle)
        if abs(angle - 90.0) < 1e-6 and abs(T[1, 3]) < 1e-9:  # closing across the object's long axis x
            lines[round(float(T[2, 3]), 4)].append(float(T[0, 3]))
    return lines, fans


@pytest.mark.parametrize("name", sorted(OBJECTS))
def test_labels_are_dense_along_lines_and_angles(name: str) -> None:
    """Neighbouring labels of a family are at most the label spacing / angle step apart, so a grasp
    between two of them stays within the rectangle metric's reach of one."""
    lines, fans = _families(name)
    assert len(OBJECTS[name].grasps) >= 5
    for xs in lines.values():
        gaps = np.diff(sorted(xs))
        # The corkscrew's two runs either side of the worm are separate families: a gap over the worm.
        gaps = gaps[gaps < 0.03]
        assert np.all(gaps <= LABEL_SPACING_M + 1e-9), (name, sorted(xs))
    for angles in fans.values():
        if len(angles) < 3:
            continue
        a = np.sort(angles)
        gaps = np.diff(a)
        gaps = gaps[gaps < 60.0]  # the cup leaves out the directions of its handle
        assert np.all(gaps <= LABEL_ANGLE_STEP_DEG + 1e-6), (name, a)


def test_corkscrew_labels_keep_the_pads_off_the_worm() -> None:
    """No corkscrew label puts a finger pad over the worm (it leaves the handle at x = 0)."""
    xs = [g.T_object_grasp[0, 3] for g in OBJECTS["corkscrew"].grasps]
    assert min(abs(x) for x in xs) >= 0.0155
