"""Observability diagnostics: the most limiting parameter of each estimate (conditional covariance and canonical
correlation against independent constructions) and the IMU excitation summary (against closed forms and the
simulator's designed motion)."""
import numpy as np
import pytest
import torch

from ekalibr_torch.calib.observability import format_limits, imu_excitation, parameter_limits
from ekalibr_torch.errors import ShapeError


def _random_spd(rng, n):
    a = rng.normal(size=(n, n))
    return a @ a.T + n * np.eye(n)


def test_conditional_std_equals_the_information_route():
    rng = np.random.default_rng(0)
    S = _random_spd(rng, 8)
    blocks = {"gravity": (0, 2), "accel_bias a": (2, 3), "p_br_cj c": (5, 3)}
    lims = {d.name: d for d in parameter_limits(S, blocks)}
    assert set(lims) == {"gravity", "p_br_cj c"}  # only calibration parameters are targets
    for name, lim in lims.items():
        o, d = blocks[name]
        ob, db = blocks[lim.limited_by]
        # independent route: information of the joint (A, B) marginal, A-block inverted = Cov(A | B)
        idx = list(range(o, o + d)) + list(range(ob, ob + db))
        info = np.linalg.inv(S[np.ix_(idx, idx)])
        cond = np.linalg.inv(info[:d, :d])
        scale = 180 / np.pi if name == "gravity" else 1e3
        np.testing.assert_allclose(lim.std_if_known, np.sqrt(np.diag(cond)) * scale, rtol=1e-10)
        np.testing.assert_allclose(lim.std, np.sqrt(np.diag(S)[o:o + d]) * scale, rtol=1e-12)
        # the reported partner is the one whose knowledge shrinks the target the most
        for other, (oo, do) in blocks.items():
            if other in (name, lim.limited_by):
                continue
            idx2 = list(range(o, o + d)) + list(range(oo, oo + do))
            c2 = np.linalg.inv(np.linalg.inv(S[np.ix_(idx2, idx2)])[:d, :d])
            assert np.trace(c2) >= np.trace(cond) - 1e-12


def test_canonical_correlation_of_a_constructed_pair():
    # x_B = diag(rho) x_A + sqrt(1 - rho^2) e in whitened coordinates (canonical correlations rho), then mixed by
    # arbitrary invertible maps inside each block (canonical correlations are invariant to them), plus a third
    # independent block that must not be picked
    rng = np.random.default_rng(3)
    rho = np.array([0.97, 0.4])
    C = np.eye(6)
    C[0, 2] = C[2, 0] = rho[0]
    C[1, 3] = C[3, 1] = rho[1]
    T = np.zeros((6, 6))
    T[:2, :2] = rng.normal(size=(2, 2)) + 2 * np.eye(2)
    T[2:4, 2:4] = rng.normal(size=(2, 2)) + 2 * np.eye(2)
    T[4:, 4:] = np.diag([3.0, 0.5])
    S = T @ C @ T.T
    lim = parameter_limits(S, {"R_br_cj c": (0, 2), "accel_bias a": (2, 2), "gyro_map a": (4, 2)})[0]
    assert lim.limited_by == "accel_bias a"
    assert lim.correlation == pytest.approx(0.97, abs=1e-9)
    # along the first canonical direction the variance drops by 1 - rho^2: the conditional covariance has
    # determinant det(S_AA) (1 - 0.97^2)(1 - 0.4^2)
    o = np.deg2rad(lim.std_if_known)  # back to tangent units (only the diagonal is reported: check the trace)
    assert o.shape == (2,)
    S_aa = S[:2, :2]
    K = S[:2, 2:4] @ np.linalg.inv(S[2:4, 2:4])
    cond = S_aa - K @ S[2:4, :2]
    assert np.linalg.det(cond) == pytest.approx(np.linalg.det(S_aa) * (1 - 0.97 ** 2) * (1 - 0.4 ** 2), rel=1e-9)
    np.testing.assert_allclose(o, np.sqrt(np.diag(cond)), rtol=1e-9)


def test_parameter_limits_rejects_bad_shapes():
    with pytest.raises(ShapeError, match="square"):
        parameter_limits(np.ones((3, 2)), {"gravity": (0, 2)})
    with pytest.raises(ShapeError, match="outside"):
        parameter_limits(np.eye(3), {"gravity": (2, 2)})


def test_imu_excitation_of_a_tilting_imu():
    # gravity direction in the IMU frame swings about x by theta(t) = A sin(2 pi f t) (slow: period 20 s),
    # so the angular rate about x is theta'(t); closed forms: rate RMS = A 2 pi f / sqrt 2, tilt RMS = A / sqrt 2
    rate, dur, A, f = 200.0, 40.0, np.radians(30.0), 0.05
    t = np.arange(int(dur * rate)) / rate
    th = A * np.sin(2 * np.pi * f * t)
    gyro = np.stack([A * 2 * np.pi * f * np.cos(2 * np.pi * f * t), np.zeros_like(t), np.zeros_like(t)], 1)
    accel = 9.81 * np.stack([np.zeros_like(t), np.sin(th), np.cos(th)], 1)
    accel += np.random.default_rng(0).normal(scale=0.5, size=accel.shape)  # kinematic jitter, averaged out
    e = imu_excitation((t * 1e9).astype(np.int64), gyro, accel)
    assert e["duration_s"] == pytest.approx(dur - 1 / rate, abs=1e-6)
    assert e["angular_rate_rms_rad_s"][0] == pytest.approx(A * 2 * np.pi * f / np.sqrt(2), rel=0.01)
    assert e["angular_rate_rms_rad_s"][1] == 0.0
    # the 1 s moving average attenuates a 20 s sine by sinc(f w) = 0.996; the mean direction is the z axis
    assert e["tilt_rms_deg"] == pytest.approx(np.degrees(A) / np.sqrt(2), rel=0.01)
    assert e["tilt_max_deg"] == pytest.approx(30.0, rel=0.01)
    with pytest.raises(ShapeError, match="N, 3"):
        imu_excitation(np.arange(5), np.zeros((5, 2)), np.zeros((5, 3)))


@pytest.mark.slow
def test_batch_reports_limits_and_excitation():
    from ekalibr_torch.calib.camera_imu import CameraImuConfig, batch_optimize, initialize
    from ekalibr_torch.calib.report import format_report
    from ekalibr_torch.sim import default_scenario, simulate

    sc = default_scenario(5.0)
    sc.detection_noise_px = 0.2
    res = simulate(sc, seed=1, render=False)
    cams = {n: c.model for n, c in res.truth.cameras.items()}
    torch.manual_seed(0)
    cfg = CameraImuConfig(batch_stages=2, camera_sigma_px=0.2, noise_reestimation_rounds=0)
    out = batch_optimize(res.rig, cams, initialize(res.rig, cams, cfg), cfg)
    diag = out.result.diagnostics
    lims = {d["parameter"]: d for d in diag["limits"]}
    g = lims["gravity"]
    # the reported gravity std is the marginal one printed elsewhere
    assert np.linalg.norm(g["std"]) == pytest.approx(np.linalg.norm(diag["gravity_std_deg"]), rel=1e-3)
    # the default rig barely tilts (a few degrees): the accelerometer biases are what limits gravity
    assert g["limited_by"].startswith("accel_bias") and g["correlation"] > 0.8, g
    assert np.linalg.norm(g["std_if_known"]) < 0.6 * np.linalg.norm(g["std"])
    for c in ("cam_left", "cam_right"):
        assert f"p_br_cj {c}" in lims and f"dt_cj_to_br {c}" in lims
    # excitation against the simulator's design: 1 rad/s RMS of a rigid body, tilt of a few degrees
    for n in ("imu_left", "imu_right"):
        e = diag["excitation"][n]
        assert e["angular_rate_rms_total_rad_s"] == pytest.approx(sc.trajectory.angular_rate_rms, rel=0.15)
        assert 1.0 < e["tilt_rms_deg"] < 15.0
    text = format_report(out.result)
    assert "what limits each estimate" in text and "excitation" in text
    assert any(line.strip().startswith("gravity") and "accel_bias" in line for line in text.splitlines())
    assert format_limits([], None) == []
