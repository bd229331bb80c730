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
from ekalibr_torch._sort import merge_argsort
from ekalibr_torch.events._normal_flow import NormalFlows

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


def _no_clusters(num_flows: int, h: int, w: int, label_image: bool) -> Clusters:
    return Clusters(np.full(num_flows, -1, np.int64), np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, bool),
                    np.zeros(0, np.int8), np.full((h, w), -1, np.int32) if label_image else np.zeros((0, 0), np.int32))


def cluster_flows(flows: NormalFlows, polarity_map: np.ndarray, dilate: int = 3, min_area: int = 10,
                  label_image: bool = True) -> Clusters:
    """Cluster normal flows by polarity and dilation-merged connectivity; classify each cluster.

    Args:
        flows: the window's normal flows.
        polarity_map: (H, W) bool, True where the latest accepted event is positive.
        dilate: ClusterDilateSize (square side, pixels).
        min_area: ValidClusterAreaThd (pixels).
        label_image: also build the full-size cluster label image (visualisation only).

    Works on the bounding box of the inlier pixels (plus the dilation margin): most of the image is empty.
    The masks and everything after the connected components (OpenCV) are compiled loops (``_cluster_kernel``).
    """
    h, w = polarity_map.shape
    S = len(flows)
    empty = _no_clusters(S, h, w, label_image)
    if S == 0:
        return empty
    wx, wy = np.ascontiguousarray(flows.win_x, np.int64), np.ascontiguousarray(flows.win_y, np.int64)
    inl = np.ascontiguousarray(flows.inliers, np.bool_)
    box, masks = _masks_kernel(wx, wy, inl, np.ascontiguousarray(polarity_map, np.bool_), int(dilate))
    y0, y1, x0, x1 = box
    if y1 <= y0 or x1 <= x0:  # no inlier pixel at all
        return empty
    labs, counts = [], []
    for pol in range(2):
        lab, n = _components(masks[pol], dilate)
        labs.append(lab)
        counts.append(n - 1)  # component 0 is background
    if counts[0] + counts[1] == 0:
        return empty
    nf = np.ascontiguousarray(flows.nf, np.float64)
    fc, center, direction, polarity, kind, lab_crop = _cluster_kernel(
        wx, wy, inl, nf, labs[0], labs[1], masks, y0, x0, counts[0], counts[1], int(min_area), bool(label_image))
    if center.shape[0] == 0:
        return empty
    if label_image:
        lab_full = np.full((h, w), -1, np.int32)
        lab_full[y0:y1, x0:x1] = lab_crop
    else:
        lab_full = np.zeros((0, 0), np.int32)
    return Clusters(fc, center, direction, polarity, kind, lab_full)


@njit
def _masks_kernel(wx, wy, inl, polarity_map, margin):
    """Bounding box (y0, y1, x0, x1) of the inlier pixels plus ``margin`` (clipped to the image) and the inlier
    pixels of each polarity in it, (2, y1 - y0, x1 - x0) uint8 (0/1)."""
    h, w = polarity_map.shape
    S, n = inl.shape
    ymin, ymax, xmin, xmax = h, -1, w, -1
    for s in range(S):
        for i in range(n):
            if inl[s, i]:
                ymin, ymax = min(ymin, wy[s, i]), max(ymax, wy[s, i])
                xmin, xmax = min(xmin, wx[s, i]), max(xmax, wx[s, i])
    y0, y1 = max(ymin - margin, 0), min(ymax + margin + 1, h)
    x0, x1 = max(xmin - margin, 0), min(xmax + margin + 1, w)
    masks = np.zeros((2, max(y1 - y0, 0), max(x1 - x0, 0)), np.uint8)
    for s in range(S):
        for i in range(n):
            if inl[s, i]:
                yy, xx = wy[s, i], wx[s, i]
                masks[1 if polarity_map[yy, xx] else 0, yy - y0, xx - x0] = 1
    return (y0, y1, x0, x1), masks


@njit
def _cluster_kernel(wx, wy, inl, nf, lab0, lab1, masks, y0, x0, n0, n1, min_area, label_image):
    """Everything of ``cluster_flows`` after the connected components: classes (polarity-0 components first),
    areas, the cluster of each flow (the class of its first inlier pixel whose class is large enough), compact
    ids, descriptors (centre: mean inlier pixel; direction: inlier-count weighted mean flow direction) and the
    RUN / CHASE / OTHER classification, with the arithmetic of the vectorised form it replaces, in its order."""
    S, n = inl.shape
    ch, cw = masks.shape[1], masks.shape[2]
    ncls = n0 + n1
    # class of an inlier pixel: its component in the mask of its own polarity (polarity-0 classes first)
    # area: distinct inlier pixels per class, visited through the flows' windows (not the whole crop: ~8x fewer
    # pixels); a counted pixel is marked 2 in its mask (masks are nonzero-tested from here on)
    area = np.zeros(ncls, np.int64)
    for s in range(S):
        for i in range(n):
            if inl[s, i]:
                yy, xx = wy[s, i] - y0, wx[s, i] - x0
                if masks[1, yy, xx] == 1:
                    area[lab1[yy, xx] - 1 + n0] += 1
                    masks[1, yy, xx] = 2
                elif masks[0, yy, xx] == 1:
                    area[lab0[yy, xx] - 1] += 1
                    masks[0, yy, xx] = 2
    raw = np.full(S, -1, np.int64)
    used = np.zeros(ncls, np.bool_)
    for s in range(S):
        for i in range(n):
            if inl[s, i]:
                yy, xx = wy[s, i] - y0, wx[s, i] - x0
                c = lab1[yy, xx] - 1 + n0 if masks[1, yy, xx] else lab0[yy, xx] - 1
                if area[c] >= min_area:
                    raw[s] = c
                    used[c] = True
                    break
    remap = np.full(ncls, -1, np.int64)
    K = 0
    for c in range(ncls):
        if used[c]:
            remap[c] = K
            K += 1
    fc = np.full(S, -1, np.int64)
    polarity = np.zeros(K, np.bool_)
    for c in range(ncls):
        if used[c]:
            polarity[remap[c]] = c >= n0
    # descriptors (sums in flow order)
    sx, sy, cnt = np.zeros(K), np.zeros(K), np.zeros(K)
    dsx, dsy = np.zeros(K), np.zeros(K)
    dirs = np.zeros((S, 2))
    for s in range(S):
        if raw[s] < 0:
            continue
        k = remap[raw[s]]
        fc[s] = k
        ix, iy, m = 0, 0, 0
        for i in range(n):
            if inl[s, i]:
                ix += wx[s, i]
                iy += wy[s, i]
                m += 1
        nn = np.sqrt(nf[s, 0] * nf[s, 0] + nf[s, 1] * nf[s, 1])
        nn = nn if nn > 0 else 1.0
        dirs[s, 0], dirs[s, 1] = nf[s, 0] / nn, nf[s, 1] / nn
        sx[k] += ix
        sy[k] += iy
        cnt[k] += m
        dsx[k] += m * dirs[s, 0]
        dsy[k] += m * dirs[s, 1]
    center = np.empty((K, 2))
    direction = np.empty((K, 2))
    for k in range(K):
        cc = max(cnt[k], 1.0)
        center[k, 0], center[k, 1] = sx[k] / cc, sy[k] / cc
        dn = np.sqrt(dsx[k] * dsx[k] + dsy[k] * dsy[k])
        dn = dn if dn > 0 else 1.0
        direction[k, 0], direction[k, 1] = dsx[k] / dn, dsy[k] / dn
    # RUN / CHASE / OTHER: the 2x2 side-count matrix of each cluster against the templates
    M = np.zeros((K, 2, 2))
    for s in range(S):
        k = fc[s]
        if k < 0:
            continue
        dx, dy = direction[k, 0], direction[k, 1]
        cr_flow = dirs[s, 0] * dy - dirs[s, 1] * dx
        if not abs(cr_flow) > 1e-6:  # skip flows collinear with the cluster direction
            continue
        row = 1 if cr_flow < 0 else 0
        for i in range(n):
            if not inl[s, i]:
                continue
            cr_pt = (wx[s, i] - center[k, 0]) * dy - (wy[s, i] - center[k, 1]) * dx
            if cr_pt != 0:
                M[k, row, 1 if cr_pt < 0 else 0] += 1.0
    kind = np.empty(K, np.int8)
    for k in range(K):
        fro = np.sqrt(M[k, 0, 0] * M[k, 0, 0] + M[k, 0, 1] * M[k, 0, 1] + M[k, 1, 0] * M[k, 1, 0]
                      + M[k, 1, 1] * M[k, 1, 1])
        if fro == 0:
            kind[k] = OTHER
            continue
        best, bt = -np.inf, 0
        for t in range(3):
            e2, l2 = 0.0, 0.0
            for a in range(2):
                for b in range(2):
                    e = M[k, a, b] / fro - _TEMPLATES[t, a, b]
                    e2 += e * e
                    l2 += _TEMPLATES[t, a, b] * _TEMPLATES[t, a, b]
            sim = 1.0 - np.sqrt(e2) / np.sqrt(l2)
            if sim > best:
                best, bt = sim, t
        kind[k] = bt
    lab = np.full((ch if label_image else 0, cw if label_image else 0), -1, np.int32)
    if label_image:
        for yy in range(ch):
            for xx in range(cw):
                if masks[1, yy, xx]:
                    lab[yy, xx] = remap[lab1[yy, xx] - 1 + n0]
                elif masks[0, yy, xx]:
                    lab[yy, xx] = remap[lab0[yy, xx] - 1]
    return fc, center, direction, polarity, kind, lab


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


# The kernels below are plain loops over preallocated arrays (no array expressions, fancy indexing, sorts or
# lists): numba compiles those several times faster, which is what a fresh install pays once.


@njit
def _pair_distances(c, d, pol, K, cos_thd, D):
    """D[:K, :K]: distance of every (chase i, run j) role assignment passing the polarity and direction tests (inf
    elsewhere). The "no third cluster centre inside the circle on the pair's diameter" test costs O(K^3): it is
    applied lazily to the candidates about to be picked (``_blocked``)."""
    for i in range(K):
        for j in range(K):
            D[i, j] = np.inf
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


@njit
def _blocked(c, K, i, j):
    """True where another cluster centre lies strictly inside the circle whose diameter is the segment c_i c_j."""
    mx, my = 0.5 * (c[i, 0] + c[j, 0]), 0.5 * (c[i, 1] + c[j, 1])
    ex, ey = c[i, 0] - c[j, 0], c[i, 1] - c[j, 1]
    rad2 = 0.25 * (ex * ex + ey * ey)
    for k in range(K):
        if k == i or k == j:
            continue
        fx, fy = c[k, 0] - mx, c[k, 1] - my
        if fx * fx + fy * fy < rad2:
            return True
    return False


@njit
def _nearest(D, K, transposed, role, row_kind, col_kind, matched, c, max_retries, cd, ci, cj, n, swap):
    """For each row r (clusters of kind ``row_kind``, unmatched when ``matched`` is given), its nearest valid
    column among the clusters of kind ``col_kind`` (and unmatched), appended as candidate (dist, row, col) at
    ``cd/ci/cj[n:]`` (``swap``: stored as (col, row)); returns the new count. ``transposed``: read D[col, row].
    A candidate blocked by a third cluster is removed from D (both role orders: the test is symmetric) and the
    next nearest is tried, at most ``max_retries`` times: the result equals an eager check of every pair."""
    for r in range(K):
        if role[r] != row_kind or matched[r]:
            continue
        for _ in range(max_retries):
            best, bj = np.inf, -1
            for j in range(K):
                if role[j] == col_kind and not matched[j]:
                    v = D[j, r] if transposed else D[r, j]
                    if v < best:
                        best, bj = v, j
            if bj < 0:
                break
            if _blocked(c, K, r, bj):
                D[r, bj] = np.inf
                D[bj, r] = np.inf
                continue
            cd[n] = best
            if swap:
                ci[n], cj[n] = bj, r
            else:
                ci[n], cj[n] = r, bj
            n += 1
            break
    return n


@njit
def _greedy(cd, ci, cj, n, order, matched, K):
    """Shortest-first one-to-one selection among the candidates [0, n) (ties by chase, then run id): writes the
    chosen ones' indices, in that order, to ``order[:m]`` and returns m; sets ``matched``."""
    for a in range(n):
        order[a] = a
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
    for k in range(K):
        matched[k] = False
    m = 0
    for q in range(n):
        u = order[q]
        if matched[ci[u]] or matched[cj[u]]:
            continue
        matched[ci[u]] = True
        matched[cj[u]] = True
        order[m] = u
        m += 1
    return m


@njit
def _match_one(c, d, pol, kind, K, cos_thd, max_retries, D, Dsym, cd, ci, cj, order, matched, nomatch, role):
    """The three pairing passes of one window (``match_clusters``) on its K clusters (the first K rows of the
    buffers: whole buffers are passed, not slices, so that every kernel compiles for one array layout); the
    chosen pairs are candidates ``order[:m]`` of (ci, cj); returns m."""
    if K < 2:
        return 0
    _pair_distances(c, d, pol, K, cos_thd, D)
    for k in range(K):
        nomatch[k] = False
        matched[k] = False
        role[k] = kind[k]
        for j in range(K):
            Dsym[k, j] = np.inf
    # the passes (one call site each for _nearest and _greedy: numba re-optimises callees at every call site)
    #   0: every CHASE to its nearest valid RUN; greedy
    #   1, 2: unmatched CHASE / RUN with the nearest valid OTHER in the complementary role (the OTHERs are in no
    #         pair yet); greedy
    #   3: OTHER <-> OTHER (symmetric distances; the better of the two role assignments); greedy
    n, m = 0, 0
    for step in range(4):
        if step == 3:
            n_free = 0
            for k in range(K):
                n_free += role[k] == OTHER and not matched[k]
            if n_free < 2:
                break
            for i in range(K):
                for j in range(K):
                    Dsym[i, j] = min(D[i, j], D[j, i])
        rk = CHASE if step <= 1 else (RUN if step == 2 else OTHER)
        ck = RUN if step == 0 else OTHER
        n0 = n
        n = _nearest(Dsym if step == 3 else D, K, step == 2, role, rk, ck, nomatch if step == 0 else matched, c,
                     max_retries, cd, ci, cj, n, step == 2)
        if step == 3:
            for q in range(n0, n):
                i, j = ci[q], cj[q]
                if not D[i, j] <= D[j, i]:
                    ci[q], cj[q] = j, i
        if step != 1:
            m = _greedy(cd, ci, cj, n, order, matched, K)
    return m


@njit
def _match_kernel(center, direction, polarity, kind, order, bounds, cos_thd, max_retries):
    nw = bounds.shape[0] - 1
    kmax = 2
    for w in range(nw):
        kmax = max(kmax, bounds[w + 1] - bounds[w])
    D, Dsym = np.empty((kmax, kmax)), np.empty((kmax, kmax))
    c, d = np.empty((kmax, 2)), np.empty((kmax, 2))
    pol, kd = np.empty(kmax, np.bool_), np.empty(kmax, np.int8)
    cap = 3 * kmax + 1
    cd, ci, cj, sel = np.empty(cap), np.empty(cap, np.int64), np.empty(cap, np.int64), np.empty(cap, np.int64)
    matched, nomatch, role = np.empty(kmax, np.bool_), np.empty(kmax, np.bool_), np.empty(kmax, np.int8)
    out = np.empty((order.shape[0] // 2 + 1, 2), np.int64)
    counts = np.zeros(nw, np.int64)
    total = 0
    for w in range(nw):
        b0, K = bounds[w], bounds[w + 1] - bounds[w]
        for k in range(K):
            g = order[b0 + k]
            c[k, 0], c[k, 1] = center[g, 0], center[g, 1]
            d[k, 0], d[k, 1] = direction[g, 0], direction[g, 1]
            pol[k], kd[k] = polarity[g], kind[g]
        m = _match_one(c, d, pol, kd, K, cos_thd, max_retries, D, Dsym, cd, ci, cj, sel, matched, nomatch, role)
        for q in range(m):
            out[total, 0], out[total, 1] = order[b0 + ci[sel[q]]], order[b0 + cj[sel[q]]]
            total += 1
        counts[w] = m
    return out[:total], counts


def gather_pair_events(flows: NormalFlows, cl: Clusters, pairs: np.ndarray, width: int
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Pixel-unique (x, y, t) samples of every pair, trimmed to a common start (pipeline.md §2.6, end).

    Each pixel is used once, first come first served in (pair, side, flow, window slot) order; both clusters of
    a pair are then trimmed to start at the later of their first timestamps; samples are time-ordered (stable)
    inside each pair.

    Returns:
        pair_id (E,), x (E,), y (E,), t_s (E,) (relative to the trigger), side (E,) (0 chase, 1 run).
    """
    Q = pairs.shape[0]
    if Q == 0 or len(flows) == 0:
        z = np.zeros(0)
        return z.astype(np.int64), z, z, z, z.astype(np.int8)
    return _gather_kernel(np.ascontiguousarray(flows.win_x, np.int64), np.ascontiguousarray(flows.win_y, np.int64),
                          np.ascontiguousarray(flows.win_t, np.float64), np.ascontiguousarray(flows.inliers, np.bool_),
                          np.ascontiguousarray(cl.flow_cluster, np.int64), np.ascontiguousarray(pairs, np.int64),
                          len(cl), int(width))


@njit
def _gather_kernel(wx, wy, wt, inl, flow_cluster, pairs, K, width):
    S, n = inl.shape
    Q = pairs.shape[0]
    pair_of = np.full(K, -1, np.int64)
    side_of = np.zeros(K, np.int64)
    for q in range(Q):
        pair_of[pairs[q, 0]] = q
        pair_of[pairs[q, 1]] = q
        side_of[pairs[q, 1]] = 1
    # samples bucketed by (pair, side), flow order then slot order inside a bucket (a stable counting sort)
    fb = np.full(S, -1, np.int64)  # bucket of each flow
    bstart = np.zeros(2 * Q + 1, np.int64)
    ymax = 0
    for s in range(S):
        c = flow_cluster[s]
        if c < 0 or pair_of[c] < 0:
            continue
        fb[s] = 2 * pair_of[c] + side_of[c]
        for i in range(n):
            if inl[s, i]:
                bstart[fb[s] + 1] += 1
                ymax = max(ymax, wy[s, i])
    for b in range(2 * Q):
        bstart[b + 1] += bstart[b]
    m = bstart[2 * Q]
    fill = bstart[:-1].copy()
    smp_f, smp_i, smp_b = np.empty(m, np.int64), np.empty(m, np.int64), np.empty(m, np.int64)
    for s in range(S):
        b = fb[s]
        for i in range(n if b >= 0 else 0):
            if inl[s, i]:
                smp_f[fill[b]], smp_i[fill[b]], smp_b[fill[b]] = s, i, b
                fill[b] += 1
    # first come first served per pixel; first time of each (pair, side)
    seen = np.zeros((ymax + 1) * width, np.bool_)
    keep = np.zeros(m, np.bool_)
    tmin = np.full(2 * Q, np.inf)
    has = np.zeros(2 * Q, np.bool_)
    for b in range(2 * Q):
        for r in range(bstart[b], bstart[b + 1]):
            s, i = smp_f[r], smp_i[r]
            key = wy[s, i] * width + wx[s, i]
            if seen[key]:
                continue
            seen[key] = True
            keep[r] = True
            has[b] = True
            tmin[b] = min(tmin[b], wt[s, i])
    # trim both sides of a pair to the later first time (a side without samples does not constrain it)
    out_n = 0
    for q in range(Q):
        start = -np.inf
        for b in range(2 * q, 2 * q + 2):
            if has[b]:
                start = max(start, tmin[b])
        for r in range(bstart[2 * q], bstart[2 * q + 2]):
            if keep[r] and not wt[smp_f[r], smp_i[r]] >= start:
                keep[r] = False
            out_n += keep[r]
    # output: pair by pair (buckets are in pair order), each pair's samples in time order, stable (ties keep the
    # (side, flow, slot) order)
    P = np.empty(out_n, np.int64)
    X, Y, T = np.empty(out_n), np.empty(out_n), np.empty(out_n)
    Sd = np.empty(out_n, np.int8)
    seg = np.empty(m, np.int64)
    tseg = np.empty(m)
    idx, tmp = np.empty(m, np.int64), np.empty(m, np.int64)
    o = 0
    for q in range(Q):
        ns = 0
        for r in range(bstart[2 * q], bstart[2 * q + 2]):
            if keep[r]:
                seg[ns] = r
                tseg[ns] = wt[smp_f[r], smp_i[r]]
                ns += 1
        merge_argsort(tseg, idx, tmp, 0, ns)  # idx[:ns]: stable time order of the pair's samples
        for a in range(ns):
            r = seg[idx[a]]
            s, i = smp_f[r], smp_i[r]
            P[o], X[o], Y[o], T[o], Sd[o] = q, wx[s, i], wy[s, i], tseg[idx[a]], smp_b[r] - 2 * q
            o += 1
    return P, X, Y, T, Sd
