"""Every exporter's round trip, parsed the way its consumer parses it (cv2.FileStorage for the OpenCV-dialect
files, json for Basalt, YAML for camera_info): for a rig with two cameras (pinhole-radtan + KB4) and two IMUs,
a 3-D point seen by a camera maps to the same point in the body IMU's frame, projects to the same pixel
(cv2.projectPoints / cv2.fisheye.projectPoints on the parsed intrinsics vs the library's model), and the time
offset keeps its meaning (t_imu = t_cam + offset, derived independently from the result's definitions)."""
import json
import warnings

import cv2
import numpy as np
import pytest
import torch
import yaml

from ekalibr_torch.data.result import CalibrationResult, CameraCalibration, Extrinsic, ImuCalibration
from ekalibr_torch.io.export import EXPORTERS, ExportWarning, export, read_run
from ekalibr_torch.lie import so3_exp
from ekalibr_torch.sensors.models import from_calibration


def _R(rv):
    return so3_exp(torch.tensor(rv, dtype=torch.float64)).numpy()


def rig(k3=0.0) -> CalibrationResult:
    ex = {"imu0": Extrinsic(),
          "imu1": Extrinsic(_R([0.02, -0.03, 0.015]), [0.06, 0.004, -0.003], 0.004),
          "cam0": Extrinsic(_R([1.2, -1.1, 0.3]), [0.004, -0.006, 0.012], 0.012),
          "cam1": Extrinsic(_R([1.25, -1.0, 0.35]), [0.068, -0.003, 0.009], 0.012)}
    cams = {"cam0": CameraCalibration(640, 480, [455.0, 454.0, 321.5, 242.2], [-0.28, 0.09, 3e-4, -2e-4, k3]),
            "cam1": CameraCalibration(752, 480, [380.0, 381.0, 370.1, 238.7], [0.01, -0.005, 0.002, -0.0007],
                                      "kb4")}
    imus = {"imu0": ImuCalibration(gyro_bias=[0.001, -0.002, 0.0005], accel_bias=[0.03, -0.02, 0.01],
                                   gyro_noise_density=1.7e-4, accel_noise_density=2e-3, gyro_random_walk=2e-5,
                                   accel_random_walk=3e-3, rate_hz=200.0),
            "imu1": ImuCalibration(gyro_noise_density=2.1e-4, accel_noise_density=1.9e-3, rate_hz=400.0)}
    return CalibrationResult("imu0", ex, cams, imus, np.array([0.0, 9.79, 0.5]), topics={"cam0": "/cam0/image_raw"})


POINTS_C = np.array([[0.1, -0.05, 1.2], [-0.3, 0.2, 2.0], [0.45, 0.3, 0.9], [0.0, 0.0, 1.5]])


def expected_imu_point(res, cam, imu, p_c):
    """p_imu from the definitions: p_br = R_br_c p_c + p_br_c, p_imu = R_br_imu^T (p_br - p_br_imu)."""
    ec, ei = res.extrinsics[cam], res.extrinsics[imu]
    p_br = p_c @ ec.R_br_sensor.T + ec.p_br_sensor
    return (p_br - ei.p_br_sensor) @ ei.R_br_sensor


def expected_dt(res, cam, imu):
    """t_br = t_sensor + dt_sensor_to_br for every sensor => t_imu = t_cam + (dt_cam - dt_imu)."""
    return res.extrinsics[cam].dt_sensor_to_br - res.extrinsics[imu].dt_sensor_to_br


def library_pixels(res, cam, p_c):
    uv, valid = from_calibration(res.cameras[cam]).project(torch.as_tensor(p_c))
    assert bool(valid.all())
    return uv.detach().numpy()


def cv_project(p_c, K, D, fisheye=False):
    if fisheye:
        return cv2.fisheye.projectPoints(p_c.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, np.asarray(D, float)).__getitem__(0).reshape(-1, 2)
    return cv2.projectPoints(p_c, np.zeros(3), np.zeros(3), K, np.asarray(D, float))[0].reshape(-1, 2)


def K_of(fx, fy, cx, cy):
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])


def fs_mat(node):
    """A matrix node as OpenVINS / OKVIS read it: an opencv-matrix, a list of rows or a flat list."""
    if node.isMap():
        return node.mat()
    vals = []
    for i in range(node.size()):
        n = node.at(i)
        vals.append([n.at(k).real() for k in range(n.size())] if n.isSeq() else n.real())
    return np.array(vals, dtype=float)


# ----------------------------------------------------------------------------------- consumer parsers
def parse_openvins(d):
    fs = cv2.FileStorage(str(d / "kalibr_imucam_chain.yaml"), cv2.FILE_STORAGE_READ)
    cams = []
    for j in range(2):
        n = fs.getNode(f"cam{j}")
        T = fs_mat(n.getNode("T_imu_cam"))
        assert np.allclose(np.linalg.inv(fs_mat(n.getNode("T_cam_imu"))), T, atol=1e-12)
        intr = fs_mat(n.getNode("intrinsics"))
        dist = fs_mat(n.getNode("distortion_coeffs"))
        fisheye = n.getNode("distortion_model").string() == "equidistant"
        cams.append((T, K_of(*intr), dist, fisheye, n.getNode("timeshift_cam_imu").real()))
    fs_imu = cv2.FileStorage(str(d / "kalibr_imu_chain.yaml"), cv2.FILE_STORAGE_READ)  # keep it alive
    imu = fs_imu.getNode("imu0")
    assert np.allclose(fs_mat(imu.getNode("T_i_b")), np.eye(4))
    noise = imu.getNode("gyroscope_noise_density").real()
    return cams, noise


def parse_vins(d):
    fs = cv2.FileStorage(str(d / "vins_config.yaml"), cv2.FILE_STORAGE_READ)
    td = fs.getNode("td").real()
    cams = []
    for j in range(int(fs.getNode("num_of_cam").real())):
        T = fs.getNode(f"body_T_cam{j}").mat()
        cf = cv2.FileStorage(str(d / fs.getNode(f"cam{j}_calib").string()), cv2.FILE_STORAGE_READ)
        pp = cf.getNode("projection_parameters")
        if cf.getNode("model_type").string() == "PINHOLE":
            dp = cf.getNode("distortion_parameters")
            K = K_of(*(pp.getNode(k).real() for k in ("fx", "fy", "cx", "cy")))
            cams.append((T, K, [dp.getNode(k).real() for k in ("k1", "k2", "p1", "p2")], False, td))
        else:
            K = K_of(*(pp.getNode(k).real() for k in ("mu", "mv", "u0", "v0")))
            cams.append((T, K, [pp.getNode(k).real() for k in ("k2", "k3", "k4", "k5")], True, td))
    return cams, fs.getNode("gyr_n").real()


def parse_orbslam3(d):
    cams = []
    for f in sorted(d.glob("orbslam3*.yaml")):
        fs = cv2.FileStorage(str(f), cv2.FILE_STORAGE_READ)
        assert fs.getNode("File.version").string() == "1.0"
        fisheye = fs.getNode("Camera.type").string() == "KannalaBrandt8"
        T_b_c1 = fs.getNode("IMU.T_b_c1").mat()
        Ts = [T_b_c1]
        if not fs.getNode("Stereo.T_c1_c2").empty():
            Ts.append(T_b_c1 @ fs.getNode("Stereo.T_c1_c2").mat())
        for k, T in enumerate(Ts):
            p = f"Camera{k + 1}."
            K = K_of(*(fs.getNode(p + x).real() for x in ("fx", "fy", "cx", "cy")))
            names = ("k1", "k2", "k3", "k4") if fisheye else ("k1", "k2", "p1", "p2", "k3")
            cams.append((T, K, [fs.getNode(p + x).real() for x in names], fisheye, None))
        noise = fs.getNode("IMU.NoiseGyro").real()
    return cams, noise


def parse_basalt(d):
    v = json.loads((d / "calibration.json").read_text())["value0"]
    dt = v["cam_time_offset_ns"] * 1e-9
    cams = []
    for pose, intr in zip(v["T_imu_cam"], v["intrinsics"]):
        q = [pose["qw"], pose["qx"], pose["qy"], pose["qz"]]
        from ekalibr_torch.lie import quat_to_matrix

        T = np.eye(4)
        T[:3, :3] = quat_to_matrix(torch.tensor(q, dtype=torch.float64)).numpy()
        T[:3, 3] = [pose["px"], pose["py"], pose["pz"]]
        i = intr["intrinsics"]
        K = K_of(i["fx"], i["fy"], i["cx"], i["cy"])
        if intr["camera_type"] == "kb4":
            cams.append((T, K, [i[k] for k in ("k1", "k2", "k3", "k4")], True, dt))
        else:
            assert intr["camera_type"] == "pinhole-radtan8" and i["rpmax"] > 0
            cams.append((T, K, [i[k] for k in ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")], False, dt))
    return cams, v["gyro_noise_std"][0]


def parse_okvis(d):
    fs = cv2.FileStorage(str(d / "okvis.yaml"), cv2.FILE_STORAGE_READ)
    delay = fs.getNode("camera_parameters").getNode("image_delay").real()
    node = fs.getNode("cameras")
    cams = []
    for j in range(node.size()):
        c = node.at(j)
        T = fs_mat(c.getNode("T_SC")).reshape(4, 4)
        f, pp = fs_mat(c.getNode("focal_length")), fs_mat(c.getNode("principal_point"))
        cams.append((T, K_of(f[0], f[1], pp[0], pp[1]), fs_mat(c.getNode("distortion_coefficients")),
                     c.getNode("distortion_type").string() == "equidistant", -delay))
    return cams, fs.getNode("imu_parameters").getNode("sigma_g_c").real()


PARSERS = {"openvins": parse_openvins, "vins": parse_vins, "orbslam3": parse_orbslam3, "basalt": parse_basalt,
           "okvis": parse_okvis}
SINGLE_OFFSET = {"vins", "basalt", "okvis"}


@pytest.mark.parametrize("imu", ["imu0", "imu1"])
@pytest.mark.parametrize("to", sorted(PARSERS))
def test_export_round_trip(tmp_path, to, imu):
    res = rig()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ExportWarning)
        paths = export(res, tmp_path, to, imu=imu)
    assert paths and all(p.exists() for p in paths)
    messages = [str(w.message) for w in caught]
    cams, gyro_noise = PARSERS[to](tmp_path)
    assert gyro_noise == pytest.approx(res.imus[imu].gyro_noise_density, rel=1e-12)
    assert len(cams) == 2
    for (T, K, D, fisheye, dt), name in zip(cams, ["cam0", "cam1"]):
        assert fisheye == (res.cameras[name].model == "pinhole-equi")
        p_imu = POINTS_C @ T[:3, :3].T + T[:3, 3]
        np.testing.assert_allclose(p_imu, expected_imu_point(res, name, imu, POINTS_C), atol=1e-12)
        np.testing.assert_allclose(cv_project(POINTS_C, K, D, fisheye), library_pixels(res, name, POINTS_C),
                                   atol=1e-8)
        if to == "orbslam3":
            assert dt is None and any("no time-offset field" in m for m in messages)
        else:
            assert dt == pytest.approx(expected_dt(res, name, imu), abs=1e-9)


def test_single_offset_consumers_warn_when_cameras_disagree(tmp_path):
    res = rig()
    res.extrinsics["cam1"].dt_sensor_to_br = -0.008
    for to in sorted(SINGLE_OFFSET):
        with pytest.warns(ExportWarning, match="one camera-IMU time offset"):
            export(res, tmp_path / to, to)
    with pytest.warns(ExportWarning, match="no k3"):
        export(rig(k3=0.01), tmp_path / "ov", "openvins")


def test_camera_info_round_trip(tmp_path):
    res = rig()
    paths = export(res, tmp_path, "camera_info")
    assert len(paths) == 2
    for name in ("cam0", "cam1"):
        d = yaml.safe_load((tmp_path / f"camera_info_{name}.yaml").read_text())
        K = np.array(d["camera_matrix"]["data"]).reshape(3, 3)
        P = np.array(d["projection_matrix"]["data"]).reshape(3, 4)
        np.testing.assert_allclose(P[:, :3], K)
        fisheye = d["distortion_model"] == "equidistant"
        uv = cv_project(POINTS_C, K, d["distortion_coefficients"]["data"], fisheye)
        np.testing.assert_allclose(uv, library_pixels(res, name, POINTS_C), atol=1e-8)


def test_exports_never_overwrite_and_cli_reads_a_run(tmp_path):
    from ekalibr_torch.errors import ConfigError
    from ekalibr_torch.io.calib_files import write_ekalibr_param, write_kalibr_imu
    from ekalibr_torch.io.export.cli import main

    res = rig()
    export(res, tmp_path / "x", "basalt")
    with pytest.raises(ConfigError, match="refusing to overwrite"):
        export(res, tmp_path / "x", "basalt")
    run = tmp_path / "run"
    write_ekalibr_param(res, run / "ekalibr_param.yaml")
    write_kalibr_imu(res, run / "imu.yaml")
    back = read_run(run)  # the KB4 camera and the noise model survive the run files
    assert back.cameras["/cam0/image_raw"].model == "pinhole-radtan" and back.cameras["cam1"].model == "pinhole-equi"
    assert back.imus["imu1"].gyro_noise_density == pytest.approx(2.1e-4)
    assert main([str(run), "--to", "all"]) == 0
    for to in EXPORTERS:
        assert any((run / "export" / to).iterdir()), to
    assert main([str(tmp_path / "nope"), "--to", "vins"]) == 2


def test_ekalibr_param_json_round_trip(tmp_path):
    import json

    from ekalibr_torch.io.calib_files import read_ekalibr_param, write_ekalibr_param

    res = rig()
    write_ekalibr_param(res, tmp_path / "p.json", fmt="json")
    tree = json.loads((tmp_path / "p.json").read_text())
    assert set(tree["CalibParam"]) >= {"EXTRI", "TEMPORAL", "INTRI", "GRAVITY"}
    back = read_ekalibr_param(tmp_path / "p.json")
    for n in ("cam0", "cam1", "imu1"):
        key = res.topic(n)
        np.testing.assert_allclose(back.extrinsics[key].T_br_sensor(), res.extrinsics[n].T_br_sensor(), atol=1e-12)
    assert back.cameras["cam1"].model == "pinhole-equi"
