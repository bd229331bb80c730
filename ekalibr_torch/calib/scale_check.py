"""Units and scale of an IMU against a camera's board poses, before any calibration is estimated.

Two numbers that a wrong setting changes by a large factor and a right one leaves at 1:

* ``gyro_ratio`` = |gyro| / |camera angular velocity from PnP| (rotation-invariant, so no extrinsic is needed):
  1 for rad/s, 57.3 for a gyroscope in deg/s read as rad/s.
* ``board_scale`` s = true camera acceleration / acceleration of the PnP positions: 1 when the board's
  ``spacing`` is right, 0.1 when it is ten times too large (PnP positions scale with the board).

The board scale comes from an exact identity, so smoothing cannot bias it. For three poses t0 < t1 < t2 the
second divided difference D2[x] = 2 x[t0, t1, t2] equals the average of x'' under the hat kernel M on [t0, t2]
(unit integral). With p_w_c = p_w_i + R_w_i p_i_c (camera centre from the IMU's) and the accelerometer's
specific force f = R_w_i^T (a_w_i - g_w):

    Y := int M(t) R_w_i(t) f(t) dt = s D2[p_w_c^pnp] - D2[R_w_i] p_i_c - g_w,

linear in s, the lever arm p_i_c (3) and gravity g_w (3), solved by least squares over all triplets. R_w_i(t) =
R_w_c(t) R_c_i at the IMU samples (rotations interpolated between poses); R_c_i from the angular velocities
(Kabsch), the time offset from the cross-correlation of the angular speeds. Frames: w board, c camera, i IMU.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ekalibr_torch.lie import so3_exp, so3_log


@dataclass
class ScaleCheck:
    """Result of :func:`check_imu_camera_scales` (all dimensionless unless said).

    gyro_ratio: |gyro| / |camera angular velocity| (1 expected). board_scale, board_scale_std: s and its 1 sigma
    (1 expected). gravity_norm: |g_w| of the fit [m/s^2] (the accelerometer's g). dt_s: time offset used, t_imu =
    t_cam + dt; rate_correlation: correlation of the angular speeds at that offset. n_pairs, n_triplets: samples behind the two numbers. accel_excitation: RMS of the dynamic part of
    the camera acceleration [m/s^2, at the configured board scale].
    """

    gyro_ratio: float
    board_scale: float
    board_scale_std: float
    gravity_norm: float
    dt_s: float
    rate_correlation: float
    n_pairs: int
    n_triplets: int
    accel_excitation: float

    def as_dict(self) -> dict:
        return {k: (round(v, 6) if isinstance(v, float) else v) for k, v in self.__dict__.items()}


def _interval_means(t_imu: np.ndarray, x: np.ndarray, ta: np.ndarray, tb: np.ndarray) -> np.ndarray:
    """Mean of x over each [ta, tb] (trapezoid integral of the IMU samples, linear interpolation at the ends)."""
    cum = np.concatenate([np.zeros((1, x.shape[1])), np.cumsum(0.5 * (x[1:] + x[:-1]) * np.diff(t_imu)[:, None], 0)])

    def integral(t):
        i = np.clip(np.searchsorted(t_imu, t) - 1, 0, len(t_imu) - 2)
        h = (t - t_imu[i])[:, None]
        # integral up to t_imu[i] plus the trapezoid from t_imu[i] to t with x interpolated linearly
        slope = (x[i + 1] - x[i]) / np.diff(t_imu)[i][:, None]
        return cum[i] + x[i] * h + 0.5 * slope * h * h

    return (integral(tb) - integral(ta)) / (tb - ta)[:, None]


def _best_lag(t_mid: np.ndarray, w_cam: np.ndarray, t_imu: np.ndarray, gyro: np.ndarray, ta, tb, max_lag_s: float,
              step_s: float = 0.002) -> float:
    """(time offset t_imu = t_cam + dt maximising the correlation of the angular speeds, that correlation)."""
    best, best_c = 0.0, -np.inf
    a = np.linalg.norm(w_cam, axis=1)
    a = a - a.mean()
    for dt in np.arange(-max_lag_s, max_lag_s + 1e-12, step_s):
        ok = (ta + dt >= t_imu[0]) & (tb + dt <= t_imu[-1])
        if ok.sum() < 10:
            continue
        b = np.linalg.norm(_interval_means(t_imu, gyro, ta[ok] + dt, tb[ok] + dt), axis=1)
        aa = a[ok] - a[ok].mean()
        b = b - b.mean()
        c = float(aa @ b / (np.linalg.norm(aa) * np.linalg.norm(b) + 1e-300))
        if c > best_c:
            best, best_c = float(dt), c
    return best, best_c


def _slerp(t_q: np.ndarray, t: np.ndarray, R: torch.Tensor) -> np.ndarray:
    """Rotations R (P, 3, 3) at stamps t (P,) interpolated (geodesically) at t_q (inside [t0, t_{P-1}])."""
    i = np.clip(np.searchsorted(t, t_q) - 1, 0, len(t) - 2)
    u = torch.as_tensor((t_q - t[i]) / (t[i + 1] - t[i]), dtype=R.dtype)
    Ri = R[i]
    d = so3_log(Ri.transpose(-1, -2) @ R[i + 1])
    return (Ri @ so3_exp(d * u[:, None])).numpy()


def check_imu_camera_scales(imu_t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray, poses,
                            max_gap_s: float = 0.1, half_width_s: float = 0.2, max_lag_s: float = 0.3,
                            pair_dt_s: float = 0.1, max_triplets: int = 300, n_blocks: int = 8) -> ScaleCheck:
    """Gyroscope units and board scale of one IMU against one camera's board poses (module docstring).

    Args:
        imu_t_ns: (N,) int64 IMU stamps; gyro (N, 3) as read [rad/s expected]; accel (N, 3) [m/s^2].
        poses: align.CameraPoses of the camera (t_ns (P,), R_w_c (P, 3, 3), p_w_c (P, 3) in the board frame).
        max_gap_s: consecutive poses further apart do not form a pair (the board was lost in between).
        half_width_s: triplet half width for the second differences (longer: less PnP noise, less resolution).
        max_lag_s: searched range of the camera-IMU time offset.
        pair_dt_s: baseline of the pose pairs whose relative rotation gives the camera's angular velocity.
        max_triplets: at most this many triplets (evenly spread) enter the board-scale fit.
        n_blocks: contiguous blocks of triplets of the jackknife that gives ``board_scale_std``.
    Returns:
        ScaleCheck; ``board_scale`` is nan when fewer than 10 triplets exist.
    """
    t_imu = (np.asarray(imu_t_ns, np.int64) - int(imu_t_ns[0])) * 1e-9
    t0 = int(imu_t_ns[0])
    tc = (poses.t_ns.numpy().astype(np.int64) - t0) * 1e-9
    R_w_c = poses.R_w_c.detach().double().cpu()
    p_w_c = poses.p_w_c.detach().double().cpu().numpy()
    gyro = np.asarray(gyro, np.float64)
    accel = np.asarray(accel, np.float64)
    # --- angular velocities over pose pairs ~pair_dt_s apart (camera frame; PnP rotation noise divided by the
    # baseline) vs the mean gyro over the same interval
    gap_ok = np.concatenate([[0], np.cumsum(np.diff(tc) > max_gap_s)])  # segment id of every pose
    jb = np.clip(np.searchsorted(tc, tc + pair_dt_s), 0, len(tc) - 1)
    keep = (np.abs(tc[jb] - tc - pair_dt_s) < 0.5 * pair_dt_s) & (gap_ok[jb] == gap_ok) & (jb > np.arange(len(tc)))
    ia, ib = np.nonzero(keep)[0], jb[keep]
    ta, tb = tc[ia], tc[ib]
    w_c = so3_log(R_w_c[ia].transpose(-1, -2) @ R_w_c[ib]).numpy() / (tb - ta)[:, None]
    dt, corr = _best_lag(0.5 * (ta + tb), w_c, t_imu, gyro, ta, tb, max_lag_s)
    ok = (ta + dt >= t_imu[0]) & (tb + dt <= t_imu[-1])
    w_i = _interval_means(t_imu, gyro, ta[ok] + dt, tb[ok] + dt)
    w_c = w_c[ok]
    from ekalibr_torch.align._gyro import kabsch

    # omega_c = R_c_i omega_i / ratio (Kabsch is scale-free); the noisy camera side is the regressand, so the
    # ratio is not biased by the PnP noise (a regression on the noisy side would shrink it)
    R_c_i = kabsch(torch.as_tensor(w_i), torch.as_tensor(w_c)).numpy()
    w_ir = w_i @ R_c_i.T
    ratio = float((w_ir * w_ir).sum() / max(float((w_c * w_ir).sum()), 1e-300))
    # --- triplets (t0, t1, t2) around every pose with poses near t1 -+ half_width_s
    rows_a, rows_y, rows_l = [], [], []
    stride = max(1, int(np.ceil(len(tc) / max_triplets)))  # neighbouring triplets overlap: a subset suffices
    for k in range(0, len(tc), stride):
        j0 = int(np.argmin(np.abs(tc - (tc[k] - half_width_s))))
        j2 = int(np.argmin(np.abs(tc - (tc[k] + half_width_s))))
        if not (j0 < k < j2) or abs(tc[j0] - (tc[k] - half_width_s)) > 0.5 * half_width_s or \
                abs(tc[j2] - (tc[k] + half_width_s)) > 0.5 * half_width_s:
            continue
        if np.any(np.diff(tc[j0:j2 + 1]) > max_gap_s):  # the rotations are interpolated between these poses
            continue
        a, b, c = tc[j0], tc[k], tc[j2]
        if a + dt < t_imu[0] or c + dt > t_imu[-1]:
            continue

        def d2(x0, x1, x2):
            return 2.0 * ((x2 - x1) / (c - b) - (x1 - x0) / (b - a)) / (c - a)

        sel = np.nonzero((t_imu >= a + dt) & (t_imu <= c + dt))[0]
        if len(sel) < 4:
            continue
        tq = t_imu[sel] - dt
        m = np.where(tq <= b, (tq - a) / (b - a), (c - tq) / (c - b)).clip(0, None)
        wts = m / m.sum()
        R_w_i = _slerp(tq, tc[j0:j2 + 1], R_w_c[j0:j2 + 1]) @ R_c_i
        rows_y.append(np.einsum("n,nij,nj->i", wts, R_w_i, accel[sel]))
        rows_a.append(d2(p_w_c[j0], p_w_c[k], p_w_c[j2]))
        Rk = [R_w_c[j].numpy() @ R_c_i for j in (j0, k, j2)]
        rows_l.append(d2(*Rk))
    n = len(rows_y)
    if n < 10:
        return ScaleCheck(ratio, float("nan"), float("nan"), float("nan"), dt, corr, int(ok.sum()), n, float("nan"))
    A_p = np.stack(rows_a)  # (n, 3) PnP accelerations (noisy: PnP's lateral position noise is large)
    Y = np.stack(rows_y)  # (n, 3) accelerometer side (precise)
    L = np.stack(rows_l)  # (n, 3, 3)
    # the noisy PnP side is the regressand: A_p = u Y + L q + c with u = 1/s, q = u p_i_c, c = u g_w (linear)
    J = np.zeros((n, 3, 7))
    J[:, :, 0] = Y
    J[:, :, 1:4] = L
    J[:, :, 4:7] = np.eye(3)
    Jf, Af = J.reshape(-1, 7), A_p.reshape(-1)
    x, *_ = np.linalg.lstsq(Jf, Af, rcond=None)
    u = float(x[0])
    s = 1.0 / u if u != 0 else float("inf")
    # 1 sigma of s by a delete-one-block jackknife over contiguous blocks of triplets: honest about the residuals'
    # time correlation (motion the kernels do not share, interpolated rotations) as well as the PnP noise
    blocks = np.array_split(np.arange(n), n_blocks)
    us = []
    for b in blocks:
        keep = np.ones(n, bool)
        keep[b] = False
        xb, *_ = np.linalg.lstsq(J[keep].reshape(-1, 7), A_p[keep].reshape(-1), rcond=None)
        us.append(float(xb[0]))
    us = np.asarray(us)
    u_std = float(np.sqrt((len(us) - 1) / len(us) * np.sum((us - us.mean()) ** 2)))
    s_std = u_std * s * s  # delta method
    excitation = float(np.sqrt(np.mean(np.sum((A_p - A_p.mean(0)) ** 2, axis=1))))
    return ScaleCheck(ratio, s, s_std, float(np.linalg.norm(x[4:7]) * abs(s)), dt, corr, int(ok.sum()), n, excitation)
