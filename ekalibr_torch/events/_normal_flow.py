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
deviation from eKalibr in this module. For eKalibr's 3x3 windows the passes run on the four parity sub-lattices.

Speed: several windows are processed at once by stacking their (trigger-relative) time surfaces in one image
(``tile_period``); RANSAC draws its minimal samples from a table of the valid triples of each 3x3 validity
pattern; planes are fitted in window offsets, so the least-squares sums are two small matrix products (torch,
single-threaded: numpy's OpenBLAS threads cost 20x more CPU on a busy machine for these shapes).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from ekalibr_torch._threads import torch_threads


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
    """Pixels whose time surface lies in [t_now - decay, t_now] (``NO_EVENT`` is never active).

    One unsigned comparison: T - (t_now - decay) wraps around to a huge value below the window (and for
    ``NO_EVENT``, the most negative int64).
    """
    lo = np.uint64((int(t_now_ns) - int(decay_ns)) % (1 << 64))
    return (T.view(np.uint64) - lo) <= np.uint64(int(decay_ns))


def _nonzero_xy(mask: np.ndarray) -> np.ndarray:
    """(S, 2) int64 (x, y) of the True pixels in raster order (np.flatnonzero is ~4x faster than np.nonzero)."""
    i = np.flatnonzero(mask)
    return np.stack([i % mask.shape[1], i // mask.shape[1]], 1).astype(np.int64)


def select_seeds(active: np.ndarray, win: int, min_count: int, tile_period: int | None = None,
                 tile_height: int | None = None) -> np.ndarray:
    """(S, 2) int64 (x, y) seed pixels: eligible pixels with pairwise Chebyshev distance > 2 win - 1.

    ``tile_period``/``tile_height``: ``active`` stacks images of ``tile_height`` rows every ``tile_period`` rows
    (the rows between are inactive); each image keeps its own border (as if processed alone). The period must
    be a multiple of 2 win and leave >= 2 win - 1 empty rows between images.
    """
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
        if tile_period is not None:
            r = np.arange(h) % int(tile_period)
            eligible[(r < sub) | (r >= int(tile_height) - sub), :] = False
    if nd == 1:
        return _seeds_nd1(eligible)
    ys_e, xs_e = np.nonzero(eligible)
    if nd == 0 or ys_e.shape[0] == 0:
        return np.stack([xs_e, ys_e], 1).astype(np.int64)
    step = nd + 1
    # work on the bounding box of the eligible pixels, aligned to the parity lattice (same classes)
    y0, x0 = (int(ys_e.min()) // step) * step, (int(xs_e.min()) // step) * step
    y1, x1 = int(ys_e.max()) + 1, int(xs_e.max()) + 1
    elig = eligible[y0:y1, x0:x1]
    seeds = np.zeros_like(elig)
    blocked = np.zeros_like(elig)
    kernel = np.ones((2 * nd + 1, 2 * nd + 1), np.uint8)
    for py in range(step):
        for px in range(step):
            cls = np.zeros_like(elig)
            cls[py::step, px::step] = elig[py::step, px::step]
            cls &= ~blocked
            if not cls.any():
                continue
            seeds |= cls
            blocked = cv2.dilate(seeds.view(np.uint8), kernel).view(bool)
    ys, xs = np.nonzero(seeds)
    return np.stack([xs + x0, ys + y0], 1).astype(np.int64)


def _shift(a: np.ndarray, di: int, dj: int) -> np.ndarray:
    """b[i, j] = a[i + di, j + dj], False outside."""
    b = np.zeros_like(a)
    h, w = a.shape
    b[max(0, -di):h - max(0, di), max(0, -dj):w - max(0, dj)] = a[max(0, di):h + min(0, di), max(0, dj):w + min(0, dj)]
    return b


def _seeds_nd1(eligible: np.ndarray) -> np.ndarray:
    """The 4 parity passes of ``select_seeds`` for Chebyshev spacing 2 (win = 1), on the 4 sub-lattices.

    Class (py, px) holds the pixels (2 i + py, 2 j + px); passes run (0, 0), (0, 1), (1, 0), (1, 1) and a pixel is
    blocked by a seed of an earlier class among its 8 neighbours, which sit at fixed sub-lattice shifts.
    """
    h, w = eligible.shape
    E = np.zeros((h + h % 2, w + w % 2), bool)
    E[:h, :w] = eligible
    s00 = E[0::2, 0::2]
    s01 = E[0::2, 1::2] & ~(s00 | _shift(s00, 0, 1))
    s10 = E[1::2, 0::2] & ~(s00 | _shift(s00, 1, 0) | _shift(s01, 0, -1) | s01 | _shift(s01, 1, -1) | _shift(s01, 1, 0))
    s11 = E[1::2, 1::2] & ~(s00 | _shift(s00, 0, 1) | _shift(s00, 1, 0) | _shift(s00, 1, 1) | s01 | _shift(s01, 1, 0)
                            | s10 | _shift(s10, 0, 1))
    seeds = np.zeros_like(E)
    seeds[0::2, 0::2] = s00
    seeds[0::2, 1::2] = s01
    seeds[1::2, 0::2] = s10
    seeds[1::2, 1::2] = s11
    return _nonzero_xy(seeds[:h, :w])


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


_TRIPLES: dict = {}


def _triples(n_win: int) -> tuple[np.ndarray, np.ndarray]:
    """For every validity pattern of an n_win-pixel window (bit i = pixel i valid): the triples of valid
    pixels, (2^n_win, C(n_win, 3), 3) int64, and their count (2^n_win,)."""
    if n_win not in _TRIPLES:
        from itertools import combinations

        combos = np.asarray(list(combinations(range(n_win), 3)), np.int64)
        bits = (np.arange(1 << n_win)[:, None] >> np.arange(n_win)[None]) & 1  # (2^n, n)
        ok = bits[:, combos].all(2)  # (2^n, C)
        order = np.argsort(~ok, axis=1, kind="stable")  # valid triples first, in lexicographic order
        tri = combos[order]
        _TRIPLES[n_win] = (tri, ok.sum(1))
    return _TRIPLES[n_win]


def _plane_lstsq_offsets(ox: np.ndarray, oy: np.ndarray, t: np.ndarray, w: np.ndarray):
    """Weighted LS plane t = -(A x + B y + C) per row, samples at the fixed window offsets (ox, oy) (n_win,):
    the sums are two small matrix products. Returns (S, 3) (A, B, C) and a solvable flag."""
    phi = np.stack([ox * ox, oy * oy, ox * oy, ox, oy, np.ones_like(ox)], 1)  # (n_win, 6)
    # torch's single-threaded matmul: numpy's OpenBLAS spreads these (S, 9) x (9, 6) products over all cores,
    # which costs 20x more CPU on a busy machine
    with torch_threads(1):
        wp = torch.from_numpy(np.ascontiguousarray(w)) @ torch.from_numpy(phi)
        wt = torch.from_numpy(np.ascontiguousarray(w * t)) @ torch.from_numpy(np.ascontiguousarray(phi[:, 3:6]))
    sxx, syy, sxy, sx, sy, sw = wp.numpy().T
    sxt, syt, st = wt.numpy().T
    M = np.stack([sxx, sxy, sx, sxy, syy, sy, sx, sy, sw], -1).reshape(-1, 3, 3)
    rhs = -np.stack([sxt, syt, st], -1)
    abc, det = _solve3(M, rhs)
    return abc, np.abs(det) > 1e-9


def estimate_normal_flows(T: np.ndarray, t_now_ns: int, decay_ns: int, win: int = 1, ransac_iters: int = 2,
                          inlier_ratio: float = 0.8, time_thd_s: float = 2e-3, max_flow_px_s: float = 4000.0,
                          rng: np.random.Generator | None = None, active: np.ndarray | None = None,
                          tile_period: int | None = None, tile_height: int | None = None) -> NormalFlows:
    """Normal flows of the time surface T (int64 ns, ``NO_EVENT`` where empty) at trigger time t_now_ns.

    Several windows can be processed at once by stacking their surfaces (relative to their own trigger times,
    t_now_ns = 0) every ``tile_period`` rows, see ``select_seeds``.
    """
    rng = rng or np.random.default_rng(0)
    h, w = T.shape
    if active is None:
        active = active_mask(T, t_now_ns, decay_ns)
    k = 2 * win + 1
    n_win = k * k
    min_count = max(int(n_win * inlier_ratio), 3)
    seeds = select_seeds(active, win, min_count, tile_period, tile_height)
    S = seeds.shape[0]
    off = np.arange(-win, win + 1)
    oy, ox = (o.ravel() for o in np.meshgrid(off, off, indexing="ij"))  # (n_win,) window offsets
    wx = seeds[:, 0:1] + ox[None]
    wy = seeds[:, 1:2] + oy[None]
    flat = wy * w + wx
    valid = active.reshape(-1)[flat]
    tw = np.where(valid, (T.reshape(-1)[flat] - t_now_ns) * 1e-9, 0.0)
    n = valid.sum(1)
    # the plane is fitted in window offsets (ox, oy) and trigger-relative seconds: the gradient is the same as in
    # image coordinates and the 3x3 normal equations are well conditioned without centring
    oxf, oyf = ox.astype(np.float64), oy.astype(np.float64)

    best_cnt = np.zeros(S, np.int64)
    best_inl = np.zeros((S, n_win), bool)
    rows = np.arange(S)[:, None]
    small = n_win <= 12  # 3x3 windows (eKalibr's): a table of the valid triples of every validity pattern
    if small:
        tri, n_tri = _triples(n_win)
        pattern = valid.astype(np.int64) @ (1 << np.arange(n_win, dtype=np.int64)) if S else np.zeros(0, np.int64)
        cnt_p = n_tri[pattern]
    for _ in range(int(ransac_iters)):
        # a uniformly random triple of distinct valid window pixels
        if small:
            j = (rng.random(S) * cnt_p).astype(np.int64)
            pick = tri[pattern, np.minimum(j, np.maximum(cnt_p - 1, 0))]
        else:
            keys = rng.random((S, n_win))
            keys[~valid] = 2.0
            pick = np.argpartition(keys, 2, axis=1)[:, :3]
        px, py, pt = oxf[pick], oyf[pick], tw[rows, pick]  # (S, 3) minimal samples
        # plane through 3 points: normal n = (P2 - P1) x (P3 - P1); t = t1 - (n_x (x - x1) + n_y (y - y1)) / n_t
        ux, uy, ut = px[:, 1] - px[:, 0], py[:, 1] - py[:, 0], pt[:, 1] - pt[:, 0]
        vx, vy, vt = px[:, 2] - px[:, 0], py[:, 2] - py[:, 0], pt[:, 2] - pt[:, 0]
        nx, ny, nt = uy * vt - ut * vy, ut * vx - ux * vt, ux * vy - uy * vx
        ok = np.abs(nt) > 0.25  # integer pixels: |n_t| = twice the triangle area >= 1 unless collinear
        nt_s = np.where(ok, nt, 1.0)
        A, B = nx / nt_s, ny / nt_s
        c0 = pt[:, 0] + A * px[:, 0] + B * py[:, 0]
        pred = c0[:, None] - (A[:, None] * oxf[None] + B[:, None] * oyf[None])
        inl = valid & (np.abs(tw - pred) < time_thd_s) & ok[:, None]
        cnt = inl.sum(1)
        better = cnt > best_cnt
        best_cnt = np.where(better, cnt, best_cnt)
        best_inl[better] = inl[better]
    accept = (best_cnt >= 3) & (best_cnt >= inlier_ratio * np.maximum(n, 1))
    abc, ok = _plane_lstsq_offsets(oxf, oyf, tw, best_inl.astype(np.float64))
    g = -abc[:, :2]  # dt/dx, dt/dy  [s/px]
    g2 = (g * g).sum(1)
    accept &= ok & (g2 > 0)
    nf = g / np.where(g2 > 0, g2, 1.0)[:, None]
    accept &= np.linalg.norm(nf, axis=1) <= max_flow_px_s
    t_seed = (T[seeds[:, 1], seeds[:, 0]] - t_now_ns) * 1e-9 if S else np.zeros(0)
    a = accept
    return NormalFlows(seeds[a], t_seed[a], nf[a], wx[a], wy[a], tw[a], best_inl[a], int(S))
