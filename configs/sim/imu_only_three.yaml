# IMU-only rig (no camera): three IMUs (200, 200, 400 Hz) on one body, 30 s hand-held at 1 rad/s RMS.
# The IMU-only multi-IMU calibration (ekalibr_torch.calib.multi_imu) runs on it:
#   ekalibr-torch data.scenario=configs/sim/imu_only_three.yaml data.detections=truth
# Conventions as configs/sim/default.yaml (q_* are w, x, y, z; p_* metres; t_br = t_sensor + dt).
name: three_imus_no_camera
duration_s: 30.0
start_s: 0.5
board: {type: asymmetric_grid, cols: 4, rows: 11, spacing: 0.05, radius_rate: 2.5}
board_margin_m: 0.04
board_white: 0.85
board_black: 0.12
background: 0.35
gravity_w: [0.35, 9.79, 0.45]
imus:
- name: imu_left
  rate_hz: 200.0
  q_br_bi_wxyz: [1.0, 0.0, 0.0, 0.0]
  p_br_bi: [0.0, 0.0, 0.0]
  dt_bi_to_br: 0.0
  gyro_noise_density: 0.000187
  accel_noise_density: 0.00186
  gyro_random_walk: 2.66e-05
  accel_random_walk: 0.000433
  gyro_bias: [0.002, -0.0015, 0.001]
  accel_bias: [0.04, -0.03, 0.05]
  gyro_map: [1.002, 0.998, 1.001, 0.0008, -0.0005, 0.0006]
  accel_map: [0.997, 1.003, 1.001, -0.0007, 0.0004, 0.0009]
  q_g_a_wxyz: [1.0, 0.0, 0.0, 0.0]
  add_noise: true
- name: imu_right
  rate_hz: 200.0
  q_br_bi_wxyz: [0.9997239531645625, 0.01308876488624777, -0.017451686514997025, 0.008725843257498513]
  p_br_bi: [0.06, 0.004, -0.003]
  dt_bi_to_br: 0.004
  gyro_noise_density: 0.000187
  accel_noise_density: 0.00186
  gyro_random_walk: 2.66e-05
  accel_random_walk: 0.000433
  gyro_bias: [-0.001, 0.0025, -0.0005]
  accel_bias: [-0.05, 0.02, 0.03]
  gyro_map: [0.999, 1.001, 1.002, -0.0004, 0.0007, -0.0003]
  accel_map: [1.002, 0.998, 0.999, 0.0005, -0.0006, 0.0003]
  q_g_a_wxyz: [1.0, 0.0, 0.0, 0.0]
  add_noise: true
- name: imu_back
  rate_hz: 400.0
  q_br_bi_wxyz: [0.9993813096728725, -0.02181211622130148, 0.008724846488520593, 0.02617453946556178]
  p_br_bi: [-0.03, 0.05, 0.02]
  dt_bi_to_br: -0.006
  gyro_noise_density: 0.0001
  accel_noise_density: 0.0012
  gyro_random_walk: 2.66e-05
  accel_random_walk: 0.000433
  gyro_bias: [0.0005, 0.001, -0.002]
  accel_bias: [0.03, 0.04, -0.02]
  gyro_map: [1.001, 0.999, 1.0, 0.0003, -0.0002, 0.0004]
  accel_map: [0.999, 1.001, 1.002, 0.0004, 0.0002, -0.0005]
  q_g_a_wxyz: [1.0, 0.0, 0.0, 0.0]
  add_noise: true
cameras: []
reference_imu: null
trajectory:
  mode: handheld
  view: full
  distance_m: 1.0
  roll_deg: 90.0
  angular_rate_rms: 1.0
  acceleration_rms: 1.0
  rotation_amplitude_deg: 20.0
  position_amplitude_m: [0.15, 0.12, 0.2]
  num_harmonics: 3
  axis_v: [0.0, 0.0, 1.0]
  velocity_w: [0.004, 0.002, 0.01]
  knot_dt_s: 0.01
  seed: null
detection_rate_hz: 50.0
detection_noise_px: 0.3
min_visible_fraction: 0.0
scene: board
texture: {feature_deg: 2.5, resolution_deg: 0.25, sharpness: 150.0, low: 0.1, high: 0.7}
