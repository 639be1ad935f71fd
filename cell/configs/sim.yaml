# The simulated cell: an AUBO i5 with a parallel-plate gripper on a table, an RGB-D camera on a tripod
# about 0.6 m above the table looking down at 80 deg, opposite the arm. Every device is the MuJoCo
# simulation; the camera pose under `sim` is the simulator's ground truth, which only the simulator
# reads -- the rest of the cell uses the calibration file made by `cell calibrate --sim`.
name: sim-cell

robot:
  model: aubo_i5
  joint_lower_deg: [-175, -175, -175, -175, -175, -175]
  joint_upper_deg: [175, 175, 175, 175, 175, 175]
  max_velocity_rad_s: [2.6, 2.6, 2.6, 3.1, 3.1, 3.1]
  max_acceleration_rad_s2: [30, 30, 30, 25, 25, 25]
  max_jerk_rad_s3: [300, 300, 300, 300, 300, 300]
  speed_scale: 0.5
  home_deg: [-30, 20, 90, -20, 90, 0]
  controller_period_s: 0.008
  cartesian_speed_m_s: 0.15
  cartesian_acceleration_m_s2: 0.6
  cartesian_jerk_m_s3: 6.0
  gripper:
    stroke_m: 0.085
    body_length_m: 0.11
    finger_length_m: 0.05

planning:
  collision_margin_m: 0.005
  pregrasp_offset_m: 0.10
  lift_m: 0.15

workspace:
  table_size_m: [1.6, 1.2]
  table_center_xy_m: [0.35, 0.0]
  table_thickness_m: 0.05
  table_top_z_m: 0.0
  fixtures: []

safety:
  tcp_min_m: [-0.30, -0.80, 0.005]
  tcp_max_m: [0.90, 0.80, 1.10]
  max_step_rad: 0.05

# The simulated sensors are not ideal by default: the camera has a small lens distortion and colour noise,
# the arm's encoders read with noise and zero offsets (drivers/sim/config.py). Ideal ones, for comparison:
#   camera: {type: sim, distortion: [0, 0, 0, 0, 0], rgb_read_noise_dn: 0, rgb_shot_noise_gain_dn: 0}
#   arm: {type: sim, encoder_noise_std_rad: 0, joint_zero_offset_rad: [0, 0, 0, 0, 0, 0]}
devices:
  arm: {type: sim}
  gripper: {type: sim}
  camera: {type: sim}

sim: {}

paths:
  calibration_file: sim-calibration.yaml
  checkpoint: ""
  logs_dir: logs

task:
  target: cup
  trials: 10
  scene: single
  seed: 0
