"""ORB-SLAM3 settings, format 1.0 (``File.version: "1.0"``, OpenCV YAML).

``IMU.T_b_c1`` maps camera 1 into the body (IMU); ``Stereo.T_c1_c2`` maps camera 2 into camera 1 (the inverse of
Kalibr's cam1 ``T_cn_cnm1``). ORB-SLAM3 has ONE camera type for the rig (``Camera.type``: ``PinHole`` with
k1, k2, p1, p2, k3 or ``KannalaBrandt8`` with k1..k4) and NO time-offset field: the exporter warns and writes the
offset as a comment; shift the image stamps by it (t_imu = t_cam + offset) before running ORB-SLAM3. A rig whose
cameras use different models cannot be one stereo settings file: each camera then gets its own
monocular-inertial file (with a warning).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ekalibr_torch._atomic import atomic_write_text, file_stem
from ekalibr_torch.data.result import CalibrationResult
from ekalibr_torch.io.export._common import cv_header, cv_matrix, cv_num, require_imu, rig_view, warn

_TYPE = {"pinhole-radtan": "PinHole", "pinhole-equi": "KannalaBrandt8"}


def _camera(prefix: str, cam) -> str:
    fx, fy, cx, cy = (float(x) for x in cam.intrinsics)
    out = f"{prefix}.fx: {cv_num(fx)}\n{prefix}.fy: {cv_num(fy)}\n{prefix}.cx: {cv_num(cx)}\n{prefix}.cy: {cv_num(cy)}\n"
    names = ("k1", "k2", "p1", "p2", "k3") if cam.model == "pinhole-radtan" else ("k1", "k2", "k3", "k4")
    return out + "".join(f"{prefix}.{k}: {cv_num(v)}\n" for k, v in zip(names, cam.distortion))


def _settings(result, view, cams, rate_fps: float) -> str:
    ic = require_imu(view, "ORB-SLAM3")
    c1 = cams[0]
    txt = cv_header() + "# written by ekalibr_torch\nFile.version: \"1.0\"\n"
    txt += f"Camera.type: \"{_TYPE[c1.camera.model]}\"\n"
    for k, c in enumerate(cams):
        txt += _camera(f"Camera{k + 1}", c.camera)
    txt += (f"Camera.width: {int(c1.camera.width)}\nCamera.height: {int(c1.camera.height)}\n"
            f"Camera.fps: {int(round(rate_fps))}\nCamera.RGB: 1\n")
    if len(cams) == 2:
        T_c1_c2 = np.linalg.inv(cams[0].T_imu_cam) @ cams[1].T_imu_cam
        txt += cv_matrix("Stereo.T_c1_c2", T_c1_c2) + "Stereo.ThDepth: 60.0\n"
    txt += cv_matrix("IMU.T_b_c1", c1.T_imu_cam)
    txt += (f"IMU.NoiseGyro: {cv_num(ic.gyro_noise_density)}\nIMU.NoiseAcc: {cv_num(ic.accel_noise_density)}\n"
            f"IMU.GyroWalk: {cv_num(ic.gyro_random_walk)}\nIMU.AccWalk: {cv_num(ic.accel_random_walk)}\n"
            f"IMU.Frequency: {cv_num(ic.rate_hz)}\nIMU.InsertKFsWhenLost: 0\n")
    offs = ", ".join(f"{c.name}: {c.dt_cam_to_imu:+.6f} s" for c in cams)
    txt += f"# time offsets NOT representable in ORB-SLAM3 (t_imu = t_cam + offset): {offs}\n"
    txt += ("ORBextractor.nFeatures: 1200\nORBextractor.scaleFactor: 1.2\nORBextractor.nLevels: 8\n"
            "ORBextractor.iniThFAST: 20\nORBextractor.minThFAST: 7\n")
    return txt


def orbslam3_files(result: CalibrationResult, imu: str | None = None, fps: float = 20.0) -> dict[str, str]:
    view = rig_view(result, imu)
    if any(abs(c.dt_cam_to_imu) > 0 for c in view.cameras):
        warn("ORB-SLAM3 settings have no time-offset field: shift each camera's image stamps by its offset "
             "(t_imu = t_cam + offset, written as a comment in the file) before running ORB-SLAM3")
    if len(view.cameras) > 2:
        warn(f"ORB-SLAM3 uses at most two cameras: writing {view.cameras[0].name} and {view.cameras[1].name}")
    cams = view.cameras[:2]
    if len(cams) == 2 and cams[0].camera.model != cams[1].camera.model:
        warn(f"ORB-SLAM3 has one camera type per rig; {cams[0].name} is {cams[0].camera.model} and {cams[1].name} "
             f"is {cams[1].camera.model}: writing one monocular-inertial settings file per camera")
        return {f"orbslam3_{file_stem(c.name)}.yaml": _settings(result, view, [c], fps) for c in cams}
    return {"orbslam3.yaml": _settings(result, view, cams, fps)}


def write_orbslam3(result: CalibrationResult, out_dir, imu: str | None = None, overwrite: bool = False) -> list[Path]:
    return [atomic_write_text(Path(out_dir) / n, t, overwrite) for n, t in orbslam3_files(result, imu).items()]
