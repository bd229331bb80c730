"""Board detection on images (pipeline.md §2.10): circle grids by OpenCV blob detection, chessboards by corners,
AprilGrids by the ``aprilgrid`` package (frames._aprilgrid), ChArUco boards by OpenCV's CharucoDetector
(frames._charuco).

* Circle grids: ``cv2.findCirclesGrid(gray, (cols, rows), flags)`` with OpenCV's default SimpleBlobDetector
  (dark blobs on a light board), ``CALIB_CB_ASYMMETRIC_GRID`` or ``CALIB_CB_SYMMETRIC_GRID``: eKalibr's frame
  path. No ellipse refinement, no centre velocity (frame cameras give discrete observations).
* Chessboards: ``cv2.findChessboardCorners`` (adaptive threshold + normalise, fast check) refined by
  ``cv2.cornerSubPix`` (30 iterations / 1e-3 px; half window per corner, 0.4 of its shortest corner spacing, at most 11:
  :func:`subpix_half_windows`); when that fails, the sector-based
  ``cv2.findChessboardCornersSB`` is tried (``use_sb_fallback``).

AprilGrid and ChArUco views may be partial (their points carry ids); circle grids and chessboards are whole.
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


def detect_points(image: np.ndarray, board: CalibrationBoard, use_sb_fallback: bool = True,
                  min_tags: int = 4) -> tuple[np.ndarray, np.ndarray] | None:
    """Board points in one uint8 image (mono or BGR), whole or (AprilGrid, ChArUco) partial.

    Args:
        min_tags: AprilGrid: fewer tags give None (ChArUco: fewer than 6 corners).

    Returns:
        (pixels (P, 2) float64 in board-point order, invalid -1; valid (P,) bool) or None when not found.
    """
    gray = _gray(np.ascontiguousarray(image))
    if board.type == BoardType.APRILGRID:
        from ekalibr_torch.frames._aprilgrid import detect_aprilgrid

        return detect_aprilgrid(gray, board, min_tags)
    if board.type == BoardType.CHARUCO:
        from ekalibr_torch.frames._charuco import detect_charuco

        return detect_charuco(gray, board)
    pts = _detect_whole(gray, board, use_sb_fallback)
    return None if pts is None else (pts, np.ones(pts.shape[0], bool))


def detect_in_image(image: np.ndarray, board: CalibrationBoard, use_sb_fallback: bool = True) -> np.ndarray | None:
    """Board points in one uint8 image (mono or BGR).

    Returns:
        (P, 2) float64 pixels in board-point order, or None when the full board was not found.
    """
    got = detect_points(image, board, use_sb_fallback)
    if got is None or not got[1].all():
        return None
    return got[0]


def subpix_half_windows(grid: np.ndarray, fraction: float = 0.4, largest: int = 11) -> np.ndarray:
    """Per-corner half-size of the ``cv2.cornerSubPix`` window for a chessboard lattice (rows, cols, 2) of pixels.

    The window must stay within the four squares around a corner: one reaching the next corner, or the board's
    outer edge beyond a border corner, pulls the corner towards that edge (on a foreshortened or distant board
    the squares are only a few pixels wide). ``fraction`` of the corner's shortest spacing to its lattice
    neighbours, between 2 and ``largest`` (OpenCV's usual 11). Returns (rows * cols,) int.
    """
    d_r = np.linalg.norm(np.diff(grid, axis=0), axis=-1)
    d_c = np.linalg.norm(np.diff(grid, axis=1), axis=-1)
    near = np.full(grid.shape[:2], np.inf)
    for sl, d in (((slice(1, None), slice(None)), d_r), ((slice(None, -1), slice(None)), d_r),
                  ((slice(None), slice(1, None)), d_c), ((slice(None), slice(None, -1)), d_c)):
        near[sl] = np.minimum(near[sl], d)
    near = np.where(np.isfinite(near), near, 2.5 * largest)
    return np.clip(np.floor(fraction * near), 2, largest).astype(int).ravel()


def _corner_subpix(gray: np.ndarray, corners: np.ndarray, rows: int, cols: int) -> np.ndarray:
    """cornerSubPix of a chessboard's corners, each with its own window, twice: half the corner spacing first
    (findChessboardCorners' corners can be several pixels off, beyond a small window's reach), then 0.4 of it
    from there (:func:`subpix_half_windows`), so that no window reaches a neighbouring corner or the board's
    outer edge, whose pull biases the corner."""
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 1e-3)
    pts = corners.reshape(-1, 1, 2).astype(np.float32)
    for fraction in (0.5, 0.4):
        win = subpix_half_windows(pts.reshape(rows, cols, 2).astype(np.float64), fraction)
        out = pts.copy()
        for w in np.unique(win):
            sel = np.nonzero(win == w)[0]
            out[sel] = cv2.cornerSubPix(gray, pts[sel].copy(), (int(w), int(w)), (-1, -1), crit)
        pts = out
    return pts


def _detect_whole(gray: np.ndarray, board: CalibrationBoard, use_sb_fallback: bool) -> np.ndarray | None:
    size = (int(board.cols), int(board.rows))
    P = board.num_points
    try:
        if board.type == BoardType.CHESSBOARD:
            flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
            found, corners = cv2.findChessboardCorners(gray, size, flags=flags)
            if found:
                corners = _corner_subpix(gray, corners, int(board.rows), int(board.cols))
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
        board: circle grid (asymmetric / symmetric), chessboard, AprilGrid or ChArUco.
        use_sb_fallback: for chessboards, try ``findChessboardCornersSB`` where the classic detector fails.

    Returns:
        GridDetections with one observation per frame in which the board was found (stamp = frame stamp):
        whole boards for circle grids and chessboards, possibly partial (``valid``, ``complete``) for AprilGrids
        and ChArUco boards; ``center_velocity`` and ``span_ns`` are None.
    """
    P = board.num_points
    ts, pix, val = [], [], []
    for t, img in zip(frames.t_ns, frames.images):
        got = detect_points(img, board, use_sb_fallback)
        if got is not None:
            ts.append(int(t))
            pix.append(got[0])
            val.append(got[1])
    G = len(ts)
    pixels = np.stack(pix) if G else np.zeros((0, P, 2))
    valid = np.stack(val) if G else np.zeros((0, P), bool)
    return GridDetections(np.asarray(ts, np.int64), pixels, valid, board.points(), frames.width,
                          frames.height, frames.name, valid.all(axis=1))
