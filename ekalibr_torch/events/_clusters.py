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


def match_clusters(cl: Clusters, dir_thd_deg: float = 30.0) -> np.ndarray:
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
