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
runs over the few pixels on moving edges.
"""
from __future__ import annotations

import numpy as np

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
        L = np.asarray(L, dtype=np.float32)
        if t_s.shape[0] == 0:
            return
        prev = self.L_prev[pix]
        ref = self.ref[pix]
        cp = self.cp[pix]
        cn = self.cn[pix]
        hi = np.maximum(L.max(axis=0), prev)
        lo = np.minimum(L.min(axis=0), prev)
        cand = ((hi - ref >= cp) | (ref - lo >= cn)).nonzero()[0]
        if cand.size:
            self._run(t_s, pix[cand], np.concatenate([prev[cand][None], L[:, cand]], axis=0),
                      ref[cand], cp[cand], cn[cand])
        self.L_prev[pix] = L[-1]
        self.t_prev = float(t_s[-1])

    def advance(self, t_s: np.ndarray) -> None:
        """Steps in which no pixel changed."""
        if len(t_s):
            self.t_prev = float(np.asarray(t_s)[-1])

    def _run(self, t_s, pix, Lc, ref, cp, cn) -> None:
        refr = float(self.spec.refractory_s)
        last = self.last_t[pix]
        ts = np.concatenate([[self.t_prev], t_s])
        n0 = len(self._t)
        for k in range(1, Lc.shape[0]):
            d = Lc[k] - ref
            pos = d >= cp
            fire = (pos | (d <= -cn)).nonzero()[0]
            if fire.size == 0:
                continue
            pol = pos[fire]
            c = np.where(pol, cp[fire], cn[fire])
            cnt = np.maximum(np.floor(np.abs(d[fire]) / c), 1).astype(np.int64)
            step = np.where(pol, c, -c).astype(np.float64)
            l0 = Lc[k - 1, fire].astype(np.float64)
            dl = Lc[k, fire].astype(np.float64) - l0
            dl = np.where(dl == 0, 1e-30, dl)
            r0 = ref[fire].astype(np.float64)
            dt = ts[k] - ts[k - 1]
            nmax = int(cnt.max())
            # the i-th crossing of every pixel that crosses at least i levels; the arrays shrink with i (most
            # pixels cross one level per step), and events are appended in (i, pixel) order
            j, pl, r, st, a, b, cnt_i = fire, pol, r0, step, l0, dl, cnt
            for i in range(1, nmax + 1):
                if i > 1:
                    keep = (cnt_i >= i).nonzero()[0]
                    j, pl, r, st, a, b, cnt_i = j[keep], pl[keep], r[keep], st[keep], a[keep], b[keep], cnt_i[keep]
                level = r + i * st
                frac = np.minimum(np.maximum((level - a) / b, 0.0), 1.0)
                te = ts[k - 1] + frac * dt
                if refr > 0:
                    ok = te - last[j] >= refr
                    jj, te, pp = j[ok], te[ok], pl[ok]
                else:
                    jj, pp = j, pl
                last[jj] = te
                self._idx.append(pix[jj])
                self._t.append(te)
                self._p.append(pp)
            ref[fire] = (r0 + cnt * step).astype(np.float32)
        self.ref[pix] = ref
        self.last_t[pix] = last
        if len(self._t) > n0:  # keep the output sorted chunk by chunk (chunks do not overlap in time)
            idx = np.concatenate(self._idx[n0:])
            t = np.concatenate(self._t[n0:])
            p = np.concatenate(self._p[n0:])
            o = np.argsort(t, kind="stable")
            self._idx[n0:] = [idx[o]]
            self._t[n0:] = [t[o]]
            self._p[n0:] = [p[o]]

    def result(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(x int16, y int16, t_s float64, polarity bool) of every emitted event, unsorted."""
        if not self._idx:
            e = np.zeros(0)
            return e.astype(np.int16), e.astype(np.int16), e, e.astype(bool)
        idx = np.concatenate(self._idx)
        t = np.concatenate(self._t)
        p = np.concatenate(self._p)
        return (idx % self.width).astype(np.int16), (idx // self.width).astype(np.int16), t, p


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

    Each part should be sorted already: the stable merge sort then only merges runs (linear time).
    """
    x = np.concatenate([q[0] for q in parts]) if parts else np.zeros(0, np.int16)
    y = np.concatenate([q[1] for q in parts]) if parts else np.zeros(0, np.int16)
    t = np.concatenate([q[2] for q in parts]) if parts else np.zeros(0)
    p = np.concatenate([q[3] for q in parts]) if parts else np.zeros(0, bool)
    t_ns = np.rint(t * 1e9).astype(np.int64) + np.int64(t_offset_ns)
    order = np.argsort(t_ns, kind="stable")
    return EventStream(x[order], y[order], t_ns[order], p[order], width, height, name)
