"""VINS-Fusion (and VINS-Mono): the main config plus one camodocal camera file per camera, OpenCV's YAML dialect.

``body_T_cam<j>`` (!!opencv-matrix 4x4) maps camera j into the body (= IMU) frame. ``td`` follows VINS's
definition "image stamp + td = IMU stamp", the same sign as Kalibr's shift, and is one value for every camera.
Noise keys (``acc_n``, ``gyr_n``, ``acc_w``, ``gyr_w``) are written as the continuous-time densities; VINS users
usually inflate them (formats_and_exports.md §5.5). Camera files: ``PINHOLE`` (k1, k2, p1, p2; k3 is dropped with a
warning) and ``KANNALA_BRANDT`` (camodocal calls the four KB coefficients k2..k5; mu, mv, u0, v0 = fx, fy, cx, cy).
"""
from __future__ import annotations

from pathlib import Path

from ekalibr_torch._atomic import atomic_write_text, file_stem
from ekalibr_torch.data.result import CalibrationResult
from ekalibr_torch.io.export._common import (cv_header, cv_matrix, cv_num, cv_str, radtan4, require_imu, rig_view,
                                             single_time_offset)


def camodocal_text(cam, name: str) -> str:
    fx, fy, cx, cy = (float(x) for x in cam.intrinsics)
    head = cv_header()
    if cam.model == "pinhole-radtan":
        k1, k2, p1, p2 = radtan4(cam, f"VINS PINHOLE ({name})")
        return (head + f"model_type: PINHOLE\ncamera_name: {cv_str(name)}\nimage_width: {int(cam.width)}\n"
                f"image_height: {int(cam.height)}\ndistortion_parameters:\n   k1: {cv_num(k1)}\n   k2: {cv_num(k2)}\n"
                f"   p1: {cv_num(p1)}\n   p2: {cv_num(p2)}\nprojection_parameters:\n   fx: {cv_num(fx)}\n"
                f"   fy: {cv_num(fy)}\n   cx: {cv_num(cx)}\n   cy: {cv_num(cy)}\n")
    k = [float(x) for x in cam.distortion]
    return (head + f"model_type: KANNALA_BRANDT\ncamera_name: {cv_str(name)}\nimage_width: {int(cam.width)}\n"
            f"image_height: {int(cam.height)}\nprojection_parameters:\n   k2: {cv_num(k[0])}\n   k3: {cv_num(k[1])}\n"
            f"   k4: {cv_num(k[2])}\n   k5: {cv_num(k[3])}\n   mu: {cv_num(fx)}\n   mv: {cv_num(fy)}\n"
            f"   u0: {cv_num(cx)}\n   v0: {cv_num(cy)}\n")


def vins_files(result: CalibrationResult, imu: str | None = None) -> dict[str, str]:
    view = rig_view(result, imu)
    ic = require_imu(view, "VINS-Fusion")
    td = single_time_offset(view, "VINS-Fusion")
    cam0 = view.cameras[0].camera
    files: dict[str, str] = {}
    main = cv_header() + ("# written by ekalibr_torch\nimu: 1\n"
                          f"num_of_cam: {len(view.cameras)}\n"
                          f"imu_topic: {cv_str(result.topic(view.imu_name))}\n")
    for j, c in enumerate(view.cameras):
        main += f"image{j}_topic: {cv_str(c.topic)}\n"
    main += "output_path: \"~/output/\"\n"
    for j, c in enumerate(view.cameras):
        fname = f"cam{j}_{file_stem(c.name)}.yaml"
        files[fname] = camodocal_text(c.camera, c.name)
        main += f"cam{j}_calib: {cv_str(fname)}\n"
    main += f"image_width: {int(cam0.width)}\nimage_height: {int(cam0.height)}\n"
    main += "estimate_extrinsic: 0   # 0: trust body_T_cam* (calibrated)\n"
    for j, c in enumerate(view.cameras):
        main += cv_matrix(f"body_T_cam{j}", c.T_imu_cam)
    main += (f"acc_n: {cv_num(ic.accel_noise_density)}   # accelerometer noise density [m/s^2/sqrt(Hz)]\n"
             f"gyr_n: {cv_num(ic.gyro_noise_density)}   # gyroscope noise density [rad/s/sqrt(Hz)]\n"
             f"acc_w: {cv_num(ic.accel_random_walk)}   # accelerometer random walk [m/s^3/sqrt(Hz)]\n"
             f"gyr_w: {cv_num(ic.gyro_random_walk)}   # gyroscope random walk [rad/s^2/sqrt(Hz)]\n"
             f"g_norm: {cv_num(view.gravity_norm)}\n"
             "estimate_td: 0\n"
             f"td: {cv_num(td)}   # image stamp + td = IMU stamp [s]\n")
    return {"vins_config.yaml": main, **files}


def write_vins(result: CalibrationResult, out_dir, imu: str | None = None, overwrite: bool = False) -> list[Path]:
    return [atomic_write_text(Path(out_dir) / n, t, overwrite) for n, t in vins_files(result, imu).items()]
