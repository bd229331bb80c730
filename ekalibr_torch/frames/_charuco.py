"""ChArUco board detection with OpenCV's own ``cv2.aruco.CharucoDetector``.

The detector finds the ArUco markers, interpolates the chessboard corners between them and refines them with
``cornerSubPix``; corner ids are OpenCV's ((cols - 1) * r + c), which is CalibrationBoard.points()'s order.
"""
from __future__ import annotations

import cv2
import numpy as np

from ekalibr_torch.data import BoardType, CalibrationBoard
from ekalibr_torch.errors import ConfigError

_CACHE: dict = {}


def _cv_detector(board: CalibrationBoard):
    key = (board.cols, board.rows, board.spacing, board.marker_size, board.dictionary)
    if key not in _CACHE:
        name = "DICT_" + str(board.dictionary).upper().removeprefix("DICT_")
        if not hasattr(cv2.aruco, name):
            raise ConfigError(f"board.dictionary: OpenCV has no ArUco dictionary {name!r}")
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))
        cv_board = cv2.aruco.CharucoBoard((int(board.cols), int(board.rows)), float(board.spacing),
                                          float(board.marker_size), dictionary)
        _CACHE[key] = cv2.aruco.CharucoDetector(cv_board)
    return _CACHE[key]


def detect_charuco(gray: np.ndarray, board: CalibrationBoard, min_corners: int = 6):
    """ChArUco inner corners in one uint8 grey image.

    Returns:
        (pixels ((cols-1)*(rows-1), 2) float64, valid bool) in OpenCV's id order (invalid pixels are -1), or
        None when fewer than ``min_corners`` corners were found.
    """
    if board.type != BoardType.CHARUCO:
        raise ConfigError(f"detect_charuco: board.type must be 'charuco', got {board.type.value!r}")
    corners, ids, _, _ = _cv_detector(board).detectBoard(np.ascontiguousarray(gray))
    P = board.num_points
    pixels = np.full((P, 2), -1.0)
    valid = np.zeros(P, bool)
    if ids is None or corners is None:
        return None
    ids = ids.ravel().astype(np.int64)
    pts = corners.reshape(-1, 2).astype(np.float64)
    keep = (ids >= 0) & (ids < P) & np.all(np.isfinite(pts), axis=1)
    pixels[ids[keep]] = pts[keep]
    valid[ids[keep]] = True
    if int(valid.sum()) < int(min_corners):
        return None
    return pixels, valid
