"""Surface of active events (SAE) with eKalibr's refractory rule (pipeline.md §2.2) and the trigger schedule (§2.1).

The refractory rule looks sequential: an event (t, x, y, p) updates ``sae[p](x, y)`` when
``t > latest[p](x, y) + refractory`` or when the opposite polarity fired more recently at that pixel
(``latest[~p] > latest[p]``), and ``latest[p] = t`` is set for *every* event. Because ``latest`` holds raw event
times (not accepted ones), the decision for an event depends only on the previous event at the same pixel:

* no previous event at the pixel -> accept;
* previous event of the opposite polarity -> accept (it is the most recent of the two polarities);
* previous event of the same polarity at t_prev -> accept iff t - t_prev > refractory.

(a sort-based vectorised form used that; the compiled per-event loop, ``RefractoryFilter``, is simpler and ~10x
faster, and the front end applies it while inserting the events into the SAE). eKalibr initialises the maps to 0
(so events in the first 10 ms of a bag would be refused); we start from -inf, the intended behaviour.
"""
from __future__ import annotations

import numpy as np

from ekalibr_torch._jit import njit

NO_EVENT = np.iinfo(np.int64).min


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

    The sequential rule itself, compiled (``_refractory_kernel``): one pass with eKalibr's per-pixel latest-time
    maps, ~10x faster than the sort-based vectorised form it replaces (0.05 vs 0.53 s for 14.7 M events).
    """
    n = t_ns.shape[0]
    if n == 0:
        return np.zeros(0, bool)
    rf = RefractoryFilter(int(width), int(y.max()) + 1, refractory_ns)
    return rf.mask(x, y, t_ns, polarity)


class RefractoryFilter:
    """The refractory rule's state (eKalibr's per-pixel saeLatest maps of raw event times), for applying the rule
    to a stream in pieces: ``mask`` on consecutive blocks, or inside ``stack_time_surfaces`` while inserting."""

    def __init__(self, width: int, height: int, refractory_ns: int):
        self.width, self.refractory_ns = int(width), int(refractory_ns)
        # latest[2 pix + p]: both polarities of a pixel share a cache line
        self.latest = np.full(2 * int(width) * int(height), NO_EVENT, np.int64)
        self.num_accepted = 0

    def mask(self, x: np.ndarray, y: np.ndarray, t_ns: np.ndarray, polarity: np.ndarray) -> np.ndarray:
        """(N,) bool accepted, for the next N events of the stream (time-sorted after the previous ones)."""
        acc = np.empty(t_ns.shape[0], np.bool_)
        self.num_accepted += _refractory_kernel(
            np.ascontiguousarray(x), np.ascontiguousarray(y), np.ascontiguousarray(t_ns, np.int64),
            np.ascontiguousarray(polarity, np.bool_), self.width, self.latest, self.refractory_ns, acc)
        return acc


@njit
def _refractory_step(latest, k, p, t, refractory_ns):
    """The rule for one event at ``latest`` index k (2 pix) and polarity p: accepted?; records its time."""
    lp = latest[k + p]
    lq = latest[k + 1 - p]
    latest[k + p] = t
    return lp == NO_EVENT or t - lp > refractory_ns or lq > lp


@njit
def _refractory_kernel(x, y, t, pol, width, latest, refractory_ns, acc):
    """The rule event by event into ``acc``; returns the number accepted."""
    n_acc = 0
    for i in range(t.shape[0]):
        a = _refractory_step(latest, 2 * (np.int64(y[i]) * width + np.int64(x[i])), 1 if pol[i] else 0, t[i],
                             refractory_ns)
        acc[i] = a
        n_acc += a
    return n_acc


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


def stack_time_surfaces(sae: SurfaceOfActiveEvents, x: np.ndarray, y: np.ndarray, t_ns: np.ndarray,
                        polarity: np.ndarray, accepted, e0: int, ends: np.ndarray, t_now_ns: np.ndarray,
                        period: int, decay_ns: int, full: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Insert the windows' accepted events into ``sae`` and stack their trigger-relative time surfaces.

    Window j adds the events ``e0 <= i < ends[j]`` (event indices of the whole stream) that ``accepted`` accepts:
    a (N,) bool mask (``refractory_mask``), or a ``RefractoryFilter`` that applies the rule while inserting
    (one pass over the events instead of two; it must have seen exactly the events before ``e0``). Then
    its surface T - t_now_ns[j] fills rows [j period, j period + H) (``NO_EVENT`` where no event, and in the
    rows between images). ``full=False``: T and polarity are written at the active pixels only (undefined
    elsewhere: what normal flows and clustering read), a third of the memory traffic.

    Returns:
        T (nk period, W) int64 ns relative to each window's trigger, polarity (nk period, W) bool (sae+ > sae-),
        active (nk period, W) bool (T in [-decay_ns, 0], ``active_mask``).
    """
    nk = ends.shape[0]
    T = np.empty((nk * period, sae.width), np.int64)
    pol = np.empty((nk * period, sae.width), np.bool_)
    act = np.empty((nk * period, sae.width), np.bool_)
    inline = isinstance(accepted, RefractoryFilter)
    acc = np.zeros(0, np.bool_) if inline else accepted
    latest = accepted.latest if inline else np.zeros(0, np.int64)
    refr = accepted.refractory_ns if inline else 0
    n_acc = _stack_kernel(sae.sae, x, y, t_ns, polarity, acc, inline, latest, refr, int(e0),
                          np.ascontiguousarray(ends, np.int64), np.ascontiguousarray(t_now_ns, np.int64), sae.height,
                          sae.width, int(period), int(decay_ns), bool(full), T, pol, act)
    if inline:
        accepted.num_accepted += n_acc
    return T, pol, act


@njit
def _stack_kernel(sae, x, y, t, pol, acc, inline, latest, refractory_ns, e0, ends, t_now, H, W, period, decay_ns, full,
                  T_out, pol_out, act_out):
    HW = H * W
    i0 = e0
    n_acc = 0
    for j in range(ends.shape[0]):
        for i in range(i0, ends[j]):
            pix = np.int64(y[i]) * W + np.int64(x[i])
            p = 1 if pol[i] else 0
            a = _refractory_step(latest, 2 * pix, p, t[i], refractory_ns) if inline else acc[i]
            if a:
                n_acc += 1
                k = p * HW + pix
                if t[i] > sae.flat[k]:
                    sae.flat[k] = t[i]
        i0 = ends[j]
        tn = t_now[j]
        for r in range(period):
            row = j * period + r
            for c in range(W):
                if r < H:
                    neg, pos = sae.flat[r * W + c], sae.flat[HW + r * W + c]
                    tt = max(neg, pos)
                    d = tt - tn
                    a = tt != NO_EVENT and -decay_ns <= d <= 0
                    act_out[row, c] = a
                    if a or full:
                        T_out[row, c] = d if tt != NO_EVENT else NO_EVENT
                        pol_out[row, c] = pos > neg
                else:
                    act_out[row, c] = False
                    if full:
                        T_out[row, c] = NO_EVENT
                        pol_out[row, c] = False
    return n_acc


def decayed_surface(T: np.ndarray, t_now_ns: int, decay_s: float) -> np.ndarray:
    """Visualisation image 255 exp(-(t_now - T)/decay) as uint8 (0 where no event)."""
    valid = T != NO_EVENT
    dt = np.where(valid, (t_now_ns - np.where(valid, T, t_now_ns)) * 1e-9, np.inf)
    return np.clip(255.0 * np.exp(-dt / decay_s), 0, 255).astype(np.uint8)
