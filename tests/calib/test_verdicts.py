"""Observability verdicts: canonical correlation against a closed form, the bounds, exports written as the
prior, and the verdicts of the batch on short simulations of each degenerate motion (configs/sim/degenerate_*)
and of planar vehicle motion, against what the motion leaves undetermined."""
from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import torch
import yaml

from ekalibr_torch.calib.unobservable import (ObservabilityBounds, canonical_correlation, observability_verdicts,
                                          weak_imu_maps)
from ekalibr_torch.data.result import CalibrationResult, Extrinsic, exportable
from ekalibr_torch.errors import ConfigError

ROOT = Path(__file__).resolve().parents[2]


def test_canonical_correlation_matches_the_closed_form():
    # two scalar blocks: the canonical correlation is |Pearson correlation|
    S = np.array([[4.0, -1.8], [-1.8, 1.0]])
    assert canonical_correlation(S, np.array([0]), np.array([1])) == pytest.approx(0.9, abs=1e-12)
    # block a = (x1, x2) independent, b = x1 + noise: the largest is corr(x1, b)
    rng = np.random.default_rng(0)
    x = rng.normal(size=(200000, 3))
    b = x[:, 0] + 0.5 * x[:, 2]
    Z = np.column_stack([x[:, 0], x[:, 1], b])
    S = np.cov(Z.T)
    expected = 1.0 / math.sqrt(1.25)
    assert canonical_correlation(S, np.array([0, 1]), np.array([2])) == pytest.approx(expected, abs=5e-3)


def _blocks(*names_dofs):
    out, o = {}, 0
    for n, d in names_dofs:
        out[n] = (o, d)
        o += d
    return out, o


def test_bounds_and_correlations_give_verdicts():
    blocks, n = _blocks(("p_br_bi imu1", 3), ("dt_bi_to_br imu1", 1), ("gravity", 2), ("accel_bias imu0", 3),
                        ("p_br_cj cam0", 3), ("p_br_cj cam1", 3))
    S = np.eye(n) * 1e-8
    S[0, 0] = 0.2 ** 2  # lever arm x: 20 cm 1-sigma
    S[3, 3] = 0.004 ** 2  # time offset 4 ms: inside 5 ms
    # gravity x (0.2 deg, inside the 1 deg bound) and accel bias x 0.999 correlated
    S[4, 4], S[6, 6] = math.radians(0.2) ** 2, 1e-6
    S[4, 6] = S[6, 4] = 0.999 * math.sqrt(S[4, 4] * 1e-6)
    # the two cameras' lever arms co-vary (shared reference): not a verdict
    S[9, 12] = S[12, 9] = 0.9999e-8
    v = {x.parameter: x for x in observability_verdicts(S, blocks)}
    assert set(v) == {"p_br_bi imu1", "gravity"}
    # a 1 mm lever arm 0.995 correlated with another kind is determined (its std includes the correlation)
    S[9, 9], S[6, 6] = 1e-6, 1e-6
    S[9, 6] = S[6, 9] = 0.995e-6
    S[4, 6] = S[6, 4] = 0.0
    assert "p_br_cj cam0" not in {x.parameter for x in observability_verdicts(S, blocks)}
    assert v["p_br_bi imu1"].kind == "lever_arm" and "exceeds the bound 0.1 m" in v["p_br_bi imu1"].reason
    assert v["gravity"].correlated_with == "accel_bias imu0" and v["gravity"].correlation > 0.99
    assert "tilt" in v["gravity"].fix
    tight = ObservabilityBounds(time_offset_ms=3.0)
    assert "dt_bi_to_br imu1" in {x.parameter for x in observability_verdicts(S, blocks, tight)}
    with pytest.raises(ConfigError, match="lever_arm_m"):
        ObservabilityBounds(lever_arm_m=-1)
    with pytest.raises(ConfigError, match="unknown keys"):
        ObservabilityBounds.from_mapping({"lever_arm": 0.1})


def test_weak_imu_maps():
    blocks, n = _blocks(("gyro_map imu0", 6), ("R_br_cj cam0", 3), ("accel_map imu0", 6))
    S = np.eye(n) * 1e-8
    S[0, 0] = 0.05 ** 2  # a 5 % scale std
    S[9, 9] = 1e-6
    S[9, 6] = S[6, 9] = 0.995 * math.sqrt(1e-6 * 1e-8)  # accel map correlated with the camera rotation
    weak = weak_imu_maps(S, blocks)
    assert set(weak) == {"gyro_map imu0", "accel_map imu0"}


def test_exports_write_the_prior_with_a_comment(tmp_path):
    from ekalibr_torch.io.calib_files import read_ekalibr_param, write_ekalibr_param, write_kalibr_camchain
    from ekalibr_torch.data.result import CameraCalibration, ImuCalibration

    cam = CameraCalibration(346, 260, np.array([300.0, 300, 173, 130]), np.zeros(5))
    res = CalibrationResult("imu0", {"imu0": Extrinsic(), "cam0": Extrinsic(np.eye(3), [1.5, 0.2, -0.3], 0.02)},
                            {"cam0": cam}, {"imu0": ImuCalibration()}, gravity_w=np.array([0.0, 0.0, -9.81]))
    res.diagnostics["unobservable"] = [{"parameter": "p_br_cj cam0", "kind": "lever_arm", "reason": "1-sigma 1.3 m",
                                        "fix": "rotate the rig", "prior": [0.0, 0.0, 0.0]}]
    out, lines = exportable(res)
    assert np.allclose(out.extrinsics["cam0"].p_br_sensor, 0) and np.allclose(res.extrinsics["cam0"].p_br_sensor, [1.5, 0.2, -0.3])
    assert out.extrinsics["cam0"].dt_sensor_to_br == pytest.approx(0.02)  # determined parameters stay
    f = write_ekalibr_param(res, tmp_path / "ekalibr_param.yaml")
    text = f.read_text()
    assert "# UNOBSERVABLE" in text and "p_br_cj cam0" in text and "rotate the rig" in text
    back = read_ekalibr_param(f, reference="imu0")
    assert np.allclose(back.extrinsics["cam0"].p_br_sensor, 0)
    assert yaml.safe_load(text)["Unobservable"][0]["parameter"] == "p_br_cj cam0"
    chain = write_kalibr_camchain(res, tmp_path / "camchain.yaml").read_text()
    assert "# UNOBSERVABLE" in chain
    T = np.array(yaml.safe_load(chain)["cam0"]["T_cam_imu"])
    assert np.allclose(T[:3, 3], 0)
    # the downstream exporters hand on the prior too, and say why
    from ekalibr_torch.io.export import ExportWarning, export

    with pytest.warns(ExportWarning, match="p_br_cj cam0"):
        files = export(res, tmp_path / "openvins", "openvins")
    imucam = next(f for f in files if f.name == "kalibr_imucam_chain.yaml")
    fs = cv2.FileStorage(str(imucam), cv2.FILE_STORAGE_READ)
    rows = fs.getNode("cam0").getNode("T_imu_cam")
    T_imu_cam = np.array([[rows.at(i).at(k).real() for k in range(4)] for i in range(4)])
    fs.release()
    assert np.allclose(T_imu_cam[:3, 3], 0) and np.isclose(T_imu_cam[3, 3], 1)


# ------------------------------------------------------------------------------------ degenerate motions
class _VehicleDesign:
    """Planar vehicle motion: yaw about the gravity axis and translation in the horizontal plane, the rig
    tilted by 7 deg (a car on a slope), no roll or pitch rate."""

    def __init__(self, sc, rng):
        from ekalibr_torch.sim._trajectory import TrajectoryDesign, _look_at

        self._base = TrajectoryDesign(sc, rng)
        self.tr, self.t_rec0, self.duration = self._base.tr, self._base.t_rec0, self._base.duration
        c = self._base.center
        self.p0 = c + np.array([0.0, 0.0, -float(sc.trajectory.distance_m)])
        R0 = _look_at(self.p0[None], c[None])[0]
        tilt = math.radians(7.0)
        Rx = np.array([[1, 0, 0], [0, math.cos(tilt), -math.sin(tilt)], [0, math.sin(tilt), math.cos(tilt)]])
        self.R0 = R0 @ Rx
        g = np.asarray(sc.gravity_w, dtype=np.float64)
        self.up = g / np.linalg.norm(g)
        h1 = np.cross(self.up, [0.0, 0.0, 1.0])
        self.h1 = h1 / np.linalg.norm(h1)
        self.h2 = np.cross(self.up, self.h1)

    def pose(self, t):
        from ekalibr_torch.sim._geometry import rotvec_to_matrix_np

        t = np.asarray(t, dtype=np.float64)
        yaw = 0.08 * np.sin(2 * np.pi * 0.5 * t) + 0.05 * np.sin(2 * np.pi * 0.9 * t + 1.0)
        R = rotvec_to_matrix_np(yaw[:, None] * self.up[None]) @ self.R0
        p = (self.p0 + 0.12 * np.sin(2 * np.pi * 0.4 * t)[:, None] * self.h1
             + 0.08 * np.sin(2 * np.pi * 0.7 * t + 0.5)[:, None] * self.h2)
        return R, p

    def stats(self):
        return {}


# motion -> parameters that must be UNOBSERVABLE (a subset of what is flagged) and that must not be flagged.
# near static: nothing rotates or accelerates, so every rotation, offset, the camera lever arm and gravity
# (the accelerometer sees one attitude) are open; the IMU-IMU lever arm stays just inside 10 cm from the
# residual wobble. Constant velocity: no rotation at all. Single axis: the camera rotation about the axis and
# the lever arm along it are open, and gravity keeps one direction in the IMU frames. Planar vehicle: yaw
# about gravity leaves gravity in the IMU frame fixed (confounded with the accelerometer biases) and the
# camera lever arm along the yaw axis open. Pure rotation about every axis determines the rotations.
_OPEN = {"R_br_cj cam_left", "p_br_cj cam_left", "dt_cj_to_br cam_left", "gravity"}
_EXPECT = {
    "near_static": (_OPEN | {"R_br_bi imu_right", "dt_bi_to_br imu_right"}, set()),
    "constant_velocity": (_OPEN | {"R_br_bi imu_right", "dt_bi_to_br imu_right"}, set()),
    "single_axis": ({"R_br_cj cam_left", "p_br_cj cam_left", "gravity"}, set()),
    "pure_rotation": (set(), {"R_br_bi imu_right", "R_br_cj cam_left"}),
    "vehicle": ({"p_br_cj cam_left", "gravity"}, {"R_br_bi imu_right"}),
}


def _scenario(motion: str, duration: float):
    from ekalibr_torch.sim import load_scenario

    name = "single_axis" if motion == "vehicle" else motion
    sc = load_scenario(ROOT / "configs" / "sim" / f"degenerate_{name}.yaml")
    sc.duration_s = duration
    sc.cameras = sc.cameras[:1]
    sc.detection_noise_px = 0.2
    sc.min_visible_fraction = 0.0
    return sc


def _truth_init(sim, knot_dt_s: float):
    """The batch's starting point from the ground truth (the initialiser refuses degenerate motion): the true
    parameters and a rotation spline whose knots are the true R_w_br at their basis peaks t0 + (i - 1) dt."""
    from ekalibr_torch.calib.camera_imu import InitialState
    from ekalibr_torch.pipeline.data_sources import truth_to_result
    from ekalibr_torch.spline import SO3Spline
    from ekalibr_torch.spline.rn import n_knots_for_range

    tr = sim.truth
    dt_ns = int(knot_dt_s * 1e9)
    t0, t1 = tr.t_begin_ns - 150_000_000, tr.t_end_ns + 150_000_000
    n = n_knots_for_range(t0, t1, dt_ns, 4)
    t_knots = t0 + (np.arange(n) - 1) * dt_ns
    R = tr.pose_w_br(np.clip(t_knots, 0, None).astype(np.int64))[0]
    return InitialState(truth_to_result(tr), SimpleNamespace(spline=SO3Spline(torch.as_tensor(R), t0, dt_ns), poses={}))


@pytest.mark.slow
@pytest.mark.parametrize("motion", list(_EXPECT))
def test_batch_verdicts_on_degenerate_motion(motion, monkeypatch):
    from ekalibr_torch.calib.camera_imu import CameraImuConfig, batch_optimize
    from ekalibr_torch.sim import simulate

    if motion == "vehicle":
        monkeypatch.setattr("ekalibr_torch.sim._simulate.TrajectoryDesign", _VehicleDesign)
    torch.manual_seed(0)
    sc = _scenario(motion, 2.5)
    sim = simulate(sc, seed=1, render=False)
    cams = {n: c.model for n, c in sim.truth.cameras.items()}
    # a few iterations from the truth: the verdicts come from the covariance, not from the last digits
    cfg = CameraImuConfig(knot_dt_s=0.1, camera_sigma_px=0.2, max_iterations=6, noise_reestimation_rounds=0)
    logs = []
    init = _truth_init(sim, 0.1)
    out = batch_optimize(sim.rig, cams, init, cfg, progress=logs.append)
    flagged = {v["parameter"] for v in out.result.diagnostics.get("unobservable", [])}
    must, must_not = _EXPECT[motion]
    assert must <= flagged, (motion, flagged)
    assert not (must_not & flagged), (motion, flagged)
    for p in must:
        assert any(line.startswith(f"batch: UNOBSERVABLE {p}:") for line in logs), logs
    if motion == "single_axis":  # the maps cannot be separated from the rotations: frozen at the prior
        assert {"gyro_map imu_right", "accel_map imu_right"} <= set(out.result.diagnostics["frozen_imu_maps"])
        assert np.array_equal(out.result.imus["imu_right"].gyro_map, init.result.imus["imu_right"].gyro_map)


def test_report_names_unobservable_parameters_and_both_std_devs():
    from ekalibr_torch.calib.report import format_report

    res = CalibrationResult("imu0", {"imu0": Extrinsic(), "imu1": Extrinsic(np.eye(3), [1.5, 0.0, 0.0])})
    res.diagnostics["unobservable"] = [{"parameter": "p_br_bi imu1", "kind": "lever_arm",
                                        "reason": "1-sigma 1.3 m exceeds the bound 0.1 m", "fix": "rotate the rig",
                                        "prior": [0.0, 0.0, 0.0]}]
    res.diagnostics["covariance"] = {"method": "hac", "bin_s": 0.1, "bandwidth_s": 3.8, "n_bins": 370,
                                     "std_ratio_to_hessian": {"p_br_bi imu1": [8.6, 7.0, 5.0], "gravity": [1.2, 1.1]}}
    text = format_report(res)
    assert "UNOBSERVABLE p_br_bi imu1: 1-sigma 1.3 m exceeds the bound 0.1 m; exported as its prior" in text
    assert "p_br_bi imu1" in text.split("inverse-Hessian std, where more than 2x")[1].splitlines()[1]
    assert "gravity" not in text.split("inverse-Hessian std, where more than 2x")[1].splitlines()[1:2][0]


def test_bad_covariance_settings_are_refused_before_the_solve():
    from ekalibr_torch.calib.camera_imu import CameraImuConfig, batch_optimize

    with pytest.raises(ConfigError, match="stages.batch.covariance"):
        batch_optimize(None, {}, None, CameraImuConfig(covariance="bootstrap"))
    with pytest.raises(ConfigError, match="covariance_bin_s"):
        batch_optimize(None, {}, None, CameraImuConfig(covariance_bin_s=0.0))
    with pytest.raises(ConfigError, match="observability"):
        CameraImuConfig.from_mapping({"batch": {"observability": {"rotation_deg": 0}}})
