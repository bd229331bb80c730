# Which stages run, in order. A stage left out is loaded from `resume_from` when it is needed.
run: [intrinsics, init, batch]
init:
  knot_dt_s: 0.05
  quadrature: cubic
batch:
  knot_dt_s: 0.05
  stages: 3                # eKalibr's three cumulative stages (0: spline+camera, 1: +IMU extrinsics/biases, 2: +IMU maps)
  max_iterations: 50
  huber_px: 3.0
  time_offset_padding_s: 0.1
  optimize_time_offsets: true
  camera_sigma_px: null      # reprojection noise [px]; null: the data source's (simulator) or eKalibr's 0.8
