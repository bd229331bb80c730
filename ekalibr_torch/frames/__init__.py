"""Frame-camera front end: circle-grid and chessboard detection on images (OpenCV), as ``GridDetections``."""
from ekalibr_torch.frames._detect import detect_grids as detect_grids
from ekalibr_torch.frames._detect import detect_in_image as detect_in_image

__all__ = ["detect_grids", "detect_in_image"]
