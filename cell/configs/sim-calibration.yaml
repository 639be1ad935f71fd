# Eye-to-hand calibration of the cell, written by calibration.store.
# T_base_camera maps camera coordinates to robot base coordinates (metres); rerun `cell calibrate`
# rather than editing it by hand.
T_base_camera:
  - [0.0001265653138927743, 0.9847981142473904, -0.17370278684006615, 0.5558121972719572]
  - [0.999999986514931, -0.00014281906148119788, -8.107313933027184e-05, 3.6788410545823975e-05]
  - [-0.00010464874372175214, -0.17370277423662475, -0.9847981190432589, 0.6000004982125395]
  - [0.0, 0.0, 0.0, 1.0]
T_flange_board:
  - [0.9999999856202308, -0.00010587184973533535, 0.00013247901538326692, -0.10498056443489936]
  - [-0.00010587357190499059, -0.9999999943109896, 1.2992622545708828e-05, 0.07501217845635466]
  - [0.00013247763907652007, -1.3006648385121739e-05, -0.9999999911402513, 0.17497530336589326]
  - [0.0, 0.0, 0.0, 1.0]
metadata:
  created_utc: "2026-12-13T09:00:53Z"
  method: "HORAUD+refine"
  samples: 15
  residual_position_mm_rms: 0.08640585955996348
  residual_position_mm_max: 0.17148884603599363
  residual_rotation_deg_rms: 0.03071661052103138
  reprojection_rms_px: 0.04810930860611394
  robot_id: "aubo_i5/sim"
  camera_id: "sim"
  command: "cell calibrate --sim"
  run_dir: "/tmp/scratch/logs/calibrate-20261213-090050"
