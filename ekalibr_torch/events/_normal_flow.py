"""Normal flow from local plane fits of the time surface, batched over all seed pixels (pipeline.md §2.3).

For a seed pixel the active pixels of its (2 ws + 1)^2 window give samples (x, y, t); a plane
t = -(A x + B y + C) is fitted with RANSAC (minimal samples of 3, inlier if |t - t_pred| < threshold in
seconds, ``RansacMaxIterations`` hypotheses), accepted when the inlier ratio reaches
``RansacInlierRatioThd`` and refitted by least squares on the inliers. The temporal gradient is
g = (-A, -B) s/px and the normal flow nf = g / |g|^2 px/s.

Seed selection. eKalibr scans pixels in raster order and makes an eligible pixel (active, with enough active
neighbours, off the border) a seed unless a seed already lies within +-(2 ws - 1). That greedy scan is
sequential; here the same *kind* of set (a maximal set of eligible pixels with Chebyshev spacing
> neighbour distance) is built in (nd + 1)^2 vectorised passes, one per lattice parity class
(pixels of one class are nd + 1 apart, so they never suppress each other). The seeds differ from the raster
scan's in position (by at most a pixel) but have the same spacing and coverage; this is the one deliberate
deviation from eKalibr in this module.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ekalibr_torch.events._sae import NO_EVENT


@dataclass
class NormalFlows:
    """Accepted normal flows of one window (S flows, window of Wn = (2 ws + 1)^2 pixels).

    Attributes:
        xy: (S, 2) int64 seed pixels.
        t_s: (S,) time surface at the seed, seconds relative to the window's trigger time.
        nf: (S, 2) normal flow, px/s.
        win_x, win_y: (S, Wn) int64 window pixel coordinates.
        win_t: (S, Wn) window times, seconds relative to the trigger time.
        inliers: (S, Wn) bool RANSAC inliers (the flow's events).
        num_seeds: seeds tried (accepted or not).
    """

    xy: np.ndarray
    t_s: np.ndarray
    nf: np.ndarray
    win_x: np.ndarray
    win_y: np.ndarray
    win_t: np.ndarray
    inliers: np.ndarray
    num_seeds: int

    def __len__(self) -> int:
        return int(self.xy.shape[0])

    @property
    def direction(self) -> np.ndarray:
        n = np.linalg.norm(self.nf, axis=1, keepdims=True)
        return self.nf / np.where(n > 0, n, 1.0)


def active_mask(T: np.ndarray, t_now_ns: int, decay_ns: int) -> np.ndarray:
    """Pixels whose time surface lies in [t_now - decay, t_now]."""
    return (T != NO_EVENT) & (T >= t_now_ns - decay_ns) & (T <= t_now_ns)


def select_seeds(active: np.ndarray, win: int, min_count: int) -> np.ndarray:
    """(S, 2) int64 (x, y) seed pixels: eligible pixels with pairwise Chebyshev distance > 2 win - 1."""
    h, w = active.shape
    nd = max(2 * win - 1, 0)
    sub = max(win, nd)
    a8 = active.astype(np.uint8)
    k = 2 * win + 1
    count = cv2.boxFilter(a8, cv2.CV_16U, (k, k), normalize=False, borderType=cv2.BORDER_CONSTANT)
    eligible = active & (count >= min_count)
    if sub > 0:
        eligible[:sub, :] = False
        eligible[-sub:, :] = False
        eligible[:, :sub] = False
        eligible[:, -sub:] = False
    if nd == 0:
        ys, xs = np.nonzero(eligible)
        return np.stack([xs, ys], 1).astype(np.int64)
    step = nd + 1
    seeds = np.zeros_like(eligible)
    blocked = np.zeros_like(eligible)
    kernel = np.ones((2 * nd + 1, 2 * nd + 1), np.uint8)
    for py in range(step):
        for px in range(step):
            cls = np.zeros_like(eligible)
            cls[py::step, px::step] = eligible[py::step, px::step]
            cls &= ~blocked
            if not cls.any():
                continue
            seeds |= cls
            blocked = cv2.dilate(seeds.astype(np.uint8), kernel).astype(bool)
    ys, xs = np.nonzero(seeds)
    return np.stack([xs, ys], 1).astype(np.int64)


def _solve3(M: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Batched 3x3 solve by Cramer's rule (much faster than LAPACK for many tiny systems); (x, det)."""
    a, bb, c = M[:, 0, 0], M[:, 0, 1], M[:, 0, 2]
    d, e, f = M[:, 1, 0], M[:, 1, 1], M[:, 1, 2]
    g, h, i = M[:, 2, 0], M[:, 2, 1], M[:, 2, 2]
    A, B, C = e * i - f * h, -(d * i - f * g), d * h - e * g
    det = a * A + bb * B + c * C
    inv = 1.0 / np.where(det != 0, det, 1.0)
    D, E, F = -(bb * i - c * h), a * i - c * g, -(a * h - bb * g)
    G, H, I = bb * f - c * e, -(a * f - c * d), a * e - bb * d
    x0 = (A * b[:, 0] + D * b[:, 1] + G * b[:, 2]) * inv
    x1 = (B * b[:, 0] + E * b[:, 1] + H * b[:, 2]) * inv
    x2 = (C * b[:, 0] + F * b[:, 1] + I * b[:, 2]) * inv
    return np.stack([x0, x1, x2], 1), det


def _plane_lstsq(x, y, t, w):
    """Weighted LS plane t = -(A x + B y + C) per row; returns (S, 3) (A, B, C) and a solvable flag."""
    sw = w.sum(1)
    wx, wy = w * x, w * y
    sx, sy = wx.sum(1), wy.sum(1)
    sxx, syy, sxy = (wx * x).sum(1), (wy * y).sum(1), (wx * y).sum(1)
    wt = w * t
    st, sxt, syt = wt.sum(1), (wt * x).sum(1), (wt * y).sum(1)
    M = np.stack([sxx, sxy, sx, sxy, syy, sy, sx, sy, sw], -1).reshape(-1, 3, 3)
    rhs = -np.stack([sxt, syt, st], -1)
    abc, det = _solve3(M, rhs)
    return abc, np.abs(det) > 1e-9


def estimate_normal_flows(T: np.ndarray, t_now_ns: int, decay_ns: int, win: int = 1, ransac_iters: int = 2,
                          inlier_ratio: float = 0.8, time_thd_s: float = 2e-3, max_flow_px_s: float = 4000.0,
                          rng: np.random.Generator | None = None, active: np.ndarray | None = None
                          ) -> NormalFlows:
    """Normal flows of the time surface T (int64 ns, ``NO_EVENT`` where empty) at trigger time t_now_ns."""
    rng = rng or np.random.default_rng(0)
    h, w = T.shape
    if active is None:
        active = active_mask(T, t_now_ns, decay_ns)
    k = 2 * win + 1
    n_win = k * k
    min_count = max(int(n_win * inlier_ratio), 3)
    seeds = select_seeds(active, win, min_count)
    S = seeds.shape[0]
    off = np.arange(-win, win + 1)
    oy, ox = np.meshgrid(off, off, indexing="ij")
    wx = seeds[:, 0:1] + ox.ravel()[None]
    wy = seeds[:, 1:2] + oy.ravel()[None]
    valid = active[wy, wx]
    tw = np.where(valid, (T[wy, wx] - t_now_ns) * 1e-9, 0.0)
    n = valid.sum(1)
    vf = valid.astype(np.float64)
    # centre the samples (conditioning; the gradient is unchanged)
    mx = (vf * wx).sum(1) / np.maximum(n, 1)
    my = (vf * wy).sum(1) / np.maximum(n, 1)
    mt = (vf * tw).sum(1) / np.maximum(n, 1)
    xc, yc, tc = wx - mx[:, None], wy - my[:, None], np.where(valid, tw - mt[:, None], 0.0)

    best_cnt = np.zeros(S, np.int64)
    best_inl = np.zeros((S, n_win), bool)
    rows = np.arange(S)[:, None]
    for _ in range(int(ransac_iters)):
        keys = rng.random((S, n_win))
        keys[~valid] = 2.0
        pick = np.argpartition(keys, 2, axis=1)[:, :3]
        px, py, pt = xc[rows, pick], yc[rows, pick], tc[rows, pick]  # (S, 3) minimal samples
        # plane through 3 points: normal n = (P2 - P1) x (P3 - P1); t = t1 - (n_x (x - x1) + n_y (y - y1)) / n_t
        ux, uy, ut = px[:, 1] - px[:, 0], py[:, 1] - py[:, 0], pt[:, 1] - pt[:, 0]
        vx, vy, vt = px[:, 2] - px[:, 0], py[:, 2] - py[:, 0], pt[:, 2] - pt[:, 0]
        nx, ny, nt = uy * vt - ut * vy, ut * vx - ux * vt, ux * vy - uy * vx
        ok = np.abs(nt) > 0.25  # integer pixels: |n_t| = twice the triangle area >= 1 unless collinear
        nt_s = np.where(ok, nt, 1.0)
        A, B = nx / nt_s, ny / nt_s
        pred = pt[:, 0:1] - (A[:, None] * (xc - px[:, 0:1]) + B[:, None] * (yc - py[:, 0:1]))
        inl = valid & (np.abs(tc - pred) < time_thd_s) & ok[:, None]
        cnt = inl.sum(1)
        better = cnt > best_cnt
        best_cnt = np.where(better, cnt, best_cnt)
        best_inl[better] = inl[better]
    accept = (best_cnt >= 3) & (best_cnt >= inlier_ratio * np.maximum(n, 1))
    abc, ok = _plane_lstsq(xc, yc, tc, best_inl.astype(np.float64))
    g = -abc[:, :2]  # dt/dx, dt/dy  [s/px]
    g2 = (g * g).sum(1)
    accept &= ok & (g2 > 0)
    nf = g / np.where(g2 > 0, g2, 1.0)[:, None]
    accept &= np.linalg.norm(nf, axis=1) <= max_flow_px_s
    t_seed = (T[seeds[:, 1], seeds[:, 0]] - t_now_ns) * 1e-9 if S else np.zeros(0)
    a = accept
    return NormalFlows(seeds[a], t_seed[a], nf[a], wx[a], wy[a], tw[a], best_inl[a], int(S))
