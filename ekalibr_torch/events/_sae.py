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
    k = np.asarray(key, dtype=np.int64)
    if k.shape[0] and int(k.max()) < 1 << 16:
        return np.argsort(k.astype(np.uint16), kind="stable")
    o = np.argsort((k & 0xFFFF).astype(np.uint16), kind="stable")
    return o[np.argsort((k[o] >> 16).astype(np.uint16), kind="stable")]


def refractory_mask(x: np.ndarray, y: np.ndarray, t_ns: np.ndarray, polarity: np.ndarray, width: int,
                    refractory_ns: int) -> np.ndarray:
    """Events accepted by the SAE refractory rule.

    Args:
        x, y: (N,) integer pixel coordinates.
        t_ns: (N,) int64 non-decreasing stamps.
        polarity: (N,) bool.
        width: image width (pixel index = y * width + x).
        refractory_ns: same-polarity refractory period, ns.

    Returns:
        (N,) bool, True for events that update the SAE.
    """
    n = t_ns.shape[0]
    if n == 0:
        return np.zeros(0, bool)
    pix = y.astype(np.int64) * int(width) + x.astype(np.int64)
    order = stable_argsort_u32(pix)  # stable: time order inside a pixel
    p, t, q = pix[order], t_ns[order], polarity[order]
    same_pix = np.zeros(n, bool)
    same_pix[1:] = p[1:] == p[:-1]
    # runs of equal (pixel, polarity) in pixel-sorted order; inside a pixel, runs alternate polarity
    run_start = ~same_pix.copy()
    run_start[1:] |= q[1:] != q[:-1]
    run_id = np.cumsum(run_start) - 1
    run_first = np.nonzero(run_start)[0]
    run_last = np.append(run_first[1:] - 1, n - 1)
    run_pix = p[run_first]
    # time of the previous same-polarity event at the pixel (latest[p] before the event):
    #  inside a run the previous event; at a run start the last event of the run two back, if same pixel
    has_same = np.zeros(n, bool)
    t_same = np.zeros(n, np.int64)
    inner = ~run_start
    has_same[inner] = True
    t_same[inner] = t[np.nonzero(inner)[0] - 1]
    r = run_id[run_start]
    two_back = r >= 2
    ok2 = np.zeros(r.shape[0], bool)
    ok2[two_back] = run_pix[r[two_back] - 2] == run_pix[r[two_back]]
    idx_start = run_first
    has_same[idx_start[ok2]] = True
    t_same[idx_start[ok2]] = t[run_last[r[ok2] - 2]]
    # the previous event at the pixel has the other polarity (a run start inside a pixel) and fired strictly
    # after latest[p]: the opposite polarity fired more recently
    t_prev = np.zeros(n, np.int64)
    t_prev[1:] = t[:-1]
    opp_later = run_start & same_pix & (~has_same | (t_prev > t_same))
    acc_s = ~has_same | (t - t_same > refractory_ns) | opp_later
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
