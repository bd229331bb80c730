# Which stages run, in order. A stage left out is loaded from `resume_from` when it is needed.
run: [frontend, intrinsics, init, batch]
frontend: {}               # FrontEndConfig overrides for the event front end, e.g.
                           #   +stages.frontend.ransac_inlier_ratio_thd=0.8 +stages.frontend.decay_s=0.015
init:
  knot_dt_s: auto          # the batch's setting is used (kept for the init-only runs)
  quadrature: cubic
batch:
  knot_dt_s: auto          # spline knot spacing [s], or auto: the largest spacing whose gyro-only spline fits
                           # the reference gyro within 25 % of the finest grid's misfit (eKalibr: fixed 0.05)
  stages: 3                # eKalibr's three cumulative stages (0: spline+camera, 1: +IMU extrinsics/biases, 2: +IMU maps)
  max_iterations: 50
  huber_px: 3.0
  time_offset_padding_s: 0.1
  optimize_time_offsets: true
  camera_sigma_px: null      # reprojection noise [px]; null: the data source's (simulator) or eKalibr's 0.8
  imu_rate_hz: 400.0         # IMU factors use every sample up to this rate (higher-rate IMUs are decimated)
  bias_knot_dt_s: 0.0        # 0: constant IMU biases (eKalibr); > 0: piecewise-linear biases tied by the random walk
  estimate_gyro_rotation: false  # free each IMU's accel-to-gyro rotation R_g_a in the last stage (weak)
  circle_centre_correction: true  # circle grids: correct imaged-ellipse centres to projected circle centres
  noise_reestimation_rounds: 2  # rescale each sensor's noise to its residual RMS and re-solve (0: configured noise, eKalibr)
  priors_path: null          # eKalibr spat-temp-priori.yaml (fixed relative to the reference IMU, 1e4 soft otherwise)
  covariance: hac            # hac: sandwich over 0.1 s time bins, Newey-West (holds on real data); hessian: inverse Hessian
  covariance_bin_s: 0.1
  covariance_bandwidth_s: null  # Bartlett kernel width [s]; null: Andrews' rule
  observability: {}          # UNOBSERVABLE bounds (1 sigma), e.g. {lever_arm_m: 0.1, rotation_deg: 1.0,
                             #   time_offset_ms: 5.0, gravity_deg: 1.0, correlation: 0.99, imu_map: 0.02}
multi_camera:              # rigs without an IMU and >= 2 cameras (eKalibr-Stereo); unset keys fall back to batch.*
  reference_camera: null   # null: the camera whose continuous segments cover the longest time
  segment_max_gap_s: 0.1
  segment_min_length_s: 1.0
  rough_knot_dt_s: 0.2
  knot_dt_s: 0.05
  covariance_from_residuals: true
