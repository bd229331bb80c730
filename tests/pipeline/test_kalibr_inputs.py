"""Kalibr files in (data.kalibr.camchain / imu / target), the camera-model registry, per-camera models from the
CLI, data.gravity_norm and the IMU-less path of every data source."""
from pathlib import Path

import numpy as np
import pytest
import torch

from ekalibr_torch.data import ImuSamples, RigData
from ekalibr_torch.data.result import CalibrationResult, CameraCalibration, Extrinsic, ImuCalibration
from ekalibr_torch.errors import ConfigError
from ekalibr_torch.io.calib_files import write_kalibr_camchain, write_kalibr_imu
from ekalibr_torch.lie import so3_exp
from ekalibr_torch.pipeline.data_sources import LoadedData
from ekalibr_torch.pipeline.kalibr_inputs import apply_kalibr_inputs
from ekalibr_torch.sensors import KannalaBrandt4, PinholeRadtan
from ekalibr_torch.sensors.models import canonical_name, model_name, models_per_camera

ROOT = Path(__file__).resolve().parents[2]

# Kalibr's own imu.yaml layout (its documentation's ADIS16448 example values)
KALIBR_IMU = """#Accelerometers
accelerometer_noise_density: 1.86e-03   #Noise density (continuous-time)
accelerometer_random_walk:   4.33e-04   #Bias random walk
#Gyroscopes
gyroscope_noise_density:     1.87e-04   #Noise density (continuous-time)
gyroscope_random_walk:       2.66e-05   #Bias random walk
rostopic:                    /imu0      #the IMU ROS topic
update_rate:                 200.0      #Hz (for discretization of the values above)
"""


def _compose(*overrides):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


def _imu(name, n=400):
    t = np.arange(n, dtype=np.int64) * 5_000_000
    return ImuSamples(t, np.zeros((n, 3)), np.tile([0, 0, 9.81], (n, 1)), name)


def _result():
    R = so3_exp(torch.tensor([1.2, -1.1, 0.3], dtype=torch.float64)).numpy()
    ex = {"/imu0": Extrinsic(), "/cam0/image_raw": Extrinsic(R, [0.01, -0.02, 0.03], 0.0042),
          "/cam1/image_raw": Extrinsic(R.T, [0.07, 0.0, 0.01], 0.0042)}
    cams = {"/cam0/image_raw": CameraCalibration(752, 480, [458.6, 457.3, 367.2, 248.4], [-0.28, 0.07, 2e-4, 2e-5, 0]),
            "/cam1/image_raw": CameraCalibration(752, 480, [380.0, 381.0, 370.1, 238.7], [0.01, -0.005, 0.002, -7e-4],
                                                 "kb4")}
    imus = {"/imu0": ImuCalibration(gyro_noise_density=2.1e-4, accel_noise_density=2.5e-3, gyro_random_walk=3e-5,
                                    accel_random_walk=5e-4, rate_hz=200.0)}
    return CalibrationResult("/imu0", ex, cams, imus)


def _loaded(cams=("cam0", "cam1"), imus=("imu0",)):
    rig = RigData(imus={n: _imu(n) for n in imus}, reference_imu=imus[0] if imus else None)
    return LoadedData(rig, {c: None for c in cams}, False)


def test_our_camchain_and_imu_files_read_back_as_inputs(tmp_path):
    res = _result()
    write_kalibr_camchain(res, tmp_path / "camchain-imucam.yaml")
    write_kalibr_imu(res, tmp_path / "imu.yaml")
    data = _loaded()
    msgs = apply_kalibr_inputs({"camchain": str(tmp_path / "camchain-imucam.yaml"), "camchain_priors": True,
                                "imu": str(tmp_path / "imu.yaml")}, data)
    assert data.fixed_intrinsics and len(msgs) == 4  # imu, cam0, cam1, priors
    # cameras matched by order (the file's topics are not the rig's names), models kept
    assert isinstance(data.cameras["cam0"], PinholeRadtan) and isinstance(data.cameras["cam1"], KannalaBrandt4)
    np.testing.assert_allclose(data.cameras["cam1"].intrinsics.detach().numpy(), [380.0, 381.0, 370.1, 238.7])
    np.testing.assert_allclose(data.cameras["cam1"].distortion.detach().numpy(), [0.01, -0.005, 0.002, -7e-4])
    imu = data.rig.imus["imu0"]
    assert (imu.gyro_noise_density, imu.accel_noise_density, imu.gyro_random_walk, imu.accel_random_walk) == \
        pytest.approx((2.1e-4, 2.5e-3, 3e-5, 5e-4))
    pri = {(p.kind, p.first): p for p in data.extra["priors"]}
    # priors are the camera's pose in the reference IMU: R_imu_cam, p_cam_in_imu, t_imu = t_cam + shift
    np.testing.assert_allclose(pri[("rotation", "cam0")].value, res.extrinsics["/cam0/image_raw"].R_br_sensor, atol=1e-12)
    np.testing.assert_allclose(pri[("position", "cam0")].value, [0.01, -0.02, 0.03], atol=1e-12)
    assert pri[("time_offset", "cam1")].value == pytest.approx(0.0042)
    assert all(p.second == "imu0" for p in pri.values())


def test_kalibr_flat_imu_yaml_applies_to_every_imu_and_bad_files_are_named(tmp_path):
    (tmp_path / "imu.yaml").write_text(KALIBR_IMU)
    data = _loaded(imus=("imu_left", "imu_right"))
    apply_kalibr_inputs({"imu": str(tmp_path / "imu.yaml")}, data)
    for n in ("imu_left", "imu_right"):
        assert data.rig.imus[n].gyro_random_walk == pytest.approx(2.66e-5)
    (tmp_path / "bad.yaml").write_text(KALIBR_IMU.replace("gyroscope_random_walk", "gyro_rw"))
    from ekalibr_torch.errors import DataFormatError

    with pytest.raises(DataFormatError, match="bad.yaml.*gyroscope_random_walk"):
        apply_kalibr_inputs({"imu": str(tmp_path / "bad.yaml")}, _loaded())
    with pytest.raises(ConfigError, match="data.kalibr.camchain.*not a file"):
        apply_kalibr_inputs({"camchain": str(tmp_path / "nope.yaml")}, _loaded())
    with pytest.raises(ConfigError, match="unknown key"):
        apply_kalibr_inputs({"camchian": "x"}, _loaded())
    write_kalibr_camchain(_result(), tmp_path / "cc.yaml")
    with pytest.raises(ConfigError, match="match neither"):
        apply_kalibr_inputs({"camchain": str(tmp_path / "cc.yaml")}, _loaded(cams=("a", "b", "c")))


def test_kalibr_target_sets_the_board(tmp_path):
    (tmp_path / "target.yaml").write_text("target_type: 'aprilgrid'\ntagCols: 6\ntagRows: 6\ntagSize: 0.088\n"
                                          "tagSpacing: 0.3\n")
    data = _loaded()
    apply_kalibr_inputs({"target": str(tmp_path / "target.yaml")}, data)
    assert data.board.type.value == "aprilgrid" and data.board.cols == 6


def test_camera_model_registry():
    for alias in ("kb4", "Kannala-Brandt4", "pinhole-equi", "equidistant", "pinhole_fisheye"):
        assert canonical_name(alias) == "pinhole-equi"
    for alias in ("pinhole_radtan", "pinhole-radtan", "radtan"):
        assert canonical_name(alias) == "pinhole-radtan"
    with pytest.raises(ConfigError, match="unknown camera model 'omni'"):
        canonical_name("omni")
    assert model_name(KannalaBrandt4(10, 10, 5, 5, 5, 5)) == "pinhole-equi"
    assert CameraCalibration(10, 10, [1, 1, 1, 1], [0, 0, 0, 0], "kb4").model == "pinhole-equi"
    assert models_per_camera({"cam1": "kb4"}, ["cam0", "cam1"]) == {"cam0": "pinhole-radtan", "cam1": "pinhole-equi"}
    assert models_per_camera("kb4", ["a"]) == {"a": "pinhole-equi"}
    with pytest.raises(ConfigError, match="camx"):
        models_per_camera({"camx": "kb4"}, ["cam0"])


def test_resume_keeps_the_kb4_model(tmp_path):
    """ekalibr_param.yaml stores KB4 cameras (veta's pinhole_fisheye) and reads them back as KB4."""
    from ekalibr_torch.io.calib_files import read_ekalibr_param, write_ekalibr_param
    from ekalibr_torch.sensors.models import from_calibration

    res = _result()
    write_ekalibr_param(res, tmp_path / "p.yaml")
    back = read_ekalibr_param(tmp_path / "p.yaml")
    cam = from_calibration(back.cameras["/cam1/image_raw"])
    assert isinstance(cam, KannalaBrandt4)
    np.testing.assert_allclose(cam.distortion.detach().numpy(), [0.01, -0.005, 0.002, -7e-4], atol=1e-15)
    np.testing.assert_allclose(back.cameras["/cam0/image_raw"].distortion, [-0.28, 0.07, 2e-4, 2e-5, 0], atol=1e-15)


def test_gravity_norm_setting():
    from ekalibr_torch.pipeline.runner import _gravity_norm

    data = _loaded()
    assert _gravity_norm({"gravity_norm": 9.7803}, data) == 9.7803
    data.extra["gravity_norm"] = 9.8066
    assert _gravity_norm({"gravity_norm": None}, data) == 9.8066
    with pytest.raises(ConfigError, match="gravity_norm"):
        _gravity_norm({"gravity_norm": 1.0}, data)


@pytest.mark.slow
def test_gravity_norm_reaches_the_initial_alignment():
    """The initialisation (and so the batch's S2 gravity) takes |g| from CameraImuConfig.gravity_norm."""
    from ekalibr_torch.calib.camera_imu import CameraImuConfig, initialize
    from ekalibr_torch.sim import default_scenario, simulate

    sim = simulate(default_scenario(4.0), seed=1, render=False)
    cams = {n: c.model.copy() for n, c in sim.truth.cameras.items()}
    for g in (9.78, 9.83):
        init = initialize(sim.rig, cams, CameraImuConfig(knot_dt_s=0.05, gravity_norm=g))
        assert np.linalg.norm(init.result.gravity_w) == pytest.approx(g, rel=1e-9)


@pytest.mark.slow
def test_imu_less_path_of_detections_and_recording(tmp_path):
    from ekalibr_torch.io import write_npz
    from ekalibr_torch.pipeline.data_sources import load_data
    from ekalibr_torch.sim import default_scenario, simulate

    euroc = ROOT.parent / "shared" / "data" / "euroc-imu-april"
    if (euroc / "cam0_detections.csv.gz").exists() or (euroc / "cam0_detections.csv").exists():
        cfg = _compose("data=euroc_april", f"data.path={euroc}", "data.imus=false", "data.duration_s=2")
        d = load_data(cfg.data, 0)
        assert d.rig.imus == {} and d.rig.reference_imu is None and list(d.rig.detections) == ["cam0"]
    scen = default_scenario(1.0)
    sim = simulate(scen, seed=0, render=False)
    write_npz(sim.rig, tmp_path / "rec.npz")
    cfg = _compose("data=recording", f"data.path={tmp_path / 'rec.npz'}", "data.imus=false",
                   "data.use_recorded_detections=true")
    d = load_data(cfg.data, 0)
    assert d.rig.imus == {} and d.rig.reference_imu is None and sorted(d.rig.detections) == ["cam_left", "cam_right"]
    with pytest.raises(ConfigError, match="data.imus"):
        load_data(_compose("data=recording", f"data.path={tmp_path / 'rec.npz'}", "data.imus=imu0").data, 0)


def test_registry_projector_matches_each_model():
    """sensors.models.projector gives the model's own projection (radtan and KB4) with detached intrinsics."""
    from ekalibr_torch.sensors.models import projector

    p = torch.tensor([[0.1, -0.05, 1.2], [-0.3, 0.2, 2.0]], dtype=torch.float64)
    for cam in (PinholeRadtan(640, 480, 455.0, 454.0, 321.5, 242.2, dist=(-0.28, 0.09, 3e-4, -2e-4, 0.01)),
                KannalaBrandt4(752, 480, 380.0, 381.0, 370.1, 238.7, dist=(0.01, -0.005, 0.002, -7e-4))):
        uv, ok = projector(cam)(p)
        want, ok2 = cam.project(p)
        assert not uv.requires_grad and bool(ok.all() and ok2.all())
        np.testing.assert_allclose(uv.numpy(), want.detach().numpy(), atol=1e-12)
