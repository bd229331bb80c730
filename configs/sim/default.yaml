# Default simulated scenario (mirrors ekalibr_torch.sim.Scenario; load with ekalibr_torch.sim.load_scenario).
# DAVIS346-like stereo event rig with two IMUs, 4x11 asymmetric circle grid (50 mm, radius 20 mm), 30 s hand-held
# at 1 rad/s RMS; IMU triads aligned (SO3_AtoG = I, as eKalibr models them; see misaligned_triads.yaml).
# Conventions: q_* are (w, x, y, z); p_* metres; dt_sensor_to_br seconds with t_br = t_sensor + dt; dist in OpenCV order.
name: davis346_stereo_imu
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
cameras:
- name: cam_left
  kind: event
  model: pinhole_radtan
  width: 346
  height: 260
  fx: 301.2
  fy: 300.4
  cx: 175.3
  cy: 128.1
  dist: [-0.32, 0.11, 0.0004, -0.0003, 0.0]
  q_br_cj_wxyz: [0.9999200389929558, 0.006981130929272552, -0.00959905502774976, 0.0043632068307953445]
  p_br_cj: [0.004, -0.006, 0.012]
  dt_cj_to_br: 0.012
  events: {threshold_pos: 0.3, threshold_neg: 0.3, threshold_sigma: 0.03, refractory_s: 0.0001, background_rate_hz: 0.05,
    hot_pixels: 0, hot_pixel_rate_hz: 50.0, max_pixel_motion: 0.25, max_step_s: 0.002, log_eps: 0.001, random_initial_reference: true}
  frames: {rate_hz: 20.0, exposure_s: 0.004, gain_dn: 220.0, offset_dn: 8.0, read_noise_dn: 1.5, shot_noise: true,
    max_blur_step_px: 0.5, color: false}
- name: cam_right
  kind: event
  model: pinhole_radtan
  width: 346
  height: 260
  fx: 298.7
  fy: 298.1
  cx: 170.2
  cy: 131.6
  dist: [-0.3, 0.095, -0.0002, 0.0005, 0.0]
  q_br_cj_wxyz: [0.9997072007949082, -0.010470953429978775, 0.02094190685995755, -0.006108056167487619]
  p_br_cj: [0.068, -0.003, 0.009]
  dt_cj_to_br: -0.008
  events: {threshold_pos: 0.3, threshold_neg: 0.3, threshold_sigma: 0.03, refractory_s: 0.0001, background_rate_hz: 0.05,
    hot_pixels: 0, hot_pixel_rate_hz: 50.0, max_pixel_motion: 0.25, max_step_s: 0.002, log_eps: 0.001, random_initial_reference: true}
  frames: {rate_hz: 20.0, exposure_s: 0.004, gain_dn: 220.0, offset_dn: 8.0, read_noise_dn: 1.5, shot_noise: true,
    max_blur_step_px: 0.5, color: false}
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
