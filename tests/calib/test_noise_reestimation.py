"""Noise re-estimation of the camera-IMU batch (variance components): a sensor group configured with a wrong
noise sigma is found from its residuals, and the reported std devs then match those of a solve that was given
the true sigma; with re-estimation off, the std devs of camera-dominated parameters come out too small."""
import numpy as np
import pytest
import torch

from ekalibr_torch.calib.camera_imu import CameraImuConfig, batch_optimize, initialize, noise_factors
from ekalibr_torch.sim import default_scenario, simulate

NOISE_PX = 0.2


@pytest.fixture(scope="module")
def sim():
    sc = default_scenario(6.0)
    sc.detection_noise_px = NOISE_PX
    res = simulate(sc, seed=4, render=False)
    return res, {n: c.model for n, c in res.truth.cameras.items()}, sc.board.spacing / sc.board.radius_rate


def _run(sim, sigma_px, rounds):
    res, cams, radius = sim
    torch.manual_seed(0)
    # the inverse-Hessian std devs scale with the configured sigmas (the HAC default does not: tests/optim/
    # test_sandwich.py); they show what the re-estimation does to the weighting
    cfg = CameraImuConfig(batch_stages=1, camera_sigma_px=sigma_px, circle_radius_m=radius,
                          noise_reestimation_rounds=rounds, covariance="hessian")
    return batch_optimize(res.rig, cams, initialize(res.rig, cams, cfg), cfg)


@pytest.mark.slow
def test_wrong_camera_noise_is_reestimated_and_std_devs_follow(sim):
    right = _run(sim, NOISE_PX, 0)
    wrong = _run(sim, NOISE_PX / 4, 2)      # configured 4x too small
    naive = _run(sim, NOISE_PX / 4, 0)
    scale = wrong.result.diagnostics["noise_scale"]
    for c in ("cam_left", "cam_right"):
        # the simulator's detection noise is 0.2 px: the factor must come out near 4 (the circle-centre model
        # and the spline leave a little extra misfit, so allow 15 %)
        assert 3.4 < scale[f"reprojection {c}"] < 4.6, scale
        st = wrong.result.residual_stats[f"reprojection {c}"]
        assert abs(st["rms"] - NOISE_PX) < 0.04 and st["noise_factor"] == pytest.approx(scale[f"reprojection {c}"], rel=1e-3)
    for n in ("imu_left", "imu_right"):  # the IMU noise was right: its factors stay near 1
        assert 0.8 < scale[f"gyro {n}"] < 1.25 and 0.8 < scale[f"accel {n}"] < 1.25, scale
    for c in ("cam_left", "cam_right"):
        s_right = np.asarray(right.result.extrinsics[c].std_p_mm)
        s_wrong = np.asarray(wrong.result.extrinsics[c].std_p_mm)
        s_naive = np.asarray(naive.result.extrinsics[c].std_p_mm)
        np.testing.assert_allclose(s_wrong, s_right, rtol=0.15)
        # overconfident without re-estimation (the lever arm also rests on the IMUs, so less than the factor 4)
        assert (s_naive < s_right).all() and (s_naive / s_right).mean() < 0.9, (s_naive, s_right)
        # and the estimate itself is that of the correctly weighted solve
        dp = np.linalg.norm(np.asarray(wrong.result.extrinsics[c].p_br_sensor) - np.asarray(right.result.extrinsics[c].p_br_sensor))
        assert dp * 1e3 < 2 * float(np.linalg.norm(s_right)), dp


def test_noise_factors_stop_inside_tolerance():
    from types import SimpleNamespace

    # robust chi^2 per dof 1.1^2 and 0.95^2: within 20 % -> nothing to do
    st = {"gyro a": SimpleNamespace(count=100, dim=3, cost=0.5 * 300 * 1.21),
          "reprojection c": SimpleNamespace(count=50, dim=2, cost=0.5 * 100 * 0.9025),
          "so3 regularisation": SimpleNamespace(count=10, dim=3, cost=1e9)}
    sig = {"gyro a": 0.01, "reprojection c": 0.5}
    assert noise_factors(st, sig) == {}
    st["gyro a"] = SimpleNamespace(count=100, dim=3, cost=0.5 * 300 * 49.0)
    f = noise_factors(st, sig)
    # by default a sigma is never lowered below its configured value (docs/pipeline.md, "Noise re-estimation")
    assert f["gyro a"] == pytest.approx(7.0) and f["reprojection c"] == pytest.approx(1.0)
    assert noise_factors(st, sig, lower=True)["reprojection c"] == pytest.approx(0.95)
    assert "so3 regularisation" not in f


def test_noise_factors_never_raise_a_weight_above_the_configured_one():
    from types import SimpleNamespace

    # the camera's residuals are 1/7 of its configured sigma (event front end: errors absorbed by the trajectory)
    st = {"reprojection c": SimpleNamespace(count=5000, dim=2, cost=0.5 * 10000 / 49.0),
          "gyro a": SimpleNamespace(count=6000, dim=3, cost=0.5 * 18000 * 4.0)}
    sig = {"reprojection c": 0.2, "gyro a": 0.01}
    f = noise_factors(st, sig)
    assert f["reprojection c"] == pytest.approx(1.0) and f["gyro a"] == pytest.approx(2.0)
    assert noise_factors(st, sig, lower=True)["reprojection c"] == pytest.approx(1.0 / 7.0)
    # a sigma raised in an earlier round may come back down, but not below the configured value
    st["gyro a"] = SimpleNamespace(count=6000, dim=3, cost=0.5 * 18000 * 0.25)
    assert noise_factors(st, sig, scale={"gyro a": 2.0})["gyro a"] == pytest.approx(0.5)
    assert noise_factors(st, sig, scale={"gyro a": 1.5})["gyro a"] == pytest.approx(1.0 / 1.5)
    st["reprojection c"] = SimpleNamespace(count=5000, dim=2, cost=0.5 * 10000)
    assert noise_factors(st, sig, scale={"gyro a": 1.0}) == {}
