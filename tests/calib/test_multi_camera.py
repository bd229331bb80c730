"""Multi-camera calibration without an IMU (eKalibr-Stereo, calib/multi_camera.py) on a simulated stereo rig.

The simulator runs the default stereo event rig with its IMUs removed (render=False: the detections are the
true ellipse centres + 0.2 px noise). The truth is relative to the simulator's body frame br; the test composes
the camera-to-camera truth T_cr_cj, dt_cj_to_cr itself.
"""
import numpy as np
import pytest
import torch

from ekalibr_torch.calib import MultiCameraConfig, MultiCameraResult, calibrate_multi_camera
from ekalibr_torch.calib.multi_camera import (continuous_segments, infer_board_type, merge_segments,
                                              relative_to)
from ekalibr_torch.data.result import CalibrationResult, Extrinsic
from ekalibr_torch.data import GridDetections, RigData
from ekalibr_torch.data.board import BoardType, CalibrationBoard
from ekalibr_torch.errors import ConfigError, UnobservableError
from ekalibr_torch.lie import so3_log
from ekalibr_torch.testing import central_difference

NOISE_PX = 0.2


@pytest.fixture(scope="module")
def sim():
    from ekalibr_torch.sim import default_scenario, simulate

    sc = default_scenario(10.0)
    sc.imus = []  # a camera-only rig: the simulator's frame br is then a virtual body frame
    sc.detection_noise_px = NOISE_PX
    res = simulate(sc, seed=3, render=False)
    assert not res.rig.imus and res.truth.reference_imu is None
    cams = {n: c.model.copy() for n, c in res.truth.cameras.items()}
    return res, cams


@pytest.fixture(scope="module")
def calibrated(sim):
    res, cams = sim
    out = calibrate_multi_camera(res.rig, cams, MultiCameraConfig(camera_sigma_px=NOISE_PX))
    return out


def true_relative(truth, ref: str, cam: str):
    """(R_cr_cj, p_cr_cj, dt_cj_to_cr) from the simulator's R_br_cj, p_br_cj, dt_cj_to_br of both cameras."""
    a, b = truth.cameras[ref], truth.cameras[cam]
    R = a.R_br_cj.T @ b.R_br_cj
    p = a.R_br_cj.T @ (b.p_br_cj - a.p_br_cj)
    return R, p, b.dt_cj_to_br - a.dt_cj_to_br  # t_br = t_cj + dt_cj = t_cr + dt_cr


def _rotvec_deg(r):
    return so3_log(torch.as_tensor(r, dtype=torch.float64)).numpy() * 180 / np.pi


@pytest.mark.slow
def test_stereo_extrinsics_and_time_offset_match_truth(sim, calibrated):
    res, _ = sim
    out = calibrated
    assert isinstance(out, MultiCameraResult) and isinstance(out, CalibrationResult)
    ref = out.reference
    assert ref in res.truth.cameras and not out.imus
    (cam,) = [c for c in out.extrinsics if c != ref]
    R_t, p_t, dt_t = true_relative(res.truth, ref, cam)
    e = out.extrinsics[cam]
    T = out.T_s1_s2(ref, cam)  # T_cr_cj
    np.testing.assert_allclose(T[:3, :3], e.R_br_sensor, atol=1e-12)
    err_rot = _rotvec_deg(R_t.T @ T[:3, :3])  # right-perturbation tangent, as the std devs
    err_p_mm = (T[:3, 3] - p_t) * 1e3
    err_dt_ms = (e.dt_sensor_to_br - dt_t) * 1e3
    assert np.linalg.norm(err_rot) < 0.05, err_rot
    assert np.linalg.norm(err_p_mm) < 1.0, err_p_mm
    assert abs(err_dt_ms) < 0.1, err_dt_ms
    # std devs reported and consistent with the true errors
    assert e.std_rot_deg is not None and e.std_p_mm is not None and e.std_dt_ms is not None
    assert np.all(e.std_rot_deg > 0) and np.all(e.std_p_mm > 0) and e.std_dt_ms > 0
    assert np.all(np.abs(err_rot) < 4 * e.std_rot_deg), (err_rot, e.std_rot_deg)
    assert np.all(np.abs(err_p_mm) < 4 * e.std_p_mm), (err_p_mm, e.std_p_mm)
    assert abs(err_dt_ms) < 4 * e.std_dt_ms, (err_dt_ms, e.std_dt_ms)
    # the reference camera defines the frame and the clock
    r = out.extrinsics[ref]
    assert np.allclose(r.R_br_sensor, np.eye(3)) and not r.p_br_sensor.any() and r.dt_sensor_to_br == 0 and r.std_rot_deg is None
    # the noise model fits: whitened reprojection rms ~ 1 for both cameras
    for c in (ref, cam):
        st = out.residual_stats[f"reprojection {c}"]
        assert 0.9 < st["normalised_rms"] < 1.1 and abs(st["rms"] - NOISE_PX) < 0.03, st
    # the initial estimate (hand-eye + spline refit) is close enough for the batch
    ei = out.initial.extrinsics[cam]
    assert np.linalg.norm(_rotvec_deg(R_t.T @ ei.R_br_sensor)) < 1.0
    assert np.linalg.norm(ei.p_br_sensor - p_t) < 0.01 and abs(ei.dt_sensor_to_br - dt_t) < 5e-3
    d = out.diagnostics
    assert d["reference_camera"] == ref and d["segments"][cam]["count"] >= 1 and d["batch"]["iterations"] >= 1
    assert set(out.extras) >= {"so3_spline", "pos_spline", "residuals", "sigmas"}


@pytest.mark.slow
def test_reference_override_gives_the_inverse(sim, calibrated):
    res, cams = sim
    other = [c for c in sorted(res.rig.detections) if c != calibrated.reference][0]
    out = calibrate_multi_camera(res.rig, cams, MultiCameraConfig(reference_camera=other, bundle_adjustment=False))
    assert out.reference == other and out.diagnostics["reference_chosen_by"] == "config" and not out.summaries
    R_t, p_t, dt_t = true_relative(res.truth, other, calibrated.reference)
    e = out.extrinsics[calibrated.reference]
    assert np.linalg.norm(_rotvec_deg(R_t.T @ e.R_br_sensor)) < 1.0
    assert np.linalg.norm(e.p_br_sensor - p_t) < 0.01 and abs(e.dt_sensor_to_br - dt_t) < 5e-3


@pytest.mark.slow
def test_gap_in_the_recording_is_reported_and_bridged(sim):
    """Both cameras lose the board for ~1 s: two segments each, one spline over both with the gap bridged."""
    res, cams = sim
    t_gap = (4_000_000_000, 5_000_000_000)
    det = {n: d.select(np.nonzero((d.t_ns < t_gap[0]) | (d.t_ns > t_gap[1]))[0]) for n, d in res.rig.detections.items()}
    out = calibrate_multi_camera(RigData(detections=det), cams, MultiCameraConfig(camera_sigma_px=NOISE_PX))
    d = out.diagnostics
    for c in det:
        assert d["segments"][c]["count"] == 2
        (start, length), = d["segments"][c]["gaps_s"]
        assert abs(start - 3.98) < 0.03 and 1.0 < length < 1.1
    assert len(d["union_segments"]["gaps_s"]) == 1 and d["gap_bridge_knot_pairs"] >= 20
    assert d["batch"]["iterations"] <= 10  # the bridged gap keeps the batch well conditioned
    ref = out.reference
    (cam,) = [c for c in out.extrinsics if c != ref]
    R_t, p_t, dt_t = true_relative(res.truth, ref, cam)
    e = out.extrinsics[cam]
    assert np.linalg.norm(_rotvec_deg(R_t.T @ e.R_br_sensor)) < 0.05
    assert np.linalg.norm(e.p_br_sensor - p_t) * 1e3 < 1.0 and abs(e.dt_sensor_to_br - dt_t) * 1e3 < 0.1


def test_gap_bridge_jacobian_matches_finite_differences():
    from ekalibr_torch.calib.multi_camera import _GapBridge
    from ekalibr_torch.optim import RnKnots, SO3Knots, Values
    from ekalibr_torch.lie import quat_exp

    g = torch.Generator().manual_seed(0)
    q = quat_exp(torch.randn(8, 3, generator=g, dtype=torch.float64))
    for var in (SO3Knots(q, 0, 10**8), RnKnots(torch.randn(8, 3, generator=g, dtype=torch.float64), 0, 10**8)):
        cost = _GapBridge(var, torch.tensor([1, 2, 5]), 2.0, "bridge")
        vals = Values({var: var.init})
        jac = cost.linearize(vals).knot_jac[var]  # (N, m, 2, p)
        num = central_difference(lambda d: cost.residual(Values({var: var.retract(var.init, d)})),
                                 torch.zeros(24, dtype=torch.float64))  # (N, m, 8 knots * 3)
        for n, i in enumerate(cost.first.tolist()):
            for w in range(2):
                np.testing.assert_allclose(num[n, :, 3 * (i + w):3 * (i + w + 1)].numpy(), jac[n, :, w].numpy(),
                                           atol=1e-7)


# ------------------------------------------------------------------------------------------------ refusals
def _with_points(det: GridDetections, pts: np.ndarray) -> GridDetections:
    return GridDetections(det.t_ns, det.pixels, det.valid, pts, det.width, det.height, det.name, det.complete)


def test_symmetric_grid_is_refused(sim):
    res, cams = sim
    sym = CalibrationBoard(BoardType.SYMMETRIC_GRID, 4, 11, 0.05).points()
    rig = RigData(detections={n: _with_points(d, sym) for n, d in res.rig.detections.items()})
    with pytest.raises(ConfigError, match="ASYMMETRIC") as ei:
        calibrate_multi_camera(rig, cams)
    assert "'cam_left'" in str(ei.value) and "symmetric_grid" in str(ei.value)
    with pytest.raises(ConfigError, match="declared as 'symmetric_grid'"):
        calibrate_multi_camera(res.rig, cams, MultiCameraConfig(board_type="symmetric_grid"))


def test_single_camera_is_refused(sim):
    res, cams = sim
    rig = RigData(detections={"cam_left": res.rig.detections["cam_left"]})
    with pytest.raises(ConfigError, match=r">= 2 cameras.*'cam_left'.*intrinsics"):
        calibrate_multi_camera(rig, cams)


def test_missing_intrinsics_and_unknown_reference_are_refused(sim):
    res, cams = sim
    with pytest.raises(ConfigError, match="cam_right.*no intrinsics"):
        calibrate_multi_camera(res.rig, {"cam_left": cams["cam_left"]})
    with pytest.raises(ConfigError, match="reference_camera: 'nope'"):
        calibrate_multi_camera(res.rig, cams, MultiCameraConfig(reference_camera="nope"))


def test_too_little_data_names_the_camera(sim):
    res, cams = sim
    d = res.rig.detections
    short = d["cam_right"].select(np.nonzero(d["cam_right"].t_ns < d["cam_right"].t_ns[0] + 800_000_000)[0])
    rig = RigData(detections={"cam_left": d["cam_left"], "cam_right": short})
    with pytest.raises(UnobservableError, match=r"camera 'cam_right'.*longer than 1.0 s") as ei:
        calibrate_multi_camera(rig, cams)
    assert ei.value.diagnostics["camera"] == "cam_right"
    # both cameras long enough but never at the same time: no hand-eye pairs for the other camera
    t_mid = int(d["cam_left"].t_ns[len(d["cam_left"]) // 2])
    rig = RigData(detections={"cam_left": d["cam_left"].select(np.nonzero(d["cam_left"].t_ns < t_mid)[0]),
                              "cam_right": d["cam_right"].select(np.nonzero(d["cam_right"].t_ns > t_mid + 10**9)[0])})
    with pytest.raises(UnobservableError, match=r"camera 'cam_(left|right)': only 0 hand-eye pose pairs"):
        calibrate_multi_camera(rig, cams, MultiCameraConfig(bundle_adjustment=False))


def test_bad_config_values_are_refused():
    with pytest.raises(ConfigError, match="knot_dt_s"):
        MultiCameraConfig(knot_dt_s=0)
    with pytest.raises(ConfigError, match="board_type"):
        MultiCameraConfig(board_type="hexagonal")
    with pytest.raises(ConfigError, match="unknown key"):
        MultiCameraConfig.from_mapping({"multi_camera": {"bogus": 1}})


# ------------------------------------------------------------------------------------------------ helpers
def test_segments_and_board_inference():
    ms = 1_000_000
    t = np.concatenate([np.arange(0, 1500, 20), np.arange(1700, 2500, 20), np.arange(2600, 4000, 50)]) * ms
    # gap of 0.2 s splits, 0.8 s segment is too short, 50 ms spacing is continuous
    assert continuous_segments(t) == [(0, 1480 * ms), (2600 * ms, 3950 * ms)]
    assert continuous_segments(t, max_gap_s=0.25) == [(0, 3950 * ms)]
    assert merge_segments([(5, 9), (0, 4)], max_gap_s=2e-9) == [(0, 9)]
    assert merge_segments([(0, 4), (10, 12)], max_gap_s=1e-9) == [(0, 4), (10, 12)]
    for kind in (BoardType.ASYMMETRIC_GRID, BoardType.SYMMETRIC_GRID):
        assert infer_board_type(CalibrationBoard(kind, 4, 11, 0.05).points() + 0.3) == kind
    assert infer_board_type(np.random.default_rng(0).normal(size=(44, 3))) is None


def test_relative_to_composes_frames_and_clocks():
    rng = np.random.default_rng(1)
    from ekalibr_torch.lie import so3_exp

    R = [so3_exp(torch.as_tensor(rng.normal(size=3))).numpy() for _ in range(2)]
    res = CalibrationResult("imu", {"imu": Extrinsic(), "a": Extrinsic(R[0], rng.normal(size=3), 0.01),
                                    "b": Extrinsic(R[1], rng.normal(size=3), -0.02)})
    rel = relative_to(res, "a")
    assert rel.reference == "a" and np.allclose(rel.extrinsics["a"].T_br_sensor(), np.eye(4))
    np.testing.assert_allclose(rel.T_s1_s2("a", "b"), res.T_s1_s2("a", "b"), atol=1e-12)
    assert rel.extrinsics["b"].dt_sensor_to_br == pytest.approx(-0.03)
    assert rel.extrinsics["imu"].dt_sensor_to_br == pytest.approx(-0.01)


# ------------------------------------------------------------------------------------------------ pipeline
def _compose(*overrides):
    from hydra import compose, initialize_config_dir

    from ekalibr_torch.pipeline.app import CONFIG_DIR

    with initialize_config_dir(version_base="1.3", config_dir=str(CONFIG_DIR)):
        return compose(config_name="config", overrides=list(overrides))


@pytest.mark.slow
def test_pipeline_runs_multi_camera_without_imu(tmp_path):
    from ekalibr_torch.io.calib_files import read_ekalibr_param
    from ekalibr_torch.pipeline.runner import run_pipeline

    cfg = _compose("data.imus=false", "data.duration_s=5", "output.rerun=false", "output.plots=false",
                   "print_table=false")
    summary = run_pipeline(cfg, tmp_path)
    for f in ("ekalibr_param.yaml", "camchain.yaml", "report.txt", "stages/init/ekalibr_param.yaml",
              "stages/batch/ekalibr_param.yaml"):
        assert (tmp_path / f).exists(), f
    (err,) = [v for k, v in summary["errors"].items() if k.startswith("cam_") and "rot_deg" in v]
    assert err["rot_deg"] < 0.05 and err["p_mm"] < 1.0 and err["dt_ms"] < 0.1, err
    saved = read_ekalibr_param(tmp_path / "ekalibr_param.yaml")
    assert not saved.imus and set(saved.cameras) == {"cam_left", "cam_right"}
    assert "error vs truth" in (tmp_path / "report.txt").read_text()
    # the bundle adjustment alone, resumed from the saved init stage
    cfg2 = _compose("data.imus=false", "data.duration_s=5", "output.rerun=false", "output.plots=false",
                    "print_table=false", "stages.run=[batch]", f"resume_from={tmp_path}")
    summary2 = run_pipeline(cfg2, tmp_path / "resumed")
    (err2,) = [v for k, v in summary2["errors"].items() if k.startswith("cam_") and "rot_deg" in v]
    assert err2["rot_deg"] < 0.05 and err2["p_mm"] < 1.0 and err2["dt_ms"] < 0.1, err2
    assert not (tmp_path / "resumed" / "stages" / "init").exists()


@pytest.mark.slow
def test_pipeline_single_camera_without_imu_is_intrinsics_only(sim, tmp_path):
    from ekalibr_torch.pipeline.data_sources import LoadedData, truth_to_result
    from ekalibr_torch.pipeline.runner import _run_without_imu

    res, cams = sim
    rig = RigData(detections={"cam_left": res.rig.detections["cam_left"]})
    data = LoadedData(rig, {"cam_left": cams["cam_left"]}, True, truth_to_result(res.truth))
    cfg = _compose("output.rerun=false", "output.plots=false", "print_table=false")
    summary = _run_without_imu(cfg, tmp_path, data, {"cam_left": cams["cam_left"]}, ["init", "batch"], None, {})
    saved = (tmp_path / "ekalibr_param.yaml").read_text()
    assert "cam_left" in saved and "cam_right" not in saved
    assert summary["errors"]["cam_left"]["f_pct"] == pytest.approx(0.0, abs=1e-9)
