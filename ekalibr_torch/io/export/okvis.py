"""OKVIS (okvis2 config layout, OpenCV YAML): ``cameras`` list with ``T_SC`` (camera -> sensor/IMU, 16 values
row-major), ``image_dimension``, ``distortion_coefficients`` + ``distortion_type`` (``radialtangential``: k1, k2, p1,
p2, k3 dropped with a warning; ``equidistant``: k1..k4), ``focal_length``, ``principal_point``;
``imu_parameters`` with ``T_BS`` (identity: the body is the IMU) and the continuous-time noise
(``sigma_g_c``, ``sigma_a_c``, ``sigma_gw_c``, ``sigma_aw_c``). ``camera_parameters.image_delay`` is OKVIS's
"corrected camera stamp = stamp - image_delay" on the IMU clock, i.e. ``image_delay = -(t_imu - t_cam)``; OKVIS
has one delay for all cameras."""
from __future__ import annotations

from pathlib import Path

from ekalibr_torch._atomic import atomic_write_text
from ekalibr_torch.data.result import CalibrationResult
from ekalibr_torch.io.export._common import (cv_header, cv_list, cv_num, radtan4, require_imu, rig_view,
                                             single_time_offset)
import numpy as np


def okvis_text(result: CalibrationResult, imu: str | None = None) -> str:
    view = rig_view(result, imu)
    ic = require_imu(view, "OKVIS")
    dt = single_time_offset(view, "OKVIS")
    txt = cv_header() + "# written by ekalibr_torch\ncameras:\n"
    for c in view.cameras:
        cam = c.camera
        if cam.model == "pinhole-radtan":
            dist, dtype = radtan4(cam, f"OKVIS ({c.name})"), "radialtangential"
        else:
            dist, dtype = [float(x) for x in cam.distortion], "equidistant"
        txt += (f"    - {{T_SC: {cv_list(c.T_imu_cam)},\n       image_dimension: [{int(cam.width)}, {int(cam.height)}],\n"
                f"       distortion_coefficients: {cv_list(dist)},\n       distortion_type: {dtype},\n"
                f"       focal_length: {cv_list(cam.intrinsics[:2])},\n       principal_point: {cv_list(cam.intrinsics[2:])}}}\n")
    txt += ("camera_parameters:\n    timestamp_tolerance: 0.005\n    sync_cameras: "
            f"{list(range(len(view.cameras)))}\n    image_delay: {cv_num(-dt)}   # t_imu = t_cam - image_delay [s]\n"
            "    online_calibration: {do_extrinsics: false, do_extrinsics_final_ba: false}\n")
    txt += ("imu_parameters:\n    use: true\n    a_max: 160.0\n    g_max: 10.0\n"
            f"    sigma_g_c: {cv_num(ic.gyro_noise_density)}\n    sigma_bg: 0.03\n"
            f"    sigma_a_c: {cv_num(ic.accel_noise_density)}\n    sigma_ba: 0.1\n"
            f"    sigma_gw_c: {cv_num(ic.gyro_random_walk)}\n    sigma_aw_c: {cv_num(ic.accel_random_walk)}\n"
            f"    g: {cv_num(view.gravity_norm)}\n    g0: {cv_list(ic.gyro_bias)}\n    a0: {cv_list(ic.accel_bias)}\n"
            f"    s_a: [1.0, 1.0, 1.0]\n    imu_rate: {int(round(ic.rate_hz))}\n"
            f"    T_BS: {cv_list(np.eye(4))}\n")
    return txt


def write_okvis(result: CalibrationResult, out_dir, imu: str | None = None, overwrite: bool = False) -> list[Path]:
    return [atomic_write_text(Path(out_dir) / "okvis.yaml", okvis_text(result, imu), overwrite)]
