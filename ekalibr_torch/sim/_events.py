"""Event generation from rendered log intensity (ESIM-style level crossings, vectorised over pixels).

Model (Rebecq et al., "ESIM: an open event camera simulator", CoRL 2018): every pixel keeps a reference
log intensity ``ref``. Between two render steps (t_{k-1}, L_{k-1}) -> (t_k, L_k) the log intensity is taken
as linear in time; each crossing of ``ref + C+`` (positive) or ``ref - C-`` (negative) emits an event at the
linearly interpolated crossing time and moves ``ref`` by one threshold, so several events per step are
possible. Per-pixel thresholds C+ / C- are drawn once (mean, standard deviation, floor 0.01).

Refractory period: an event closer than ``refractory_s`` to the pixel's previous *emitted* event is dropped;
the reference still moves (the pixel "misses" that level; it does not fire late).

Speed: the generator is fed chunks of K render steps over the N pixels of a region; a pixel takes part in the
per-step loop only if its log intensity reaches one of its thresholds somewhere in the chunk, so the loop
runs over the few pixels on moving edges. The loop is one compiled kernel (:func:`_level_crossings`, numba),
checked against a numpy reference in tests/sim/test_sim_kernels.py.
"""
from __future__ import annotations

import numpy as np

from ekalibr_torch._jit import njit
from ekalibr_torch._sort import insertion_sort as _insertion_sort
from ekalibr_torch._sort import merge_argsort as _merge_argsort
from ekalibr_torch.data.events import EventStream
from ekalibr_torch.sim._config import EventSpec


class EventGenerator:
    """Stateful level-crossing generator for one sensor of ``width`` x ``height`` pixels.

    Args:
        width, height: sensor size.
        spec: thresholds, refractory period (noise events are added by :func:`noise_events`).
        rng: numpy generator (thresholds and initial references are drawn from it).
        L0: (H*W,) float32 log intensity at the first time ``t0_s``.
        t0_s: time of L0, seconds on the camera clock.
    """

    def __init__(self, width: int, height: int, spec: EventSpec, rng: np.random.Generator, L0: np.ndarray,
                 t0_s: float):
        n = int(width) * int(height)
        self.width, self.height = int(width), int(height)
        self.spec = spec
        sig = float(spec.threshold_sigma)
        self.cp = np.maximum(float(spec.threshold_pos) + sig * rng.standard_normal(n), 0.01).astype(np.float32)
        self.cn = np.maximum(float(spec.threshold_neg) + sig * rng.standard_normal(n), 0.01).astype(np.float32)
        L0 = np.asarray(L0, dtype=np.float32).reshape(n)
        if spec.random_initial_reference:
            # ref - L0 in (-C+, C-): no pixel is past a threshold at the start
            u = rng.uniform(-0.99, 0.99, size=n).astype(np.float32)
            self.ref = L0 + np.where(u > 0, u * self.cn, u * self.cp)
        else:
            self.ref = L0.copy()
        self.L_prev = L0.copy()
        self.t_prev = float(t0_s)
        self.last_t = np.full(n, -np.inf)
        self._idx: list[np.ndarray] = []
        self._t: list[np.ndarray] = []
        self._p: list[np.ndarray] = []

    # ---------------------------------------------------------------------------------------------------- #
    def feed(self, t_s: np.ndarray, pix: np.ndarray, L: np.ndarray) -> None:
        """Process K render steps at times ``t_s`` (K,) for pixels ``pix`` (N,) with log intensities L (K, N).

        Pixels not in ``pix`` are assumed unchanged since their last step. Times must increase and start
        after the previous chunk.
        """
        t_s = np.asarray(t_s, dtype=np.float64)
        if t_s.shape[0] == 0:
            return
        ts = np.empty(t_s.shape[0] + 1)
        ts[0] = self.t_prev
        ts[1:] = t_s
        idx, t, p = _level_crossings(ts, np.ascontiguousarray(pix, dtype=np.int64),
                                     np.ascontiguousarray(L, dtype=np.float32), self.L_prev, self.ref, self.cp,
                                     self.cn, self.last_t, float(self.spec.refractory_s))
        if idx.size:
            self._idx.append(idx)
            self._t.append(t)
            self._p.append(p)
        self.t_prev = float(t_s[-1])

    def advance(self, t_s: np.ndarray) -> None:
        """Steps in which no pixel changed."""
        if len(t_s):
            self.t_prev = float(np.asarray(t_s)[-1])

    def result(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(x int16, y int16, t_s float64, polarity bool) of every emitted event, unsorted."""
        if not self._idx:
            e = np.zeros(0)
            return e.astype(np.int16), e.astype(np.int16), e, e.astype(bool)
        x, y = _pixel_xy(np.concatenate(self._idx), self.width)
        return x, y, np.concatenate(self._t), np.concatenate(self._p)



@njit
def _level_crossings(ts, pix, L, L_prev, ref_all, cp_all, cn_all, last_all, refractory_s):
    """Level crossings of one chunk: K steps ts[k-1] -> ts[k] (ts (K+1,), ts[0] the previous chunk's last
    time) of the pixels ``pix`` (N,) with log intensities L (K, N) float32. Updates the per-pixel state
    (L_prev, ref, last event time; indexed by pixel) in place and returns the chunk's events (pixel index int64,
    t_s float64, polarity bool) stably sorted by time.

    Only pixels whose log intensity reaches one of their thresholds in the chunk take part in the step loop.
    In a step, each firing pixel emits ``max(floor(|L - ref| / C), 1)`` crossings at the linearly interpolated
    times of the levels ``ref +- i C`` and its reference moves by as many thresholds; events emitted within
    ``refractory_s`` of the pixel's previous emitted event are dropped. Events are emitted in (step, level i,
    pixel) order, then sorted stably by time (sorting step by step is the same permutation when the steps'
    times do not overlap; otherwise the whole chunk is sorted).
    """
    K, N = L.shape
    # candidates: the chunk's log-intensity range reaches a threshold (row-major passes over L)
    hi = np.empty(N, np.float32)
    lo = np.empty(N, np.float32)
    for j in range(N):
        hi[j] = L_prev[pix[j]]
        lo[j] = hi[j]
    for k in range(K):
        for j in range(N):
            v = L[k, j]
            hi[j] = max(hi[j], v)
            lo[j] = min(lo[j], v)
    cand = np.empty(N, np.int64)
    nc = 0
    for j in range(N):
        n = pix[j]
        r = ref_all[n]
        if hi[j] - r >= cp_all[n] or r - lo[j] >= cn_all[n]:
            cand[nc] = j
            nc += 1
    cap = 4 * nc + 64
    out_i = np.empty(cap, np.int64)
    out_t = np.empty(cap, np.float64)
    out_p = np.empty(cap, np.bool_)
    step_start = np.zeros(K + 1, np.int64)
    ne = 0
    if nc:
        ref = np.empty(nc, np.float32)
        last = np.empty(nc, np.float64)
        l_prev = np.empty(nc, np.float32)
        cpc = np.empty(nc, np.float32)
        cnc = np.empty(nc, np.float32)
        for c in range(nc):
            n = pix[cand[c]]
            ref[c] = ref_all[n]
            last[c] = last_all[n]
            l_prev[c] = L_prev[n]
            cpc[c] = cp_all[n]
            cnc[c] = cn_all[n]
        f_c = np.empty(nc, np.int64)
        f_cnt = np.empty(nc, np.int64)
        f_pol = np.empty(nc, np.bool_)
        f_step = np.empty(nc, np.float64)
        f_l0 = np.empty(nc, np.float64)
        f_dl = np.empty(nc, np.float64)
        f_r0 = np.empty(nc, np.float64)
        for k in range(K):
            step_start[k] = ne
            t_a = ts[k]
            dt = ts[k + 1] - ts[k]
            nf = 0
            nmax = 0
            total = 0
            for c in range(nc):
                lk = L[k, cand[c]]
                d = lk - ref[c]
                cp = cpc[c]
                cn = cnc[c]
                if d >= cp:
                    pol = True
                    th = cp
                elif d <= -cn:
                    pol = False
                    th = cn
                else:
                    continue
                cnt = np.floor(np.abs(d) / th)
                cnt_i = int(cnt) if cnt > 1 else 1
                l0 = np.float64(l_prev[c] if k == 0 else L[k - 1, cand[c]])
                dl = np.float64(lk) - l0
                f_c[nf] = c
                f_cnt[nf] = cnt_i
                f_pol[nf] = pol
                f_step[nf] = np.float64(th) if pol else -np.float64(th)
                f_l0[nf] = l0
                f_dl[nf] = 1e-30 if dl == 0 else dl
                f_r0[nf] = np.float64(ref[c])
                nf += 1
                total += cnt_i
                if cnt_i > nmax:
                    nmax = cnt_i
            if nf == 0:
                continue
            if ne + total > cap:
                cap = 2 * (ne + total)
                out_i = _grow(out_i, cap, ne)
                out_t = _grow(out_t, cap, ne)
                out_p = _grow(out_p, cap, ne)
            for i in range(1, nmax + 1):
                for f in range(nf):
                    if f_cnt[f] < i:
                        continue
                    level = f_r0[f] + i * f_step[f]
                    frac = (level - f_l0[f]) / f_dl[f]
                    frac = min(max(frac, 0.0), 1.0)
                    te = t_a + frac * dt
                    c = f_c[f]
                    if refractory_s > 0 and not te - last[c] >= refractory_s:
                        continue
                    last[c] = te
                    out_i[ne] = pix[cand[c]]
                    out_t[ne] = te
                    out_p[ne] = f_pol[f]
                    ne += 1
            for f in range(nf):
                ref[f_c[f]] = np.float32(f_r0[f] + f_cnt[f] * f_step[f])
        for c in range(nc):
            n = pix[cand[c]]
            ref_all[n] = ref[c]
            last_all[n] = last[c]
    step_start[K] = ne
    for j in range(N):
        L_prev[pix[j]] = L[K - 1, j]
    order = _stable_time_order(out_t, ne, step_start)
    r_i = np.empty(ne, np.int64)
    r_t = np.empty(ne, np.float64)
    r_p = np.empty(ne, np.bool_)
    for m in range(ne):  # (explicit gathers: numba's fancy indexing takes seconds to compile)
        o = order[m]
        r_i[m] = out_i[o]
        r_t[m] = out_t[o]
        r_p[m] = out_p[o]
    return r_i, r_t, r_p


@njit
def _grow(a, cap, n):
    b = np.empty(cap, a.dtype)
    for m in range(n):  # (a loop: slice assignment takes seconds to compile)
        b[m] = a[m]
    return b


@njit
def _stable_time_order(t, n, step_start):
    """Stable argsort of t[:n], computed step by step (the steps' events are in increasing time blocks)."""
    order = np.empty(n, np.int64)
    buf = np.empty(n, np.int64)
    counts = np.empty(n + 2, np.int64)
    for k in range(step_start.shape[0] - 1):
        _argsort_stable(t, order, buf, counts, step_start[k], step_start[k + 1])
    for m in range(1, n):
        if t[order[m]] < t[order[m - 1]]:  # the steps overlap in time (not expected): sort the whole chunk
            _argsort_stable(t, order, buf, counts, 0, n)
            break
    return order


@njit
def _argsort_stable(t, order, buf, counts, a, b):
    """order[a:b] = a + the stable argsort of t[a:b] (``buf``, ``counts``: scratch space, no allocation).

    A stable counting sort into b - a buckets of equal time width (the bucket is non-decreasing in t, so
    events of an earlier bucket never come later), then an insertion sort that only moves events within their
    bucket: linear for the spread-out times of a step's events. Clustered times (more than 8 moves per event)
    fall back to a merge sort."""
    n = b - a
    if n > 32:
        lo, hi = t[a], t[a]
        for m in range(a, b):
            lo = min(lo, t[m])
            hi = max(hi, t[m])
        if hi > lo:
            scale = n / (hi - lo)
            for q in range(n + 1):
                counts[q] = 0
            for m in range(a, b):
                buf[m] = min(int((t[m] - lo) * scale), n - 1)
                counts[buf[m] + 1] += 1
            for q in range(1, n + 1):
                counts[q] += counts[q - 1]
            for m in range(a, b):  # in index order: stable
                order[a + counts[buf[m]]] = m
                counts[buf[m]] += 1
            if _insertion_sort(t, order, a, b, 8 * n):
                return
    _merge_argsort(t, order, buf, a, b)


def noise_events(width: int, height: int, spec: EventSpec, t0_s: float, t1_s: float,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Background-noise events (Poisson per pixel, uniform in time, random polarity) and hot pixels."""
    span = max(t1_s - t0_s, 0.0)
    n_pix = width * height
    n_bg = int(rng.poisson(float(spec.background_rate_hz) * n_pix * span)) if spec.background_rate_hz > 0 else 0
    idx = rng.integers(0, n_pix, size=n_bg)
    t = rng.uniform(t0_s, t1_s, size=n_bg)
    p = rng.random(n_bg) < 0.5
    if int(spec.hot_pixels) > 0 and spec.hot_pixel_rate_hz > 0:
        hot = rng.choice(n_pix, size=int(spec.hot_pixels), replace=False)
        counts = rng.poisson(float(spec.hot_pixel_rate_hz) * span, size=hot.size)
        idx = np.concatenate([idx, np.repeat(hot, counts)])
        t = np.concatenate([t, rng.uniform(t0_s, t1_s, size=int(counts.sum()))])
        p = np.concatenate([p, rng.random(int(counts.sum())) < 0.5])
    o = np.argsort(t, kind="stable")
    idx, t, p = idx[o], t[o], p[o]
    return (idx % width).astype(np.int16), (idx // width).astype(np.int16), t, p


def assemble_stream(parts, width: int, height: int, name: str, t_offset_ns: int = 0) -> EventStream:
    """Merge (x, y, t_s, p) parts into one time-sorted EventStream (stamps rounded to ns).

    Each part should be sorted already: the parts are then merged (linear time, stable: on equal stamps the
    earlier part first, as a stable sort of their concatenation); unsorted parts are sorted.
    """
    if not parts:
        return EventStream(np.zeros(0, np.int16), np.zeros(0, np.int16), np.zeros(0, np.int64), np.zeros(0, bool),
                           width, height, name)
    runs = [(np.asarray(q[0], np.int16), np.asarray(q[1], np.int16),
             np.rint(np.asarray(q[2], np.float64) * 1e9).astype(np.int64) + np.int64(t_offset_ns),
             np.asarray(q[3], bool)) for q in parts]
    if all(_is_sorted(r[2]) for r in runs):
        x, y, t_ns, p = runs[0]
        for r in runs[1:]:
            x, y, t_ns, p = _merge_two(x, y, t_ns, p, *r)
        return EventStream(x, y, t_ns, p, width, height, name)
    x, y, t_ns, p = (np.concatenate([r[k] for r in runs]) for k in range(4))
    order = np.argsort(t_ns, kind="stable")
    return EventStream(x[order], y[order], t_ns[order], p[order], width, height, name)


@njit
def _pixel_xy(idx, width):
    """(x, y) int16 of row-major pixel indices."""
    n = idx.shape[0]
    x = np.empty(n, np.int16)
    y = np.empty(n, np.int16)
    for m in range(n):
        q = idx[m] // width
        y[m] = q
        x[m] = idx[m] - q * width
    return x, y


@njit
def _is_sorted(t):
    for m in range(1, t.shape[0]):
        if t[m] < t[m - 1]:
            return False
    return True


@njit
def _merge_two(xa, ya, ta, pa, xb, yb, tb, pb):
    """Stable merge of two time-sorted event runs (on equal stamps the first run's events first)."""
    na, nb = ta.shape[0], tb.shape[0]
    x = np.empty(na + nb, np.int16)
    y = np.empty(na + nb, np.int16)
    t = np.empty(na + nb, np.int64)
    p = np.empty(na + nb, np.bool_)
    i, j = 0, 0
    for o in range(na + nb):
        if j >= nb or (i < na and ta[i] <= tb[j]):
            x[o], y[o], t[o], p[o] = xa[i], ya[i], ta[i], pa[i]
            i += 1
        else:
            x[o], y[o], t[o], p[o] = xb[j], yb[j], tb[j], pb[j]
            j += 1
    return x, y, t, p
