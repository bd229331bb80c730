"""IMU synthesis from the ground-truth splines through the library's IMU model.

Readings are ``predict_gyro`` / ``predict_accel`` (ekalibr_torch.sensors.imu: extrinsics, time offset,
scale/misalignment maps, accelerometer-to-gyroscope rotation) with zero bias, plus

* the bias: b(t_k) = b_0 + sum_{i<k} sigma_rw sqrt(dt) n_i (random walk from the continuous density), and
* white noise: sigma_d n_k with sigma_d = density * sqrt(rate) (Kalibr's discretisation),

with n standard normal. The Allan deviation of the white part at tau is density / sqrt(tau).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ekalibr_torch.data.imu import ImuSamples
from ekalibr_torch.sensors.imu import ImuIntrinsics, predict_accel, predict_gyro
from ekalibr_torch.sim._config import ImuSpec
from ekalibr_torch.sim._geometry import quat_wxyz_to_matrix_np


@dataclass
class ImuTruth:
    """Ground truth of one IMU.

    Attributes:
        R_br_bi, p_br_bi, dt_bi_to_br: extrinsics and time offset (t_br = t_bi + dt).
        intrinsics: ImuIntrinsics with the *initial* biases, maps and R_g_a (what eKalibr estimates).
        t_ns: (N,) sample stamps on the IMU clock.
        gyro_bias, accel_bias: (N, 3) bias at every sample (random walk), rad/s and m/s^2.
        gyro_true, accel_true: (N, 3) noise-free, bias-free model readings.
    """

    R_br_bi: np.ndarray
    p_br_bi: np.ndarray
    dt_bi_to_br: float
    intrinsics: ImuIntrinsics
    t_ns: np.ndarray
    gyro_bias: np.ndarray
    accel_bias: np.ndarray
    gyro_true: np.ndarray
    accel_true: np.ndarray


def imu_intrinsics(spec: ImuSpec, with_bias: bool = True) -> ImuIntrinsics:
    z = np.zeros(3)
    return ImuIntrinsics(
        gyro_bias=torch.as_tensor(np.asarray(spec.gyro_bias, dtype=np.float64) if with_bias else z),
        accel_bias=torch.as_tensor(np.asarray(spec.accel_bias, dtype=np.float64) if with_bias else z),
        gyro_map=torch.as_tensor(np.asarray(spec.gyro_map, dtype=np.float64)),
        accel_map=torch.as_tensor(np.asarray(spec.accel_map, dtype=np.float64)),
        R_g_a=torch.as_tensor(quat_wxyz_to_matrix_np(spec.q_g_a_wxyz)),
    )


def imu_stamps(spec: ImuSpec, t0_s: float, duration_s: float) -> np.ndarray:
    """Regular stamps (int64 ns) on the IMU clock covering [t0, t0 + duration]."""
    n = int(np.floor(duration_s * spec.rate_hz + 1e-9)) + 1
    return np.rint((t0_s + np.arange(n) / float(spec.rate_hz)) * 1e9).astype(np.int64)


def synthesize_imu(spec: ImuSpec, so3, pos, gravity_w, t_ns: np.ndarray, rng: np.random.Generator,
                   chunk: int = 40_000) -> tuple[ImuSamples, ImuTruth]:
    """Gyro and accel readings of one IMU at stamps ``t_ns`` (IMU clock) from the splines (R_w_br, p_w_br).

    Queries go to the splines in chunks of ``chunk`` (< 50k keeps the spline kernels eager: the library
    torch.compiles its kernels for larger batches, which costs minutes on a small machine).
    """
    R_br_bi = quat_wxyz_to_matrix_np(spec.q_br_bi_wxyz)
    p_br_bi = np.asarray(spec.p_br_bi, dtype=np.float64)
    intr0 = imu_intrinsics(spec, with_bias=False)
    g = torch.as_tensor(np.asarray(gravity_w, dtype=np.float64))
    gy, ac = [], []
    with torch.no_grad():
        for i in range(0, len(t_ns), chunk):
            t = torch.as_tensor(t_ns[i:i + chunk])
            gy.append(predict_gyro(so3, t, torch.as_tensor(R_br_bi), float(spec.dt_bi_to_br), intr0).numpy())
            ac.append(predict_accel(so3, pos, t, g, torch.as_tensor(R_br_bi), torch.as_tensor(p_br_bi),
                                    float(spec.dt_bi_to_br), intr0).numpy())
    gyro_true = np.concatenate(gy) if gy else np.zeros((0, 3))
    accel_true = np.concatenate(ac) if ac else np.zeros((0, 3))
    n = len(t_ns)
    dt = 1.0 / float(spec.rate_hz)
    bg0 = np.asarray(spec.gyro_bias, dtype=np.float64)
    ba0 = np.asarray(spec.accel_bias, dtype=np.float64)
    # draw every random number even when noise is off, so that switching noise keeps the other streams equal
    n_bg = rng.standard_normal((n, 3))
    n_ba = rng.standard_normal((n, 3))
    w_g = rng.standard_normal((n, 3))
    w_a = rng.standard_normal((n, 3))
    if spec.add_noise:
        steps_g = np.concatenate([np.zeros((1, 3)), n_bg[:-1]]) * (spec.gyro_random_walk * np.sqrt(dt))
        steps_a = np.concatenate([np.zeros((1, 3)), n_ba[:-1]]) * (spec.accel_random_walk * np.sqrt(dt))
        gyro_bias = bg0 + np.cumsum(steps_g, axis=0)
        accel_bias = ba0 + np.cumsum(steps_a, axis=0)
        white_g = w_g * (spec.gyro_noise_density * np.sqrt(spec.rate_hz))
        white_a = w_a * (spec.accel_noise_density * np.sqrt(spec.rate_hz))
    else:
        gyro_bias = np.broadcast_to(bg0, (n, 3)).copy()
        accel_bias = np.broadcast_to(ba0, (n, 3)).copy()
        white_g = white_a = 0.0
    gyro = gyro_true + gyro_bias + white_g
    accel = accel_true + accel_bias + white_a
    samples = ImuSamples(t_ns, gyro, accel, spec.name, spec.gyro_noise_density, spec.accel_noise_density,
                         spec.gyro_random_walk, spec.accel_random_walk)
    truth = ImuTruth(R_br_bi, p_br_bi, float(spec.dt_bi_to_br), imu_intrinsics(spec), t_ns, gyro_bias, accel_bias,
                     gyro_true, accel_true)
    return samples, truth
