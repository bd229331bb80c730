"""OpenVINS: ``kalibr_imucam_chain.yaml`` + ``kalibr_imu_chain.yaml`` in Kalibr's layout and OpenCV's YAML dialect.

OpenVINS reads both with cv::FileStorage (so the files start with ``%YAML:1.0``) and prefers ``T_imu_cam``
(camera -> IMU, R_CtoI and p_CinI) over Kalibr's ``T_cam_imu``; both are written, each the other's inverse.
``timeshift_cam_imu`` keeps Kalibr's sign (t_imu = t_cam + shift). The IMU chain holds one IMU (the body);
the noise keys are Kalibr's continuous-time densities; a non-identity scale/misalignment uses OpenVINS's
``model: kalibr`` mapping (Tw = gyroscopes.M, R_IMUtoGYRO = gyroscopes.C_gyro_i, Ta = accelerometers.M).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ekalibr_torch._atomic import atomic_write_text
from ekalibr_torch.data.result import CalibrationResult
from ekalibr_torch.io.export._common import cv_header, cv_list, cv_str, radtan4, require_imu, rig_view


def _rows(name: str, m: np.ndarray, comment: str = "") -> str:
    out = f"    {name}:" + (f"  # {comment}" if comment else "") + "\n"
    return out + "".join(f"      - {cv_list(r)}\n" for r in np.asarray(m, dtype=np.float64))


def openvins_files(result: CalibrationResult, imu: str | None = None) -> dict[str, str]:
    """{file name: text} of the two OpenVINS files."""
    view = rig_view(result, imu)
    ic = require_imu(view, "OpenVINS")
    chain = cv_header()
    for j, c in enumerate(view.cameras):
        cam = c.camera
        if cam.model == "pinhole-radtan":
            dmodel, dist = "radtan", radtan4(cam, f"OpenVINS ({c.name})")
        else:
            dmodel, dist = "equidistant", [float(x) for x in cam.distortion]
        chain += f"cam{j}:\n"
        chain += _rows("T_imu_cam", c.T_imu_cam, "camera -> IMU: R_CtoI, p_CinI")
        chain += _rows("T_cam_imu", np.linalg.inv(c.T_imu_cam), "IMU -> camera (Kalibr's key)")
        if j > 0:
            chain += _rows("T_cn_cnm1", view.T_ci_cj(j, j - 1), "camera n-1 -> camera n")
        chain += (f"    cam_overlaps: {[i for i in range(len(view.cameras)) if i != j]}\n"
                  f"    camera_model: pinhole\n    distortion_coeffs: {cv_list(dist)}\n"
                  f"    distortion_model: {dmodel}\n    intrinsics: {cv_list(cam.intrinsics)}\n"
                  f"    resolution: [{int(cam.width)}, {int(cam.height)}]\n    rostopic: {cv_str(c.topic)}\n"
                  f"    timeshift_cam_imu: {float(c.dt_cam_to_imu)!r}  # t_imu = t_cam + timeshift_cam_imu [s]\n")
    identity = np.allclose(ic.gyro_map, [1, 1, 1, 0, 0, 0]) and np.allclose(ic.accel_map, [1, 1, 1, 0, 0, 0]) \
        and np.allclose(ic.R_g_a, np.eye(3))
    imu_txt = cv_header() + "imu0:\n"
    imu_txt += _rows("T_i_b", np.eye(4), "the body frame is this IMU")
    imu_txt += (f"    accelerometer_noise_density: {ic.accel_noise_density!r}  # [m/s^2/sqrt(Hz)]\n"
                f"    accelerometer_random_walk: {ic.accel_random_walk!r}  # [m/s^3/sqrt(Hz)]\n"
                f"    gyroscope_noise_density: {ic.gyro_noise_density!r}  # [rad/s/sqrt(Hz)]\n"
                f"    gyroscope_random_walk: {ic.gyro_random_walk!r}  # [rad/s^2/sqrt(Hz)]\n"
                f"    model: {'calibrated' if identity else 'kalibr'}\n"
                f"    rostopic: {cv_str(result.topic(view.imu_name))}\n    time_offset: 0.0\n"
                f"    update_rate: {float(ic.rate_hz)!r}\n")
    if not identity:
        from ekalibr_torch.sensors.imu import upper_triangular

        tri = lambda v: upper_triangular(torch.as_tensor(np.asarray(v, dtype=np.float64))).numpy()  # noqa: E731
        imu_txt += _rows("Tw", tri(ic.gyro_map)) + _rows("R_IMUtoGYRO", ic.R_g_a) + _rows("Ta", tri(ic.accel_map))
        imu_txt += _rows("R_IMUtoACC", np.eye(3)) + _rows("Tg", np.zeros((3, 3)))
    return {"kalibr_imucam_chain.yaml": chain, "kalibr_imu_chain.yaml": imu_txt}


def write_openvins(result: CalibrationResult, out_dir, imu: str | None = None, overwrite: bool = False) -> list[Path]:
    """Write the OpenVINS pair into ``out_dir`` (atomically; existing files are kept unless ``overwrite``)."""
    return [atomic_write_text(Path(out_dir) / n, t, overwrite) for n, t in openvins_files(result, imu).items()]
