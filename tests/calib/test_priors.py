"""Spatiotemporal priors (eKalibr spat-temp-priori.yaml): parsing, refusals, and their effect on the batch
solve (fixed relative to the reference IMU; 1e4 soft factors between other sensors)."""
import numpy as np
import pytest
import torch

from ekalibr_torch.calib.camera_imu import CameraImuConfig, batch_optimize, initialize
from ekalibr_torch.calib.priors import SpatTempPrior, check_priors, read_spat_temp_priori
from ekalibr_torch.errors import ConfigError
from ekalibr_torch.lie import so3_exp

PRIORI = """
SpatialTemporalPriori:
  SO3_Sen1ToSen2:
    - key: {first: cam_left, second: imu_left}
      value: {qx: 0.0, qy: 0.0, qz: 0.0, qw: 1.0}
  POS_Sen1InSen2:
    - key: {first: cam_left, second: imu_left}
      value: {r0c0: 0.01, r1c0: -0.02, r2c0: 0.03}
  TO_Sen1ToSen2:
    - key: {first: cam_right, second: cam_left}
      value: -0.02
"""


def test_read_priors(tmp_path):
    f = tmp_path / "spat-temp-priori.yaml"
    f.write_text(PRIORI)
    pr = read_spat_temp_priori(f)
    kinds = {(p.kind, p.first, p.second) for p in pr}
    assert kinds == {("rotation", "cam_left", "imu_left"), ("position", "cam_left", "imu_left"),
                     ("time_offset", "cam_right", "cam_left")}
    rot = next(p for p in pr if p.kind == "rotation")
    np.testing.assert_allclose(rot.value, np.eye(3), atol=1e-15)
    pos = next(p for p in pr if p.kind == "position")
    np.testing.assert_allclose(pos.value, [0.01, -0.02, 0.03])


def test_bad_priors(tmp_path):
    f = tmp_path / "p.yaml"
    f.write_text(PRIORI + """    - key: {first: cam_left, second: cam_right}
      value: 0.02
""")
    with pytest.raises(ConfigError, match="ambiguous"):
        read_spat_temp_priori(f)
    f.write_text(PRIORI.replace("qw: 1.0", "qw: 2.0"))
    with pytest.raises(ConfigError, match="quaternion norm"):
        read_spat_temp_priori(f)
    f.write_text(PRIORI.replace("r2c0: 0.03", "r3c0: 0.03"))
    with pytest.raises(ConfigError, match=r"POS_Sen1InSen2\[0\].*r0c0"):
        read_spat_temp_priori(f)
    with pytest.raises(ConfigError, match="is not a file"):
        read_spat_temp_priori(tmp_path / "missing.yaml")
    f.write_text(PRIORI)
    pr = read_spat_temp_priori(f)
    with pytest.raises(ConfigError, match="'cam_right' is not in the rig"):
        check_priors(pr, ["imu_left", "cam_left"], "imu_left")
    with pytest.raises(ConfigError, match="reference IMU"):
        check_priors([SpatTempPrior("time_offset", "imu_left", "cam_left", 0.0)], ["imu_left", "cam_left"], "imu_left")


@pytest.fixture(scope="module")
def short_sim():
    from ekalibr_torch.sim import default_scenario, simulate

    sc = default_scenario(6.0)
    sc.detection_noise_px = 0.2
    return simulate(sc, seed=1, render=False)


@pytest.mark.slow
def test_priors_in_batch(short_sim):
    sim = short_sim
    cams = {n: c.model for n, c in sim.truth.cameras.items()}
    R_prior = so3_exp(torch.tensor([0.01, -0.02, 0.005], dtype=torch.float64)).numpy()
    p_prior = np.array([0.0, 0.0, 0.02])
    dt_rel = 0.0123  # deliberately not the truth (0.020): the soft prior must win at weight 1e4
    priors = (SpatTempPrior("rotation", "cam_left", "imu_left", R_prior),
              SpatTempPrior("position", "cam_left", "imu_left", p_prior),
              SpatTempPrior("time_offset", "cam_right", "cam_left", dt_rel))
    cfg = CameraImuConfig(batch_stages=1, camera_sigma_px=0.2, max_iterations=15, priors=priors)
    init = initialize(sim.rig, cams, cfg)
    out = batch_optimize(sim.rig, cams, init, cfg)
    ex = out.result.extrinsics
    # relative to the reference IMU: set to the prior and held fixed (no std reported)
    np.testing.assert_allclose(ex["cam_left"].R_br_sensor, R_prior, atol=1e-12)
    np.testing.assert_allclose(ex["cam_left"].p_br_sensor, p_prior, atol=1e-12)
    assert ex["cam_left"].std_rot_deg is None and ex["cam_left"].std_p_mm is None
    # soft PT prior between the cameras (sigma 1e-4 s): it pulls dt_right - dt_left towards the prior, but
    # the data (sigma ~0.03 ms) dominate, as in eKalibr
    cfg0 = CameraImuConfig(batch_stages=1, camera_sigma_px=0.2, max_iterations=15, priors=priors[:2])
    ex0 = batch_optimize(sim.rig, cams, init, cfg0).result.extrinsics
    rel = ex["cam_right"].dt_sensor_to_br - ex["cam_left"].dt_sensor_to_br
    rel0 = ex0["cam_right"].dt_sensor_to_br - ex0["cam_left"].dt_sensor_to_br
    assert 2e-5 < (rel - rel0) / np.sign(dt_rel - rel0) < abs(dt_rel - rel0) / 2, (rel0, rel)


def test_prior_residuals_vanish_at_the_stated_relation():
    """PR / PP / PT are zero exactly when sensor 1 sits at the prior relative to sensor 2 (independent
    composition T_br_s1 = T_br_s2 T_s2_s1), and grow with a perturbation."""
    from ekalibr_torch.calib.priors import position_prior_residual, rotation_prior_residual, time_prior_residual

    d = torch.float64
    R2 = so3_exp(torch.tensor([0.3, -0.2, 0.1], dtype=d))
    p2 = torch.tensor([0.05, 0.01, -0.02], dtype=d)
    R21 = so3_exp(torch.tensor([-0.1, 0.05, 0.2], dtype=d))
    p21 = torch.tensor([0.01, -0.03, 0.04], dtype=d)
    R1, p1 = R2 @ R21, p2 + R2 @ p21
    assert float(rotation_prior_residual(R1, R2, prior=R21, w=1.0).abs().max()) < 1e-12
    assert float(position_prior_residual(R2, p1, p2, prior=p21, w=1.0).abs().max()) < 1e-12
    assert float(time_prior_residual(torch.tensor(0.013, dtype=d), torch.tensor(0.004, dtype=d),
                                     prior=torch.tensor(0.009, dtype=d), w=1.0).abs().max()) < 1e-12
    r = rotation_prior_residual(so3_exp(torch.tensor([0.0, 0.0, 1e-3], dtype=d)) @ R1, R2, prior=R21, w=1.0)
    assert abs(float(r.norm()) - 1e-3) < 1e-9

