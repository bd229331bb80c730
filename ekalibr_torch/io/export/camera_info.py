"""ROS ``camera_info`` YAML per camera (camera_calibration_parsers layout): K, D, R = I, P = [K | 0].
``plumb_bob`` (k1, k2, p1, p2, k3: OpenCV order, nothing dropped) or ``equidistant`` (k1..k4). No extrinsics or
time offsets (camera_info has none)."""
from __future__ import annotations

from pathlib import Path

import yaml

from ekalibr_torch._atomic import atomic_write_text, file_stem
from ekalibr_torch.data.result import CalibrationResult


def camera_info_dict(cam, name: str) -> dict:
    fx, fy, cx, cy = (float(x) for x in cam.intrinsics)
    d = [float(x) for x in cam.distortion]
    return {"image_width": int(cam.width), "image_height": int(cam.height), "camera_name": name,
            "camera_matrix": {"rows": 3, "cols": 3, "data": [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0]},
            "distortion_model": "plumb_bob" if cam.model == "pinhole-radtan" else "equidistant",
            "distortion_coefficients": {"rows": 1, "cols": len(d), "data": d},
            "rectification_matrix": {"rows": 3, "cols": 3, "data": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0]},
            "projection_matrix": {"rows": 3, "cols": 4, "data": [fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0, 0, 1.0, 0]}}


def write_camera_info(result: CalibrationResult, out_dir, imu: str | None = None, overwrite: bool = False) -> list[Path]:
    """One ``camera_info_<camera>.yaml`` per camera (``imu`` is ignored)."""
    return [atomic_write_text(Path(out_dir) / f"camera_info_{file_stem(n)}.yaml",
                              yaml.safe_dump(camera_info_dict(c, n), sort_keys=False), overwrite)
            for n, c in result.cameras.items()]
