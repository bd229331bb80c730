"""What limits each calibrated parameter, and how much the recording excited the IMUs.

Two diagnostics for the report, both computed after the batch solve:

* :func:`parameter_limits`: for each calibration parameter (extrinsic rotation / translation / time offset,
  gravity), the *other* parameter whose uncertainty costs it the most. From the border covariance
  Sigma (tangent coordinates), for a target block A and a candidate block B:

      Sigma_A|B = Sigma_AA - Sigma_AB Sigma_BB^-1 Sigma_BA     (the covariance of A if B were known)

  The candidate with the smallest trace of Sigma_A|B is reported, with the largest canonical correlation
  between the two blocks (the square root of the largest eigenvalue of
  Sigma_AA^-1 Sigma_AB Sigma_BB^-1 Sigma_BA, in [0, 1]). "gravity: 0.026 deg, 0.93 correlated with
  accel_bias imu_left, 0.006 deg if that were known" tells a user to rotate the rig more, not to buy a better
  IMU. Knots are marginalised already (the border covariance is the Schur complement).
* :func:`imu_excitation`: angular-rate RMS per IMU axis and the spread of the low-passed specific-force
  direction in the IMU frame (the "tilt" range that separates accelerometer biases from gravity).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ekalibr_torch.errors import ShapeError


@dataclass
class ParameterLimit:
    """One target parameter and the parameter that limits it most.

    name: the variable's name ("gravity", "p_br_cj cam_left", ...). unit: of ``std`` and ``std_if_known``.
    std: (dof,) marginal standard deviation. limited_by: name of the most limiting other variable (None if
    the target is the only free one). correlation: largest canonical correlation with it, in [0, 1].
    std_if_known: (dof,) standard deviation if ``limited_by`` were known exactly.
    """

    name: str
    unit: str
    std: np.ndarray
    limited_by: str | None
    correlation: float
    std_if_known: np.ndarray

    def as_dict(self) -> dict:
        return {"parameter": self.name, "unit": self.unit, "std": np.round(self.std, 6).tolist(),
                "limited_by": self.limited_by, "correlation": round(float(self.correlation), 4),
                "std_if_known": np.round(self.std_if_known, 6).tolist()}


# target prefixes -> (unit, factor from tangent units: rad, m, s)
_TARGET_UNITS = {"R_": ("deg", 180.0 / np.pi), "p_": ("mm", 1e3), "dt_": ("ms", 1e3), "gravity": ("deg", 180.0 / np.pi)}


def _unit_of(name: str):
    for prefix, unit in _TARGET_UNITS.items():
        if name.startswith(prefix):
            return unit
    return None


def parameter_limits(matrix, blocks: dict, targets=None) -> list[ParameterLimit]:
    """The most limiting other parameter of every target parameter.

    Args:
        matrix: (n, n) covariance of the free border variables (tangent coordinates: rad, m, s, ...).
        blocks: {name: (offset, dof)} of every variable in ``matrix``.
        targets: names to analyse (default: the calibration parameters, i.e. names starting with "R_", "p_",
            "dt_" or "gravity").
    Returns:
        One :class:`ParameterLimit` per target, in the order of ``blocks``.
    Raises:
        ShapeError: ``matrix`` is not square, or a block lies outside it.
    """
    S = np.asarray(matrix.detach().cpu().numpy() if isinstance(matrix, torch.Tensor) else matrix, dtype=np.float64)
    if S.ndim != 2 or S.shape[0] != S.shape[1]:
        raise ShapeError(f"parameter_limits: covariance must be square, got shape {S.shape}")
    n = S.shape[0]
    for name, (o, d) in blocks.items():
        if o < 0 or d < 1 or o + d > n:
            raise ShapeError(f"parameter_limits: block {name!r} ({o}, {d}) outside the {n}x{n} covariance")
    if targets is None:
        targets = [k for k in blocks if _unit_of(k) is not None]
    out = []
    idx = {k: np.arange(o, o + d) for k, (o, d) in blocks.items()}
    for name in targets:
        unit, scale = _unit_of(name) or ("", 1.0)
        a = idx[name]
        S_aa = S[np.ix_(a, a)]
        std = np.sqrt(np.clip(np.diag(S_aa), 0.0, None))
        best, best_tr, best_rho, best_cond = None, np.inf, 0.0, S_aa
        for other, b in idx.items():
            if other == name:
                continue
            S_ab, S_bb = S[np.ix_(a, b)], S[np.ix_(b, b)]
            # pseudo-inverse: a block may be (nearly) singular, e.g. a parameter pinned by a tight prior
            K = S_ab @ np.linalg.pinv(S_bb, rcond=1e-12, hermitian=True)
            cond = S_aa - K @ S_ab.T
            tr = float(np.trace(cond))
            if tr < best_tr:
                M = np.linalg.pinv(S_aa, rcond=1e-12, hermitian=True) @ K @ S_ab.T
                rho = float(np.sqrt(np.clip(np.max(np.real(np.linalg.eigvals(M))), 0.0, 1.0)))
                best, best_tr, best_rho, best_cond = other, tr, rho, cond
        std_known = np.sqrt(np.clip(np.diag(best_cond), 0.0, None))
        out.append(ParameterLimit(name, unit, std * scale, best, best_rho, std_known * scale))
    return out


def covariance_blocks(cov) -> dict:
    """{variable name: (offset, dof)} of an :class:`ekalibr_torch.optim.Covariance`."""
    return {v.name: (int(cov.offsets[v]), int(v.dof)) for v in cov.variables}


def imu_excitation(t_ns, gyro, accel, window_s: float = 1.0) -> dict:
    """How much an IMU recording excites the calibration.

    Args:
        t_ns: (N,) int64 sample stamps, ns (increasing). gyro: (N, 3) rad/s. accel: (N, 3) m/s^2 (specific force).
        window_s: low-pass window of the specific force, s (averages out the kinematic acceleration).
    Returns:
        {"duration_s", "angular_rate_rms_rad_s": [x, y, z] (per IMU axis), "angular_rate_rms_total_rad_s",
        "tilt_rms_deg": RMS angle between the low-passed specific-force direction and its mean,
        "tilt_max_deg"}. A small tilt (the rig kept nearly the same attitude) leaves accelerometer biases and
        the gravity direction correlated; a small rate on an axis leaves rotations about it weakly determined.
    Raises:
        ShapeError: mismatched or too short inputs.
    """
    t = np.asarray(t_ns, dtype=np.int64).reshape(-1)
    g = np.asarray(gyro, dtype=np.float64)
    a = np.asarray(accel, dtype=np.float64)
    if g.shape != (t.shape[0], 3) or a.shape != (t.shape[0], 3):
        raise ShapeError(f"imu_excitation: expected (N,) stamps with (N, 3) gyro and accel, got {t.shape}, "
                         f"{g.shape}, {a.shape}")
    if t.shape[0] < 2:
        raise ShapeError(f"imu_excitation: need >= 2 samples, got {t.shape[0]}")
    dur = float(t[-1] - t[0]) * 1e-9
    rate = (t.shape[0] - 1) / dur if dur > 0 else 1.0
    w = max(1, min(t.shape[0], int(round(window_s * rate))))
    # moving average by cumulative sums (valid part only): the kinematic acceleration of hand-held motion
    # averages out over ~1 s, what remains is the gravity direction in the IMU frame
    c = np.cumsum(np.vstack([np.zeros((1, 3)), a]), axis=0)
    lp = (c[w:] - c[:-w]) / w
    norm = np.linalg.norm(lp, axis=1)
    lp = lp[norm > 1e-9] / norm[norm > 1e-9, None]
    if lp.shape[0]:
        m = lp.mean(0)
        m = m / max(np.linalg.norm(m), 1e-12)
        ang = np.degrees(np.arccos(np.clip(lp @ m, -1.0, 1.0)))
        tilt_rms, tilt_max = float(np.sqrt(np.mean(ang ** 2))), float(ang.max())
    else:
        tilt_rms = tilt_max = 0.0
    w_rms = np.sqrt(np.mean((g - g.mean(0)) ** 2, axis=0))
    return {"duration_s": round(dur, 3), "angular_rate_rms_rad_s": np.round(w_rms, 4).tolist(),
            "angular_rate_rms_total_rad_s": round(float(np.linalg.norm(w_rms)), 4),
            "tilt_rms_deg": round(tilt_rms, 2), "tilt_max_deg": round(tilt_max, 2)}


def format_limits(limits: list[dict], excitation: dict | None = None) -> list[str]:
    """Report lines for the diagnostics ``limits`` (list of :meth:`ParameterLimit.as_dict`) and ``excitation``."""
    lines = []
    if excitation:
        lines.append("excitation (per IMU; tilt = spread of the gravity direction in the IMU frame: a small tilt "
                     "leaves accelerometer biases and gravity correlated)")
        for name, e in excitation.items():
            r = e["angular_rate_rms_rad_s"]
            lines.append(f"  {name}: {e['duration_s']:.1f} s, angular rate RMS [{r[0]:.2f}, {r[1]:.2f}, {r[2]:.2f}] rad/s, "
                         f"tilt RMS {e['tilt_rms_deg']:.1f} deg (max {e['tilt_max_deg']:.1f})")
    if limits:
        lines.append("what limits each estimate (the other parameter whose uncertainty costs it the most; "
                     "correlation = largest canonical correlation)")
        for d in limits:
            s = float(np.linalg.norm(d["std"]))
            k = float(np.linalg.norm(d["std_if_known"]))
            if d["limited_by"] is None:
                lines.append(f"  {d['parameter']:<24} {s:.4g} {d['unit']} (the only free parameter)")
                continue
            lines.append(f"  {d['parameter']:<24} {s:.4g} {d['unit']}: {d['correlation']:.2f} correlated with "
                         f"{d['limited_by']}; {k:.4g} {d['unit']} if that were known")
    return lines
