"""Writers of a simulated scenario: recording (via ekalibr_torch.io), ground truth as YAML + npz."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import yaml

from ekalibr_torch.data.rig import RigData
from ekalibr_torch.errors import ConfigError
from ekalibr_torch.sim._config import scenario_to_dict

TRUTH_YAML = "ground_truth.yaml"
TRUTH_NPZ = "ground_truth.npz"
SCENARIO_YAML = "scenario.yaml"


def _mat(a) -> list:
    return np.asarray(a, dtype=np.float64).tolist()


def _quat_wxyz(R: np.ndarray) -> list:
    from ekalibr_torch.lie import matrix_to_quat

    return matrix_to_quat(torch.as_tensor(np.asarray(R, dtype=np.float64))).numpy().tolist()


def truth_to_dict(result) -> dict:
    """Plain dict (floats, ints, strings, lists) of the ground truth, for YAML."""
    tr = result.truth
    sc = result.scenario
    so3, pos = tr.so3_spline, tr.pos_spline
    out = {
        "scenario": sc.name, "seed": int(result.seed), "duration_s": float(sc.duration_s),
        "t_begin_ns": int(tr.t_begin_ns), "t_end_ns": int(tr.t_end_ns),
        "time_convention": "t_br = t_sensor + dt_sensor_to_br; stamps int64 ns on each sensor's clock",
        "reference_imu": tr.reference_imu, "gravity_w": _mat(tr.gravity_w),
        "board": {"type": tr.board.type.value, "cols": int(tr.board.cols), "rows": int(tr.board.rows),
                  "spacing": float(tr.board.spacing), "radius_rate": float(tr.board.radius_rate),
                  "radius": float(tr.board.radius), "margin_m": float(tr.board_margin_m)},
        "splines": {"file": TRUTH_NPZ, "order": int(so3.order), "t0_ns": int(so3.t0_ns), "dt_ns": int(so3.dt_ns),
                    "num_knots": int(so3.num_knots), "so3_knots": "so3_knots_wxyz (R_w_br)",
                    "pos_knots": "pos_knots (p_w_br, m)"},
        "imus": {}, "cameras": {},
        "detections": {"file": TRUTH_NPZ, "definition": "centre of the conic fitted to the projected, distorted "
                       "circle boundary (32 points); -1 where the circle is not completely in the image",
                       "rate_hz": float(sc.detection_rate_hz), "noise_px_in_recording": float(sc.detection_noise_px)},
        "stats": _plain(result.stats),
    }
    for name, m in tr.imus.items():
        spec = next(s for s in sc.imus if s.name == name)
        intr = m.intrinsics
        out["imus"][name] = {
            "R_br_bi": _mat(m.R_br_bi), "q_br_bi_wxyz": _quat_wxyz(m.R_br_bi), "p_br_bi": _mat(m.p_br_bi),
            "dt_bi_to_br": float(m.dt_bi_to_br), "rate_hz": float(spec.rate_hz),
            "gyro_noise_density": float(spec.gyro_noise_density), "accel_noise_density": float(spec.accel_noise_density),
            "gyro_random_walk": float(spec.gyro_random_walk), "accel_random_walk": float(spec.accel_random_walk),
            "gyro_bias_initial": _mat(intr.gyro_bias), "accel_bias_initial": _mat(intr.accel_bias),
            "gyro_bias_final": _mat(m.gyro_bias[-1]) if len(m.gyro_bias) else None,
            "accel_bias_final": _mat(m.accel_bias[-1]) if len(m.accel_bias) else None,
            "gyro_bias_mean": _mat(m.gyro_bias.mean(0)) if len(m.gyro_bias) else None,
            "accel_bias_mean": _mat(m.accel_bias.mean(0)) if len(m.accel_bias) else None,
            "gyro_map": _mat(intr.gyro_map), "accel_map": _mat(intr.accel_map), "R_g_a": _mat(intr.R_g_a),
            "q_g_a_wxyz": _quat_wxyz(np.asarray(intr.R_g_a)),
        }
    for name, c in tr.cameras.items():
        spec = next(s for s in sc.cameras if s.name == name)
        out["cameras"][name] = {
            "kind": c.kind, "model": spec.model, "width": int(spec.width), "height": int(spec.height),
            "intrinsics_fx_fy_cx_cy": _mat(c.model.intrinsics.detach()), "dist": _mat(c.model.distortion.detach()),
            "dist_order": "k1, k2, p1, p2, k3" if spec.model == "pinhole_radtan" else "k1, k2, k3, k4",
            "R_br_cj": _mat(c.R_br_cj), "q_br_cj_wxyz": _quat_wxyz(c.R_br_cj), "p_br_cj": _mat(c.p_br_cj),
            "dt_cj_to_br": float(c.dt_cj_to_br),
        }
    return out


def _plain(v):
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, (np.floating, float)):
        return float(v)
    if isinstance(v, (np.integer, int)) and not isinstance(v, bool):
        return int(v)
    return v


def write_truth(result, out_dir) -> tuple[Path, Path]:
    """Write ground_truth.yaml (yaml.safe_dump of plain floats/lists) and ground_truth.npz (spline knots,
    bias trajectories, true detections and projected centres, 200 Hz poses of every sensor) into ``out_dir``."""
    out_dir = Path(out_dir)
    tr = result.truth
    y = out_dir / TRUTH_YAML
    with open(y, "x", encoding="utf-8") as fh:
        yaml.safe_dump(truth_to_dict(result), fh, sort_keys=False)
    arrays = {"so3_knots_wxyz": tr.so3_spline.knot_quaternions().detach().numpy(),
              "pos_knots": tr.pos_spline.knots.detach().numpy(),
              "spline_t0_ns": np.int64(tr.so3_spline.t0_ns), "spline_dt_ns": np.int64(tr.so3_spline.dt_ns)}
    for name, m in tr.imus.items():
        arrays[f"imu/{name}/t_ns"] = m.t_ns
        arrays[f"imu/{name}/gyro_bias"] = m.gyro_bias
        arrays[f"imu/{name}/accel_bias"] = m.accel_bias
    for name, d in tr.detections.items():
        arrays[f"det/{name}/t_ns"] = d.t_ns
        arrays[f"det/{name}/ellipse_centers"] = d.pixels
        arrays[f"det/{name}/valid"] = d.valid
        arrays[f"det/{name}/projected_centers"] = tr.projected_centers[name]
        if d.center_velocity is not None:
            arrays[f"det/{name}/center_velocity"] = d.center_velocity
    # sampled poses of every sensor (200 Hz on its own clock), for consumers that do not use the splines
    from ekalibr_torch.lie import matrix_to_quat

    for name in list(tr.imus) + list(tr.cameras):
        t_ns = np.arange(tr.t_begin_ns, tr.t_end_ns + 1, 5_000_000, dtype=np.int64)
        R, pw = tr.sensor_pose(name, t_ns)
        arrays[f"pose/{name}/t_ns"] = t_ns
        arrays[f"pose/{name}/q_w_s_wxyz"] = matrix_to_quat(torch.as_tensor(R)).numpy()
        arrays[f"pose/{name}/p_w_s"] = pw
    arrays["board_points"] = tr.board.points()
    n = out_dir / TRUTH_NPZ
    with open(n, "xb") as fh:
        np.savez(fh, **arrays)
    return y, n


def read_truth_splines(path):
    """(SO3Spline R_w_br, RnSpline p_w_br) from a ground_truth.npz written by :func:`write_truth`."""
    from ekalibr_torch.spline.rn import RnSpline
    from ekalibr_torch.spline.so3 import SO3Spline

    z = np.load(path)
    t0, dt = int(z["spline_t0_ns"]), int(z["spline_dt_ns"])
    return SO3Spline(torch.as_tensor(z["so3_knots_wxyz"]), t0, dt), RnSpline(torch.as_tensor(z["pos_knots"]), t0, dt)


def write_recording(rig: RigData, out_dir, fmt: str = "npz") -> list[Path]:
    """Write the recording with the IO writers: ``recording.npz`` (everything) or ``recording.bag`` (ROS1:
    events, IMUs, images) plus ``detections.npz`` (ROS has no message for detections)."""
    from ekalibr_torch.io import write_npz, write_rosbag1

    out_dir = Path(out_dir)
    if fmt == "npz":
        return [write_npz(rig, out_dir / "recording.npz")]
    if fmt == "bag":
        paths = [write_rosbag1(rig, out_dir / "recording.bag")]
        if rig.detections:
            paths.append(write_npz(RigData(detections=rig.detections), out_dir / "detections.npz"))
        return paths
    raise ConfigError(f"format: unknown output format {fmt!r}; expected 'npz' or 'bag'")


def write_result(result, out_dir, fmt: str = "npz") -> list[Path]:
    """Write recording, ground truth and the scenario into a new or empty folder (never overwrites)."""
    out_dir = Path(out_dir)
    if out_dir.exists() and (not out_dir.is_dir() or any(out_dir.iterdir())):
        raise FileExistsError(f"{out_dir}: exists and is not an empty folder; refusing to overwrite")
    if fmt not in ("npz", "bag"):
        raise ConfigError(f"format: unknown output format {fmt!r}; expected 'npz' or 'bag'")
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = write_recording(result.rig, out_dir, fmt)
    paths.extend(write_truth(result, out_dir))
    sp = out_dir / SCENARIO_YAML
    with open(sp, "x", encoding="utf-8") as fh:
        yaml.safe_dump(scenario_to_dict(result.scenario), fh, sort_keys=False)
    paths.append(sp)
    return paths
