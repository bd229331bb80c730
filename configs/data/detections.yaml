# Board detections from any detector + IMU CSV, in the layout of ../shared/data/euroc-imu-april:
#   <path>/<camera>_detections.csv[.gz] (t_ns,point_id,u,v), <path>/board_points.csv (point_id,x,y,z),
#   <path>/<camera>_sensor.yaml (resolution, intrinsics, distortion), <path>/<imu>.csv (EuRoC IMU CSV).
source: detections
path: ../shared/data/euroc-imu-april
cameras: [cam0]
imus: [imu0]
reference_imu: imu0
intrinsics: file           # file: read <camera>_sensor.yaml and keep fixed; estimate: run the intrinsics stage
gyro_noise_density: 1.6968e-04
accel_noise_density: 2.0e-03
begin_s: 0.0               # time window relative to the first stamp of any stream (e.g. half a recording)
duration_s: 0.0            # 0 = to the end
max_drop_fraction: 0.05    # the run stops when a reader dropped more than this fraction of a sensor's samples
imu_units: SENSOR_IMU       # units of the IMU CSV (eKalibr types): SENSOR_IMU (rad/s, m/s^2), SENSOR_IMU_G, SENSOR_IMU_DEG, SENSOR_IMU_DEG_G, ...
