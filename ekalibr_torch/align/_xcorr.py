"""Time offset between two scalar signals by FFT cross-correlation with parabolic sub-sample refinement.

eKalibr brute-forces every integer lag (O(N^2) IMU-IMU, O(N M) IMU-camera; pipeline §5.1, §5.2, §9). Here
both signals are resampled (linear interpolation) onto one uniform grid, mean-subtracted, and correlated
with one real FFT; the peak is refined by the vertex of the parabola through it and its neighbours.
"""
from __future__ import annotations

import numpy as np

from ekalibr_torch._device import to_numpy as _as_np
from ekalibr_torch.errors import UnobservableError


def xcorr_time_offset(t_a, x_a, t_b, x_b, max_lag_s: float = 0.5, step_s: float | None = None,
                      min_overlap_s: float = 2.0) -> tuple[float, dict]:
    """Offset dt (s) such that x_b(t) ~ x_a(t + dt), i.e. t_a = t_b + dt (the library's dt_b_to_a).

    Args:
        t_a, x_a: (N,) times [s] and values of the reference signal (e.g. spline |omega| on its clock).
        t_b, x_b: (M,) times [s] on the other sensor's clock and its values.
        max_lag_s: search |dt| <= max_lag_s.
        step_s: resampling step (default: the finer median sample spacing, at most 5 ms).
    Returns:
        (dt, diagnostics {"peak", "lag_steps", "step_s", "normalised_peak"}).
    Raises:
        UnobservableError: too little overlap, or a flat signal (no motion to correlate).
    """
    t_a, x_a, t_b, x_b = map(_as_np, (t_a, x_a, t_b, x_b))
    if step_s is None:
        step_s = min(float(np.median(np.diff(t_a))), float(np.median(np.diff(t_b))), 0.005)
    # b on the common span shrunk by the lag range, so that every lag of a stays inside a's data
    lo = max(t_a[0] + max_lag_s, t_b[0])
    hi = min(t_a[-1] - max_lag_s, t_b[-1])
    if hi - lo < min_overlap_s:
        raise UnobservableError(f"xcorr_time_offset: the signals overlap for {hi - lo:.3f} s beyond the lag range "
                                f"+-{max_lag_s} s (< {min_overlap_s} s)",
                                {"overlap_s": hi - lo})
    grid_b = np.arange(lo, hi, step_s)
    n_lag = int(np.ceil(max_lag_s / step_s))
    grid_a = grid_b[0] + (np.arange(grid_b.shape[0] + 2 * n_lag) - n_lag) * step_s
    ya = np.interp(grid_a, t_a, x_a)
    yb = np.interp(grid_b, t_b, x_b)
    ya = ya - ya.mean()
    yb = yb - yb.mean()
    if yb.std() < 1e-9 or ya.std() < 1e-9:
        raise UnobservableError("xcorr_time_offset: a signal is constant (no motion: e.g. no rotation for angular-speed signals): the time offset and the rotation extrinsics are unobservable",
                                {"std_a": float(ya.std()), "std_b": float(yb.std())})
    n = grid_a.shape[0] + grid_b.shape[0]
    nfft = 1 << int(np.ceil(np.log2(n)))
    fa = np.fft.rfft(ya, nfft)
    fb = np.fft.rfft(yb, nfft)
    full = np.fft.irfft(fa * np.conj(fb), nfft)  # full[L] = sum_m ya[m + L] yb[m]
    # lag L (a-index shift) corresponds to dt = (L - n_lag) * step
    # normalise by the energy of a's window at every lag (mean-removed; yb is zero-mean, so the window
    # mean of a does not change the numerator): a proper normalised cross-correlation, whose peak is not
    # pulled by how a's energy varies with the lag
    nb = yb.shape[0]
    c1 = np.concatenate([[0.0], np.cumsum(ya)])
    c2 = np.concatenate([[0.0], np.cumsum(ya * ya)])
    lags = np.arange(2 * n_lag + 1)
    s1 = c1[lags + nb] - c1[lags]
    s2 = c2[lags + nb] - c2[lags]
    energy = np.maximum(s2 - s1 * s1 / nb, 1e-300)
    c = full[: 2 * n_lag + 1] / np.sqrt(energy)
    i = int(np.argmax(c))
    frac = 0.0
    if 0 < i < c.shape[0] - 1:
        den = c[i - 1] - 2 * c[i] + c[i + 1]
        if den < 0:
            frac = 0.5 * (c[i - 1] - c[i + 1]) / den
    dt = (i - n_lag + frac) * step_s
    norm = float(c[i] / (np.linalg.norm(yb) + 1e-300))
    at_edge = i == 0 or i == c.shape[0] - 1
    return float(dt), {"lag_steps": i - n_lag + frac, "step_s": step_s, "normalised_peak": norm,
                       "peak_at_search_edge": bool(at_edge)}
