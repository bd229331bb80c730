"""Choosing the spline knot spacing from the data (``knot_dt_s="auto"``).

eKalibr hard-wires the knot spacing to 2.5 x the event decay time (0.05 s). That is right for smooth
hand-held motion, but a recording with faster motion content leaves a misfit the batch then treats as
sensor noise: on EuRoC imu_april the gyro residuals of a 0.05 s spline are 8x the ADIS16448's white noise,
and that time-correlated misfit moves the lever arm by millimetres.

The rule: fit the gyro-only SO(3) spline (the init's first step) at each candidate spacing and compute the
dof-corrected residual sigma  s(dt) = sqrt(SSR / (3 N - 3 K))  (N samples, K knots). Where the spline follows
the motion, s(dt) is the gyro's white noise for every finer dt; where it does not, s grows. The choice is the
largest candidate whose s is within ``tolerance`` of the smallest s over the candidates (grids with fewer than
2 IMU samples per knot are not tried). Knots finer than the camera frame interval are fine: between frames the
accelerometer constrains the position spline (Kalibr's camera-IMU calibration uses 100 knots/s with 20 Hz
cameras; on EuRoC imu_april this rule picks 0.0125 s).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ekalibr_torch.errors import ConfigError, UnobservableError

#: candidate spacings in seconds, coarsest (eKalibr's 0.05 s) first
DEFAULT_CANDIDATES_S = (0.05, 0.04, 1.0 / 30.0, 0.025, 0.02, 1.0 / 60.0, 0.0125, 0.01)


@dataclass
class KnotSpacingChoice:
    """The chosen spacing and the evidence.

    dt_s: chosen spacing, s. candidates_s: the spacings tried (coarsest first). sigma_rad_s: dof-corrected gyro
    misfit of each, rad/s. finest_allowed_s: the lower limit applied (2 IMU samples per knot).
    white_sigma_rad_s: the IMU's declared white noise per sample (density x sqrt(rate)), or None.
    """

    dt_s: float
    candidates_s: list
    sigma_rad_s: list
    finest_allowed_s: float
    white_sigma_rad_s: float | None = None

    def as_dict(self) -> dict:
        return {"knot_dt_s": round(self.dt_s, 6), "finest_allowed_s": round(self.finest_allowed_s, 6),
                "candidates_s": [round(c, 6) for c in self.candidates_s],
                "gyro_misfit_rad_s": [round(s, 6) for s in self.sigma_rad_s],
                "gyro_white_sigma_rad_s": None if self.white_sigma_rad_s is None else round(self.white_sigma_rad_s, 6)}


def select_knot_spacing(t_ns, gyro, candidates_s=DEFAULT_CANDIDATES_S,
                        tolerance: float = 1.25, white_sigma_rad_s: float | None = None,
                        max_span_s: float = 60.0) -> KnotSpacingChoice:
    """Pick the spline knot spacing for a recording from its reference gyroscope.

    Args:
        t_ns: (N,) int64 stamps of the reference IMU, ns. gyro: (N, 3) rad/s.
        candidates_s: spacings to try, s (> 0).
        tolerance: accept a spacing whose misfit is within this factor of the smallest one (> 1).
        white_sigma_rad_s: the declared gyro white noise per sample, reported only.
        max_span_s: the fits use at most this much of the recording (centred), for speed.
    Returns:
        :class:`KnotSpacingChoice`.
    Raises:
        ConfigError: bad candidates / tolerance. UnobservableError: the recording is too short for every
        candidate.
    """
    from ekalibr_torch.align._gyro import fit_gyro_spline

    cands = sorted((float(c) for c in candidates_s), reverse=True)
    if not cands or cands[-1] <= 0 or not all(np.isfinite(cands)):
        raise ConfigError(f"knot spacing candidates must be positive seconds, got {list(candidates_s)!r}")
    if not tolerance > 1.0:
        raise ConfigError(f"knot spacing tolerance must be > 1, got {tolerance!r}")
    t = torch.as_tensor(np.asarray(t_ns, dtype=np.int64))
    g = torch.as_tensor(np.asarray(gyro, dtype=np.float64))
    if t.ndim != 1 or g.shape != (t.shape[0], 3) or t.shape[0] < 10:
        raise ConfigError(f"select_knot_spacing: expected (N >= 10,) stamps and (N, 3) gyro, got {tuple(t.shape)}, "
                          f"{tuple(g.shape)}")
    span = float(t[-1] - t[0]) * 1e-9
    rate = (t.shape[0] - 1) / span
    if span > max_span_s:  # the misfit statistic settles long before a minute of data
        mid, half = int(t[0]) + int((t[-1] - t[0]) // 2), int(max_span_s * 0.5e9)
        keep = (t >= mid - half) & (t <= mid + half)
        t, g = t[keep], g[keep]
    finest = 2.0 / rate
    cands = [c for c in cands if c >= finest * (1 - 1e-9)] or [cands[0]]
    tried, sig = [], []
    for c in cands:
        try:
            _, d = fit_gyro_spline(t, g, dt_ns=int(round(c * 1e9)), iterations=4, tol=1e-7)
        except UnobservableError:
            continue  # too short for this spacing
        n, k = d["num_samples"], d["num_knots"]
        dof = 3 * n - 3 * k
        if dof <= 0:
            continue
        tried.append(c)
        sig.append(d["rms_rad_s"] * (3 * n / dof) ** 0.5)
    if not tried:
        raise UnobservableError(f"knot spacing: {span:.3f} s of gyro data is too short for any candidate spacing "
                                f"{cands}", {"span_s": span})
    floor = min(sig)
    dt = next(c for c, s in zip(tried, sig) if s <= tolerance * floor)
    return KnotSpacingChoice(dt, tried, sig, finest, white_sigma_rad_s)
