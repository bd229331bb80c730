"""Basalt ``calibration.json`` (cereal JSON, root ``value0``).

``T_imu_cam`` per camera as px, py, pz, qx, qy, qz, qw (camera -> IMU; quaternion x, y, z, w). Cameras:
``kb4`` (fx, fy, cx, cy, k1..k4: OpenCV fisheye) and ``pinhole-radtan8`` (OpenCV's rational model
k1, k2, p1, p2, k3, k4, k5, k6 with k4..k6 = 0, which is exactly the 5-coefficient radtan; ``rpmax`` = 1.5 x the
largest undistorted radius of the image corners, beyond which Basalt treats projections as invalid).
``cam_time_offset_ns`` is one integer for all cameras with Kalibr's sign (t_imu = t_cam + offset).
Noise: ``accel_noise_std`` / ``gyro_noise_std`` / ``*_bias_std`` 3-vectors of continuous-time densities.
``calib_accel_bias`` (9) / ``calib_gyro_bias`` (12) hold the biases; a non-identity scale/misalignment is not
converted (warning).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ekalibr_torch._atomic import atomic_write_text
from ekalibr_torch.data.result import CalibrationResult
from ekalibr_torch.io._common import quat_dict
from ekalibr_torch.io.export._common import require_imu, rig_view, single_time_offset, warn


def _pose(T: np.ndarray) -> dict:
    return {"px": float(T[0, 3]), "py": float(T[1, 3]), "pz": float(T[2, 3]), **quat_dict(T[:3, :3])}


def _rpmax(cam) -> float:
    import cv2

    fx, fy, cx, cy = (float(x) for x in cam.intrinsics)
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    corners = np.array([[[0, 0]], [[cam.width - 1, 0]], [[0, cam.height - 1]], [[cam.width - 1, cam.height - 1]]],
                       dtype=np.float64)
    xy = cv2.undistortPoints(corners, K, np.asarray(cam.distortion, dtype=np.float64)).reshape(-1, 2)
    return float(1.5 * np.linalg.norm(xy, axis=1).max())


def _intrinsics(cam) -> dict:
    fx, fy, cx, cy = (float(x) for x in cam.intrinsics)
    d = [float(x) for x in cam.distortion]
    if cam.model == "pinhole-equi":
        return {"camera_type": "kb4", "intrinsics": {"fx": fx, "fy": fy, "cx": cx, "cy": cy,
                                                      "k1": d[0], "k2": d[1], "k3": d[2], "k4": d[3]}}
    k1, k2, p1, p2, k3 = d
    return {"camera_type": "pinhole-radtan8", "intrinsics": {
        "fx": fx, "fy": fy, "cx": cx, "cy": cy, "k1": k1, "k2": k2, "p1": p1, "p2": p2, "k3": k3,
        "k4": 0.0, "k5": 0.0, "k6": 0.0, "rpmax": _rpmax(cam)}}


def basalt_dict(result: CalibrationResult, imu: str | None = None) -> dict:
    view = rig_view(result, imu)
    ic = require_imu(view, "Basalt")
    dt = single_time_offset(view, "Basalt")
    if not (np.allclose(ic.gyro_map, [1, 1, 1, 0, 0, 0]) and np.allclose(ic.accel_map, [1, 1, 1, 0, 0, 0])):
        warn("Basalt export: the IMU scale/misalignment maps are not converted (biases only)")
    return {"value0": {
        "T_imu_cam": [_pose(c.T_imu_cam) for c in view.cameras],
        "intrinsics": [_intrinsics(c.camera) for c in view.cameras],
        "resolution": [[int(c.camera.width), int(c.camera.height)] for c in view.cameras],
        "calib_accel_bias": [float(x) for x in ic.accel_bias] + [0.0] * 6,
        "calib_gyro_bias": [float(x) for x in ic.gyro_bias] + [0.0] * 9,
        "imu_update_rate": float(ic.rate_hz),
        "accel_noise_std": [float(ic.accel_noise_density)] * 3,
        "gyro_noise_std": [float(ic.gyro_noise_density)] * 3,
        "accel_bias_std": [float(ic.accel_random_walk)] * 3,
        "gyro_bias_std": [float(ic.gyro_random_walk)] * 3,
        "cam_time_offset_ns": int(round(dt * 1e9)),
        "vignette": [],
    }}


def write_basalt(result: CalibrationResult, out_dir, imu: str | None = None, overwrite: bool = False) -> list[Path]:
    text = json.dumps(basalt_dict(result, imu), indent=4) + "\n"
    return [atomic_write_text(Path(out_dir) / "calibration.json", text, overwrite)]
