# A raw recording: ROS1 bag, ROS2 bag (folder, .db3 or .mcap; dvs_msgs, prophesee_event_msgs or
# event_camera_msgs/EventPacket events), jAER AEDAT 2.0 / AEDAT 3.1 / AEDAT4, Prophesee RAW (EVT 2.0 / 3.0),
# HDF5 events (DSEC, M3ED, e2calib, Prophesee), npz (python -m ekalibr_torch.sim), EuRoC or Event Camera Dataset
# folder, or <camera>/<stamp>.png image folders with imu.csv. The frontend stage extracts the board from every camera's events or
# frames. Example (a simulated recording written as a ROS1 bag):
#   python -m ekalibr_torch.sim --out rec --format bag --duration 20
#   ekalibr-torch data=recording data.path=rec/recording.bag data.truth=rec/ground_truth.yaml \
#     'data.topics={/cam_left: DVS_EVENT, /cam_right: DVS_EVENT, /imu_left: SENSOR_IMU, /imu_right: SENSOR_IMU}'
source: recording          # data source: a raw recording (see the header)
path: null                 # the recording: bag (file or ROS2 folder), .aedat4, .npz, EuRoC or ECD folder
resolution: null           # [width, height] for HDF5 events / Prophesee RAW / AEDAT 3.1 files that carry no sensor size
topics: null               # bags only: {topic: eKalibr type} (DVS_EVENT, PROPHESEE_EVENT, SENSOR_IMU[_G|_DEG...], SENSOR_IMAGE...)
begin_s: 0.0               # time window relative to the first stamp of any stream (eKalibr's BagBeginTime)
duration_s: 0.0            # 0 = to the end (eKalibr's BagDuration)
max_drop_fraction: 0.05    # the run stops when a reader dropped more than this fraction of a sensor's samples
imu_units: null            # non-bag recordings whose IMU is not in rad/s, m/s^2: SENSOR_IMU_G, SENSOR_IMU_DEG, ... (bags: the type in data.topics)
cameras: null              # null: every camera of the recording; or a list of sensor names (topics for bags)
imus: null                 # null: every IMU; or a list; false: no IMU (camera-only calibration)
reference_imu: null        # null: the first IMU in alphabetical order (eKalibr)
gyro_noise_density: null   # rad/s/sqrt(Hz) for every IMU (null: the reader's value / datasheet default)
accel_noise_density: null  # m/s^2/sqrt(Hz)
imu_noise: null            # per IMU: {name: [gyro density, accel density]}
use_recorded_detections: false  # true: use detections stored in the recording (npz) instead of the front end
board:                     # the calibration board (eKalibr's CirclePattern), or a Kalibr target.yaml path:
                           #   data.board=path/to/target.yaml (aprilgrid, checkerboard, circlegrid)
  type: asymmetric_grid    # asymmetric_grid | symmetric_grid (intrinsics only) | chessboard (frames, blinking)
                           # | aprilgrid (+tag_spacing; frames) | charuco (+marker_size, dictionary; frames)
  cols: 4                  # circles (or inner corners; AprilGrid: tags; ChArUco: squares) per row
  rows: 11                 # rows of circles (or inner corners; AprilGrid: tags; ChArUco: squares)
  spacing: 0.05            # metres; asymmetric grids: HALF the centre distance along a row (eKalibr/OpenCV)
  radius_rate: 2.5         # circle radius = spacing / radius_rate
intrinsics: estimate       # estimate: the intrinsics stage; file: read intrinsics_files and keep them fixed
intrinsics_files: null     # {camera: EuRoC-style sensor.yaml}, e.g. an earlier run's intrinsics/<camera>_sensor.yaml
truth: null                # optional ground_truth.yaml (ekalibr_torch.sim) for the error tables
camera_models: null        # camera model: null (pinhole-radtan), one name for all, or {camera: model}; pinhole-radtan | pinhole-equi (kb4)
gravity_norm: 9.81         # |g| at the recording site [m/s^2] (eKalibr GravityNorm)
kalibr:                    # Kalibr files as inputs (any data source)
  camchain: null           # camchain(-imucam).yaml: fixed intrinsics per camera (skips the intrinsics stage)
  camchain_priors: false   # true: its T_cam_imu / timeshift_cam_imu fix each camera relative to the reference IMU
  imu: null                # imu.yaml: noise densities and random walks (one flat entry: every IMU)
  target: null             # target.yaml (aprilgrid / checkerboard / circlegrid) as the board
