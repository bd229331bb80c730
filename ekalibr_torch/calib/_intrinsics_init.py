"""Initial guess and per-view poses for intrinsic calibration (pipeline.md section 3.2, steps 1-2).

Private helper of :mod:`ekalibr_torch.calib.intrinsics`; numpy + OpenCV only.
"""
from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np

from ekalibr_torch.data import GridDetections


def _criteria(max_iter: int, eps: float):
    return (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, int(max_iter), float(eps))


def opencv_calibrate(kind: str, obj: list[np.ndarray], img: list[np.ndarray], size: tuple[int, int],
                     max_iter: int, eps: float, use_qr: bool):
    """One cv2.calibrateCamera / cv2.fisheye.calibrate run.

    Args:
        obj: per view (N_i, 3) board points; img: per view (N_i, 2) pixels; size: (width, height).

    Returns:
        (rms, K (3,3), dist (5,) or (4,)) or None when OpenCV throws or returns non-finite values.
    """
    try:
        if kind == "pinhole-radtan":
            flags = cv2.CALIB_USE_QR if (use_qr and hasattr(cv2, "CALIB_USE_QR")) else 0
            rms, K, D, _, _ = cv2.calibrateCamera(
                [o.astype(np.float32) for o in obj], [i.reshape(-1, 1, 2).astype(np.float32) for i in img],
                size, None, None, flags=flags, criteria=_criteria(max_iter, eps))
            D = np.asarray(D, dtype=np.float64).reshape(-1)[:5]
        else:
            flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
            rms, K, D, _, _ = cv2.fisheye.calibrate(
                [o.reshape(1, -1, 3).astype(np.float64) for o in obj],
                [i.reshape(1, -1, 2).astype(np.float64) for i in img],
                size, np.eye(3), np.zeros(4), flags=flags, criteria=_criteria(max_iter, eps))
            D = np.asarray(D, dtype=np.float64).reshape(-1)[:4]
    except cv2.error:
        return None
    K = np.asarray(K, dtype=np.float64)
    if not (math.isfinite(rms) and np.isfinite(K).all() and np.isfinite(D).all() and K[0, 0] > 0 and K[1, 1] > 0):
        return None
    return float(rms), K, D


def best_of_n_initial_guess(kind: str, det: GridDetections, complete_idx: np.ndarray, attempts: int,
                            per_attempt: int, seed: int, max_iter: int, eps: float, use_qr: bool, threads: int = 1):
    """eKalibr's initial guess: the lowest-RMS OpenCV calibration over random subsets of complete grids.

    Each attempt draws ``min(per_attempt, #complete)`` complete grids without replacement from
    ``np.random.default_rng(seed)`` (eKalibr seeds each attempt from the clock and caps with the total grid
    count, quirk 8; here the cap uses the complete grids and the draw is reproducible). When every attempt
    would draw the same set (all complete grids), a single run is made. All subsets are drawn before the
    attempts run (on ``threads`` threads; OpenCV releases the GIL), and ties go to the earlier attempt, so the
    result does not depend on the thread count.

    Returns:
        (rms, K, dist, n_ok) of the best attempt, or None when every attempt failed.
    """
    n = int(complete_idx.size)
    k = min(int(per_attempt), n)
    pts = det.board_points
    rng = np.random.default_rng(seed)
    if k >= n:
        subsets = [complete_idx]
    else:
        subsets = [np.sort(rng.choice(complete_idx, size=k, replace=False)) for _ in range(int(attempts))]

    def run(sel: np.ndarray):
        return opencv_calibrate(kind, [pts for _ in sel], [det.pixels[g] for g in sel], (det.width, det.height),
                                max_iter, eps, use_qr)

    if int(threads) > 1 and len(subsets) > 1:
        with ThreadPoolExecutor(max_workers=int(threads)) as pool:
            results = list(pool.map(run, subsets))
    else:
        results = [run(sel) for sel in subsets]
    ok = [r for r in results if r is not None]
    if not ok:
        return None
    best = min(ok, key=lambda r: r[0])  # min() keeps the first of equal RMS values
    return (*best, len(ok))


def pnp_poses(kind: str, det: GridDetections, K: np.ndarray, D: np.ndarray, min_points: int):
    """cv2.solvePnP (ITERATIVE, no extrinsic guess) on the valid points of every grid.

    For the fisheye model the pixels are first undistorted to normalised coordinates
    (``cv2.fisheye.undistortPoints``) and PnP runs with K = I and no distortion.

    Returns:
        ok (G,) bool, R_c_w (G, 3, 3), p_c_w (G, 3) (identity / zero where not ok).
    """
    G = len(det)
    ok = np.zeros(G, dtype=bool)
    R_all = np.tile(np.eye(3), (G, 1, 1))
    t_all = np.zeros((G, 3))
    for g in range(G):
        v = det.valid[g]
        if int(v.sum()) < min_points:
            continue
        obj = det.board_points[v].astype(np.float64)
        img = det.pixels[g, v].astype(np.float64)
        try:
            if kind == "pinhole-radtan":
                good, rvec, tvec = cv2.solvePnP(obj, img, K, D, flags=cv2.SOLVEPNP_ITERATIVE)
            else:
                norm = cv2.fisheye.undistortPoints(img.reshape(-1, 1, 2), K, D).reshape(-1, 2)
                good, rvec, tvec = cv2.solvePnP(obj, norm, np.eye(3), None, flags=cv2.SOLVEPNP_ITERATIVE)
        except cv2.error:
            continue
        if not good or not (np.isfinite(rvec).all() and np.isfinite(tvec).all()):
            continue
        R, _ = cv2.Rodrigues(rvec)
        t = tvec.reshape(3)
        if not np.all((obj @ R.T + t)[:, 2] > 0):  # the board must lie in front of the camera
            continue
        ok[g], R_all[g], t_all[g] = True, R, t
    return ok, R_all, t_all


def max_normal_angle_deg(R_c_w: np.ndarray) -> float:
    """Largest angle between the board normals (z axes of w, in c) of the given views, in degrees."""
    n = R_c_w[:, :, 2]
    n = n * np.sign(n[:, 2:3] + (n[:, 2:3] == 0))  # orient towards the camera's +z (sign is irrelevant)
    c = np.clip(n @ n.T, -1.0, 1.0)
    return float(np.degrees(np.arccos(c.min()))) if len(n) else 0.0
