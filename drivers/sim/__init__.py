"""The simulated cell (MuJoCo): world, Table V objects, scene sampler, and the sim camera, arm and
gripper drivers (`drivers.sim.camera`, `.arm`, `.gripper`, which the registry loads for type `sim`).

The three drivers share one `SimWorld`, which the wiring builds first and hands to their factories as
`DriverContext.sim_world`. Importing this package imports no MuJoCo; building a world does. A trial
sets up its table with
`world.reset(sample_scene(world.spec, "multi", target="cup", seed=s))`; scoring and dataset code read the
ground truth from the world (`object_poses()`, `render_masks()`, `held_object()`), never through the
device contracts.
"""

from drivers.sim.config import (
    SimArmConfig,
    SimCameraConfig,
    SimGripperConfig,
    SimWorldSpec,
    camera_pose,
    depression_angle_deg,
    tray_fixtures,
)
from drivers.sim.objects import OBJECT_CLASSES, OBJECT_NAMES, OBJECTS, GraspLabel, ObjectModel, object_model
from drivers.sim.scene import PlacedObject, Scene, sample_scene
from drivers.sim.world import FlangeBoard, RenderOutput, SceneMasks, SimWorld

__all__ = [
    "OBJECTS",
    "OBJECT_CLASSES",
    "OBJECT_NAMES",
    "FlangeBoard",
    "GraspLabel",
    "ObjectModel",
    "PlacedObject",
    "RenderOutput",
    "Scene",
    "SceneMasks",
    "SimArmConfig",
    "SimCameraConfig",
    "SimGripperConfig",
    "SimWorld",
    "SimWorldSpec",
    "camera_pose",
    "depression_angle_deg",
    "object_model",
    "sample_scene",
    "tray_fixtures",
]
