"""IMU synthesis: RK4 integration of noise-free readings reproduces the ground truth; noise statistics."""
import numpy as np
import pytest
import torch

from ekalibr_torch.sim import ImuSpec, Scenario, TrajectorySpec, simulate
from ekalibr_torch.spline.rn import RnSpline
from ekalibr_torch.spline.so3 import SO3Spline


def _quat_mul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def _quat_to_R(q):
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _R_to_quat(R):
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return np.array([w, x, y, z])


@pytest.mark.slow
def test_rk4_integration_of_noise_free_imu_reproduces_the_ground_truth_pose():
    rate = 2000.0
    sc = Scenario(name="rk4", duration_s=5.0, imus=[ImuSpec(name="imu", rate_hz=rate, add_noise=False)],
                  trajectory=TrajectorySpec(angular_rate_rms=1.0, acceleration_rms=2.0))
    res = simulate(sc, seed=7)
    imu = res.rig.imus["imu"]
    truth = res.truth
    assert isinstance(truth.so3_spline, SO3Spline) and isinstance(truth.pos_spline, RnSpline)
    assert truth.so3_spline.dt_ns <= 10_000_000
    g = truth.gravity_w
    t = imu.t_ns * 1e-9
    R_gt, p_gt = truth.pose_w_br(imu.t_ns)
    with torch.no_grad():
        v0 = truth.pos_spline.evaluate(torch.as_tensor(imu.t_ns[:1]), derivative=1).numpy()[0]
    w, f = imu.gyro, imu.accel
    assert np.abs(w).max() > 0.5 and np.abs(f - f.mean(0)).max() > 1.0  # it really moves

    def deriv(q, v, wk, fk):
        dq = 0.5 * _quat_mul(q, np.array([0.0, *wk]))
        return dq, _quat_to_R(q) @ fk + g, v

    q = _R_to_quat(R_gt[0])
    v = v0.copy()
    p = p_gt[0].copy()
    H = 2.0 / rate
    n_steps = (len(t) - 1) // 2
    for k in range(n_steps):
        i = 2 * k
        w0, wm, w1 = w[i], w[i + 1], w[i + 2]
        f0, fm, f1 = f[i], f[i + 1], f[i + 2]
        k1 = deriv(q, v, w0, f0)
        k2 = deriv(q + 0.5 * H * k1[0], v + 0.5 * H * k1[1], wm, fm)
        k3 = deriv(q + 0.5 * H * k2[0], v + 0.5 * H * k2[1], wm, fm)
        k4 = deriv(q + H * k3[0], v + H * k3[1], w1, f1)
        q = q + H / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        q /= np.linalg.norm(q)
        p = p + H / 6 * (k1[2] + 2 * k2[2] + 2 * k3[2] + k4[2])
        v = v + H / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
    i_end = 2 * n_steps
    assert t[i_end] - t[0] >= 4.99
    dR = _quat_to_R(q).T @ R_gt[i_end]
    rot_err = np.linalg.norm([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]]) / 2  # sin(angle)
    pos_err = np.linalg.norm(p - p_gt[i_end])
    assert rot_err < 1e-6, rot_err
    assert pos_err < 1e-5, pos_err


def _oadev(y: np.ndarray, rate: float, tau: float) -> np.ndarray:
    """Overlapping Allan deviation per column of rate samples y (N, 3) at averaging time tau."""
    m = int(round(tau * rate))
    theta = np.concatenate([np.zeros((1, y.shape[1])), np.cumsum(y, axis=0)]) / rate
    d = theta[2 * m:] - 2 * theta[m:-m] + theta[:-2 * m]
    return np.sqrt((d ** 2).sum(0) / (2 * tau ** 2 * d.shape[0]))


def test_static_noise_matches_configured_densities():
    sg, sa = 1.87e-4, 1.86e-3
    spec = ImuSpec(name="imu", rate_hz=200.0, gyro_noise_density=sg, accel_noise_density=sa,
                   gyro_random_walk=0.0, accel_random_walk=0.0, gyro_bias=(1e-3, -2e-3, 3e-3))
    sc = Scenario(name="allan", duration_s=1000.0, imus=[spec], trajectory=TrajectorySpec(mode="static"))
    res = simulate(sc, seed=11)
    imu = res.rig.imus["imu"]
    assert len(imu) == 200_001
    ad_g = _oadev(imu.gyro, 200.0, 1.0)
    ad_a = _oadev(imu.accel, 200.0, 1.0)
    # the estimator's own spread at tau = 1 s over 1000 s is ~1.8% per axis: pool the three axes for the 5%
    # check (~1%), and bound every axis more loosely
    assert abs(np.sqrt((ad_g ** 2).mean()) / sg - 1) < 0.05, ad_g / sg
    assert abs(np.sqrt((ad_a ** 2).mean()) / sa - 1) < 0.05, ad_a / sa
    assert np.all(np.abs(ad_g / sg - 1) < 0.08) and np.all(np.abs(ad_a / sa - 1) < 0.08)
    # discrete standard deviation = density * sqrt(rate); the static mean is bias and -R^T g
    assert np.allclose(imu.gyro.std(0), sg * np.sqrt(200.0), rtol=0.02)
    assert np.allclose(imu.gyro.mean(0), spec.gyro_bias, atol=5 * sg * np.sqrt(200.0) / np.sqrt(len(imu)))
    R, _ = res.truth.pose_w_br(imu.t_ns[:1])
    assert np.allclose(imu.accel.mean(0), -R[0].T @ res.truth.gravity_w, atol=1e-3)


def test_bias_random_walk_statistics():
    spec = ImuSpec(name="imu", rate_hz=100.0, gyro_random_walk=1e-3, accel_random_walk=1e-2)
    sc = Scenario(name="rw", duration_s=100.0, imus=[spec], trajectory=TrajectorySpec(mode="static"))
    res = simulate(sc, seed=5)
    b = res.truth.imus["imu"].gyro_bias
    inc = np.diff(b, axis=0)
    assert np.allclose(inc.std(), 1e-3 * np.sqrt(1 / 100.0), rtol=0.03)
    assert np.allclose(b[0], spec.gyro_bias)
