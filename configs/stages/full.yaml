# Which stages run, in order. A stage left out is loaded from `resume_from` when it is needed.
run: [frontend, intrinsics, init, batch]  # stages to run, in order (frontend, intrinsics, init, batch)
frontend:                  # event front end overrides (any FrontEndConfig field, listed by --help), e.g.
                           #   stages.frontend.ransac_inlier_ratio_thd=0.8 stages.frontend.decay_s=0.015
  mode: circles            # event cameras: circles (eKalibr's circle grids from raw events) | blinking (still
                           # camera, pattern flashing on a monitor; stages.frontend.blinking.<BlinkingConfig field>)
                           # | accumulate (moving camera: gyro-compensated event frames -> frame detectors, any
                           # board; stages.frontend.accumulate.<AccumulateConfig field>); docs/recording.md
init:
  knot_dt_s: auto          # the batch's setting is used (kept for the init-only runs)
  quadrature: cubic        # alignment integration rule (cubic | trapezoid)
batch:
  knot_dt_s: auto          # spline knot spacing [s], or auto: the largest spacing whose gyro-only spline fits
                           # the reference gyro within 25 % of the finest grid's misfit (eKalibr: fixed 0.05)
  stages: 3                # eKalibr's three cumulative stages (0: spline+camera, 1: +IMU extrinsics/biases, 2: +IMU maps)
  max_iterations: 50       # Levenberg-Marquardt iterations per batch stage
  huber_px: 3.0            # Huber threshold of the reprojection loss [px]
  time_offset_padding_s: 0.1  # time offsets are bounded to +- this around their value at the start of a stage [s]
  optimize_time_offsets: true  # estimate the time offsets (eKalibr's OptTemporalParams)
  camera_sigma_px: null      # reprojection noise [px]; null: the data source's (simulator) or eKalibr's 0.8
  imu_rate_hz: 400.0         # IMU factors use every sample up to this rate (higher-rate IMUs are decimated)
  bias_knot_dt_s: 0.0        # 0: constant IMU biases (eKalibr); > 0: piecewise-linear biases tied by the random walk
  estimate_gyro_rotation: false  # free each IMU's accel-to-gyro rotation R_g_a in the last stage (weak)
  circle_centre_correction: true  # circle grids: correct imaged-ellipse centres to projected circle centres
  noise_reestimation_rounds: 2  # rescale each sensor's noise to its residual RMS and re-solve (0: configured noise, eKalibr)
  noise_reestimation_lower: false  # false: re-estimation only raises sigmas (docs/pipeline.md); true: also lowers them
  correspondences: window    # event cameras: window (centre at the window time) | async (eKalibr: centres sampled across their events)
  async_step_s: 0.005        # async: sample spacing of the time-varying centres [s]
  segment_max_gap_s: 0.5     # board-tracking gaps this long split the batch into segments (0: off)
  segment_min_length_s: 1.0  # shorter segments are dropped
  priors_path: null          # eKalibr spat-temp-priori.yaml (fixed relative to the reference IMU, 1e4 soft otherwise)
  covariance: hac            # hac: sandwich over 0.1 s time bins, Newey-West (holds on real data); hessian: inverse Hessian
  covariance_bin_s: 0.1          # time-bin width [s] over which the sandwich sums residual scores
  covariance_bandwidth_s: null  # Bartlett kernel width [s]; null: Andrews' rule
  observability: {}          # UNOBSERVABLE bounds (1 sigma), e.g. {lever_arm_m: 0.1, rotation_deg: 1.0,
                             #   time_offset_ms: 5.0, gravity_deg: 1.0, correlation: 0.99, imu_map: 0.02}
multi_camera:              # rigs without an IMU and >= 2 cameras (eKalibr-Stereo); unset keys fall back to batch.*
  reference_camera: null   # null: the camera whose continuous segments cover the longest time
  segment_max_gap_s: 0.1   # detections further apart than this split a continuous segment [s]
  segment_min_length_s: 1.0  # shorter segments are dropped [s]
  rough_knot_dt_s: 0.2     # knot spacing of the rough per-segment splines [s]
  knot_dt_s: 0.05          # knot spacing of the final spline [s]
  covariance_from_residuals: true  # scale the covariance by the residual variance
