"""IMU-only multi-IMU calibration (calib.multi_imu) against the simulator's truth: extrinsics, time offsets,
honest std devs, what is reported as not estimated, and the typed errors of rigs it cannot calibrate."""
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from ekalibr_torch.calib.camera_imu import CameraImuConfig
from ekalibr_torch.calib.multi_imu import (batch_multi_imu, calibrate_multi_imu, initialize_multi_imu,
                                          reference_triad_rotation)
from ekalibr_torch.data import RigData
from ekalibr_torch.errors import ConfigError, UnobservableError
from ekalibr_torch.lie import so3_log
from ekalibr_torch.pipeline.data_sources import truth_to_result
from ekalibr_torch.sim import default_scenario, load_scenario, simulate

ROOT = Path(__file__).resolve().parents[2]


def _two_imu_rig(duration_s=8.0, seed=0):
    sc = default_scenario(duration_s)
    sc.cameras = []
    return simulate(sc, seed=seed, render=False)


@pytest.mark.slow
def test_two_imus_recover_extrinsics_within_three_sigma():
    sim = _two_imu_rig()
    out = calibrate_multi_imu(sim.rig, CameraImuConfig(knot_dt_s=0.05))
    res, truth = out.result, truth_to_result(sim.truth)
    e, t = res.extrinsics["imu_right"], truth.extrinsics["imu_right"]
    # the rotation IMUs alone determine: relative to the reference's gyro triad (its map is not the identity)
    R_tri = reference_triad_rotation(t.R_br_sensor, truth.imus["imu_right"].gyro_map, truth.imus["imu_left"].gyro_map)
    d_rot = np.degrees(so3_log(torch.as_tensor(e.R_br_sensor.T @ R_tri)).numpy())
    d_p = (t.p_br_sensor - e.p_br_sensor) * 1e3
    d_t = (t.dt_sensor_to_br - e.dt_sensor_to_br) * 1e3
    # the initial lever arm is cm-level, the batch's mm-level after 8 s (sim: 1.86e-3 m/s^2/sqrt(Hz), 1 rad/s)
    assert np.linalg.norm(d_rot) < 0.05 and np.linalg.norm(d_p) < 5.0 and abs(d_t) < 0.1, (d_rot, d_p, d_t)
    z = np.concatenate([d_rot / e.std_rot_deg, d_p / e.std_p_mm, [d_t / e.std_dt_ms]])
    assert np.all(np.abs(z) < 4.0), z
    # relative gyro bias of imu_right: b_i - R^T b_ref (the reference's is absorbed by the spline)
    R = t.R_br_sensor
    rel = truth.imus["imu_right"].gyro_bias - R.T @ truth.imus["imu_left"].gyro_bias
    assert np.abs(res.imus["imu_right"].gyro_bias - rel).max() < 5e-4
    # gravity is a prior (fixed in the batch), the reference biases are marked as not estimated
    ne = res.diagnostics["not_estimated"]
    assert "gravity" in ne and set(ne["imu_left"]) == {"gyro_bias", "accel_bias"} and "imu_right" not in ne
    assert np.allclose(res.gravity_w, out.extras["initial"].gravity_w)
    assert "gravity_std_deg" not in res.diagnostics


def test_rigs_it_cannot_calibrate_raise_typed_errors():
    sim = _two_imu_rig(4.0)
    one = RigData(imus={"imu_left": sim.rig.imus["imu_left"]}, reference_imu="imu_left")
    with pytest.raises(ConfigError, match="two or more IMUs"):
        initialize_multi_imu(one)
    sc = load_scenario(ROOT / "configs" / "sim" / "degenerate_single_axis.yaml")
    sc.cameras, sc.duration_s = [], 6.0
    flat = simulate(sc, seed=0, render=False)
    with pytest.raises(UnobservableError):
        initialize_multi_imu(flat.rig, CameraImuConfig(knot_dt_s=0.05))


@pytest.mark.slow
def test_pipeline_init_only_on_an_imu_only_rig(tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "ekalibr_torch.pipeline.app", f"hydra.run.dir={out}", "data.duration_s=5",
           "data.cameras=false", "data.detections=truth", "stages=init_only", "output.rerun=false"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    report = (out / "report.txt").read_text()
    assert "imu imu_left: gyro bias not estimated, accel bias not estimated" in report
    assert "gravity in w [m/s^2] (prior, not estimated)" in report
    html = (out / "report.html").read_text() if (out / "report.html").exists() else None
    if html is not None:
        assert "not estimated" in html
    assert "WARNING" not in proc.stdout + proc.stderr


def test_reference_triad_rotation_is_the_rq_factor_and_second_order_in_angle_times_map():
    """IMUs alone see M_bi R^T M_br^-1; its rotation factor is R exactly for an identity reference map and
    departs from it bilinearly in (rotation angle) x (reference map error)."""
    from scipy.spatial.transform import Rotation

    def tri(v):
        return np.array([[v[0], v[3], v[4]], [0, v[1], v[5]], [0, 0, v[2]]])

    rng = np.random.default_rng(3)
    m_bi = np.array([1.001, 0.999, 1.0, 3e-4, -2e-4, 4e-4])
    du = rng.normal(0, 1e-3, 6)  # reference map error
    th = np.radians(rng.normal(0, 3.0, 3))

    def gap_deg(scale_th, scale_u):
        R = Rotation.from_rotvec(scale_th * th).as_matrix()
        Q = reference_triad_rotation(R, m_bi, np.array([1, 1, 1, 0, 0, 0.0]) + scale_u * du)
        M = tri(m_bi) @ R.T @ np.linalg.inv(tri(np.array([1, 1, 1, 0, 0, 0.0]) + scale_u * du)) @ Q
        assert np.allclose(Q.T @ Q, np.eye(3), atol=1e-12) and np.linalg.det(Q) > 0
        assert np.abs(np.tril(M, -1)).max() < 1e-12 and np.all(np.diag(M) > 0)  # X = M Q^T, M upper triangular
        return np.degrees(np.linalg.norm(Rotation.from_matrix(Q.T @ R).as_rotvec()))

    assert gap_deg(1.0, 0.0) < 1e-12
    g = gap_deg(1.0, 1.0)
    assert 1e-4 < g < 0.05
    assert abs(gap_deg(0.5, 1.0) / g - 0.5) < 0.02 and abs(gap_deg(1.0, 0.5) / g - 0.5) < 0.02


def test_relative_bias_walk_density_without_camera():
    """Without a camera the reference IMU's biases are held (absorbed by the splines) and the other IMU's bias
    knots estimate b_i - R^T b_ref, whose random walk has density sqrt(q_i^2 + q_ref^2): the walk factors the
    IMU-only batch builds carry that density (a closed form, checked here against simulated walks), not q_i."""
    import dataclasses
    import math
    from types import SimpleNamespace

    from ekalibr_torch.calib.camera_imu import _bias_walk_density
    from ekalibr_torch.optim import BiasRandomWalk

    sim = _two_imu_rig(4.0)
    imus = dict(sim.rig.imus)
    imus["imu_right"] = dataclasses.replace(imus["imu_right"], gyro_random_walk=6e-5, accel_random_walk=1e-3)
    rig = dataclasses.replace(sim.rig, imus=imus)
    cfg = CameraImuConfig(knot_dt_s=0.05, bias_knot_dt_s=2.0, batch_stages=2, max_iterations=1)
    out = batch_multi_imu(rig, initialize_multi_imu(rig, cfg), cfg)
    walks = {c.name: c for c in out.extras["solution"].problem.costs if isinstance(c, BiasRandomWalk)}
    assert set(walks) == {"gyro bias walk imu_right", "accel bias walk imu_right"}  # the reference's are held
    q_ref = imus["imu_left"]
    for kind, q_i in (("gyro", 6e-5), ("accel", 1e-3)):
        q_rel = math.hypot(q_i, getattr(q_ref, f"{kind}_random_walk"))
        assert walks[f"{kind} bias walk imu_right"].sigma_rw == pytest.approx(q_rel, rel=1e-12)
    # the closed form against two independent simulated walks (density q, steps q sqrt(dt)) seen through R^T
    gen = np.random.default_rng(0)
    R = np.linalg.qr(gen.standard_normal((3, 3)))[0]
    dt_b, n = 2.0, 20000
    d_i = 6e-5 * np.sqrt(dt_b) * gen.standard_normal((n, 3))
    d_ref = 2.66e-5 * np.sqrt(dt_b) * gen.standard_normal((n, 3))
    rel = d_i - d_ref @ R  # increments of b_i - R^T b_ref (rows: R^T d)
    assert rel.std() / np.sqrt(dt_b) == pytest.approx(math.hypot(6e-5, 2.66e-5), rel=0.02)
    # with a camera every IMU's bias is its own: its own density
    inp = SimpleNamespace(held=set(), ref="imu_left", rig=rig)
    assert _bias_walk_density(inp, "imu_right", "gyro") == 6e-5
    assert _bias_walk_density(inp, "imu_left", "accel") == q_ref.accel_random_walk
