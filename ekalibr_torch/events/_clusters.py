"""Normal-flow clustering, RUN/CHASE/OTHER classification and cluster pairing (pipeline.md §2.4-2.6).

Clustering (§2.4): the inlier pixels of all normal flows are split by the boolean polarity map. eKalibr labels
8-connected components, grey-dilates the label image with a k x k square and merges labels that touch after
dilation; the merged classes are exactly the 8-connected components of the dilated binary mask, each
original pixel taking the class of the dilated component it lies in, with area = number of original pixels.
That is what is computed here (``cv2.dilate`` + ``cv2.connectedComponents``).

Classification (§2.5): a dark disc moving along d gives, on its leading edge, normal flows that diverge from
the cluster axis (RUN: the side of the flow direction w.r.t. d equals the side of the pixel w.r.t. the cluster
centre) and on its trailing edge flows that converge (CHASE). The 2x2 side-count matrix, normalised, is
compared to the RUN / CHASE / OTHER templates by 1 - |M - L|_F / |L|_F.

Pairing (§2.6): a CHASE cluster pairs with a RUN cluster of the other polarity lying ahead of it along both
directions (cosine thresholds), with no third cluster centre inside the circle on the pair's diameter. eKalibr
then runs three passes (CHASE->RUN, unmatched->OTHER, OTHER<->OTHER), each followed by removing ambiguous
matches (several chases on one run, A->B with B->A, chains A->B->C: keep the shorter link). Here each pass
adds its candidates and the accumulated set is resolved by a greedy shortest-first one-to-one matching,
which implements those removal rules in one step.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ekalibr_torch._jit import njit
from ekalibr_torch.events._normal_flow import NormalFlows
from ekalibr_torch.events._sae import stable_argsort_u32

RUN, CHASE, OTHER = 0, 1, 2
_SQ = np.sqrt(0.5)
# a pairing candidate blocked by a third cluster is replaced by the row's next nearest at most this many times
_MAX_BLOCKED_RETRIES = 64
_TEMPLATES = np.array([[[_SQ, 0.0], [0.0, _SQ]], [[0.0, _SQ], [_SQ, 0.0]], [[0.5, 0.5], [0.5, 0.5]]])


@dataclass
class Clusters:
    """K clusters of normal flows of one window.

    Attributes:
        flow_cluster: (S,) int64 cluster id of each normal flow, -1 when unassigned.
        center: (K, 2) mean inlier pixel.
        direction: (K, 2) unit mean flow direction (weighted by inlier counts).
        polarity: (K,) bool.
        kind: (K,) int8 RUN / CHASE / OTHER.
        label_image: (H, W) int32 class of every normal-flow inlier pixel (-1 elsewhere), for visualisation;
            (0, 0) when not requested.
    """

    flow_cluster: np.ndarray
    center: np.ndarray
    direction: np.ndarray
    polarity: np.ndarray
    kind: np.ndarray
    label_image: np.ndarray

    def __len__(self) -> int:
        return int(self.center.shape[0])


def _components(mask: np.ndarray, dilate: int) -> tuple[np.ndarray, int]:
    m8 = mask.astype(np.uint8)
    if dilate > 1:
        m8 = cv2.dilate(m8, np.ones((dilate, dilate), np.uint8))
    n, lab = cv2.connectedComponents(m8, connectivity=8, ltype=cv2.CV_32S)
    return lab, n


def cluster_flows(flows: NormalFlows, polarity_map: np.ndarray, dilate: int = 3, min_area: int = 10,
                  label_image: bool = True) -> Clusters:
    """Cluster normal flows by polarity and dilation-merged connectivity; classify each cluster.

    Args:
        flows: the window's normal flows.
        polarity_map: (H, W) bool, True where the latest accepted event is positive.
        dilate: ClusterDilateSize (square side, pixels).
        min_area: ValidClusterAreaThd (pixels).
        label_image: also build the full-size cluster label image (visualisation only).
    """
    h, w = polarity_map.shape
    S = len(flows)
    empty = Clusters(np.full(S, -1, np.int64), np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, bool),
                     np.zeros(0, np.int8), np.full((h, w), -1, np.int32) if label_image else np.zeros((0, 0), np.int32))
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


def match_clusters(cl: Clusters, dir_thd_deg: float = 30.0) -> np.ndarray:
    """(Q, 2) int64 pairs (chase cluster, run cluster), each cluster in at most one pair."""
    K = len(cl)
    pairs, _ = match_clusters_per_window(cl, np.zeros(K, np.int64), 1, dir_thd_deg)
    return pairs


def match_clusters_per_window(cl: Clusters, cl_win: np.ndarray, num_windows: int, dir_thd_deg: float = 30.0
                              ) -> tuple[np.ndarray, np.ndarray]:
    """``match_clusters`` on the clusters of each window separately (``cl_win`` (K,): window of each cluster).

    Returns (pairs (Q, 2) int64 cluster ids, window by window, each window's pairs in matching order;
    pairs per window (num_windows,) int64).
    """
    K = len(cl)
    order = np.argsort(cl_win, kind="stable")
    bounds = np.searchsorted(cl_win[order], np.arange(num_windows + 1))
    cos_thd = float(np.cos(np.deg2rad(dir_thd_deg)))
    return _match_kernel(np.ascontiguousarray(cl.center, np.float64).reshape(K, 2),
                         np.ascontiguousarray(cl.direction, np.float64).reshape(K, 2),
                         np.ascontiguousarray(cl.polarity, np.bool_), np.ascontiguousarray(cl.kind, np.int8),
                         order.astype(np.int64), bounds.astype(np.int64), cos_thd, _MAX_BLOCKED_RETRIES)


@njit
def _pair_distances(c, d, pol, cos_thd):
    """(K, K) distance of every (chase i, run j) role assignment passing the polarity and direction tests (inf
    elsewhere). The "no third cluster centre inside the circle on the pair's diameter" test costs O(K^3): it is
    applied lazily to the candidates about to be picked (``_blocked``)."""
    K = c.shape[0]
    D = np.full((K, K), np.inf)
    for i in range(K):
        for j in range(K):
            if pol[i] == pol[j]:
                continue
            dx, dy = c[j, 0] - c[i, 0], c[j, 1] - c[i, 1]
            dist = np.sqrt(dx * dx + dy * dy)
            if not dist > 0:
                continue
            if not d[i, 0] * d[j, 0] + d[i, 1] * d[j, 1] >= cos_thd:
                continue
            inv = 1.0 / dist
            if (dx * d[i, 0] + dy * d[i, 1]) * inv >= cos_thd and (dx * d[j, 0] + dy * d[j, 1]) * inv >= cos_thd:
                D[i, j] = dist
    return D


@njit
def _blocked(c, i, j):
    """True where another cluster centre lies strictly inside the circle whose diameter is the segment c_i c_j."""
    mx, my = 0.5 * (c[i, 0] + c[j, 0]), 0.5 * (c[i, 1] + c[j, 1])
    ex, ey = c[i, 0] - c[j, 0], c[i, 1] - c[j, 1]
    rad2 = 0.25 * (ex * ex + ey * ey)
    for k in range(c.shape[0]):
        if k == i or k == j:
            continue
        fx, fy = c[k, 0] - mx, c[k, 1] - my
        if fx * fx + fy * fy < rad2:
            return True
    return False


@njit
def _nearest(D, rows, cols_mask, c, max_retries, cd, ci, cj, n):
    """For each row, its nearest valid column among ``cols_mask``, appended as candidate (dist, row, col) at
    ``cd/ci/cj[n:]``; returns the new count. A candidate blocked by a third cluster is removed from D (both role
    orders: the test is symmetric) and the next nearest is tried, at most ``max_retries`` times: the result
    equals an eager check of every pair."""
    K = D.shape[1]
    for r in rows:
        for _ in range(max_retries):
            best, bj = np.inf, -1
            for j in range(K):
                if cols_mask[j] and D[r, j] < best:
                    best, bj = D[r, j], j
            if bj < 0:
                break
            if _blocked(c, r, bj):
                D[r, bj] = np.inf
                D[bj, r] = np.inf
                continue
            cd[n], ci[n], cj[n] = best, r, bj
            n += 1
            break
    return n


@njit
def _greedy(cd, ci, cj, n, matched):
    """Shortest-first one-to-one selection among the candidates [0, n) (ties by chase, then run id): the indices
    of the chosen ones, in that order; sets ``matched``."""
    order = np.arange(n)
    for a in range(1, n):  # insertion sort by (dist, i, j): a few dozen candidates per window
        v = order[a]
        b = a - 1
        while b >= 0:
            u = order[b]
            if cd[u] < cd[v] or (cd[u] == cd[v] and (ci[u] < ci[v] or (ci[u] == ci[v] and cj[u] <= cj[v]))):
                break
            order[b + 1] = u
            b -= 1
        order[b + 1] = v
    matched[:] = False
    out = np.empty(n, np.int64)
    m = 0
    for q in range(n):
        u = order[q]
        if matched[ci[u]] or matched[cj[u]]:
            continue
        matched[ci[u]] = True
        matched[cj[u]] = True
        out[m] = u
        m += 1
    return out[:m]


@njit
def _match_one(c, d, pol, kind, cos_thd, max_retries):
    """The three pairing passes of one window (``match_clusters``): (Q, 2) local (chase, run) ids."""
    K = c.shape[0]
    if K < 2:
        return np.zeros((0, 2), np.int64)
    D = _pair_distances(c, d, pol, cos_thd)
    DT = D.T  # a view: blocking updates are seen through both
    cap = 3 * K + 1
    cd, ci, cj = np.empty(cap), np.empty(cap, np.int64), np.empty(cap, np.int64)
    matched = np.zeros(K, np.bool_)
    is_run, is_chase, is_other = kind == RUN, kind == CHASE, kind == OTHER
    # pass 1: every CHASE to its nearest valid RUN
    n = _nearest(D, np.nonzero(is_chase)[0], is_run, c, max_retries, cd, ci, cj, 0)
    sel = _greedy(cd, ci, cj, n, matched)
    # pass 2: unmatched RUN / CHASE with the nearest valid OTHER in the complementary role
    n = _nearest(D, np.nonzero(is_chase & ~matched)[0], is_other, c, max_retries, cd, ci, cj, n)
    n = _nearest(DT, np.nonzero(is_run & ~matched)[0], is_other, c, max_retries, cd, cj, ci, n)  # (other, run)
    sel = _greedy(cd, ci, cj, n, matched)
    # pass 3: OTHER <-> OTHER, the better of the two role assignments
    free = is_other & ~matched
    o = np.nonzero(free)[0]
    if o.shape[0] >= 2:
        Dsym = np.minimum(D, DT)
        n3 = _nearest(Dsym, o, free, c, max_retries, cd, ci, cj, n)
        for q in range(n, n3):
            i, j = ci[q], cj[q]
            if not D[i, j] <= D[j, i]:
                ci[q], cj[q] = j, i
        n = n3
        sel = _greedy(cd, ci, cj, n, matched)
    out = np.empty((sel.shape[0], 2), np.int64)
    for q in range(sel.shape[0]):
        out[q, 0], out[q, 1] = ci[sel[q]], cj[sel[q]]
    return out


@njit
def _match_kernel(center, direction, polarity, kind, order, bounds, cos_thd, max_retries):
    nw = bounds.shape[0] - 1
    counts = np.zeros(nw, np.int64)
    parts = []
    total = 0
    for w in range(nw):
        idx = order[bounds[w]:bounds[w + 1]]
        pr = _match_one(center[idx], direction[idx], polarity[idx], kind[idx], cos_thd, max_retries)
        counts[w] = pr.shape[0]
        total += pr.shape[0]
        g = np.empty_like(pr)
        for q in range(pr.shape[0]):
            g[q, 0], g[q, 1] = idx[pr[q, 0]], idx[pr[q, 1]]
        parts.append(g)
    out = np.empty((total, 2), np.int64)
    m = 0
    for g in parts:
        out[m:m + g.shape[0]] = g
        m += g.shape[0]
    return out, counts


def gather_pair_events(flows: NormalFlows, cl: Clusters, pairs: np.ndarray, width: int
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Pixel-unique (x, y, t) samples of every pair, trimmed to a common start (pipeline.md §2.6, end).

    Returns:
        pair_id (E,), x (E,), y (E,), t_s (E,) (relative to the trigger), side (E,) (0 chase, 1 run).
    """
    Q = pairs.shape[0]
    if Q == 0 or len(flows) == 0:
        z = np.zeros(0)
        return z.astype(np.int64), z, z, z, z.astype(np.int8)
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
