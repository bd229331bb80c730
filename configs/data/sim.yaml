# The built-in default: the simulated DAVIS346-like stereo event rig with two IMUs (ekalibr_torch.sim).
source: sim                # data source: the built-in simulator
scenario: ${oc.select:sim,default}  # default | a name in configs/sim (or sim=NAME) | a scenario YAML path
duration_s: ${oc.select:sim.duration_s,30.0}  # seconds simulated (sim=NAME: that scenario's length)
detections: events         # events: run the event front end on the simulated events (default, ~1 min for 30 s);
                           # truth: the simulator's true imaged-ellipse centres + detection_noise_px (fast)
detection_noise_px: 0.2    # pixel noise of data.detections=truth (and the reprojection sigma)
intrinsics: estimate       # estimate: run the intrinsics stage (default); truth: start from and keep the true intrinsics
imus: true                 # false: simulate the cameras only (no IMU: the multi-camera calibration runs)
cameras: true              # false: simulate the IMUs only (no camera: the IMU-only multi-IMU calibration runs)
camera_models: null        # camera model: null (pinhole-radtan), one name for all, or {camera: model}; pinhole-radtan | pinhole-equi (kb4)
gravity_norm: null         # |g| at the recording site [m/s^2] (eKalibr GravityNorm); null: the scenario's
kalibr:                    # Kalibr files as inputs (any data source)
  camchain: null           # camchain(-imucam).yaml: fixed intrinsics per camera (skips the intrinsics stage)
  camchain_priors: false   # true: its T_cam_imu / timeshift_cam_imu fix each camera relative to the reference IMU
  imu: null                # imu.yaml: noise densities and random walks (one flat entry: every IMU)
  target: null             # target.yaml (aprilgrid / checkerboard / circlegrid) as the board
