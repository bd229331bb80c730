"""Knot spacing from the gyro misfit: smooth motion keeps eKalibr's 0.05 s, fast motion content gets a finer
grid whose misfit is the gyro's white noise (the closed-form floor); grids under 2 samples per knot are not tried."""
import numpy as np
import pytest

from ekalibr_torch.calib.knot_spacing import select_knot_spacing
from ekalibr_torch.errors import ConfigError

RATE, DUR, SIGMA = 200.0, 12.0, 2.4e-3  # Hz, s, rad/s per sample (EuRoC's ADIS16448: 1.7e-4 x sqrt(200))


def _gyro(freqs_hz, amp=1.0, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(int(DUR * RATE)) / RATE
    w = np.zeros((t.size, 3))
    for k in range(3):
        for f in freqs_hz:
            w[:, k] += amp / len(freqs_hz) * np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi))
    return (t * 1e9).astype(np.int64) + 10**9, w + rng.normal(scale=SIGMA, size=w.shape)


def test_smooth_motion_keeps_the_coarsest_spacing():
    t, w = _gyro([0.2, 0.5, 1.1])
    ch = select_knot_spacing(t, w)
    assert ch.dt_s == pytest.approx(0.05)
    # every candidate fits down to the white noise (dof-corrected), within 5 %
    np.testing.assert_allclose(ch.sigma_rad_s, SIGMA, rtol=0.05)
    assert ch.finest_allowed_s == pytest.approx(2 / RATE)


def test_fast_motion_gets_a_finer_grid_at_the_noise_floor():
    t, w = _gyro([0.5, 4.0, 7.0])
    ch = select_knot_spacing(t, w)
    assert ch.dt_s < 0.05
    i = ch.candidates_s.index(ch.dt_s)
    # the chosen grid's misfit is near the white noise, the coarser ones are clearly above it
    assert ch.sigma_rad_s[i] < 1.25 * SIGMA * 1.05
    assert all(s > 1.25 * min(ch.sigma_rad_s) for s in ch.sigma_rad_s[:i])
    assert ch.as_dict()["knot_dt_s"] == round(ch.dt_s, 6)
    # a 50 Hz IMU: nothing under 2 samples per knot (0.04 s) is tried
    t50, w50 = t[::4], w[::4]
    ch50 = select_knot_spacing(t50, w50)
    assert min(ch50.candidates_s) >= 0.04 - 1e-12 and ch50.finest_allowed_s == pytest.approx(0.04, rel=1e-3)


def test_bad_settings_are_refused():
    t, w = _gyro([0.5])
    with pytest.raises(ConfigError, match="tolerance"):
        select_knot_spacing(t, w, tolerance=1.0)
    with pytest.raises(ConfigError, match="positive"):
        select_knot_spacing(t, w, candidates_s=(0.05, -0.01))
    with pytest.raises(ConfigError, match="gyro"):
        select_knot_spacing(t, w[:, :2])


@pytest.mark.slow
def test_auto_setting_through_the_camera_imu_config():
    from ekalibr_torch.calib.camera_imu import CameraImuConfig, initialize
    from ekalibr_torch.sim import default_scenario, simulate

    assert CameraImuConfig.from_mapping({"batch": {"knot_dt_s": "auto"}}).knot_dt_s == "auto"
    assert CameraImuConfig.from_mapping({"batch": {"knot_dt_s": 0.02}}).knot_dt_s == 0.02
    for bad in ("fast", -0.01, 0):
        with pytest.raises(ConfigError, match="knot_dt_s"):
            CameraImuConfig.from_mapping({"batch": {"knot_dt_s": bad}})
    sc = default_scenario(5.0)
    res = simulate(sc, seed=2, render=False)
    cams = {n: c.model for n, c in res.truth.cameras.items()}
    init = initialize(res.rig, cams, CameraImuConfig(knot_dt_s="auto"))
    ks = init.result.diagnostics["knot_spacing"]
    # the simulator's motion is smooth (harmonics below 1 Hz): eKalibr's 0.05 s follows it to the gyro noise
    assert ks["knot_dt_s"] == pytest.approx(0.05) and init.estimate.spline.dt_ns == 50_000_000
    imu = sc.imus[0]
    np.testing.assert_allclose(ks["gyro_misfit_rad_s"], imu.gyro_noise_density * imu.rate_hz ** 0.5, rtol=0.1)
