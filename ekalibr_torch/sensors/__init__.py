"""Sensor models: cameras (pinhole + radtan, Kannala-Brandt 4) and the IMU measurement model."""
from ekalibr_torch.sensors.camera import (
    CameraModel,
    KannalaBrandt4,
    PinholeRadtan,
    distort_radtan,
    in_image,
    project_kb4,
    project_radtan,
    undistort_kb4,
    undistort_radtan,
)
from ekalibr_torch.sensors.imu import ImuIntrinsics, predict_accel, predict_gyro, upper_triangular

__all__ = [
    "CameraModel", "KannalaBrandt4", "PinholeRadtan", "distort_radtan", "in_image", "project_kb4",
    "project_radtan", "undistort_kb4", "undistort_radtan", "ImuIntrinsics", "predict_accel", "predict_gyro",
    "upper_triangular",
]
