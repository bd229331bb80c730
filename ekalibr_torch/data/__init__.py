"""In-memory containers for recordings (one per stream kind) and their load-time validation.

Bulk recording data (events, IMU samples, images, detections) are held as numpy arrays: they come from
readers and front ends and are converted to torch tensors (float64 by default) at the calibration
boundary with ``to_torch`` helpers. Every timestamp is int64 nanoseconds on the sensor's own clock.
"""
from ekalibr_torch.data.board import BoardType, CalibrationBoard
from ekalibr_torch.data.detections import GridDetections
from ekalibr_torch.data.events import EventStream
from ekalibr_torch.data.frames import Frames
from ekalibr_torch.data.imu import ImuSamples
from ekalibr_torch.data.rig import RigData

__all__ = [
    "BoardType",
    "CalibrationBoard",
    "EventStream",
    "Frames",
    "GridDetections",
    "ImuSamples",
    "RigData",
]
