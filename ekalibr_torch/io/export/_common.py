"""What every exporter needs: the rig as one consumer sees it (one IMU as the body frame, cameras in it, each
camera's time offset onto that IMU's clock), OpenCV-FileStorage text helpers, and the run directory reader.

Conventions (formats_and_exports.md §5.5): internally every transform is ``T_<to>_<from>``; the exporters write
camera->IMU transforms (``T_imu_cam``), which all the VIO consumers want, and the time offset as
``t_imu = t_cam + dt_cam_to_imu`` (Kalibr's ``timeshift_cam_imu``, VINS ``td``, Basalt ``cam_time_offset_ns``).
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ekalibr_torch.data.result import CalibrationResult, CameraCalibration, ImuCalibration
from ekalibr_torch.errors import ConfigError, DataFormatError


class ExportWarning(UserWarning):
    """A consumer cannot hold part of the calibration (no time-offset field, fewer distortion terms, ...)."""


def warn(msg: str) -> None:
    warnings.warn(msg, ExportWarning, stacklevel=3)


@dataclass
class CameraView:
    """One camera seen from the body IMU: T_imu_cam (4, 4) maps camera points into the IMU frame (metres);
    dt_cam_to_imu seconds with t_imu = t_cam + dt_cam_to_imu; the camera's intrinsics; its topic."""

    name: str
    topic: str
    T_imu_cam: np.ndarray
    dt_cam_to_imu: float
    camera: CameraCalibration


@dataclass
class RigView:
    """The rig as a single-IMU consumer sees it: ``imu`` is the body frame (None without IMU)."""

    imu_name: str | None
    imu: ImuCalibration | None
    cameras: list[CameraView]
    gravity_norm: float

    def T_ci_cj(self, i: int, j: int) -> np.ndarray:
        """4x4 taking camera j's points into camera i."""
        return np.linalg.inv(self.cameras[i].T_imu_cam) @ self.cameras[j].T_imu_cam


def rig_view(result: CalibrationResult, imu: str | None = None) -> RigView:
    """The result re-expressed relative to ``imu`` (default: the reference IMU); cameras in result order."""
    if imu is None:
        imu = result.reference if result.reference in result.imus else (sorted(result.imus) or [None])[0]
    elif imu not in result.imus:
        raise ConfigError(f"export: IMU {imu!r} is not one of the calibrated IMUs {sorted(result.imus)}")
    if not result.cameras:
        raise ConfigError("export: the result has no camera; the VIO exports need at least one")
    base = imu if imu is not None else next(iter(result.cameras))
    dt_base = result.extrinsics[base].dt_sensor_to_br
    cams = []
    for n, c in result.cameras.items():
        e = result.extrinsics[n]
        # t_br = t_cam + dt_cam_to_br and t_br = t_imu + dt_imu_to_br  =>  t_imu = t_cam + (dt_cam - dt_imu)
        cams.append(CameraView(n, result.topic(n), result.T_s1_s2(base, n), float(e.dt_sensor_to_br - dt_base), c))
    g = float(np.linalg.norm(result.gravity_w)) if result.gravity_w is not None else 9.81
    return RigView(imu, result.imus.get(imu) if imu else None, cams, g)


def require_imu(view: RigView, consumer: str) -> ImuCalibration:
    if view.imu is None:
        raise ConfigError(f"export to {consumer}: the calibration has no IMU (a visual-inertial consumer needs one)")
    return view.imu


def single_time_offset(view: RigView, consumer: str) -> float:
    """Consumers with one camera-IMU offset: camera 0's, with a warning when the cameras disagree by > 0.1 ms."""
    dts = [c.dt_cam_to_imu for c in view.cameras]
    if max(dts) - min(dts) > 1e-4:
        warn(f"{consumer} has one camera-IMU time offset for all cameras; the cameras' offsets differ "
             f"({', '.join(f'{c.name}: {c.dt_cam_to_imu * 1e3:.3f} ms' for c in view.cameras)}): writing "
             f"{view.cameras[0].name}'s; shift the other cameras' stamps by the difference")
    return dts[0]


def radtan4(cam: CameraCalibration, consumer: str) -> list[float]:
    """k1, k2, p1, p2 of a 5-coefficient radtan camera (warns when k3 is dropped)."""
    d = [float(x) for x in cam.distortion]
    if abs(d[4]) > 0:
        warn(f"{consumer} radtan has no k3: dropping k3 = {d[4]:.4g}")
    return d[:4]


# ------------------------------------------------------------------------------ OpenCV FileStorage text
def cv_header() -> str:
    return "%YAML:1.0\n---\n"


def cv_num(x: float) -> str:
    return repr(float(x))


def cv_matrix(name: str, m: np.ndarray, indent: str = "") -> str:
    """A ``!!opencv-matrix`` block (rows, cols, dt: d, row-major data)."""
    m = np.atleast_2d(np.asarray(m, dtype=np.float64))
    data = ", ".join(cv_num(x) for x in m.reshape(-1))
    return (f"{indent}{name}: !!opencv-matrix\n{indent}   rows: {m.shape[0]}\n{indent}   cols: {m.shape[1]}\n"
            f"{indent}   dt: d\n{indent}   data: [{data}]\n")


def cv_list(v) -> str:
    return "[" + ", ".join(cv_num(x) for x in np.asarray(v, dtype=np.float64).reshape(-1)) + "]"


def cv_str(s: str) -> str:
    return '"' + str(s).replace("\\", "\\\\").replace('"', '\\"') + '"'


# ---------------------------------------------------------------------------------------- run directory
def read_run(run_dir) -> CalibrationResult:
    """The final calibration of a run directory: ekalibr_param.yaml (extrinsics, time offsets, intrinsics of
    both camera models, IMU biases and maps, gravity) plus the IMU noise model from imu.yaml when present."""
    from ekalibr_torch.io.calib_files import read_ekalibr_param, read_kalibr_imu

    run_dir = Path(run_dir)
    p = next((q for q in (run_dir / "ekalibr_param.yaml", run_dir / "ekalibr_param.json") if q.exists()), None)
    if p is None:
        raise DataFormatError(f"{run_dir}: not a finished run directory (no ekalibr_param.yaml / .json)")
    result = read_ekalibr_param(p)
    imu_yaml = run_dir / "imu.yaml"
    if imu_yaml.exists():
        for name, noise in read_kalibr_imu(imu_yaml).items():
            if name in result.imus:
                for k, v in noise.items():
                    setattr(result.imus[name], k, v)
    elif result.imus:
        warn(f"{run_dir}: no imu.yaml, the exported IMU noise is the library default")
    return result
