"""Normal flow from local plane fits of the time surface, batched over all seed pixels (pipeline.md §2.3).

For a seed pixel the active pixels of its (2 ws + 1)^2 window give samples (x, y, t); a plane
t = -(A x + B y + C) is fitted with RANSAC (minimal samples of 3, inlier if |t - t_pred| < threshold in
seconds, ``RansacMaxIterations`` hypotheses), accepted when the inlier ratio reaches
``RansacInlierRatioThd`` and refitted by least squares on the inliers. The temporal gradient is
g = (-A, -B) s/px and the normal flow nf = g / |g|^2 px/s.

Seed selection. eKalibr scans pixels in raster order and makes an eligible pixel (active, with enough active
neighbours, off the border) a seed unless a seed already lies within +-(2 ws - 1). That greedy scan is
sequential; here the same *kind* of set (a maximal set of eligible pixels with Chebyshev spacing
> neighbour distance) is built in (nd + 1)^2 passes, one per lattice parity class
(pixels of one class are nd + 1 apart, so they never suppress each other). The seeds differ from the raster
scan's in position (by at most a pixel) but have the same spacing and coverage; this is the one deliberate
deviation from eKalibr in this module. For eKalibr's 3x3 windows the passes run on the four parity sub-lattices.

Speed: several windows are processed at once by stacking their (trigger-relative) time surfaces in one image
(``tile_period``). Seed selection and the per-seed RANSAC + least-squares refit are compiled loops
(``ekalibr_torch._jit``, nogil: the front end runs window batches on threads); RANSAC draws its minimal samples
(3x3 windows) from a table of the valid triples of each validity pattern, with uniforms drawn beforehand
(``ransac_uniforms``; ``ransac_uniforms_at`` jumps the seeded generator to a batch's offset, so that batches can
draw on any thread and get the numbers of one generator drawing batch after batch).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ekalibr_torch._jit import njit
from ekalibr_torch.errors import InvalidValueError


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


def select_seeds(active: np.ndarray, win: int, min_count: int, tile_period: int | None = None,
                 tile_height: int | None = None) -> np.ndarray:
    """(S, 2) int64 (x, y) seed pixels, raster order: eligible pixels with pairwise Chebyshev distance > 2 win - 1.

    Eligible: active, with >= ``min_count`` active pixels in its (2 win + 1)^2 window, at least max(win, 2 win - 1)
    pixels from the border. The greedy suppression runs over the (nd + 1)^2 lattice parity classes in order
    (py, px) = (0, 0), (0, 1), ..., each pixel of a class becoming a seed unless a seed of an earlier class lies
    within Chebyshev distance nd = 2 win - 1 (pixels of one class never suppress each other).

    ``tile_period``/``tile_height``: ``active`` stacks images of ``tile_height`` rows every ``tile_period`` rows
    (the rows between are inactive); each image keeps its own border (as if processed alone). The period must
    be a multiple of 2 win and leave >= 2 win - 1 empty rows between images.
    """
    a = np.ascontiguousarray(active, np.bool_).view(np.uint8)
    tp = 0 if tile_period is None else int(tile_period)
    th = 0 if tile_height is None else int(tile_height)
    return _seeds_kernel(a, int(win), int(min_count), tp, th)


@njit
def _seeds_kernel(active, win, min_count, tile_period, tile_height):
    """``select_seeds`` on ``active`` as uint8."""
    h, w = active.shape
    nd = max(2 * win - 1, 0)
    sub = max(win, nd)
    # eligibility: separable box sums over the (2 win + 1)^2 window, branch-free inner loops
    eligible = np.zeros((h, w), np.uint8)
    vs = np.zeros(w, np.int32)
    for y in range(sub, h - sub):
        if tile_period > 0:
            r = y % tile_period
            if r < sub or r >= tile_height - sub:
                continue
        a, e = active[y], eligible[y]
        if win == 1:  # eKalibr's 3x3 windows, unrolled (generic loops here cost ~8x more)
            a0, a2 = active[y - 1], active[y + 1]
            for x in range(w):
                vs[x] = np.int32(a0[x]) + a[x] + a2[x]
            for x in range(1, w - 1):
                e[x] = a[x] & ((vs[x - 1] + vs[x] + vs[x + 1]) >= min_count)
            continue
        vs[:] = 0
        for yy in range(y - win, y + win + 1):
            ay = active[yy]
            for x in range(w):
                vs[x] += ay[x]
        for x in range(sub, w - sub):
            c = 0
            for xx in range(x - win, x + win + 1):
                c += vs[xx]
            e[x] = a[x] & (c >= min_count)
    # greedy suppression, class by class: a pixel checks the seeds (of earlier classes) within nd; eligible
    # pixels lie >= sub >= nd from the border, so the neighbourhoods need no clipping
    seeds = np.zeros((h, w), np.uint8)
    step = nd + 1
    for py in range(step):
        for px in range(step):
            for y in range(py, h, step):
                e = eligible[y]
                if nd == 1:  # eKalibr's 3x3 windows: the 8 neighbours, unrolled
                    s0, s1, s2 = seeds[max(y - 1, 0)], seeds[y], seeds[min(y + 1, h - 1)]
                    for x in range(px, w, step):
                        if e[x] and (s0[x - 1] | s0[x] | s0[x + 1] | s1[x - 1] | s1[x + 1] | s2[x - 1] | s2[x]
                                     | s2[x + 1]) == 0:
                            s1[x] = 1
                    continue
                for x in range(px, w, step):
                    if e[x] == 0:
                        continue
                    hit = 0
                    for yy in range(y - nd, y + nd + 1):
                        srow = seeds[yy]
                        for xx in range(x - nd, x + nd + 1):
                            hit |= srow[xx]
                    if hit == 0:
                        seeds[y, x] = 1
    n = 0
    for y in range(h):
        for x in range(w):
            n += seeds[y, x]
    out = np.empty((n, 2), np.int64)
    i = 0
    for y in range(h):
        srow = seeds[y]
        for x in range(w):
            if srow[x]:
                out[i, 0], out[i, 1] = x, y
                i += 1
    return out


_TRIPLES: dict = {}


def _triples(n_win: int) -> tuple[np.ndarray, np.ndarray]:
    """For every validity pattern of an n_win-pixel window (bit i = pixel i valid): the triples of valid
    pixels, (2^n_win, C(n_win, 3), 3) int64, valid ones first in lexicographic order, and their count (2^n_win,)."""
    if n_win not in _TRIPLES:
        from itertools import combinations

        combos = np.asarray(list(combinations(range(n_win), 3)), np.int64)
        bits = (np.arange(1 << n_win)[:, None] >> np.arange(n_win)[None]) & 1  # (2^n, n)
        ok = bits[:, combos].all(2)  # (2^n, C)
        order = np.argsort(~ok, axis=1, kind="stable")  # valid triples first, in lexicographic order
        tri = combos[order]
        _TRIPLES[n_win] = (np.ascontiguousarray(tri), ok.sum(1).astype(np.int64))
    return _TRIPLES[n_win]


# at most this many window pixels use the triple table (3x3: 2^9 patterns x 84 triples); larger windows draw
# n_win uniforms per seed and iteration and take the pixels of the three smallest
_TABLE_MAX_WIN_PIXELS = 12


def ransac_uniforms(rng: np.random.Generator, num_seeds: int, win: int, ransac_iters: int) -> np.ndarray:
    """The uniforms RANSAC consumes for ``num_seeds`` seeds: (iters, S, 1) for 3x3 windows (one triple index per
    seed and iteration), (iters, S, n_win) for larger ones (random keys). Always 3-d: one kernel specialisation."""
    return rng.random((int(ransac_iters), num_seeds, uniforms_per_seed(win)))


def uniforms_per_seed(win: int) -> int:
    """Uniforms per seed and RANSAC iteration (``ransac_uniforms``)."""
    n_win = (2 * win + 1) ** 2
    return 1 if n_win <= _TABLE_MAX_WIN_PIXELS else n_win


def ransac_uniforms_at(seed: int, offset: int, num_seeds: int, win: int, ransac_iters: int) -> np.ndarray:
    """``ransac_uniforms`` of ``np.random.default_rng(seed)`` after it has drawn ``offset`` uniforms (PCG64 jumps
    ahead: each float64 uniform consumes one 64-bit output), so that window batches can draw on any thread and
    still get the numbers one generator drawing batch after batch would give."""
    bg = np.random.PCG64(seed)
    bg.advance(int(offset))
    return ransac_uniforms(np.random.Generator(bg), num_seeds, win, ransac_iters)


def estimate_normal_flows(T: np.ndarray, t_now_ns: int, decay_ns: int, win: int = 1, ransac_iters: int = 2,
                          inlier_ratio: float = 0.8, time_thd_s: float = 2e-3, max_flow_px_s: float = 4000.0,
                          rng: np.random.Generator | None = None, active: np.ndarray | None = None,
                          tile_period: int | None = None, tile_height: int | None = None) -> NormalFlows:
    """Normal flows of the time surface T (int64 ns, ``NO_EVENT`` where empty) at trigger time t_now_ns.

    Several windows can be processed at once by stacking their surfaces (relative to their own trigger times,
    t_now_ns = 0) every ``tile_period`` rows, see ``select_seeds``.
    """
    rng = rng or np.random.default_rng(0)
    if active is None:
        active = active_mask(T, t_now_ns, decay_ns)
    n_win = (2 * win + 1) ** 2
    seeds = select_seeds(active, win, max(int(n_win * inlier_ratio), 3), tile_period, tile_height)
    u = ransac_uniforms(rng, seeds.shape[0], win, ransac_iters)
    return normal_flows_at_seeds(T, active, seeds, u, t_now_ns, win, inlier_ratio, time_thd_s, max_flow_px_s)


def normal_flows_at_seeds(T: np.ndarray, active: np.ndarray, seeds: np.ndarray, uniforms: np.ndarray,
                          t_now_ns: int, win: int, inlier_ratio: float, time_thd_s: float,
                          max_flow_px_s: float) -> NormalFlows:
    """RANSAC plane fit + least-squares refit at every seed (``select_seeds``), with the draws ``uniforms``
    (``ransac_uniforms``); the accepted flows. Planes are fitted in window offsets and trigger-relative seconds:
    the gradient is the one in image coordinates and the 3x3 normal equations are well conditioned uncentred."""
    n_win = (2 * win + 1) ** 2
    h, w = T.shape
    if seeds.shape[0] and (seeds.min() < win or seeds[:, 0].max() >= w - win or seeds[:, 1].max() >= h - win):
        raise InvalidValueError(f"normal_flows_at_seeds: seeds must lie >= {win} px from the border of the {w}x{h} "
                                "surface (select_seeds)")
    if uniforms.ndim != 3 or uniforms.shape[1:] != (seeds.shape[0], uniforms_per_seed(win)):
        raise InvalidValueError(f"normal_flows_at_seeds: uniforms must be (iterations, {seeds.shape[0]}, "
                                f"{uniforms_per_seed(win)}) (ransac_uniforms), got {uniforms.shape}")
    if n_win <= _TABLE_MAX_WIN_PIXELS:
        tri, n_tri = _triples(n_win)
    else:
        tri, n_tri = np.zeros((1, 1, 3), np.int64), np.zeros(1, np.int64)
    T = np.ascontiguousarray(T, np.int64)
    res = _flows_kernel(T, np.ascontiguousarray(active, np.bool_), np.ascontiguousarray(seeds, np.int64),
                        np.ascontiguousarray(uniforms, np.float64), int(t_now_ns), int(win), float(inlier_ratio),
                        float(time_thd_s), float(max_flow_px_s), tri, n_tri)
    a, nf, wx, wy, tw, inl = res
    xy = seeds[a]
    t_seed = (T[xy[:, 1], xy[:, 0]] - int(t_now_ns)) * 1e-9
    return NormalFlows(xy, t_seed, nf, wx, wy, tw, inl, int(seeds.shape[0]))


@njit
def _flows_kernel(T, active, seeds, u, t_now, win, inlier_ratio, time_thd, max_flow, tri, n_tri):
    """Per seed: the window samples, RANSAC over ``u.shape[0]`` minimal samples, the LS refit (Cramer's rule)
    on the best inlier set and the acceptance tests. Returns (accepted (S,), nf (A, 2), win_x, win_y, win_t,
    inliers (A, n_win)) for the A accepted seeds."""
    S = seeds.shape[0]
    k = 2 * win + 1
    n_win = k * k
    iters = u.shape[0]
    table = n_win <= _TABLE_MAX_WIN_PIXELS
    ox = np.empty(n_win, np.float64)
    oy = np.empty(n_win, np.float64)
    for i in range(n_win):  # row-major window offsets (dy outer)
        oy[i] = i // k - win
        ox[i] = i % k - win
    accepted = np.zeros(S, np.bool_)
    nf_all = np.empty((S, 2), np.float64)
    tw_all = np.zeros((S, n_win), np.float64)
    best_all = np.zeros((S, n_win), np.bool_)
    valid = np.empty(n_win, np.bool_)
    inl = np.empty(n_win, np.bool_)
    pick = np.empty(3, np.int64)
    keys = np.empty(n_win, np.float64)
    for s in range(S):
        x0, y0 = seeds[s, 0], seeds[s, 1]
        nv = 0
        pattern = 0
        tw = tw_all[s]
        for i in range(n_win):
            yy, xx = y0 + np.int64(oy[i]), x0 + np.int64(ox[i])
            v = active[yy, xx]
            valid[i] = v
            if v:
                tw[i] = (T[yy, xx] - t_now) * 1e-9
                nv += 1
                pattern |= 1 << i
        best_cnt = 0
        best = best_all[s]
        for it in range(iters):
            if table:
                cp = n_tri[pattern]
                j = np.int64(u[it, s, 0] * cp)
                j = min(j, max(cp - 1, 0))
                for q in range(3):
                    pick[q] = tri[pattern, j, q]
            else:
                for i in range(n_win):
                    keys[i] = u[it, s, i] if valid[i] else 2.0
                for q in range(3):  # the three smallest keys, ascending (a selection: no sort to compile)
                    bi = 0
                    for i in range(1, n_win):
                        if keys[i] < keys[bi]:
                            bi = i
                    pick[q] = bi
                    keys[bi] = np.inf
            p0, p1, p2 = pick[0], pick[1], pick[2]
            ux, uy, ut = ox[p1] - ox[p0], oy[p1] - oy[p0], tw[p1] - tw[p0]
            vx, vy, vt = ox[p2] - ox[p0], oy[p2] - oy[p0], tw[p2] - tw[p0]
            nx, ny, nt = uy * vt - ut * vy, ut * vx - ux * vt, ux * vy - uy * vx
            ok = abs(nt) > 0.25  # integer pixels: |n_t| = twice the triangle area >= 1 unless collinear
            if not ok:
                continue  # no inliers: never better
            A, B = nx / nt, ny / nt
            c0 = tw[p0] + A * ox[p0] + B * oy[p0]
            cnt = 0
            for i in range(n_win):
                pred = c0 - (A * ox[i] + B * oy[i])
                inl[i] = valid[i] and abs(tw[i] - pred) < time_thd
                cnt += inl[i]
            if cnt > best_cnt:
                best_cnt = cnt
                for i in range(n_win):
                    best[i] = inl[i]
        if not (best_cnt >= 3 and best_cnt >= inlier_ratio * max(nv, 1)):
            continue
        # weighted LS plane t = -(A x + B y + C) on the inliers: 3x3 normal equations, Cramer's rule
        sxx = syy = sxy = sx = sy = sw = 0.0
        sxt = syt = st = 0.0
        for i in range(n_win):
            if best[i]:
                sxx += ox[i] * ox[i]
                syy += oy[i] * oy[i]
                sxy += ox[i] * oy[i]
                sx += ox[i]
                sy += oy[i]
                sw += 1.0
                sxt += tw[i] * ox[i]
                syt += tw[i] * oy[i]
                st += tw[i]
        a, bb, c = sxx, sxy, sx
        d, e, f = sxy, syy, sy
        g, h, ii = sx, sy, sw
        b0, b1, b2 = -sxt, -syt, -st
        cA, cB, cC = e * ii - f * h, -(d * ii - f * g), d * h - e * g
        det = a * cA + bb * cB + c * cC
        if not abs(det) > 1e-9:
            continue
        inv = 1.0 / det
        cD, cE = -(bb * ii - c * h), a * ii - c * g
        cG, cH = bb * f - c * e, -(a * f - c * d)
        gx = -((cA * b0 + cD * b1 + cG * b2) * inv)  # dt/dx, dt/dy [s/px]
        gy = -((cB * b0 + cE * b1 + cH * b2) * inv)
        g2 = gx * gx + gy * gy
        if not g2 > 0:
            continue
        nfx, nfy = gx / g2, gy / g2
        if not np.sqrt(nfx * nfx + nfy * nfy) <= max_flow:
            continue
        accepted[s] = True
        nf_all[s, 0] = nfx
        nf_all[s, 1] = nfy
    n_acc = 0
    for s in range(S):
        n_acc += accepted[s]
    nf = np.empty((n_acc, 2), np.float64)
    wx = np.empty((n_acc, n_win), np.int64)
    wy = np.empty((n_acc, n_win), np.int64)
    tws = np.empty((n_acc, n_win), np.float64)
    inls = np.empty((n_acc, n_win), np.bool_)
    r = 0
    for s in range(S):
        if not accepted[s]:
            continue
        nf[r, 0], nf[r, 1] = nf_all[s, 0], nf_all[s, 1]
        for i in range(n_win):
            wx[r, i] = seeds[s, 0] + np.int64(ox[i])
            wy[r, i] = seeds[s, 1] + np.int64(oy[i])
            tws[r, i] = tw_all[s, i]
            inls[r, i] = best_all[s, i]
        r += 1
    return accepted, nf, wx, wy, tws, inls
