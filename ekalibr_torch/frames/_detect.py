"""Board detection on images (pipeline.md §2.10): circle grids by OpenCV blob detection, chessboards by corners.

* Circle grids: ``cv2.findCirclesGrid(gray, (cols, rows), flags)`` with OpenCV's default SimpleBlobDetector
  (dark blobs on a light board), ``CALIB_CB_ASYMMETRIC_GRID`` or ``CALIB_CB_SYMMETRIC_GRID``: eKalibr's frame
  path. No ellipse refinement, no centre velocity (frame cameras give discrete observations).
* Chessboards: ``cv2.findChessboardCorners`` (adaptive threshold + normalise, fast check) refined by
  ``cv2.cornerSubPix`` (11 x 11 window, 30 iterations / 1e-3 px); when that fails, the sector-based
  ``cv2.findChessboardCornersSB`` is tried (``use_sb_fallback``).

Point order is OpenCV's (row by row), which is also ``CalibrationBoard.points()``'s order. As OpenCV warns, a
symmetric pattern (and a chessboard with both sizes even or odd) can come back rotated by 180 degrees
relative to the physical board; that is harmless for intrinsics.
"""
from __future__ import annotations

import cv2
import numpy as np

from ekalibr_torch.data import BoardType, CalibrationBoard, Frames, GridDetections


def _gray(img: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img


def detect_in_image(image: np.ndarray, board: CalibrationBoard, use_sb_fallback: bool = True) -> np.ndarray | None:
    """Board points in one uint8 image (mono or BGR).

    Returns:
        (P, 2) float64 pixels in board-point order, or None when the full board was not found.
    """
    gray = _gray(np.ascontiguousarray(image))
    size = (int(board.cols), int(board.rows))
    P = board.num_points
    try:
        if board.type == BoardType.CHESSBOARD:
            flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
            found, corners = cv2.findChessboardCorners(gray, size, flags=flags)
            if found:
                crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 1e-3)
                corners = cv2.cornerSubPix(gray, corners.astype(np.float32), (11, 11), (-1, -1), crit)
            elif use_sb_fallback:
                found, corners = cv2.findChessboardCornersSB(gray, size, flags=0)
        else:
            flags = (cv2.CALIB_CB_ASYMMETRIC_GRID if board.type == BoardType.ASYMMETRIC_GRID
                     else cv2.CALIB_CB_SYMMETRIC_GRID)
            found, corners = cv2.findCirclesGrid(gray, size, flags=flags)
    except cv2.error:
        return None
    if not found or corners is None:
        return None
    pts = corners.reshape(-1, 2).astype(np.float64)
    if pts.shape[0] != P or not np.all(np.isfinite(pts)):
        return None
    return pts


def detect_grids(frames: Frames, board: CalibrationBoard, use_sb_fallback: bool = True) -> GridDetections:
    """Detect the board in every frame.

    Args:
        frames: images of one camera.
        board: circle grid (asymmetric / symmetric) or chessboard.
        use_sb_fallback: for chessboards, try ``findChessboardCornersSB`` where the classic detector fails.

    Returns:
        GridDetections with one complete observation per frame in which the whole board was found (stamp =
        frame stamp, every point valid); ``center_velocity`` and ``span_ns`` are None.
    """
    P = board.num_points
    ts, pix = [], []
    for t, img in zip(frames.t_ns, frames.images):
        pts = detect_in_image(img, board, use_sb_fallback)
        if pts is not None:
            ts.append(int(t))
            pix.append(pts)
    G = len(ts)
    pixels = np.stack(pix) if G else np.zeros((0, P, 2))
    return GridDetections(np.asarray(ts, np.int64), pixels, np.ones((G, P), bool), board.points(), frames.width,
                          frames.height, frames.name, np.ones(G, bool))
