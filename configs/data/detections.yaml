# Board detections from any detector + IMU CSV, in the layout of ../shared/data/euroc-imu-april:
#   <path>/<camera>_detections.csv[.gz] (t_ns,point_id,u,v), <path>/board_points.csv (point_id,x,y,z),
#   <path>/<camera>_sensor.yaml (resolution, intrinsics, distortion), <path>/<imu>.csv (EuRoC IMU CSV).
source: detections         # data source: detections folder (see the header)
path: ../shared/data/euroc-imu-april  # the folder holding the detections, board_points.csv and IMU CSVs
cameras: [cam0]            # camera name stems (<camera>_detections.csv[.gz])
imus: [imu0]                # IMU CSV stems in the folder; false: no IMU (camera-only calibration)
reference_imu: imu0        # the IMU whose frame is the reference frame br
intrinsics: file           # file: read <camera>_sensor.yaml and keep fixed; estimate: run the intrinsics stage
gyro_noise_density: 1.6968e-04  # rad/s/sqrt(Hz) (continuous time, Kalibr convention) for every IMU
accel_noise_density: 2.0e-03  # m/s^2/sqrt(Hz) for every IMU
begin_s: 0.0               # time window relative to the first stamp of any stream (e.g. half a recording)
duration_s: 0.0            # 0 = to the end
max_drop_fraction: 0.05    # the run stops when a reader dropped more than this fraction of a sensor's samples
imu_units: SENSOR_IMU       # units of the IMU CSV (eKalibr types): SENSOR_IMU (rad/s, m/s^2), SENSOR_IMU_G, SENSOR_IMU_DEG, SENSOR_IMU_DEG_G, ...
camera_models: null        # camera model: null (pinhole-radtan), one name for all, or {camera: model}; pinhole-radtan | pinhole-equi (kb4)
gravity_norm: 9.81         # |g| at the recording site [m/s^2] (eKalibr GravityNorm)
kalibr:                    # Kalibr files as inputs (any data source)
  camchain: null           # camchain(-imucam).yaml: fixed intrinsics per camera (skips the intrinsics stage)
  camchain_priors: false   # true: its T_cam_imu / timeshift_cam_imu fix each camera relative to the reference IMU
  imu: null                # imu.yaml: noise densities and random walks (one flat entry: every IMU)
  target: null             # target.yaml (aprilgrid / checkerboard / circlegrid) as the board
