"""CalibrationResult: every estimated parameter of a rig, with standard deviations and diagnostics.

Plain numpy inside (it is an output record, written to YAML and reports). Frames and names follow
docs/conventions.md: every sensor has R_br_sensor, p_br_sensor (its pose in the reference frame br) and
dt_sensor_to_br (t_br = t_sensor + dt_sensor_to_br). The reference sensor has identity / zero.
"""
from __future__ import annotations

import copy
import warnings
from dataclasses import dataclass, field

import numpy as np

from ekalibr_torch._deprecated import deprecation_message, renamed_fields
from ekalibr_torch.errors import ConfigError, ShapeError


def _vec(name: str, v, n: int) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    if a.shape != (n,):
        raise ShapeError(f"{name}: expected {n} values, got shape {np.asarray(v).shape}")
    return a


@renamed_fields(R_br_s="R_br_sensor", p_br_s="p_br_sensor", dt_s_to_br="dt_sensor_to_br")
@dataclass
class Extrinsic:
    """Pose and time offset of one sensor relative to the reference frame br.

    R_br_sensor (3, 3), p_br_sensor (3,) metres, dt_sensor_to_br seconds. std_*: 1-sigma uncertainties
    (rotation as a right-perturbation tangent in degrees (3,), translation in mm (3,), offset in ms), None if
    unknown. The former names R_br_s, p_br_s, dt_s_to_br (a trailing ``_s`` reads as seconds) still work,
    with a DeprecationWarning.
    """

    R_br_sensor: np.ndarray = field(default_factory=lambda: np.eye(3))
    p_br_sensor: np.ndarray = field(default_factory=lambda: np.zeros(3))
    dt_sensor_to_br: float = 0.0
    std_rot_deg: np.ndarray | None = None
    std_p_mm: np.ndarray | None = None
    std_dt_ms: float | None = None

    def __post_init__(self) -> None:
        self.R_br_sensor = np.asarray(self.R_br_sensor, dtype=np.float64)
        if self.R_br_sensor.shape != (3, 3):
            raise ShapeError(f"Extrinsic.R_br_sensor: expected (3, 3), got {self.R_br_sensor.shape}")
        self.p_br_sensor = _vec("Extrinsic.p_br_sensor", self.p_br_sensor, 3)
        self.dt_sensor_to_br = float(self.dt_sensor_to_br)

    def T_br_sensor(self) -> np.ndarray:
        """(4, 4) homogeneous transform mapping sensor-frame points into br."""
        t = np.eye(4)
        t[:3, :3], t[:3, 3] = self.R_br_sensor, self.p_br_sensor
        return t

    def T_br_s(self) -> np.ndarray:
        """Deprecated name of :meth:`T_br_sensor`."""
        warnings.warn(deprecation_message("Extrinsic", "T_br_s", "T_br_sensor"), DeprecationWarning, stacklevel=2)
        return self.T_br_sensor()


@dataclass
class CameraCalibration:
    """Intrinsics of one camera: model 'pinhole-radtan' (dist k1, k2, p1, p2, k3) or 'pinhole-equi' (k1..k4)."""

    width: int
    height: int
    intrinsics: np.ndarray  # fx, fy, cx, cy
    distortion: np.ndarray
    model: str = "pinhole-radtan"
    std_intrinsics: np.ndarray | None = None
    std_distortion: np.ndarray | None = None
    is_event_camera: bool = True

    def __post_init__(self) -> None:
        from ekalibr_torch.sensors.models import MODELS, canonical_name

        self.model = canonical_name(self.model, "CameraCalibration.model")
        self.intrinsics = _vec("CameraCalibration.intrinsics", self.intrinsics, 4)
        self.distortion = _vec("CameraCalibration.distortion", self.distortion, MODELS[self.model].num_dist)


@dataclass
class ImuCalibration:
    """Intrinsics and noise model of one IMU (eKalibr's layout, see sensors/imu.py)."""

    gyro_bias: np.ndarray = field(default_factory=lambda: np.zeros(3))
    accel_bias: np.ndarray = field(default_factory=lambda: np.zeros(3))
    gyro_map: np.ndarray = field(default_factory=lambda: np.array([1.0, 1, 1, 0, 0, 0]))
    accel_map: np.ndarray = field(default_factory=lambda: np.array([1.0, 1, 1, 0, 0, 0]))
    R_g_a: np.ndarray = field(default_factory=lambda: np.eye(3))
    gyro_noise_density: float = 1.87e-4
    accel_noise_density: float = 1.86e-3
    gyro_random_walk: float = 2.66e-5
    accel_random_walk: float = 4.33e-4
    rate_hz: float = 200.0

    def __post_init__(self) -> None:
        self.gyro_bias = _vec("ImuCalibration.gyro_bias", self.gyro_bias, 3)
        self.accel_bias = _vec("ImuCalibration.accel_bias", self.accel_bias, 3)
        self.gyro_map = _vec("ImuCalibration.gyro_map", self.gyro_map, 6)
        self.accel_map = _vec("ImuCalibration.accel_map", self.accel_map, 6)
        self.R_g_a = np.asarray(self.R_g_a, dtype=np.float64).reshape(3, 3)


@dataclass
class CalibrationResult:
    """Everything a calibration run estimated.

    Attributes:
        reference: name of the reference sensor (frame br).
        extrinsics: sensor name -> Extrinsic (every IMU and camera, the reference included).
        cameras: camera name -> CameraCalibration. imus: IMU name -> ImuCalibration.
        gravity_w: (3,) gravity in the board/world frame, m/s^2 (None when not estimated).
        residual_stats: group name -> {"count", "rms", "normalised_rms", ...} (normalised = in sigma units).
        diagnostics: free-form numbers (singular values, costs, iteration counts, timings).
        topics: sensor name -> ROS topic (for exports), defaults to the name.
    """

    reference: str
    extrinsics: dict[str, Extrinsic] = field(default_factory=dict)
    cameras: dict[str, CameraCalibration] = field(default_factory=dict)
    imus: dict[str, ImuCalibration] = field(default_factory=dict)
    gravity_w: np.ndarray | None = None
    residual_stats: dict[str, dict] = field(default_factory=dict)
    diagnostics: dict = field(default_factory=dict)
    topics: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in list(self.cameras) + list(self.imus):
            if name not in self.extrinsics:
                self.extrinsics[name] = Extrinsic()
        if self.reference not in self.extrinsics:
            raise ConfigError(f"CalibrationResult.reference {self.reference!r} is not one of the sensors "
                              f"{sorted(self.extrinsics)}")
        if self.gravity_w is not None:
            self.gravity_w = _vec("CalibrationResult.gravity_w", self.gravity_w, 3)

    def topic(self, name: str) -> str:
        return self.topics.get(name, name)

    def T_s1_s2(self, s1: str, s2: str) -> np.ndarray:
        """4x4 transform mapping points of sensor s2 into sensor s1."""
        return np.linalg.inv(self.extrinsics[s1].T_br_sensor()) @ self.extrinsics[s2].T_br_sensor()


# The export view of a result: what the batch stored as UNOBSERVABLE (calib.unobservable decides it) and the
# copy the writers in io/ export. It reads the record only, so it lives with the record, below io.
def sensor_of(parameter: str) -> str | None:
    """The sensor name of a block name ("p_br_bi imu1" -> "imu1"; "gravity" -> None)."""
    parts = parameter.split(" ", 1)
    return parts[1] if len(parts) == 2 else None


def unobservable(result) -> list[dict]:
    """The verdicts (dicts of :meth:`Verdict.as_dict` plus "prior") stored in ``result.diagnostics``."""
    return list((result.diagnostics or {}).get("unobservable") or [])


def exportable(result) -> tuple[object, list[str]]:
    """(a copy of ``result`` with every UNOBSERVABLE parameter replaced by its prior, comment lines naming
    them and why) for the exporters. A result without verdicts comes back unchanged with no comments."""
    verdicts = unobservable(result)
    if not verdicts:
        return result, []
    out = copy.deepcopy(result)
    lines = ["UNOBSERVABLE parameters: the recording did not determine them; written as their prior, not as "
             "an estimate:"]
    for v in verdicts:
        s = sensor_of(v["parameter"])
        prior = v.get("prior")
        if prior is not None:
            if v["kind"] == "gravity" and out.gravity_w is not None:
                out.gravity_w = np.asarray(prior, dtype=np.float64)
            elif s in out.extrinsics:
                e = out.extrinsics[s]
                if v["kind"] == "lever_arm":
                    e.p_br_sensor, e.std_p_mm = np.asarray(prior, dtype=np.float64), None
                elif v["kind"] == "rotation":
                    e.R_br_sensor, e.std_rot_deg = np.asarray(prior, dtype=np.float64).reshape(3, 3), None
                elif v["kind"] == "time_offset":
                    e.dt_sensor_to_br, e.std_dt_ms = float(prior), None
        lines.append(f"  {v['parameter']}: {v['reason']}; fix: {v['fix']}")
    return out, lines
