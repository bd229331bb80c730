"""In-memory containers for recordings (one per stream kind), their load-time validation, and the
calibration result record (:mod:`ekalibr_torch.data.result`: what io writes and viz draws).

Bulk recording data (events, IMU samples, images, detections) are held as numpy arrays: they come from
readers and front ends and are converted to torch tensors (float64 by default) at the calibration
boundary with ``to_torch`` helpers. Every timestamp is int64 nanoseconds on the sensor's own clock.
"""
from ekalibr_torch.data.board import BoardType, CalibrationBoard
from ekalibr_torch.data.detections import GridDetections
from ekalibr_torch.data.events import EventStream
from ekalibr_torch.data.frames import Frames
from ekalibr_torch.data.imu import ImuSamples
from ekalibr_torch.data.result import CalibrationResult, CameraCalibration, Extrinsic, ImuCalibration
from ekalibr_torch.data.rig import RigData

__all__ = [
    "BoardType",
    "CalibrationBoard",
    "CalibrationResult",
    "CameraCalibration",
    "EventStream",
    "Extrinsic",
    "Frames",
    "GridDetections",
    "ImuCalibration",
    "ImuSamples",
    "RigData",
]
