"""The objects' grasp labels cover each family of good grasps densely (the rectangle metric's truth),
for the fixed models and for instances of the object families alike."""

import math
from collections import defaultdict

import numpy as np
import pytest

from drivers.sim.families import sample_object
from drivers.sim.objects import LABEL_ANGLE_STEP_DEG, LABEL_SPACING_M, OBJECT_NAMES, OBJECTS, ObjectModel

_RIM_STEP_DEG = 30.0  # labels round a rim (cup, tape), one pad inside
_INSTANCE_SEEDS = range(12)


def _families(model: ObjectModel):
    """Labels grouped as line families (closing across the long axis x, centres along it, one
    height), angle families (same centre, several closing directions) and rims (centres on a circle
    about the object's axis, closing radially)."""
    lines, fans, rims = defaultdict(list), defaultdict(list), defaultdict(list)
    for g in model.grasps:
        T = g.T_object_grasp
        closing = T[:3, 1]
        angle = math.degrees(math.atan2(closing[1], closing[0])) % 180.0
        centre = tuple(np.round(T[:3, 3], 4))
        fans[centre].append(angle)
        if abs(angle - 90.0) < 1e-6 and abs(T[1, 3]) < 1e-9:  # closing across the object's long axis x
            lines[round(float(T[2, 3]), 4)].append(float(T[0, 3]))
        r = math.hypot(T[0, 3], T[1, 3])
        if r > 1e-6 and abs(abs(closing[:2] @ T[:2, 3]) / r - 1.0) < 1e-9:  # a radial closing direction
            rims[round(r, 4)].append(math.degrees(math.atan2(T[1, 3], T[0, 3])) % 360.0)
    return lines, fans, rims


def _assert_dense(model: ObjectModel) -> None:
    lines, fans, rims = _families(model)
    what = (model.name, model.seed, model.variant)
    for xs in lines.values():
        gaps = np.diff(sorted(xs))
        # The corkscrew's two runs either side of the worm are separate families: a gap over the worm.
        gaps = gaps[gaps < 0.03]
        assert np.all(gaps <= LABEL_SPACING_M + 1e-9), (*what, sorted(xs))
    for angles in fans.values():
        if len(angles) < 3:
            continue
        a = np.sort(angles)
        gaps = np.diff(a)
        gaps = gaps[gaps < 60.0]  # the cup leaves out the directions of its handle
        assert np.all(gaps <= LABEL_ANGLE_STEP_DEG + 1e-6), (*what, a)
    for around in rims.values():
        if len(around) < 3:
            continue
        a = np.sort(around)
        gaps = np.diff(np.append(a, a[0] + 360.0))
        gaps = gaps[gaps < 100.0]  # the side of a cup's handle
        assert np.all(gaps <= _RIM_STEP_DEG + 1e-6), (*what, a)


@pytest.mark.parametrize("name", sorted(OBJECTS))
def test_labels_are_dense_along_lines_and_angles(name: str) -> None:
    """Neighbouring labels of a family are at most the label spacing / angle step apart, so a grasp
    between two of them stays within the rectangle metric's reach of one."""
    assert len(OBJECTS[name].grasps) >= 5
    _assert_dense(OBJECTS[name])


@pytest.mark.parametrize("name", OBJECT_NAMES)
def test_family_instances_are_labelled_as_densely(name: str) -> None:
    """Every sampled instance has labels, as dense along its body, about its axis and round its rim
    as the fixed models' (every 10 mm, 15 deg, 30 deg)."""
    for seed in _INSTANCE_SEEDS:
        m = sample_object(name, seed)
        assert len(m.grasps) >= 3, (name, seed, m.variant)
        _assert_dense(m)


def test_round_things_get_axis_and_rim_labels() -> None:
    """Cans are labelled every 15 deg about the axis; cups and tapes also every 30 deg round the rim
    (all round for a tape and a handleless cup)."""
    for seed in _INSTANCE_SEEDS:
        can = sample_object("ring-pull-can", seed)
        _, fans, _ = _families(can)
        assert max(len(a) for a in fans.values()) == round(180 / LABEL_ANGLE_STEP_DEG)
        tape = sample_object("tape", seed)
        _, fans, rims = _families(tape)
        across = len(fans.get((0.0, 0.0, tape.grasps[0].T_object_grasp[2, 3].round(4)), []))
        around = max((len(a) for a in rims.values()), default=0)
        # Across the diameter where the stroke allows it, round the rim where a pad fits the hole.
        assert across in (0, 12) and around in (0, 12) and across + around > 0, (seed, across, around)
    cups = [sample_object("cup", s) for s in range(40)]
    bare = [c for c in cups if c.variant == "no-handle"]
    assert bare and all(max(len(a) for a in _families(c)[2].values()) == 12 for c in bare)


def test_corkscrew_labels_keep_the_pads_off_the_worm() -> None:
    """No corkscrew label puts a finger pad over the worm (it leaves the handle at x = 0)."""
    xs = [g.T_object_grasp[0, 3] for g in OBJECTS["corkscrew"].grasps]
    assert min(abs(x) for x in xs) >= 0.0155
