"""The composed initialiser: acceptance accuracy on 30 s simulated rigs, degenerate motion, real EuRoC data."""
import math

import numpy as np
import pytest
import torch

from ekalibr_torch.align import CameraPoses, InitConfig, initialize
from ekalibr_torch.sim import make_synthetic_rig
from ekalibr_torch.data import RigData
from ekalibr_torch.errors import UnobservableError
from ekalibr_torch.lie import so3_log

TOL = {"rot_deg": 0.1, "dt_ms": 1.0, "p_imu_mm": 10.0, "p_cam_mm": 10.0, "g_deg": 0.2}


def _errors(sim, est) -> dict:
    deg = lambda a, b: float(so3_log(a.T @ b).norm()) * 180 / math.pi  # noqa: E731
    rot = [deg(est.R_br_bi[n], sim.R_br_bi[n]) for n in sim.R_br_bi] + [deg(est.R_br_cj[c], sim.R_br_cj[c]) for c in sim.R_br_cj]
    dts = [abs(est.dt_bi_to_br[n] - sim.dt_bi_to_br[n]) * 1e3 for n in sim.R_br_bi] + \
          [abs(est.dt_cj_to_br[c] - sim.dt_cj_to_br[c]) * 1e3 for c in sim.R_br_cj]
    cos = float(est.gravity_w @ sim.gravity_w / (est.gravity_w.norm() * sim.gravity_w.norm()))
    return {"rot_deg": max(rot), "dt_ms": max(dts),
            "p_imu_mm": max(float((est.p_br_bi[n] - sim.p_br_bi[n]).norm()) * 1e3 for n in sim.R_br_bi),
            "p_cam_mm": max(float((est.p_br_cj[c] - sim.p_br_cj[c]).norm()) * 1e3 for c in sim.R_br_cj),
            "g_deg": math.degrees(math.acos(min(1.0, cos)))}


@pytest.mark.slow
@pytest.mark.parametrize("noise", [True, False], ids=["default-noise", "noise-free"])
def test_initialize_30s_acceptance(noise):
    """2 IMUs at 200 Hz + 2 cameras (PnP on 0.2 px detections), 30 s, no batch optimisation."""
    sim = make_synthetic_rig(duration_s=30.0, noise=noise, detections=True, seed=0)
    est = initialize(sim.rig, cameras=sim.cameras)
    err = _errors(sim, est)
    scale = 1.0 if noise else 0.1  # noise-free: at least 10x inside the tolerances
    for k, tol in TOL.items():
        assert err[k] < tol * scale, (k, err[k])
    d = est.diagnostics
    assert len(d["camera_rotation"]["cam0"]["handeye_singular_values"]) == 4
    assert set(d["visual_inertial_alignment"]["residual_rms_whitened"]) == {"cam0/imu0", "cam0/imu1", "cam1/imu0", "cam1/imu1"}
    assert d["inertial_alignment"]["num_blocks"] > 200 and "timings_s" in d


def test_initialize_one_axis_rotation_raises():
    sim = make_synthetic_rig(duration_s=8.0, noise=True, detections=False, motion="one_axis")
    obs = {c: CameraPoses(*sim.poses[c], name=c) for c in sim.poses}
    with pytest.raises(UnobservableError, match="insufficiently excited|fewer than 2 axes"):
        initialize(sim.rig, obs)


def test_initialize_no_rotation_raises():
    sim = make_synthetic_rig(duration_s=8.0, noise=True, detections=False, motion="no_rotation")
    obs = {c: CameraPoses(*sim.poses[c], name=c) for c in sim.poses}
    with pytest.raises(UnobservableError):
        initialize(sim.rig, obs)


# ------------------------------------------------------------------------------------------ EuRoC imu_april
def _load_euroc(root):
    io = pytest.importorskip("ekalibr_torch.io")
    import yaml

    from ekalibr_torch.sensors import PinholeRadtan

    def opencv_yaml(p):
        text = p.read_text().splitlines()
        return yaml.safe_load("\n".join(line for line in text if not line.startswith("%YAML")))

    cam_y = opencv_yaml(root / "cam0_sensor.yaml")
    imu_y = opencv_yaml(root / "imu0_sensor.yaml")
    w, h = cam_y["resolution"]
    det = io.read_detections_csv(root / "cam0_detections.csv.gz", root / "board_points.csv", "cam0", w, h)
    imu = io.read_imu_csv(root / "imu0.csv", "imu0", noise=(imu_y["gyroscope_noise_density"],
                                                            imu_y["accelerometer_noise_density"]))
    fx, fy, cx, cy = cam_y["intrinsics"]
    cam = PinholeRadtan(w, h, fx, fy, cx, cy, list(cam_y["distortion_coefficients"]) + [0.0])
    T_BS = np.asarray(cam_y["T_BS"]["data"], dtype=np.float64).reshape(4, 4)
    rig = RigData(imus={"imu0": imu}, detections={"cam0": det}, reference_imu="imu0").rebased()
    return rig, cam, T_BS


@pytest.mark.slow
def test_initialize_euroc_imu_april(shared_data):
    root = shared_data / "euroc-imu-april"
    if not (root / "cam0_detections.csv.gz").exists():
        pytest.skip(f"shared data set {root} is not available")
    rig, cam, T_BS = _load_euroc(root)
    est = initialize(rig, cameras={"cam0": cam}, config=InitConfig())
    R_ref = torch.as_tensor(T_BS[:3, :3])
    rot_err = float(so3_log(est.R_br_cj["cam0"].T @ R_ref).norm()) * 180 / math.pi
    p_err = float((est.p_br_cj["cam0"] - torch.as_tensor(T_BS[:3, 3])).norm())
    assert rot_err < 0.5, rot_err
    assert p_err < 0.03, p_err
    assert abs(est.dt_cj_to_br["cam0"]) < 0.002  # hardware-synchronised
    assert abs(float(est.gravity_w.norm()) - 9.81) < 1e-9
    # the ADIS16448 gyro bias is large (~0.08 rad/s about z); the initialiser must find it
    assert abs(est.gyro_bias["imu0"][2] - 0.077) < 0.01
