"""Small simulated inputs in the pipeline's file layouts, and corruptions of them (robustness tests, fuzzing).

``write_detections_folder(out, ...)`` writes the ``data=detections`` layout of a short simulated rig:
``cam0_detections.csv`` (t_ns,point_id,u,v), ``board_points.csv`` (point_id,x,y,z), ``cam0_sensor.yaml``
(EuRoC sensor.yaml), ``imu0.csv`` (EuRoC IMU CSV: t_ns, gyro rad/s, accel m/s^2), with optional unit / scale
mistakes applied on the way (what a user with a wrong unit convention or board size would hand over).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass
class SimFolder:
    """A written detections folder and the overrides that run the pipeline on it."""

    path: Path
    overrides: list

    def args(self, *extra) -> list:
        return [*self.overrides, *extra]


_CACHE: dict = {}


def simulated_rig(duration_s: float = 4.0, seed: int = 0):
    """(RigData with detections, ground truth) of the default simulated rig, without rendering (cached)."""
    key = (duration_s, seed)
    if key not in _CACHE:
        from ekalibr_torch.sim import default_scenario, simulate

        res = simulate(default_scenario(duration_s), seed=seed, render=False)
        _CACHE[key] = (res.rig, res.truth)
    return _CACHE[key]


def write_detections_folder(out, duration_s: float = 4.0, seed: int = 0, *, accel_factor: float = 1.0,
                            gyro_factor: float = 1.0, board_scale: float = 1.0, imu_rows=None) -> SimFolder:
    """Write the simulated cam_left + imu_left as ``data=detections`` folder ``out`` (new or empty).

    Args:
        accel_factor, gyro_factor: multiply the written IMU values (1/9.81: accelerometer in g; 180/pi: deg/s).
        board_scale: multiply the written board points (10: a board spacing ten times too large).
        imu_rows: optional callable (t_ns, gyro, accel) -> (t_ns, gyro, accel) applied to the rows before writing
            (NaN rows, out-of-order rows, huge values, ...).
    """
    rig, truth = simulated_rig(duration_s, seed)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    det = rig.detections["cam_left"]
    g, i = np.nonzero(det.valid)
    uv = det.pixels[g, i]
    lines = ["t_ns,point_id,u,v\n"] + [f"{int(t)},{int(p)},{u:.6f},{v:.6f}\n" for t, p, (u, v) in zip(det.t_ns[g], i, uv)]
    (out / "cam0_detections.csv").write_text("".join(lines))
    pts = det.board_points * board_scale
    (out / "board_points.csv").write_text("point_id,x,y,z\n" + "".join(
        f"{k},{x:.9g},{y:.9g},{z:.9g}\n" for k, (x, y, z) in enumerate(pts)))
    m = truth.cameras["cam_left"].model
    fx, fy, cx, cy = (float(v) for v in m.intrinsics.detach())
    dist = [float(v) for v in m.distortion.detach()]
    (out / "cam0_sensor.yaml").write_text(
        f"sensor_type: camera\ncamera_model: pinhole\nresolution: [{int(m.width)}, {int(m.height)}]\n"
        f"intrinsics: [{fx:.17g}, {fy:.17g}, {cx:.17g}, {cy:.17g}]\ndistortion_model: radial-tangential\n"
        "distortion_coefficients: [" + ", ".join(f"{d:.17g}" for d in dist) + "]\n")
    imu = rig.imus["imu_left"]
    t, w, a = imu.t_ns.copy(), imu.gyro * gyro_factor, imu.accel * accel_factor
    if imu_rows is not None:
        t, w, a = imu_rows(t, w, a)
    rows = ["#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
            "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]\n"]
    rows += [f"{int(tt)},{x[0]:.17g},{x[1]:.17g},{x[2]:.17g},{y[0]:.17g},{y[1]:.17g},{y[2]:.17g}\n" for tt, x, y in zip(t, w, a)]
    (out / "imu0.csv").write_text("".join(rows))
    ov = ["data=detections", f"data.path={out}", "data.cameras=[cam0]", "data.imus=[imu0]", "data.reference_imu=imu0",
          "data.intrinsics=file", "output.rerun=false", "output.plots=false", "stages.batch.stages=1"]
    return SimFolder(out, ov)
