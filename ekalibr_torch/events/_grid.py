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

import math

import cv2
import numpy as np

from ekalibr_torch._jit import njit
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


@njit
def _match_kernel(pred, points, ratio, idx):
    """``match_to_prediction`` into ``idx`` (P,); returns whether the match is accepted. Nearest candidate as
    np.argmin (the first minimum; the first NaN where there is one), the acceptance radius from the closest
    pair of predictions."""
    P, K = pred.shape[0], points.shape[0]
    dmin = np.inf
    for a in range(P):
        for b in range(P):
            if a != b:
                dmin = min(dmin, math.sqrt((pred[a, 0] - pred[b, 0]) ** 2 + (pred[a, 1] - pred[b, 1]) ** 2))
    radius = ratio * dmin
    worst = -np.inf
    for a in range(P):
        best, bi = np.inf, 0
        for j in range(K):
            d = math.sqrt((pred[a, 0] - points[j, 0]) ** 2 + (pred[a, 1] - points[j, 1]) ** 2)
            if math.isnan(d):
                best, bi = d, j
                break
            if d < best:
                best, bi = d, j
        idx[a] = bi
        worst = best if (math.isnan(best) or math.isnan(worst)) else max(worst, best)
    if worst >= radius:
        return False
    taken = np.zeros(K, np.bool_)
    for a in range(P):
        if taken[idx[a]]:
            return False
        taken[idx[a]] = True
    return True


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
    idx = np.empty(P, np.int64)
    ok = _match_kernel(np.ascontiguousarray(pred, dtype=np.float64), np.ascontiguousarray(points, dtype=np.float64),
                       float(ratio), idx)
    return idx if ok else None


@njit
def _overlap_kernel(centers, radii, good, bounds, keep):
    for k in range(bounds.shape[0] - 1):
        lo, hi = bounds[k], bounds[k + 1]
        for j in range(lo, hi):
            keep[j] = good[j]
            if not good[j]:
                continue
            for i in range(lo, hi):
                # j is the bigger of the two: larger radius, or equal radius and later (a stable sort's rank)
                if i == j or not good[i] or not (radii[j] > radii[i] or (radii[j] == radii[i] and j > i)):
                    continue
                d = math.sqrt((centers[i, 0] - centers[j, 0]) ** 2 + (centers[i, 1] - centers[j, 1]) ** 2)
                if d < radii[i] + radii[j]:
                    keep[j] = False
                    break


def drop_overlapping(centers: np.ndarray, radii: np.ndarray, good: np.ndarray, bounds: np.ndarray) -> np.ndarray:
    """eKalibr's overlap filter (pipeline.md §2.7) of every window at once: of two circles of one window closer
    than the sum of their radii, drop the bigger.

    Args:
        centers: (Q, 2) circle centres, px; radii: (Q,) px; good: (Q,) bool, the circles taking part.
        bounds: (G + 1,) window k holds the circles bounds[k]:bounds[k + 1].

    Returns:
        keep (Q,) bool: good and not dropped.
    """
    keep = np.zeros(good.shape[0], np.bool_)
    _overlap_kernel(np.ascontiguousarray(centers, dtype=np.float64), np.ascontiguousarray(radii, dtype=np.float64),
                    np.ascontiguousarray(good, dtype=np.bool_), np.ascontiguousarray(bounds, dtype=np.int64), keep)
    return keep
