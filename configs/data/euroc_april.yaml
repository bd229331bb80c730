# EuRoC camera-IMU calibration sequence (AprilGrid detections of cam0 + ADIS16448 IMU), with the published
# Kalibr answer in ../shared/data/euroc-imu-april/SOURCE.txt.  Run: ekalibr-torch data=euroc_april
defaults:
  - detections
  - _self_
