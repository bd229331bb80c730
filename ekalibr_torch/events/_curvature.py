"""Curvature correction of the grid centres: the linear centre model of one window, evaluated at its end.

Each circle's time-varying fit models the centre as c(t) = b + a t over the window's events (t <= 0, seconds
from the window stamp) and reports c(0) at the stamp. On a curved trajectory c(t) = c0 + v t + q t^2 / 2 the
least-squares line through events at times t_i misses c0 by (q / 2) alpha with

    alpha = m2 - m1 (m3 - m1 m2) / (m2 - m1^2),   m_k = mean(t_i^k)

(the line's value at 0 when fitted to t^2); for events spread evenly over a window of length T, alpha =
-T^2 / 6, so c(0) = c0 - q T^2 / 12. On the project simulator's hand-held motion (T = 20 ms, |q| ~ 1000-3000
px/s^2) that is 0.03-0.1 px, the largest part of the front end's centre error: the errors regress on the true
image acceleration with a coefficient of -3.36e-5 s^2 (-T^2 / 12 = -3.33e-5), and although it is not a time
shift it biased the camera-IMU time offsets by 0.15 ms once the batch weighted the cameras by their (small)
residuals (issue 14). The acceleration q of each grid point comes from the fitted velocities (each the
velocity at its window's mean event time) of the same point in the neighbouring observations.
"""
from __future__ import annotations

import numpy as np

from ekalibr_torch._jit import njit


@njit
def _time_sums(ev_pair, t, num_pairs, out):
    """out[:, q] = (count, min, max, sum t, sum t^2, sum t^3) of the samples of pair q, accumulated in sample
    order (as np.bincount, so the sums are the same to the bit)."""
    out[0, :] = 0.0
    out[1, :] = np.inf
    out[2, :] = -np.inf
    out[3:, :] = 0.0
    for i in range(ev_pair.shape[0]):
        q = ev_pair[i]
        ti = t[i]
        t2 = ti * ti
        out[0, q] += 1.0
        out[1, q] = min(out[1, q], ti)
        out[2, q] = max(out[2, q], ti)
        out[3, q] += ti
        out[4, q] += t2
        out[5, q] += t2 * ti


def pair_time_stats(ev_pair: np.ndarray, ev_t: np.ndarray, num_pairs: int) -> np.ndarray:
    """(6, Q) per pair of the events ``ev_t`` (seconds) grouped by ``ev_pair`` (any order, ids < Q): event
    count, first and last time (inf / -inf without events), and the raw moments sum t, sum t^2, sum t^3."""
    out = np.empty((6, int(num_pairs)))
    _time_sums(np.ascontiguousarray(ev_pair, dtype=np.int64), np.ascontiguousarray(ev_t, dtype=np.float64),
               int(num_pairs), out)
    return out


def line_end_alpha(ev_pair: np.ndarray, ev_t: np.ndarray, num_pairs: int,
                   stats: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(alpha (Q,), mean event time (Q,)) per pair (circle) of the events ``ev_t`` (seconds from the window
    stamp) grouped by ``ev_pair``; alpha = 0 (no correction) where fewer than 3 events or no time spread.
    ``stats``: ``pair_time_stats`` of the same events, when already computed."""
    n, _, _, s1, s2, s3 = pair_time_stats(ev_pair, ev_t, num_pairs) if stats is None else stats
    nn = np.maximum(n, 1.0)
    m1 = s1 / nn
    m2 = s2 / nn
    m3 = s3 / nn
    var = m2 - m1 * m1
    ok = (n >= 3) & (var > 1e-12 * np.maximum(m2, 1e-30))
    alpha = np.where(ok, m2 - m1 * (m3 - m1 * m2) / np.where(ok, var, 1.0), 0.0)
    return alpha, m1


def correct_curvature(t_s: np.ndarray, pixels: np.ndarray, valid: np.ndarray, velocity: np.ndarray,
                      t_mean_s: np.ndarray, alpha: np.ndarray, max_gap_s: float, max_jump_px: float = 2.0
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Centres moved from the window's line to the curved trajectory: c0 = c(0) - (q / 2) alpha.

    Args:
        t_s: (G,) observation stamps, seconds, increasing.
        pixels, valid, velocity: (G, P, 2), (G, P), (G, P, 2) centres at the stamps, validity, fitted velocities.
        t_mean_s, alpha: (G, P) each centre's mean event time (seconds from its stamp) and ``line_end_alpha``.
        max_gap_s: observations farther apart than this are not neighbours (no acceleration across a gap).
        max_jump_px: a neighbour's point must lie within this of the point's linear prediction (guards against
            a grid recognised in another order).

    Returns:
        (pixels (G, P, 2) corrected, corrected (G, P) bool). Points without a valid neighbour are unchanged.
    """
    G = t_s.shape[0]
    tv = t_s[:, None] + t_mean_s  # absolute time of each fitted velocity
    q = np.zeros_like(pixels)
    got = np.zeros(valid.shape, bool)
    if G >= 2:
        nb_ok = np.diff(t_s) <= max_gap_s  # (G-1,) observation k and k+1 are neighbours

        def pair(a, b):  # per point, observations a -> b (index arrays of equal length)
            ok = valid[a] & valid[b] & nb_ok[np.minimum(a, b)][:, None]
            dt = t_s[b] - t_s[a]
            pred = pixels[a] + velocity[a] * dt[:, None, None]
            ok &= np.linalg.norm(pixels[b] - pred, axis=2) < max_jump_px
            return ok

        k = np.arange(G)
        prev_ok = np.zeros(valid.shape, bool)
        next_ok = np.zeros(valid.shape, bool)
        prev_ok[1:] = pair(k[:-1], k[1:])
        next_ok[:-1] = prev_ok[1:]
        lo = np.where(prev_ok, np.maximum(k - 1, 0)[:, None], k[:, None])
        hi = np.where(next_ok, np.minimum(k + 1, G - 1)[:, None], k[:, None])
        pts = np.arange(valid.shape[1])[None, :]
        dt = tv[hi, pts] - tv[lo, pts]
        got = (prev_ok | next_ok) & (dt > 0)
        q = np.where(got[..., None], (velocity[hi, pts] - velocity[lo, pts]) / np.where(got, dt, 1.0)[..., None], 0.0)
        # with both neighbours: the slope at the stamp of the parabola through the three velocities, not at the
        # window's mean event time (T / 2 earlier); else the jerk j leaves -j T^3 / 24 + j T^3 / 30 (a time shift
        # of +T^3 w^2 / 120 on a sinusoid of angular frequency w, 0.003 ms at 1 Hz, 0.06 ms at 5 Hz)
        both = prev_ok & next_ok
        if both.any():
            km, kp = np.maximum(k - 1, 0)[:, None], np.minimum(k + 1, G - 1)[:, None]
            t0, tm, tp = tv[k[:, None], pts], tv[km, pts], tv[kp, pts]
            h1, h2 = t0 - tm, tp - t0
            ok2 = both & (h1 > 0) & (h2 > 0)
            h1, h2 = np.where(ok2, h1, 1.0), np.where(ok2, h2, 1.0)
            d1 = (velocity[k[:, None], pts] - velocity[km, pts]) / h1[..., None]
            d2 = (velocity[kp, pts] - velocity[k[:, None], pts]) / h2[..., None]
            curv = (d2 - d1) / (h1 + h2)[..., None]  # half the second derivative of v
            x = t_s[:, None] - t0  # the stamp relative to the middle node
            slope = (d1 * h2[..., None] + d2 * h1[..., None]) / (h1 + h2)[..., None] + 2.0 * curv * x[..., None]
            q = np.where(ok2[..., None], slope, q)
    out = np.where(got[..., None], pixels - 0.5 * q * alpha[..., None], pixels)
    return out, got
