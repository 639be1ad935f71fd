"""What ships with the package: the checkpoint and the calibration of the simulated cell, and the
preflight that loads them."""

import numpy as np
import pytest

from calibration import load_calibration
from cell.cli import main
from cell.config import load_config, shipped_checkpoint_path, shipped_config_path
from perception.checkpoint import load_checkpoint
from perception.detector import GraspDetector


def test_default_checkpoint_is_the_family_one():
    """What `paths.checkpoint: ""` (every shipped config but the real-cell template, which names it) and a command
    without a checkpoint option use: the family checkpoint, trained to generalise."""
    assert shipped_checkpoint_path() == shipped_checkpoint_path("families-rgbd")
    assert load_config(shipped_config_path("sim.yaml")).checkpoint_path == shipped_checkpoint_path()
    assert load_config(shipped_config_path("aubo-real.yaml")).checkpoint_path == shipped_checkpoint_path()


def test_light_checkpoint_is_small_and_says_how_it_was_made():
    """The light checkpoint is at most 30 MB and records its training command, seed and metrics."""
    path = shipped_checkpoint_path("light")
    assert path.stat().st_size <= 30 * 1024 * 1024
    ck = load_checkpoint(path)
    assert ck["command"].startswith("cell train")
    assert ck["seed"] is not None
    assert ck["metrics"]["val"]["image_accuracy"] > 0
    assert ck["class_names"][0] == "background" and "cup" in ck["class_names"]
    # Trained with colour variant 2 left out (see the README): its instances are the object-wise test.
    seen = ck["training_objects"]
    assert len(seen) == 40 and not any(o.endswith(("#2", "@tint2")) for o in seen)


@pytest.mark.parametrize("name", ["families-rgbd", "light"])
def test_shipped_checkpoint_detects_in_a_simulated_frame(name):
    """Each shipped detector finds the target in a rendered single-object scene, at full camera resolution, from
    the simulated camera's frame (its depth with a stereo camera's holes)."""
    from cell.wiring import build_devices
    from drivers.sim import sample_scene

    cfg = load_config(shipped_config_path("sim.yaml"))
    devices = build_devices(cfg)
    with devices.camera:
        world = devices.context.sim_world
        world.reset(sample_scene(world.spec, mode="single", target="cup", seed=11), arm_q_rad=cfg.robot.home_rad)
        frame = devices.camera.capture()
        truth = world.render_masks().class_id
    assert np.isnan(frame.depth_m).any()  # the camera's holes
    det = GraspDetector.from_checkpoint(shipped_checkpoint_path(name))
    found = det.detect(frame.rgb, frame.depth_m, target="cup")  # the depth as the trial passes it
    assert len(found) == 1 and found[0].class_name == "cup"
    assert found[0].mask.shape == frame.rgb.shape[:2]
    g = found[0].grasp
    cup_id = det.class_names.index("cup")
    assert truth[round(g.y), round(g.x)] == cup_id  # the grasp centre lies on the cup


# Scene seeds of the held-out check: the training data drew its scene seeds at random from [0, 2**31) (4000 of
# them), so small seeds like these are not among them (see the README for the training commands).
HELD_OUT = (("cup", 9001), ("stapler", 9002), ("screwdriver", 9003), ("tape", 9004), ("spectacle-case", 9005))


@pytest.mark.parametrize("name", ["families-rgbd", "light"])
def test_shipped_checkpoint_meets_the_rectangle_metric_on_held_out_scenes(name):
    """On 5 rendered single-object scenes from held-out seeds, at full camera resolution, each shipped
    detector's grasp for the object matches a true grasp (Jaccard > 0.25, angle < 30 deg) in at least 4."""
    from cell.wiring import build_sim_world
    from drivers.sim import sample_scene
    from perception.datasets.synth import render_labelled
    from perception.metrics import rectangle_match

    cfg = load_config(shipped_config_path("sim.yaml"))
    det = GraspDetector.from_checkpoint(shipped_checkpoint_path(name))
    world = build_sim_world(cfg)
    hits = []
    try:
        for name, seed in HELD_OUT:
            world.reset(sample_scene(world.spec, mode="single", target=name, seed=seed), arm_q_rad=cfg.robot.home_rad)
            world.set_object_tint(name, (1.0, 1.0, 1.0))
            view = render_labelled(world, 640, 480, cfg.robot.gripper.stroke_m)
            assert view.positives, name  # the scene has true grasps to match
            found = [d for d in det.detect(view.rgb, view.depth_m) if d.class_name == name]
            hits.append(bool(found) and rectangle_match(found[0].grasp, view.positives, 0.25, 30.0))
    finally:
        world.close()
    assert sum(hits) >= 4, dict(zip([n for n, _ in HELD_OUT], hits, strict=True))


def test_shipped_sim_calibration_was_made_by_the_calibrate_command():
    """The simulated cell's calibration file exists, was made by `cell calibrate --sim` and is close to truth."""
    from drivers.sim import camera_pose

    cfg = load_config(shipped_config_path("sim.yaml"))
    rec = load_calibration(cfg.calibration_path)
    assert rec.metadata["command"].startswith("cell calibrate --sim")
    # Measured: 0.306 mm and 0.035 deg from the truth (the README's figures), with the simulator's
    # realistic sensors (colour noise, lens distortion, encoder noise and zero offsets); a file remade
    # from a worse run, or a moved simulated camera, breaks these bounds. A file remade on a different
    # simulator must bring its own measured bound.
    truth = camera_pose(cfg.sim)
    assert np.linalg.norm(rec.T_base_camera[:3, 3] - truth[:3, 3]) * 1000 < 0.4
    R = truth[:3, :3].T @ rec.T_base_camera[:3, :3]
    assert np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))) < 0.05


def test_check_sim_is_all_ok(capsys):
    """`cell check --sim` (the main job until the grasp task exists) reports every component ok."""
    code = main(["check", "--sim"])
    out = capsys.readouterr().out
    assert code == 0, out
    for component in ("config", "robot", "motion", "calibration", "checkpoint", "drivers", "arm", "gripper",
                      "camera"):
        assert any(line.startswith(component) and " ok " in line for line in out.splitlines()), component


FAMILIES = "families-rgbd.pt"  # the default, RGB-D, trained on object families (see the README)


def test_family_checkpoint_is_rgbd_and_says_how_it_was_made():
    """The family checkpoint, the default: RGB-D, started from the light checkpoint's weights,
    its last phase trained on family instances from the training seed range only (the held-out sets draw
    theirs from 1000000 up), with a crop verifier trained by `cell verifier` and a presence threshold chosen
    on held-out images with it, with the segmentation averaged with the mirror image's (seg_flip) and the
    normalised presence rule, which its detector then uses too."""
    path = shipped_checkpoint_path().with_name(FAMILIES)
    assert path.stat().st_size <= 30 * 1024 * 1024
    ck = load_checkpoint(path)
    assert ck["model_config"]["input"] == "rgbd" and ck["command"].startswith("cell train")
    # Family instances are name#<seed> ("none": empty scenes; name@tint<v>: a fixed model's tint).
    seeds = [int(o.rsplit("#", 1)[1]) for o in ck["training_objects"] if "#" in o]
    assert len(seeds) > 1000 and max(seeds) < 1_000_000
    assert ck["verifier"]["command"].startswith("cell verifier") and ck["verifier"]["config"]["input"] == "rgbd"
    assert "fam-val-mixed3" in ck["detection"]["data"] and ck["detection"]["seg_flip"] is True
    assert ck["detection"]["presence_rule"] == "normalised"
    det = GraspDetector.from_checkpoint(path)
    assert det.needs_depth and det.presence_threshold is not None and det.verifier is not None and det.seg_flip
    assert det.presence_rule == "normalised"


def test_family_checkpoint_finds_a_novel_instance_in_a_randomised_scene():
    """On a rendered scene of family instances from held-out seeds, with a randomised table, lights and
    camera, the family checkpoint finds the target given the frame's depth, with its grasp centre on it;
    without the depth it says in one line that it needs it."""
    import dataclasses

    from cell.core.errors import PerceptionError
    from cell.wiring import build_sim_world
    from drivers.sim import sample_scene
    from drivers.sim.config import SimRandomisation

    cfg = load_config(shipped_config_path("sim.yaml"))
    det = GraspDetector.from_checkpoint(shipped_checkpoint_path().with_name(FAMILIES)).without_threshold()
    spec = dataclasses.replace(cfg.sim, objects="sampled", instance_seeds=(1_000_000, 1_100_000),
                               randomise=SimRandomisation.everything(intrinsics=False, clutter=(0, 0)))
    world = build_sim_world(dataclasses.replace(cfg, sim=spec))
    try:
        world.reset(sample_scene(world.spec, mode="single", target="cup", seed=12), arm_q_rad=cfg.robot.home_rad)
        out = world.render(640, 480, rgb=True, depth=True, masks=True)
    finally:
        world.close()
    found = det.detect(out.rgb, out.depth_m, target="cup")
    assert len(found) == 1
    g = found[0].grasp
    assert out.masks.class_id[round(g.y), round(g.x)] == det.class_names.index("cup")
    with pytest.raises(PerceptionError, match="depth") as e:
        det.detect(out.rgb, target="cup")
    assert "\n" not in str(e.value)
