"""The vectorised numpy forms of the front-end kernels that the compiled ones (numba) replaced: test references.

Copied from the front end as it was before the kernels were compiled (same results, measured 3-10x slower);
``tests/events/test_kernels.py`` compares each compiled kernel against them.
"""
import cv2
import numpy as np
import torch

from ekalibr_torch._threads import torch_threads
from ekalibr_torch.events._clusters import (CHASE, OTHER, RUN, _MAX_BLOCKED_RETRIES, _TEMPLATES, Clusters, _components,
                                            _no_clusters)
from ekalibr_torch.events._normal_flow import NormalFlows, _triples, active_mask


def stable_argsort_u32(key: np.ndarray) -> np.ndarray:
    """Stable argsort of non-negative integer keys < 2^32 by two 16-bit radix passes (numpy sorts 16-bit
    integers with radix sort: ~3x faster than its stable sort of int64 keys on millions of events)."""
    k = np.asarray(key)
    if k.shape[0] and int(k.max()) < 1 << 16:
        return np.argsort(k.astype(np.uint16), kind="stable")
    o = np.argsort((k & 0xFFFF).astype(np.uint16), kind="stable")
    return o[np.argsort((k[o] >> 16).astype(np.uint16), kind="stable")]


def _nonzero_xy(mask: np.ndarray) -> np.ndarray:
    """(S, 2) int64 (x, y) of the True pixels in raster order (np.flatnonzero is ~4x faster than np.nonzero)."""
    i = np.flatnonzero(mask)
    return np.stack([i % mask.shape[1], i // mask.shape[1]], 1).astype(np.int64)


def select_seeds_np(active: np.ndarray, win: int, min_count: int, tile_period: int | None = None,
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


def estimate_normal_flows_np(T, t_now_ns, decay_ns, win=1, ransac_iters=2, inlier_ratio=0.8, time_thd_s=2e-3,
                             max_flow_px_s=4000.0, rng=None, active=None, tile_period=None, tile_height=None):
    """``estimate_normal_flows``, vectorised (one RANSAC iteration of all seeds at a time)."""
    rng = rng or np.random.default_rng(0)
    h, w = T.shape
    if active is None:
        active = active_mask(T, t_now_ns, decay_ns)
    k = 2 * win + 1
    n_win = k * k
    min_count = max(int(n_win * inlier_ratio), 3)
    seeds = select_seeds_np(active, win, min_count, tile_period, tile_height)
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


def cluster_flows_np(flows, polarity_map, dilate=3, min_area=10, label_image=True):
    """``cluster_flows``, vectorised."""
    h, w = polarity_map.shape
    S = len(flows)
    empty = _no_clusters(S, h, w, label_image)
    if S == 0:
        return empty
    # work on the bounding box of the inlier pixels (plus the dilation margin): most of the image is empty
    iy, ix = flows.win_y[flows.inliers], flows.win_x[flows.inliers]
    m = dilate
    y0, y1 = max(int(iy.min()) - m, 0), min(int(iy.max()) + m + 1, h)
    x0, x1 = max(int(ix.min()) - m, 0), min(int(ix.max()) + m + 1, w)
    union = np.zeros((y1 - y0, x1 - x0), bool)
    union[iy - y0, ix - x0] = True
    pol_crop = np.ascontiguousarray(polarity_map[y0:y1, x0:x1])
    cw = x1 - x0
    labs, offsets, offset = [], [], 0
    for pol in (False, True):
        mask = union & (pol_crop == pol)
        lab, n = _components(mask, dilate)
        labs.append(lab.reshape(-1))
        offsets.append(offset)
        offset += n - 1  # component 0 is background
    if offset == 0:
        return empty

    def classes(flat: np.ndarray) -> np.ndarray:
        """Class of union pixels (flat crop indices): polarity-0 components first, then polarity 1."""
        pw = pol_crop.reshape(-1)[flat]
        return np.where(pw, labs[1][flat] - 1 + offsets[1], labs[0][flat] - 1)

    upix = np.flatnonzero(union)
    ucls = classes(upix)
    area = np.bincount(ucls, minlength=offset)
    # each flow takes the class of its first inlier pixel whose class is large enough
    wflat = (flows.win_y - y0) * cw + (flows.win_x - x0)
    L = np.where(union.reshape(-1)[wflat], classes(wflat), -1)
    good = flows.inliers & (L >= 0)
    good &= area[np.where(L >= 0, L, 0)] >= min_area
    first = np.argmax(good, axis=1)
    has = good.any(1)
    raw_cluster = np.where(has, L[np.arange(S), first], -1)
    # compact ids
    used = np.nonzero(np.bincount(raw_cluster[has], minlength=offset))[0]
    remap = np.full(offset, -1, np.int64)
    remap[used] = np.arange(used.shape[0])
    flow_cluster = remap[raw_cluster[has]]
    fc = np.full(S, -1, np.int64)
    fc[has] = flow_cluster
    K = used.shape[0]
    if K == 0:
        return empty
    polarity = used >= offsets[1]

    # descriptors: centre = mean of all inlier pixels of the cluster's flows, direction = count-weighted mean
    sel = fc >= 0
    ci = fc[sel]
    inl = flows.inliers[sel]
    wx_s, wy_s = flows.win_x[sel], flows.win_y[sel]
    ninl = inl.sum(1).astype(np.float64)
    sx = np.bincount(ci, (wx_s * inl).sum(1), K)
    sy = np.bincount(ci, (wy_s * inl).sum(1), K)
    cnt = np.bincount(ci, ninl, K)
    center = np.stack([sx, sy], 1) / np.maximum(cnt, 1)[:, None]
    dirs = flows.direction[sel]
    dsum = np.stack([np.bincount(ci, ninl * dirs[:, 0], K), np.bincount(ci, ninl * dirs[:, 1], K)], 1)
    dn = np.linalg.norm(dsum, axis=1, keepdims=True)
    direction = dsum / np.where(dn > 0, dn, 1.0)

    # RUN / CHASE / OTHER
    d = direction[ci]
    cr_flow = dirs[:, 0] * d[:, 1] - dirs[:, 1] * d[:, 0]
    use_flow = np.abs(cr_flow) > 1e-6  # skip flows collinear with the cluster direction
    row = (cr_flow < 0).astype(np.int64)
    px = wx_s - center[ci, 0:1]
    py = wy_s - center[ci, 1:2]
    cr_pt = px * d[:, 1:2] - py * d[:, 0:1]
    use_pt = inl & use_flow[:, None] & (cr_pt != 0)
    col = (cr_pt < 0).astype(np.int64)
    bins = (ci[:, None] * 4 + row[:, None] * 2 + col)[use_pt]
    M = np.bincount(bins, minlength=4 * K).reshape(K, 2, 2).astype(np.float64)
    fro = np.sqrt((M * M).sum((1, 2)))
    Mn = M / np.where(fro > 0, fro, 1.0)[:, None, None]
    sim = 1.0 - np.linalg.norm((Mn[:, None] - _TEMPLATES[None]).reshape(K, 3, 4), axis=2) / np.linalg.norm(
        _TEMPLATES.reshape(3, 4), axis=1)[None]
    kind = np.argmax(sim, axis=1).astype(np.int8)
    kind[fro == 0] = OTHER

    if label_image:
        lab_full = np.full((h, w), -1, np.int32)
        lab_crop = np.full((y1 - y0) * cw, -1, np.int32)
        lab_crop[upix] = remap[ucls]
        lab_full[y0:y1, x0:x1] = lab_crop.reshape(y1 - y0, cw)
    else:
        lab_full = np.zeros((0, 0), np.int32)
    return Clusters(fc, center, direction, polarity, kind, lab_full)


def pair_distances(cl: Clusters, cos_thd: float) -> np.ndarray:
    """(K, K) distance of every (chase i, run j) role assignment passing the polarity and direction tests.

    The "no third cluster centre inside the circle on the pair's diameter" test is not applied here (it
    costs O(K^3)); ``match_clusters`` applies it lazily to the candidates it is about to pick (``_blocked``).
    """
    c, d, pol = cl.center, cl.direction, cl.polarity
    diff = c[None, :, :] - c[:, None, :]  # [i, j] = run j - chase i
    dist = np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))
    ok = (pol[:, None] != pol[None, :]) & (dist > 0)
    ok &= (d @ d.T) >= cos_thd
    inv = 1.0 / np.where(dist > 0, dist, 1.0)
    ok &= np.einsum("ijk,ik->ij", diff, d) * inv >= cos_thd
    ok &= np.einsum("ijk,jk->ij", diff, d) * inv >= cos_thd
    return np.where(ok, dist, np.inf)


def _blocked(c: np.ndarray, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """True where another cluster centre lies inside the circle whose diameter is the segment c_i c_j."""
    if i.shape[0] == 0:
        return np.zeros(0, bool)
    mid = 0.5 * (c[i] + c[j])
    rad2 = 0.25 * ((c[i] - c[j]) ** 2).sum(1)
    e = c[None, :, :] - mid[:, None, :]
    dk2 = np.einsum("qkx,qkx->qk", e, e)
    q = np.arange(i.shape[0])
    dk2[q, i] = np.inf
    dk2[q, j] = np.inf
    return (dk2 < rad2[:, None]).any(1)


def _greedy(cands: list[tuple[float, int, int]]) -> list[tuple[float, int, int]]:
    used: set[int] = set()
    out = []
    for dist, i, j in sorted(cands):
        if i in used or j in used:
            continue
        used.add(i)
        used.add(j)
        out.append((dist, i, j))
    return out


def _nearest(D: np.ndarray, rows: np.ndarray, cols_mask: np.ndarray, c: np.ndarray) -> list[tuple[float, int, int]]:
    """For each row index, its nearest valid column among ``cols_mask``: (dist, row, col) triples.

    Candidates blocked by a third cluster (``_blocked``) are removed from D (both role orders) and the next
    nearest is tried, so the result equals an eager check of every pair.
    """
    if rows.shape[0] == 0:
        return []
    out: list[tuple[float, int, int]] = []
    todo = rows
    for _ in range(_MAX_BLOCKED_RETRIES):
        sub = np.where(cols_mask[None, :], D[todo], np.inf)
        j = np.argmin(sub, axis=1)
        dist = sub[np.arange(todo.shape[0]), j]
        fin = np.isfinite(dist)
        todo, j, dist = todo[fin], j[fin], dist[fin]
        bl = _blocked(c, todo, j)
        D[todo[bl], j[bl]] = np.inf
        D[j[bl], todo[bl]] = np.inf
        out += list(zip(dist[~bl].tolist(), todo[~bl].tolist(), j[~bl].tolist()))
        todo = todo[bl]
        if todo.shape[0] == 0:
            break
    return out


def match_clusters_np(cl: Clusters, dir_thd_deg: float = 30.0) -> np.ndarray:
    """(Q, 2) int64 pairs (chase cluster, run cluster), each cluster in at most one pair."""
    K = len(cl)
    if K < 2:
        return np.zeros((0, 2), np.int64)
    D = pair_distances(cl, float(np.cos(np.deg2rad(dir_thd_deg))))
    DT = D.T  # a view: blocking updates are seen through both
    c = cl.center
    kind = cl.kind
    # pass 1: every CHASE to its nearest valid RUN
    cands = _nearest(D, np.nonzero(kind == CHASE)[0], kind == RUN, c)
    pairs = _greedy(cands)
    # pass 2: unmatched RUN / CHASE with the nearest valid OTHER in the complementary role
    matched = np.zeros(K, bool)
    for _, a, b in pairs:
        matched[a] = matched[b] = True
    is_other = kind == OTHER
    cands += _nearest(D, np.nonzero((kind == CHASE) & ~matched)[0], is_other, c)
    cands += [(dd, j, i) for dd, i, j in _nearest(DT, np.nonzero((kind == RUN) & ~matched)[0], is_other, c)]
    pairs = _greedy(cands)
    # pass 3: OTHER <-> OTHER, the better of the two role assignments
    matched[:] = False
    for _, a, b in pairs:
        matched[a] = matched[b] = True
    o = np.nonzero(is_other & ~matched)[0]
    if o.shape[0] >= 2:
        free = np.zeros(K, bool)
        free[o] = True
        Dsym = np.minimum(D, DT)
        for dd, i, j in _nearest(Dsym, o, free, c):
            cands.append((dd, i, j) if D[i, j] <= D[j, i] else (dd, j, i))
        pairs = _greedy(cands)
    if not pairs:
        return np.zeros((0, 2), np.int64)
    return np.asarray([(i, j) for _, i, j in pairs], np.int64)


def gather_pair_events_np(flows, cl, pairs, width):
    """``gather_pair_events``, vectorised (stable sorts by (pair, side) and by pixel); pairs and flows non-empty."""
    Q = pairs.shape[0]
    # role of each cluster: (pair, side)
    K = len(cl)
    pair_of = np.full(K, -1, np.int64)
    side_of = np.zeros(K, np.int8)
    pair_of[pairs[:, 0]] = np.arange(Q)
    pair_of[pairs[:, 1]] = np.arange(Q)
    side_of[pairs[:, 1]] = 1
    fpair = np.where(cl.flow_cluster >= 0, pair_of[np.maximum(cl.flow_cluster, 0)], -1)
    fsel = np.nonzero(fpair >= 0)[0]
    inl = flows.inliers[fsel]
    fi, wi = np.nonzero(inl)  # flow (row of fsel) and window slot of every inlier sample, flow order
    f_idx = fsel[fi]
    P = fpair[f_idx]
    Sd = side_of[cl.flow_cluster[f_idx]]
    # each pixel used once, first come first served in (pair, side) order (stable: flow order inside)
    order = stable_argsort_u32(P * 2 + Sd)
    f_idx, wi, P, Sd = f_idx[order], wi[order], P[order], Sd[order]
    X = flows.win_x[f_idx, wi]
    Y = flows.win_y[f_idx, wi]
    key = Y * width + X
    o = stable_argsort_u32(key)
    ks = key[o]
    run_start = np.ones(o.shape[0], bool)
    run_start[1:] = ks[1:] != ks[:-1]
    first = np.sort(o[run_start])  # first occurrence of every pixel, in (pair, side) order
    f_idx, wi, P, Sd, X, Y = f_idx[first], wi[first], P[first], Sd[first], X[first], Y[first]
    T = flows.win_t[f_idx, wi]
    # trim both clusters of a pair to start at the later of their first timestamps ((pair, side) segments are
    # contiguous: segment minima by reduceat)
    ps_key = P * 2 + Sd
    seg = np.flatnonzero(np.r_[True, ps_key[1:] != ps_key[:-1]])
    tmin = np.full((Q, 2), -np.inf)  # a side without samples does not constrain the start
    tmin[P[seg], Sd[seg].astype(np.int64)] = np.minimum.reduceat(T, seg)
    start = tmin.max(1)
    keep = np.flatnonzero(T >= start[P])
    P, Sd, X, Y, T = P[keep], Sd[keep], X[keep], Y[keep], T[keep]
    # time order inside each pair (pairs are contiguous and ascending): one stable sort on pair + scaled time
    if T.shape[0]:
        lo, span = float(T.min()), float(T.max() - T.min()) + 1.0
        order = np.argsort(P + (T - lo) / (span * 1.0001), kind="stable")
    else:
        order = np.zeros(0, np.int64)
    return (P[order], X[order].astype(np.float64), Y[order].astype(np.float64), T[order], Sd[order])
