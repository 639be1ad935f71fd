# Eye-to-hand calibration of the cell, written by calibration.store.
# T_base_camera maps camera coordinates to robot base coordinates (metres); rerun `cell calibrate`
# rather than editing it by hand.
T_base_camera:
  - [7.555925917005445e-05, 0.9848053756910788, -0.17366164314767948, 0.5558010603126128]
  - [0.9999999970755303, -7.646403876447829e-05, 1.4802493034024843e-06, -3.827414141445417e-06]
  - [-1.1821113142192117e-05, -0.17366164275165788, -0.984805378588611, 0.6000218273424575]
  - [0.0, 0.0, 0.0, 1.0]
T_flange_board:
  - [0.9999999975982508, -6.928032020083942e-05, -1.9329211698696815e-06, -0.10499574992365646]
  - [-6.928037067717526e-05, -0.999999997258827, -2.6126189878091617e-05, 0.0750128572793067]
  - [-1.931111133823173e-06, 2.6126323729011595e-05, -0.9999999996568432, 0.17500176989872568]
  - [0.0, 0.0, 0.0, 1.0]
metadata:
  created_utc: "2026-12-13T09:09:51Z"
  method: "ANDREFF+refine"
  samples: 15
  residual_position_mm_rms: 0.067508748221008
  residual_position_mm_max: 0.1452442576042898
  residual_rotation_deg_rms: 0.0395442078048529
  reprojection_rms_px: 0.046506635232009826
  robot_id: "aubo_i5/sim"
  camera_id: "sim"
  command: "cell calibrate --sim"
  run_dir: "/work/main/logs/calibrate-20261213-090943"
