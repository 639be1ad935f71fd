"""Configuration of the simulated cell: the world (table, tripod camera, fixtures, physics) and the
three simulated devices.

Each section is a `ConfigSection`: its fields are checked on construction by their types and the rules in
their `metadata` (for tuple fields the bounds apply to each element), then by the section's `validate()`,
whether it comes from YAML or from code. Fixtures are the planner's workspace boxes (`BoxConfig`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from cell.core.geometry import look_at
from cell.core.validate import ConfigSection, FieldError
from cell.robot.config import BoxConfig

# The shape sets family instances draw from (drivers.sim.families.MORE_VARIANTS says what "all" adds). Kept
# here, with the config that names them, so that families and the config share one spelling.
FAMILY_SHAPES = ("base", "all")

__all__ = [
    "MAX_CLUTTER",
    "SimArmConfig",
    "SimCameraConfig",
    "SimGripperConfig",
    "SimRandomisation",
    "SimWorldSpec",
    "camera_pose",
    "depression_angle_deg",
    "tray_fixtures",
]

# The paper's tripod: about 60 cm above the table, optical axis 80 deg below the horizontal, on the
# side of the table opposite the arm. Looking at the workspace centre from 0.6 m up at 80 deg puts the
# camera 0.6 / tan(80 deg) = 0.106 m beyond that centre.
_CAMERA_HEIGHT_M = 0.60
_DEPRESSION_DEG = 80.0
_WORKSPACE_CENTRE_M = (0.45, 0.0, 0.0)
_CAMERA_POSITION_M = (
    _WORKSPACE_CENTRE_M[0] + _CAMERA_HEIGHT_M / math.tan(math.radians(_DEPRESSION_DEG)),
    0.0,
    _CAMERA_HEIGHT_M,
)


def tray_fixtures(
    center_xy_m: tuple[float, float], inner_m: float = 0.16, wall_m: float = 0.01, height_m: float = 0.04
) -> tuple[BoxConfig, ...]:
    """A square tray (floor plate and four walls) standing on the table: a place target, as workspace
    boxes (the planner avoids them; the simulator builds them)."""
    cx, cy = center_xy_m
    half = inner_m / 2 + wall_m / 2
    outer = inner_m + 2 * wall_m
    return (
        BoxConfig("tray_floor", (outer, outer, 0.005), (cx, cy, 0.0025)),
        BoxConfig("tray_wall_n", (wall_m, outer, height_m), (cx + half, cy, height_m / 2)),
        BoxConfig("tray_wall_s", (wall_m, outer, height_m), (cx - half, cy, height_m / 2)),
        BoxConfig("tray_wall_e", (inner_m, wall_m, height_m), (cx, cy + half, height_m / 2)),
        BoxConfig("tray_wall_w", (inner_m, wall_m, height_m), (cx, cy - half, height_m / 2)),
    )


_ALL_HUES = (0.0, 360.0)
# The texture kinds of drivers.sim.textures (TABLE_TEXTURES, OBJECT_TEXTURES; "image": a procedural
# picture, a background that is no table).
_TABLE_TEXTURES = ("plain", "wood", "checks", "noise", "cloth", "image")
_OBJECT_TEXTURES = ("plain", "stripes", "checks", "noise", "gradient")
MAX_CLUTTER = 8  # texture slots are made for this many clutter bodies


@dataclass(frozen=True)
class SimRandomisation(ConfigSection):
    """Domain randomisation of the simulated scenes (the `sim.randomise:` section), drawn per scene from
    its seed. All off by default, so `cell run --sim` sees the cell as configured; `cell dataset synth
    --randomise` turns them on for training data.

    `hue_range_deg` (wrapping at 360, e.g. [300, 60]) bounds the hues of sampled objects, clutter and
    the table; `table_textures` and `object_textures` the texture kinds drawn, `light_kelvin` the
    lights' colour temperature: leave some out of a training set to test on unseen looks.
    """

    SECTION: ClassVar[str] = "sim.randomise"

    table: bool = False  # the table's colour and texture
    lights: bool = False  # number of lights, direction, intensity, colour temperature, shadows on/off
    camera_pose: bool = False  # tripod height, depression, yaw and roll jitter (bounds below)
    intrinsics: bool = False  # focal length and principal point jitter (bounds below)
    clutter: tuple[int, int] = field(default=(0, 0), metadata={"min": 0, "max": MAX_CLUTTER, "length": 2})
    hue_range_deg: tuple[float, float] = field(default=_ALL_HUES, metadata={"min": 0.0, "max": 360.0, "length": 2})
    # Colour temperature of the scene's lights (K), drawn in [low, high]: keep a range out of training
    # (e.g. 3500:7500 there, 2700:3500 for a warm-light test set) to test on unseen lighting.
    light_kelvin: tuple[float, float] = field(
        default=(2700.0, 7500.0), metadata={"min": 1500.0, "max": 12000.0, "length": 2}
    )
    table_textures: tuple[str, ...] = _TABLE_TEXTURES
    object_textures: tuple[str, ...] = _OBJECT_TEXTURES
    camera_height_m: float = field(default=0.05, metadata={"min": 0.0, "max": 0.3})  # +- this
    camera_depression_deg: float = field(default=5.0, metadata={"min": 0.0, "max": 20.0})
    camera_yaw_deg: float = field(default=3.0, metadata={"min": 0.0, "max": 30.0})
    camera_roll_deg: float = field(default=3.0, metadata={"min": 0.0, "max": 30.0})
    focal_fraction: float = field(default=0.04, metadata={"min": 0.0, "max": 0.3})  # +- this share of f
    principal_fraction: float = field(default=0.01, metadata={"min": 0.0, "max": 0.1})  # +- of the image size

    def validate(self) -> None:
        lo, hi = self.clutter
        if lo > hi:
            raise FieldError("clutter", f"expected [min, max] with min <= max, found {list(self.clutter)}")
        if self.light_kelvin[0] >= self.light_kelvin[1]:
            raise FieldError("light_kelvin", f"expected [low, high] with low < high, found {list(self.light_kelvin)}")
        if self.hue_range_deg[0] == self.hue_range_deg[1]:
            raise FieldError("hue_range_deg", f"expected two different hues, found {list(self.hue_range_deg)}")
        for key, kinds, allowed in (
            ("table_textures", self.table_textures, _TABLE_TEXTURES),
            ("object_textures", self.object_textures, _OBJECT_TEXTURES),
        ):
            bad = [k for k in kinds if k not in allowed]
            if not kinds or bad:
                raise FieldError(key, f"expected some of {', '.join(allowed)}, found {list(kinds)}")

    @property
    def any(self) -> bool:
        """Whether anything about a scene's looks is randomised."""
        return self.table or self.lights or self.camera_pose or self.intrinsics or self.clutter[1] > 0

    @staticmethod
    def everything(**changes) -> SimRandomisation:
        """All randomisations on (with up to four clutter objects), then `changes`."""
        base = {"table": True, "lights": True, "camera_pose": True, "intrinsics": True, "clutter": (0, 4)}
        return SimRandomisation(**{**base, **changes})


@dataclass(frozen=True)
class SimWorldSpec(ConfigSection):
    """The simulated table, tripod camera, fixtures and physics (the `sim:` section).

    World frame = robot base frame: x away from the robot towards the camera, z up, the base standing
    on the table top at `table_top_z_m`.
    """

    SECTION: ClassVar[str] = "sim"

    table_center_xy_m: tuple[float, float] = field(
        default=(0.35, 0.0), metadata={"min": -2.0, "max": 2.0, "length": 2}
    )
    table_size_m: tuple[float, float] = field(default=(1.6, 1.2), metadata={"min": 0.2, "max": 5.0, "length": 2})
    table_thickness_m: float = field(default=0.05, metadata={"min": 0.005, "max": 0.2})
    table_top_z_m: float = field(default=0.0, metadata={"min": -0.5, "max": 0.5})
    table_friction: float = field(default=0.6, metadata={"min": 0.05, "max": 2.0})
    timestep_s: float = field(default=0.002, metadata={"min": 1e-4, "max": 0.01})
    camera_position_m: tuple[float, float, float] = field(
        default=_CAMERA_POSITION_M, metadata={"min": -3.0, "max": 3.0, "length": 3}
    )
    camera_look_at_m: tuple[float, float, float] = field(
        default=_WORKSPACE_CENTRE_M, metadata={"min": -3.0, "max": 3.0, "length": 3}
    )
    # (x_min, y_min, x_max, y_max) on the table where scenes put objects: inside the camera's view and
    # reachable with a top-down grasp.
    scene_region_m: tuple[float, float, float, float] = field(
        default=(0.3, -0.24, 0.62, 0.24), metadata={"min": -2.0, "max": 2.0, "length": 4}
    )
    fixtures: tuple[BoxConfig, ...] = ()  # e.g. tray_fixtures((0.18, -0.42)); table top z is 0
    fixture_rgba: tuple[float, float, float, float] = field(
        default=(0.55, 0.55, 0.6, 1.0), metadata={"min": 0.0, "max": 1.0, "length": 4}
    )
    # Arm configuration the world starts in (the cell's usual home, -30 20 90 -20 90 0 deg): TCP above
    # the base side of the table, gripper pointing down, out of the camera's view.
    initial_arm_q_rad: tuple[float, ...] = field(
        default=tuple(math.radians(a) for a in (-30.0, 20.0, 90.0, -20.0, 90.0, 0.0)),
        metadata={"min": -math.pi, "max": math.pi, "length": 6},
    )
    # Physics. An elliptic cone with a high impratio and a few noslip iterations keep a squeezed object
    # from creeping out of the fingers (MuJoCo's regularised friction otherwise lets it slide slowly).
    cone: str = field(default="elliptic", metadata={"choices": ("elliptic", "pyramidal")})
    impratio: float = field(default=10.0, metadata={"min": 1.0, "max": 100.0})
    noslip_iterations: int = field(default=4, metadata={"min": 0, "max": 50})
    solver_iterations: int = field(default=50, metadata={"min": 1, "max": 1000})
    settle_s: float = field(default=0.3, metadata={"min": 0.0, "max": 5.0})  # physics run after reset()
    # Which objects scenes hold: the ten fixed Table V models ("fixed", what the shipped checkpoint was
    # trained on) or instances of the object families drawn per scene ("sampled"), their seeds from
    # [instance_seeds[0], instance_seeds[1]) (keep a training set's and a test set's ranges apart).
    objects: str = field(default="fixed", metadata={"choices": ("fixed", "sampled")})
    instance_seeds: tuple[int, int] = field(default=(0, 100_000), metadata={"min": 0, "length": 2})
    # The shape variants sampled instances draw from: "base" (what the family checkpoint was trained on) or
    # "all", which adds a standing lipstick and a waiter's-friend corkscrew (drivers.sim.families.MORE_VARIANTS).
    family_shapes: str = field(default="base", metadata={"choices": FAMILY_SHAPES})
    randomise: SimRandomisation = field(default_factory=SimRandomisation)

    def validate(self) -> None:
        if self.instance_seeds[0] >= self.instance_seeds[1]:
            raise FieldError(
                "instance_seeds", f"expected [first, end) with first < end, found {list(self.instance_seeds)}"
            )
        x0, y0, x1, y1 = self.scene_region_m
        if not (x0 < x1 and y0 < y1):
            raise FieldError(
                "scene_region_m",
                f"expected (x_min, y_min, x_max, y_max) with x_min < x_max and y_min < y_max, "
                f"found {list(self.scene_region_m)}",
            )
        tx, ty = self.table_center_xy_m
        sx, sy = self.table_size_m
        if x0 < tx - sx / 2 or x1 > tx + sx / 2 or y0 < ty - sy / 2 or y1 > ty + sy / 2:
            table = [round(v, 6) for v in (tx - sx / 2, ty - sy / 2, tx + sx / 2, ty + sy / 2)]
            raise FieldError(
                "scene_region_m", f"expected a region on the table {table}, found {list(self.scene_region_m)}"
            )
        d = np.subtract(self.camera_look_at_m, self.camera_position_m)
        if np.linalg.norm(d) < 1e-3 or np.linalg.norm(d[:2]) < 1e-6:
            raise FieldError(
                "camera_look_at_m",
                f"expected a point away from camera_position_m = {list(self.camera_position_m)} and not straight "
                f"below it (the image's up direction would be undefined), found {list(self.camera_look_at_m)}",
            )


def depression_angle_deg(spec: SimWorldSpec) -> float:
    """Angle of the camera's optical axis below the horizontal, degrees."""
    d = np.subtract(spec.camera_look_at_m, spec.camera_position_m)
    return float(math.degrees(math.atan2(-d[2], math.hypot(d[0], d[1]))))


def camera_pose(spec: SimWorldSpec) -> np.ndarray:
    """T_world_camera of the tripod camera, OpenCV convention (x right, y down, z forward). # (4, 4)

    The image's x axis is kept horizontal (world z is up), so the robot appears at the top edge of the
    image; `SimWorldSpec` refuses a camera looking straight down, where that axis is undefined.
    """
    return look_at(spec.camera_position_m, spec.camera_look_at_m, up=(0.0, 0.0, 1.0))


@dataclass(frozen=True)
class SimCameraConfig(ConfigSection):
    """The simulated RGB-D camera (the `camera:` section, type `sim`): a RealSense-D435-like colour
    stream with depth aligned to it."""

    SECTION: ClassVar[str] = "devices.camera"

    width_px: int = field(default=640, metadata={"min": 16, "max": 2048})
    height_px: int = field(default=480, metadata={"min": 16, "max": 2048})
    fovy_deg: float = field(default=58.0, metadata={"min": 10.0, "max": 150.0})
    depth_noise_std_m: float = field(default=0.001, metadata={"min": 0.0, "max": 0.1})
    depth_unit_m: float = field(default=0.001, metadata={"min": 0.0, "max": 0.01})  # quantisation, 0 = none
    hole_fraction: float = field(default=0.005, metadata={"min": 0.0, "max": 0.5})  # random NaN pixels
    edge_holes: bool = True  # NaN where depth jumps by more than `edge_jump_m` (stereo shadow at edges)
    edge_jump_m: float = field(default=0.02, metadata={"min": 0.001, "max": 1.0})
    min_range_m: float = field(default=0.28, metadata={"min": 0.0, "max": 10.0})
    max_range_m: float = field(default=3.0, metadata={"min": 0.1, "max": 20.0})
    seed: int = field(default=0, metadata={"min": 0})
    # Colour sensor noise, added behind the lens: Gaussian read noise of this standard deviation (DN,
    # 8-bit levels) plus shot noise whose variance grows with the signal, rgb_shot_noise_gain_dn * DN
    # (the DN one photo-electron adds; 0 = none). The defaults give about 1.9 DN in mid-grey, what a
    # RealSense D435's colour stream shows indoors; both 0 = the clean render.
    rgb_read_noise_dn: float = field(default=1.0, metadata={"min": 0.0, "max": 50.0})
    rgb_shot_noise_gain_dn: float = field(default=0.02, metadata={"min": 0.0, "max": 10.0})
    # Lens distortion, Brown-Conrady in OpenCV's order (k1, k2, p1, p2, k3) on normalised image
    # coordinates: the camera renders the ideal pinhole view, warps it through this lens and reports
    # the coefficients in its Intrinsics. The defaults are of the size OpenCV fits to a D435 colour
    # lens (at most 6 px displacement, in the corners; 1.4 px halfway out); all 0 = a pinhole camera.
    distortion: tuple[float, ...] = field(
        default=(0.08, -0.2, 5e-4, -4e-4, 0.1), metadata={"min": -2.0, "max": 2.0, "length": 5}
    )
    # Render quality: shadows from the key light, multisample anti-aliasing (each costs render time).
    shadows: bool = True
    antialias_samples: int = field(default=0, metadata={"min": 0, "max": 16})
    # Fault injection: 0-based capture indices (counted since connect()) that raise a timeout
    # DeviceError, and "every n-th capture is dropped" (0 = never).
    fail_on_capture: tuple[int, ...] = field(default=(), metadata={"min": 0})
    drop_every: int = field(default=0, metadata={"min": 0})

    def validate(self) -> None:
        if self.min_range_m >= self.max_range_m:
            raise FieldError(
                "min_range_m", f"expected a value below max_range_m = {self.max_range_m}, found {self.min_range_m}"
            )
        # The lens must map radii one to one out to the image corners (a little beyond, for the
        # tangential terms), or the image could not be warped through it.
        k1, k2, _, _, k3 = self.distortion
        f_px = (self.height_px / 2.0) / math.tan(math.radians(self.fovy_deg) / 2.0)
        r = np.linspace(0.0, 1.1 * math.hypot(self.width_px / 2.0, self.height_px / 2.0) / f_px, 256)
        slope = 1.0 + 3.0 * k1 * r**2 + 5.0 * k2 * r**4 + 7.0 * k3 * r**6  # d(r_distorted)/dr
        if slope.min() <= 0.05:
            raise FieldError(
                "distortion",
                f"expected a lens that keeps the image one to one out to its corners, found {list(self.distortion)}, "
                f"which folds the image back at {r[int(np.argmin(slope > 0.05))] * f_px:.0f} px from the centre; "
                "use smaller k1, k2, k3",
            )


@dataclass(frozen=True)
class SimArmConfig(ConfigSection):
    """The simulated arm's joint servos and faults (the `arm:` section, type `sim`).

    Each joint is driven by a position servo with velocity feed-forward (kp, kv) on top of gravity
    compensation; the rotor inertia reflected through the gearbox is the joint's armature.
    """

    SECTION: ClassVar[str] = "devices.arm"

    kp_nm_per_rad: tuple[float, ...] = field(
        default=(3.0e4, 3.0e4, 2.0e4, 6.0e3, 6.0e3, 4.0e3), metadata={"min": 1.0, "max": 1e7, "length": 6}
    )
    kv_nms_per_rad: tuple[float, ...] = field(
        default=(1.2e3, 1.2e3, 8.0e2, 1.5e2, 1.5e2, 1.0e2), metadata={"min": 0.0, "max": 1e6, "length": 6}
    )
    armature_kgm2: tuple[float, ...] = field(
        default=(0.6, 0.6, 0.3, 0.08, 0.08, 0.05), metadata={"min": 0.0, "max": 100.0, "length": 6}
    )
    max_torque_nm: tuple[float, ...] = field(
        default=(400.0, 400.0, 300.0, 120.0, 120.0, 80.0), metadata={"min": 1.0, "max": 1e5, "length": 6}
    )
    # What the joint encoders report. Each reading carries Gaussian noise of this standard deviation
    # (about one count of a 19-bit absolute encoder), drawn once per physical state: reading twice
    # while nothing moved gives the same angles, as one controller cycle's state does.
    encoder_noise_std_rad: float = field(default=1e-5, metadata={"min": 0.0, "max": 0.01})
    # Zero offsets of the encoders: the body stands at the encoder angle plus this. The servos regulate
    # the encoder angle, so a commanded q puts the body at q + offset while joint_positions() reads q
    # (plus noise): the error of a real arm against its nominal kinematics (the URDF, which planning
    # and calibration use) until its zeros are calibrated. About 0.3 mm at the flange at the defaults.
    joint_zero_offset_rad: tuple[float, ...] = field(
        default=(3e-4, -2e-4, 4e-4, -3e-4, 2e-4, -4e-4), metadata={"min": -0.05, "max": 0.05, "length": 6}
    )
    seed: int = field(default=0, metadata={"min": 0})  # of the encoder noise
    # A trajectory must start this close to the measured position (a real controller refuses a jump).
    start_tolerance_rad: float = field(default=0.02, metadata={"min": 0.0, "max": 1.0})
    # Tracking error above this means the arm hit something: the controller enters ProtectiveStop,
    # as the real one does on a collision. 0 disables the check.
    collision_error_rad: float = field(default=0.05, metadata={"min": 0.0, "max": 1.0})
    pace_realtime: bool = False  # sleep so that execution takes wall time (viewing); tests leave it off
    # Fault injection, in seconds of sim time: the controller enters ProtectiveStop / drops the
    # connection once sim time passes these while executing (None = never).
    protective_stop_at_s: float | None = field(default=None, metadata={"min": 0.0})
    lose_connection_at_s: float | None = field(default=None, metadata={"min": 0.0})


@dataclass(frozen=True)
class SimGripperConfig(ConfigSection):
    """The simulated parallel-plate gripper (the `gripper:` section, type `sim`)."""

    SECTION: ClassVar[str] = "devices.gripper"

    max_force_n: float = field(default=100.0, metadata={"min": 1.0, "max": 1000.0})  # per jaw, force_frac=1
    speed_m_s: float = field(default=0.12, metadata={"min": 0.005, "max": 1.0})  # jaw opening rate
    pad_friction: float = field(default=1.2, metadata={"min": 0.1, "max": 3.0})  # rubber pads
    timeout_s: float = field(default=3.0, metadata={"min": 0.1, "max": 60.0})  # sim time per open/close
    min_holding_width_m: float = field(default=0.002, metadata={"min": 0.0, "max": 0.05})
    # Fault injection: 0-based close() indices (since connect()) that fault the gripper.
    fault_on_close: tuple[int, ...] = field(default=(), metadata={"min": 0})
