# Eye-to-hand calibration of the cell, written by calibration.store.
# T_base_camera maps camera coordinates to robot base coordinates (metres); rerun `cell calibrate`
# rather than editing it by hand.
T_base_camera:
  - [7.749715339555341e-05, 0.9849132878101127, -0.173048575519321, 0.5556156377694706]
  - [0.9999999962536682, -6.965526604818798e-05, 5.1388784805068395e-05, -0.00014656702575787596]
  - [3.855975243181689e-05, -0.1730485788535081, -0.9849132895183853, 0.6001991296378866]
  - [0.0, 0.0, 0.0, 1.0]
T_flange_board:
  - [0.9999999661298061, -0.00025955280914561284, 1.9306089785836424e-05, -0.10498563318242514]
  - [-0.0002595469992532478, -0.9999999212180427, -0.0003003319218972519, 0.07506054541930253]
  - [1.9384040258829537e-05, 0.0003003269008872171, -0.9999999547140049, 0.1750663863338544]
  - [0.0, 0.0, 0.0, 1.0]
metadata:
  created_utc: "2026-12-15T08:15:11Z"
  method: "DANIILIDIS+refine"
  samples: 15
  residual_position_mm_rms: 0.18222168066799913
  residual_position_mm_max: 0.33360194353451234
  residual_rotation_deg_rms: 0.07373991951719101
  reprojection_rms_px: 0.051080736737119416
  robot_id: "aubo_i5/sim"
  camera_id: "sim"
  command: "cell calibrate --sim --out /work/main/cell/configs/sim-calibration.yaml"
  run_dir: "/tmp/shipcal/logs/calibrate-20261215-081457"
