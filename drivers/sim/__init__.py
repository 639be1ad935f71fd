"""The simulated cell (MuJoCo): world, Table V objects and their parametric families, scene sampler with
domain randomisation, and the sim camera, arm and gripper drivers (`drivers.sim.camera`, `.arm`,
`.gripper`, which the registry loads for type `sim`).

The three drivers share one `SimWorld`, which the wiring builds first and hands to their factories as
`DriverContext.sim_world`. Importing this package imports no MuJoCo; building a world does. A trial
sets up its table with
`world.reset(sample_scene(world.spec, "multi", target="cup", seed=s))`; scoring and dataset code read the
ground truth from the world (`object_poses()`, `object_model(name).grasps`, `render_masks()`,
`held_object()`, `camera_pose()`, `intrinsics()`), never through the device contracts. With
`sim.objects: sampled` scenes hold family instances (`sample_object`), and `sim.randomise` adds clutter
and randomised looks (table, lights, camera jitter).
"""

from drivers.sim.config import (
    SimArmConfig,
    SimCameraConfig,
    SimGripperConfig,
    SimRandomisation,
    SimWorldSpec,
    camera_pose,
    depression_angle_deg,
    tray_fixtures,
)
from drivers.sim.families import sample_clutter, sample_object
from drivers.sim.looks import SceneLooks
from drivers.sim.objects import OBJECT_CLASSES, OBJECT_NAMES, OBJECTS, GraspLabel, ObjectModel, object_model
from drivers.sim.scene import SCENE_MODES, PlacedObject, Scene, sample_scene
from drivers.sim.world import FlangeBoard, RenderOutput, SceneMasks, SimWorld

__all__ = [
    "OBJECTS",
    "OBJECT_CLASSES",
    "OBJECT_NAMES",
    "SCENE_MODES",
    "FlangeBoard",
    "GraspLabel",
    "ObjectModel",
    "PlacedObject",
    "RenderOutput",
    "Scene",
    "SceneLooks",
    "SceneMasks",
    "SimArmConfig",
    "SimCameraConfig",
    "SimGripperConfig",
    "SimRandomisation",
    "SimWorld",
    "SimWorldSpec",
    "camera_pose",
    "depression_angle_deg",
    "object_model",
    "sample_clutter",
    "sample_object",
    "sample_scene",
    "tray_fixtures",
]
