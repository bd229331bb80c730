"""Grid recognition from candidate circle centres (pipeline.md §2.8).

eKalibr vendors OpenCV's ``CirclesGridFinder`` so that it can feed circle centres instead of an image.
OpenCV 5.1's own ``cv2.findCirclesGrid`` already does this: with ``blobDetector=None`` the ``image``
argument is read as a Point2f array of candidates (documented in the binding; verified here: a point array
with a None detector returns the exact input points in grid order, while a uint8 image with a None
detector raises instead of silently running SimpleBlobDetector). The same code path also runs OpenCV's two
attempts with homography rectification, so no port is needed. Default ``CirclesGridFinderParameters`` are
used, as in eKalibr.

Temporal prior (our addition, ``FrontEndConfig.grid_prior``): when the previous window held a complete grid,
its centres are moved by their fitted velocities to the current trigger time and every prediction is matched
to its nearest candidate. If all board points find distinct candidates within a quarter of the smallest
predicted neighbour distance, the grid is accepted in that order without calling the finder (~8 ms of CPU
per window saved); otherwise the finder runs as usual. Prediction errors are a fraction of a pixel while
neighbours are >= 10 px apart, so the match is unambiguous; it also keeps the grid orientation consistent
from window to window (OpenCV may flip a 180-degree-symmetric grid between independent calls).
"""
from __future__ import annotations

import cv2
import numpy as np

from ekalibr_torch.data import BoardType, CalibrationBoard


def find_grid_in_points(points: np.ndarray, board: CalibrationBoard) -> np.ndarray | None:
    """Order candidate points as the board's grid.

    Args:
        points: (K, 2) candidate circle centres, pixels.
        board: asymmetric or symmetric circle grid.

    Returns:
        (P,) int64 indices into ``points`` in board-point order (OpenCV's order), or None when no full grid
        was found (or the candidates cannot be matched one-to-one).
    """
    P = board.num_points
    pts = np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 1, 2)
    if pts.shape[0] < P or not np.all(np.isfinite(pts)):
        return None
    flags = cv2.CALIB_CB_ASYMMETRIC_GRID if board.type == BoardType.ASYMMETRIC_GRID else cv2.CALIB_CB_SYMMETRIC_GRID
    try:
        found, centers = cv2.findCirclesGrid(pts, (int(board.cols), int(board.rows)), flags=flags,
                                             blobDetector=None, parameters=cv2.CirclesGridFinderParameters())
    except cv2.error:
        return None
    if not found or centers is None or centers.reshape(-1, 2).shape[0] != P:
        return None
    c = centers.reshape(-1, 2).astype(np.float64)
    # map each grid centre to the nearest candidate (L1, as eKalibr); the finder returns input points
    d = np.abs(c[:, None, :] - points[None, :, :].astype(np.float64)).sum(2)
    idx = np.argmin(d, axis=1)
    if np.unique(idx).shape[0] != P or d[np.arange(P), idx].max() > 1e-2:
        return None
    return idx.astype(np.int64)


def match_to_prediction(pred: np.ndarray, points: np.ndarray, ratio: float = 0.25) -> np.ndarray | None:
    """Order candidates by nearest-neighbour match to predicted board-point positions.

    Args:
        pred: (P, 2) predicted board points (board order).
        points: (K, 2) candidate circle centres.
        ratio: acceptance radius as a fraction of the smallest distance between two predicted points.

    Returns:
        (P,) int64 indices into ``points``, or None when a point has no candidate within the radius or two
        points share a candidate.
    """
    P = pred.shape[0]
    if points.shape[0] < P or not np.all(np.isfinite(pred)):
        return None
    dp = np.linalg.norm(pred[:, None] - pred[None], axis=2)
    np.fill_diagonal(dp, np.inf)
    radius = ratio * float(dp.min())
    d = np.linalg.norm(pred[:, None] - points[None], axis=2)
    idx = np.argmin(d, axis=1)
    if d[np.arange(P), idx].max() >= radius or np.unique(idx).shape[0] != P:
        return None
    return idx.astype(np.int64)
