"""Frame-camera front end: circle grids, chessboards, Kalibr AprilGrids and ChArUco boards on images (OpenCV,
the ``aprilgrid`` package), as ``GridDetections``."""
from ekalibr_torch.frames._detect import detect_grids as detect_grids
from ekalibr_torch.frames._detect import detect_in_image as detect_in_image
from ekalibr_torch.frames._detect import detect_points as detect_points

__all__ = ["detect_grids", "detect_in_image", "detect_points"]
