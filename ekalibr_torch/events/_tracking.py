"""Incomplete-grid tracking (eKalibr-Stereo's ``InCmpPatternTracker``, pipeline.md §2.9).

Windows whose circles did not form a full grid keep their unordered circle centres. A window is "tracked"
when it is complete or was tracked before. Passes alternate ascending and descending over the time-ordered
windows; whenever three consecutive windows are tracked, the next (ascending) or previous (descending)
window is a target: each board point valid in all three is extrapolated to the target time by quadratic
Lagrange interpolation, matched to the nearest target circle within 0.15 x the mean neighbour distance,
duplicates keep the smaller distance, and with at least max(int(0.4 P), 4) matches the target becomes a
tracked, partially valid grid. Passes stop when one adds nothing (after at least two passes).

Deliberate deviations (the intended behaviour, not eKalibr's letter):
* eKalibr runs i over [1, size - 4] in both directions; here ascending passes use triples starting at
  [0, size - 4] and descending passes triples starting at [1, size - 3], so the first and last windows can be
  targets too;
* eKalibr skips one extra index after a success; here the scan continues with the next triple, which contains
  the grid just tracked, so one pass chains through a run of consecutive incomplete windows;
* passes stop when two consecutive passes (both directions) add nothing, instead of "one pass adds nothing,
  after at least two passes", which could stop before the opposite direction was retried.
"""
from __future__ import annotations

import numpy as np

# eKalibr-Stereo's acceptance of a tracked grid: at least max(int(0.4 P), 4) matched board points (pipeline.md §2.9)
MIN_TRACKED_FRACTION, MIN_TRACKED_POINTS = 0.4, 4


def _lagrange3(t3: np.ndarray, v3: np.ndarray, t: float) -> np.ndarray:
    t0, t1, t2 = t3
    l0 = (t - t1) * (t - t2) / ((t0 - t1) * (t0 - t2))
    l1 = (t - t0) * (t - t2) / ((t1 - t0) * (t1 - t2))
    l2 = (t - t0) * (t - t1) / ((t2 - t0) * (t2 - t1))
    return l0 * v3[0] + l1 * v3[1] + l2 * v3[2]


def track_incomplete(t_s: np.ndarray, complete: np.ndarray, ordered: np.ndarray, valid: np.ndarray,
                     candidates: list[np.ndarray], min_points: int | None = None,
                     match_ratio: float = 0.15) -> tuple[np.ndarray, np.ndarray]:
    """Track incomplete grids from their complete neighbours.

    Args:
        t_s: (G,) window times, seconds, increasing.
        complete: (G,) bool.
        ordered: (G, P, 2) board-ordered centres of the complete grids (ignored elsewhere).
        valid: (G, P) bool validity of ``ordered`` (all True for complete grids).
        candidates: G arrays (K_g, 2) of unordered circle centres (used for incomplete grids).
        min_points: minimum matched points (default max(int(0.4 P), 4)).
        match_ratio: match distance as a fraction of the mean |centre 0 - centre 1| of complete grids.

    Returns:
        slot (G, P) int64: candidate index of each board point in each tracked incomplete grid (-1 when not
        matched or not tracked), and tracked (G,) bool (True for complete and newly tracked grids).
    """
    G, P = valid.shape
    slot = np.full((G, P), -1, np.int64)
    tracked = complete.copy()
    if G < 4 or not complete.any():
        return slot, tracked
    pos = ordered.copy()
    val = valid.copy()
    avg = float(np.mean(np.linalg.norm(ordered[complete, 0] - ordered[complete, 1], axis=1)))
    thd = match_ratio * avg
    min_cnt = max(int(MIN_TRACKED_FRACTION * P), MIN_TRACKED_POINTS) if min_points is None else int(min_points)
    done = np.zeros(G, bool)
    n_pass = 0
    idle = 0
    while True:
        added = 0
        ascending = n_pass % 2 == 0
        starts = range(0, G - 3) if ascending else range(G - 3, 0, -1)
        for i in starts:
            if not tracked[i:i + 3].all():
                continue
            tgt = i + 3 if ascending else i - 1
            if tracked[tgt] or done[tgt]:
                continue
            cand = candidates[tgt]
            if cand.shape[0] < min_cnt:
                continue
            done[tgt] = True
            common = val[i:i + 3].all(0)
            ks = np.nonzero(common)[0]
            if ks.shape[0] < min_cnt:
                continue
            pred = _lagrange3(t_s[i:i + 3], pos[i:i + 3][:, ks], float(t_s[tgt]))  # (n, 2)
            d = np.linalg.norm(pred[:, None, :] - cand[None, :, :], axis=2)
            nn = np.argmin(d, axis=1)
            dn = d[np.arange(ks.shape[0]), nn]
            ok = dn < thd
            # duplicates: keep the smaller distance
            order = np.argsort(np.where(ok, dn, np.inf), kind="stable")
            taken = set()
            s = np.full(P, -1, np.int64)
            for j in order:
                if not ok[j]:
                    break
                if nn[j] in taken:
                    continue
                taken.add(int(nn[j]))
                s[ks[j]] = nn[j]
            if (s >= 0).sum() < min_cnt:
                continue
            slot[tgt] = s
            tracked[tgt] = True
            val[tgt] = s >= 0
            pos[tgt] = np.where((s >= 0)[:, None], cand[np.maximum(s, 0)], -1.0)
            added += 1
        n_pass += 1
        idle = idle + 1 if added == 0 else 0
        if idle >= 2:  # both directions tried without progress
            break
    return slot, tracked
