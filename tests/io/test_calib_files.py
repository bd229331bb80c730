"""eKalibr / Kalibr result files: round trips, field conventions, atomic never-overwriting writes."""
import numpy as np
import pytest
import torch
import yaml

from ekalibr_torch._atomic import atomic_write_text, new_run_directory
from ekalibr_torch.data.result import CalibrationResult, CameraCalibration, Extrinsic, ImuCalibration
from ekalibr_torch.errors import ConfigError, DataFormatError
from ekalibr_torch.io.calib_files import (
    read_ekalibr_param,
    read_kalibr_camchain,
    write_ekalibr_param,
    write_kalibr_camchain,
    write_kalibr_imu,
)
from ekalibr_torch.lie import so3_exp


def _rot(v):
    return so3_exp(torch.tensor(v, dtype=torch.float64)).numpy()


@pytest.fixture
def result():
    return CalibrationResult(
        reference="/imu0",
        extrinsics={
            "/imu0": Extrinsic(),
            "/imu1": Extrinsic(_rot([0.1, -0.2, 0.3]), [0.05, -0.02, 0.01], 0.0042),
            "/cam0": Extrinsic(_rot([1.2, -0.4, 0.2]), [0.01, 0.03, -0.02], -0.0131),
            "/cam1": Extrinsic(_rot([1.1, -0.5, 0.3]), [0.11, 0.03, -0.02], 0.0071),
        },
        cameras={"/cam0": CameraCalibration(346, 260, [301.0, 302.5, 172.1, 130.4], [-0.3, 0.1, 1e-3, -2e-3, 0.0]),
                 "/cam1": CameraCalibration(346, 260, [299.0, 298.5, 170.1, 128.4], [-0.28, 0.09, -1e-3, 1e-3, 0.0])},
        imus={"/imu0": ImuCalibration(), "/imu1": ImuCalibration(gyro_bias=[1e-3, -2e-3, 3e-4],
                                                                 accel_map=[1.01, 0.99, 1.0, 0.01, 0.0, -0.02])},
        gravity_w=[0.1, -0.2, -9.807],
    )


def test_ekalibr_param_round_trip_and_field_names(result, tmp_path):
    p = write_ekalibr_param(result, tmp_path / "ekalibr_param.yaml")
    tree = yaml.safe_load(p.read_text())["CalibParam"]
    assert set(tree) == {"Header", "EXTRI", "TEMPORAL", "INTRI", "GRAVITY"}
    assert set(tree["EXTRI"]["SO3_CjToBr"][0]["value"]) == {"qx", "qy", "qz", "qw"}
    cam = tree["INTRI"]["Camera"][0]["value"]
    assert cam["polymorphic_name"] == "pinhole_brown_t2"
    # veta order k1, k2, k3, t1, t2 from our OpenCV order k1, k2, p1, p2, k3
    np.testing.assert_allclose(cam["ptr_wrapper"]["data"]["disto_param"], [-0.3, 0.1, 0.0, 1e-3, -2e-3])
    back = read_ekalibr_param(p)
    assert back.reference == "/imu0"
    for n, e in result.extrinsics.items():
        np.testing.assert_allclose(back.extrinsics[n].R_br_sensor, e.R_br_sensor, atol=1e-12)
        np.testing.assert_allclose(back.extrinsics[n].p_br_sensor, e.p_br_sensor)
        assert back.extrinsics[n].dt_sensor_to_br == pytest.approx(e.dt_sensor_to_br)
    for n, c in result.cameras.items():
        np.testing.assert_allclose(back.cameras[n].intrinsics, c.intrinsics)
        np.testing.assert_allclose(back.cameras[n].distortion, c.distortion)
    np.testing.assert_allclose(back.imus["/imu1"].accel_map, result.imus["/imu1"].accel_map)
    np.testing.assert_allclose(back.gravity_w, result.gravity_w)


def test_kalibr_camchain_directions_and_round_trip(result, tmp_path):
    p = write_kalibr_camchain(result, tmp_path / "camchain-imucam.yaml")
    tree = yaml.safe_load(p.read_text())
    x_imu = np.array([0.3, -0.1, 1.2])
    e = result.extrinsics["/cam0"]
    x_cam_ref = e.R_br_sensor.T @ (x_imu - e.p_br_sensor)  # our convention: x_br = R_br_c x_c + p_br_c
    t = np.array(tree["cam0"]["T_cam_imu"])
    np.testing.assert_allclose(t[:3, :3] @ x_imu + t[:3, 3], x_cam_ref, atol=1e-12)
    assert tree["cam0"]["timeshift_cam_imu"] == pytest.approx(-0.0131)  # t_imu = t_cam + shift
    # T_cn_cnm1 maps cam0 points into cam1
    t10 = np.array(tree["cam1"]["T_cn_cnm1"])
    e1 = result.extrinsics["/cam1"]
    x_c1 = e1.R_br_sensor.T @ (e.R_br_sensor @ x_cam_ref + e.p_br_sensor - e1.p_br_sensor)
    np.testing.assert_allclose(t10[:3, :3] @ x_cam_ref + t10[:3, 3], x_c1, atol=1e-12)
    assert tree["cam0"]["distortion_model"] == "radtan" and len(tree["cam0"]["distortion_coeffs"]) == 4
    back = read_kalibr_camchain(p, reference="/imu0")
    for n in result.cameras:
        np.testing.assert_allclose(back.extrinsics[n].T_br_sensor(), result.extrinsics[n].T_br_sensor(), atol=1e-12)
        np.testing.assert_allclose(back.cameras[n].intrinsics, result.cameras[n].intrinsics)


def test_kalibr_imu_file(result, tmp_path):
    p = write_kalibr_imu(result, tmp_path / "imu.yaml")
    tree = yaml.safe_load(p.read_text())
    assert tree["imu0"]["rostopic"] == "/imu0" and tree["imu0"]["model"] == "calibrated"
    assert tree["imu1"]["model"] == "scale-misalignment"
    t_i_b = np.array(tree["imu1"]["T_i_b"])
    np.testing.assert_allclose(t_i_b, np.linalg.inv(result.extrinsics["/imu1"].T_br_sensor()), atol=1e-12)
    assert tree["imu1"]["time_offset"] == pytest.approx(0.0042)


def test_k3_dropped_with_warning(result, tmp_path):
    result.cameras["/cam0"].distortion[4] = 0.01
    with pytest.warns(UserWarning, match="k3"):
        write_kalibr_camchain(result, tmp_path / "c.yaml")


def test_k3_at_noise_level_dropped_silently(result, tmp_path):
    """k3 = -3e-4 (an estimate at its noise level, the default simulated rig's) moves the corners of a
    346x260, f = 300 px image by 3e-4 r^7 f = 0.009 px: below the 0.05 px reported."""
    import warnings

    result.cameras["/cam0"].distortion[4] = -3e-4
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        write_kalibr_camchain(result, tmp_path / "c.yaml")
    r = np.hypot(173.9 / 301.0, 130.4 / 302.5)
    result.cameras["/cam0"].distortion[4] = 1.5 * 0.05 / (r ** 7 * 302.5)  # 1.5x the tolerance at the corner
    with pytest.warns(UserWarning, match="px"):
        write_kalibr_camchain(result, tmp_path / "d.yaml")


def test_writes_are_atomic_and_never_overwrite(result, tmp_path):
    p = write_ekalibr_param(result, tmp_path / "x.yaml")
    before = p.read_text()
    with pytest.raises(ConfigError, match="refusing to overwrite"):
        write_ekalibr_param(result, p)
    assert p.read_text() == before
    assert not [f for f in tmp_path.iterdir() if f.name.endswith(".tmp")]
    atomic_write_text(p, "new", overwrite=True)
    assert p.read_text() == "new"
    a, b = new_run_directory(tmp_path, "run"), new_run_directory(tmp_path, "run")
    assert a != b and a.is_dir() and b.is_dir()


def test_bad_files_raise_typed_errors(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("CalibParam: {EXTRI: 3}\n")
    with pytest.raises(DataFormatError, match="bad.yaml"):
        read_ekalibr_param(bad)
    with pytest.raises(DataFormatError, match="bad.yaml"):
        read_kalibr_camchain(bad)
