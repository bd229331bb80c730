"""Surface of active events (SAE) with eKalibr's refractory rule (pipeline.md §2.2) and the trigger schedule (§2.1).

The refractory rule looks sequential: an event (t, x, y, p) updates ``sae[p](x, y)`` when
``t > latest[p](x, y) + refractory`` or when the opposite polarity fired more recently at that pixel
(``latest[~p] > latest[p]``), and ``latest[p] = t`` is set for *every* event. Because ``latest`` holds raw event
times (not accepted ones), the decision for an event depends only on the previous event at the same pixel:

* no previous event at the pixel -> accept;
* previous event of the opposite polarity -> accept (it is the most recent of the two polarities);
* previous event of the same polarity at t_prev -> accept iff t - t_prev > refractory.

So a stable sort by pixel gives the exact result of the sequential filter in a few vectorised passes, with
no approximation (ties in time keep the input order, as the sequential filter would). eKalibr initialises the
maps to 0 (so events in the first 10 ms of a bag would be refused); we start from -inf, the intended behaviour.
"""
from __future__ import annotations

import numpy as np

NO_EVENT = np.iinfo(np.int64).min


def stable_argsort_u32(key: np.ndarray) -> np.ndarray:
    """Stable argsort of non-negative integer keys < 2^32 by two 16-bit radix passes (numpy sorts 16-bit
    integers with radix sort: ~3x faster than its stable sort of int64 keys on millions of events)."""
    k = np.asarray(key)
    if k.shape[0] and int(k.max()) < 1 << 16:
        return np.argsort(k.astype(np.uint16), kind="stable")
    o = np.argsort((k & 0xFFFF).astype(np.uint16), kind="stable")
    return o[np.argsort((k[o] >> 16).astype(np.uint16), kind="stable")]


def refractory_mask(x: np.ndarray, y: np.ndarray, t_ns: np.ndarray, polarity: np.ndarray, width: int,
                    refractory_ns: int, chunk: int = 1 << 16) -> np.ndarray:
    """Events accepted by the SAE refractory rule.

    Args:
        x, y: (N,) integer pixel coordinates.
        t_ns: (N,) int64 non-decreasing stamps.
        polarity: (N,) bool.
        width: image width (pixel index = y * width + x).
        refractory_ns: same-polarity refractory period, ns.
        chunk: events per vectorised block (the state between blocks is eKalibr's per-pixel saeLatest maps;
            blocks keep the sorts in cache: ~4x faster than one global sort on tens of millions of events).

    Returns:
        (N,) bool, True for events that update the SAE.

    Inside a block, in pixel-sorted (stable: time-ordered) order, an event whose previous event at the pixel has
    the same polarity is accepted iff it comes more than the refractory period after it (that previous event is
    the latest of its polarity, and the other polarity did not fire since). Otherwise the latest raw times of
    both polarities at that moment (from the block, or from the maps for the first event of a pixel in the
    block) decide: accept when there is no earlier same-polarity event, when the other polarity fired strictly
    more recently, or when the same-polarity event is older than the refractory period.
    """
    n = t_ns.shape[0]
    acc = np.zeros(n, bool)
    if n == 0:
        return acc
    npix = (int(y.max()) + 1) * int(width)
    # pixel indices per block, in int32 when they fit (half the memory traffic of int64 on tens of millions)
    pix_dtype = np.int32 if npix < 1 << 31 else np.int64
    latest = np.full((2, npix), NO_EVENT, np.int64)  # eKalibr's saeLatest[p], raw event times
    for c0 in range(0, n, int(chunk)):
        sl = slice(c0, min(n, c0 + int(chunk)))
        pix = y[sl].astype(pix_dtype) * pix_dtype(width) + x[sl].astype(pix_dtype)
        acc[sl] = _refractory_block(pix, t_ns[sl], polarity[sl], refractory_ns, latest)
    return acc


def _refractory_block(pix: np.ndarray, t_in: np.ndarray, pol: np.ndarray, refractory_ns: int,
                      latest: np.ndarray) -> np.ndarray:
    """One block of ``refractory_mask``; updates ``latest`` (2, npix) in place."""
    n = t_in.shape[0]
    order = stable_argsort_u32(pix)  # stable: time order inside a pixel
    p, t, q = pix[order], t_in[order], pol[order]
    qi = q.astype(np.int64)
    same_pix = p[1:] == p[:-1]  # event i + 1 has the same pixel as event i
    same_pol = q[1:] == q[:-1]
    inner = same_pix & same_pol
    acc_s = np.empty(n, bool)
    acc_s[0] = True
    acc_s[1:] = t[1:] - t[:-1] > refractory_ns  # (only kept where inner)
    # the other events: the first of a pixel in the block, and polarity switches inside a pixel
    other = np.ones(n, bool)
    other[1:] = ~inner
    oi = np.flatnonzero(other)
    first_of_pix = np.ones(n, bool)
    first_of_pix[1:] = ~same_pix
    # latest same-polarity and opposite-polarity raw times before each of these events
    lp = latest[qi[oi], p[oi]]  # from the maps (valid for the first event of a pixel)
    lq = latest[1 - qi[oi], p[oi]]
    sw = ~first_of_pix[oi]  # polarity switch inside a pixel: the previous event has the other polarity
    if sw.any():
        i = oi[sw]
        lq_sw = t[i - 1]
        # the latest same-polarity event: the end of the run two back if it lies in the same pixel, else the map
        k = np.searchsorted(oi, i)  # rank among the "other" events: oi[k - 1] starts the opposite run
        j = oi[k - 1] - 1
        in_pix = (j >= 0) & (p[np.maximum(j, 0)] == p[i])
        lp_sw = np.where(in_pix, t[np.maximum(j, 0)], latest[qi[i], p[i]])
        lp[sw], lq[sw] = lp_sw, lq_sw
    acc_s[oi] = (lp == NO_EVENT) | (t[oi] - lp > refractory_ns) | (lq > lp)
    # maps after the block: the last raw time of each polarity at each pixel (the last occurrence in sorted order)
    last = np.ones(n, bool)
    last[:-1] = (p[1:] != p[:-1]) | (q[1:] != q[:-1])  # end of a (pixel, polarity) run
    li = np.flatnonzero(last)
    # runs alternate polarity inside a pixel: the last event of each polarity ends one of the pixel's last two runs
    pl = p[li]
    last_of_pix = np.ones(li.shape[0], bool)
    last_of_pix[:-1] = pl[1:] != pl[:-1]
    keep = last_of_pix.copy()
    keep[:-1] |= last_of_pix[1:] & (pl[1:] == pl[:-1])
    li = li[keep]
    latest[qi[li], p[li]] = t[li]  # (pixel, polarity) pairs are now unique
    acc = np.empty(n, bool)
    acc[order] = acc_s
    return acc


def refractory_mask_reference(x, y, t_ns, polarity, width, height, refractory_ns) -> np.ndarray:
    """Per-event loop transcription of the rule (slow; the test reference for ``refractory_mask``)."""
    latest = np.full((2, height, width), NO_EVENT, np.int64)
    acc = np.zeros(len(t_ns), bool)
    for i in range(len(t_ns)):
        p = int(bool(polarity[i]))
        lp, lq = latest[p, y[i], x[i]], latest[1 - p, y[i], x[i]]
        acc[i] = lp == NO_EVENT or t_ns[i] > lp + refractory_ns or lq > lp
        latest[p, y[i], x[i]] = t_ns[i]
    return acc


def trigger_indices(t_ns: np.ndarray, start_delay_ns: int, period_ns: int) -> np.ndarray:
    """Indices of the events that trigger an extraction (pipeline.md §2.1).

    The first trigger is the first event at least ``start_delay_ns`` after the first event; each later one is
    the first event at least ``period_ns`` after the previous trigger. The trigger time is that event's stamp.
    """
    out = []
    if t_ns.shape[0] == 0:
        return np.zeros(0, np.int64)
    target = int(t_ns[0]) + int(start_delay_ns)
    while True:
        i = int(np.searchsorted(t_ns, target, side="left"))
        if i >= t_ns.shape[0]:
            break
        out.append(i)
        target = int(t_ns[i]) + int(period_ns)
    return np.asarray(out, dtype=np.int64)


class SurfaceOfActiveEvents:
    """Per-polarity maps of the latest accepted event time (int64 ns, ``NO_EVENT`` where none)."""

    def __init__(self, width: int, height: int):
        self.width, self.height = int(width), int(height)
        self.sae = np.full((2, self.height * self.width), NO_EVENT, np.int64)  # [negative, positive]

    def update(self, x: np.ndarray, y: np.ndarray, t_ns: np.ndarray, polarity: np.ndarray) -> None:
        """Insert accepted events (any order; the maps keep the latest time per pixel and polarity)."""
        if t_ns.shape[0] == 0:
            return
        flat = polarity.astype(np.int64) * (self.height * self.width) + y.astype(np.int64) * self.width + x
        np.maximum.at(self.sae.reshape(-1), flat, t_ns)

    def time_surface(self) -> tuple[np.ndarray, np.ndarray]:
        """Raw time surface T = max(sae+, sae-) (H, W) int64 and polarity map (H, W) bool (sae+ > sae-)."""
        neg, pos = self.sae[0], self.sae[1]
        T = np.maximum(neg, pos).reshape(self.height, self.width)
        pol = (pos > neg).reshape(self.height, self.width)
        return T, pol


def decayed_surface(T: np.ndarray, t_now_ns: int, decay_s: float) -> np.ndarray:
    """Visualisation image 255 exp(-(t_now - T)/decay) as uint8 (0 where no event)."""
    valid = T != NO_EVENT
    dt = np.where(valid, (t_now_ns - np.where(valid, T, t_now_ns)) * 1e-9, np.inf)
    return np.clip(255.0 * np.exp(-dt / decay_s), 0, 255).astype(np.uint8)
