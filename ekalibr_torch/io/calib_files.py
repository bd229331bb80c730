"""Calibration result files: eKalibr's ``ekalibr_param`` YAML and Kalibr's camchain / imu YAML.

eKalibr (pipeline.md §7): quaternions as {qx, qy, qz, qw}, vectors as {r0c0, r1c0, r2c0}, cereal's
ptr_wrapper / polymorphic wrappers, distortion in veta order (k1, k2, k3, t1, t2) -- converted here from
our OpenCV order (k1, k2, p1, p2, k3).

Kalibr (formats_and_exports.md §5.1-5.2): ``T_cam_imu`` maps reference-IMU coordinates into the camera
(= inverse of our T_br_cj), ``T_cn_cnm1`` maps camera n-1 into camera n, ``timeshift_cam_imu`` is
t_imu = t_cam + shift (= our dt_cj_to_br). Kalibr's radtan has four coefficients: k3 is dropped (with a
warning when it is not zero). ``imu.yaml``: ``T_i_b`` maps the reference IMU into IMU i (inverse of T_br_bi),
``time_offset`` is our dt_bi_to_br (t_ref = t_imu + time_offset).

Every writer is atomic and refuses to overwrite an existing file.
"""
from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import torch
import yaml

from ekalibr_torch._atomic import atomic_write_text
from ekalibr_torch.data.result import (CalibrationResult, CameraCalibration, Extrinsic, ImuCalibration, exportable,
                                       unobservable)
from ekalibr_torch.errors import ConfigError, DataFormatError
from ekalibr_torch.io._common import quat_dict, rotation_from_quat_dict

_PTR_ID = 2147483649  # cereal's first shared-pointer id


def _col(v) -> dict:
    return {f"r{i}c0": float(x) for i, x in enumerate(np.asarray(v).reshape(-1))}


def _from_col(d: dict, n: int) -> np.ndarray:
    return np.array([float(d[f"r{i}c0"]) for i in range(n)])


def _radtan_to_veta(d: np.ndarray) -> list[float]:
    k1, k2, p1, p2, k3 = (float(x) for x in d)
    return [k1, k2, k3, p1, p2]


def _veta_to_radtan(d) -> np.ndarray:
    k1, k2, k3, p1, p2 = (float(x) for x in d)
    return np.array([k1, k2, p1, p2, k3])


# ------------------------------------------------------------------------------------------ eKalibr
def ekalibr_param_dict(result: CalibrationResult) -> dict:
    """The ``CalibParam`` tree of eKalibr's ekalibr_param.all.yaml for a result."""
    imus = [n for n in result.imus]
    cams = [n for n in result.cameras]
    ex = result.extrinsics
    kv = lambda names, fn: [{"key": result.topic(n), "value": fn(n)} for n in names]  # noqa: E731
    intri_imu = []
    for i, n in enumerate(imus):
        c = result.imus[n]
        intri_imu.append({"key": result.topic(n), "value": {"ptr_wrapper": {"id": _PTR_ID + i, "data": {
            "ACCE": {"BIAS": _col(c.accel_bias), "MAP_COEFF": _col(c.accel_map)},
            "GYRO": {"BIAS": _col(c.gyro_bias), "MAP_COEFF": _col(c.gyro_map)},
            "SO3_AtoG": quat_dict(c.R_g_a)}}}})
    intri_cam = []
    for j, n in enumerate(cams):
        c = result.cameras[n]
        # veta's pinhole_brown_t2 (k1, k2, k3, t1, t2) for radtan; pinhole_fisheye (k1..k4, which eKalibr can load
        # but not estimate) for Kannala-Brandt 4
        brown = c.model == "pinhole-radtan"
        fx, fy, cx, cy = (float(x) for x in c.intrinsics)
        intri_cam.append({"key": result.topic(n), "value": {
            "polymorphic_id": _PTR_ID, "polymorphic_name": "pinhole_brown_t2" if brown else "pinhole_fisheye",
            "ptr_wrapper": {"id": _PTR_ID + len(imus) + j, "data": {
                "img_width": int(c.width), "img_height": int(c.height),
                "focal_length_note": "[fx, fy]", "focal_length": [fx, fy],
                "principal_point_note": "[cx, cy]", "principal_point": [cx, cy],
                "disto_param_note": "k1, k2, k3, t1, t2" if brown else "k1, k2, k3, k4",
                "disto_param": _radtan_to_veta(c.distortion) if brown else [float(x) for x in c.distortion]}}}})
    tree = {
        "Header": {"Software": "eKalibr", "Version": "1.0.0", "Address": "written by ekalibr_torch"},
        "EXTRI": {
            "SO3_BiToBr": kv(imus, lambda n: quat_dict(ex[n].R_br_sensor)),
            "POS_BiInBr": kv(imus, lambda n: _col(ex[n].p_br_sensor)),
            "SO3_CjToBr": kv(cams, lambda n: quat_dict(ex[n].R_br_sensor)),
            "POS_CjInBr": kv(cams, lambda n: _col(ex[n].p_br_sensor)),
        },
        "TEMPORAL": {
            "TO_BiToBr": kv(imus, lambda n: float(ex[n].dt_sensor_to_br)),
            "TO_CjToBr": kv(cams, lambda n: float(ex[n].dt_sensor_to_br)),
        },
        "INTRI": {"IMU": intri_imu, "Camera": intri_cam},
        "GRAVITY": _col(result.gravity_w if result.gravity_w is not None else np.array([0.0, 0.0, -9.81])),
    }
    return {"CalibParam": tree}


def _with_verdicts(result: CalibrationResult, tree_fn) -> str:
    """YAML text of ``tree_fn(result)`` with UNOBSERVABLE parameters written as their prior and a comment header
    naming them and why (``data.result.exportable``)."""
    out, notes = exportable(result)
    head = "".join(f"# {line}\n" for line in notes)
    return head + yaml.safe_dump(tree_fn(out), sort_keys=False)


def write_ekalibr_param(result: CalibrationResult, path, overwrite: bool = False, fmt: str | None = None) -> Path:
    """Write eKalibr's ekalibr_param file (same field names and conventions as eKalibr): YAML, or JSON when
    ``fmt="json"`` or the path ends in .json (eKalibr's cereal writes both; ``read_ekalibr_param`` reads both).
    Parameters the data did not determine (``diagnostics["unobservable"]``) are written as their prior and
    listed under a top-level ``Unobservable`` key (outside eKalibr's ``CalibParam``), in YAML also in a comment
    header."""
    def tree(r):
        d = ekalibr_param_dict(r)
        v = unobservable(result)
        if v:
            d["Unobservable"] = [{"parameter": x["parameter"], "reason": x["reason"], "fix": x.get("fix", ""),
                                  "written_as": "prior"} for x in v]
        return d

    fmt = (fmt or ("json" if str(path).endswith(".json") else "yaml")).lower()
    if fmt == "json":
        import json

        return atomic_write_text(path, json.dumps(tree(exportable(result)[0]), indent=4) + "\n", overwrite)
    if fmt != "yaml":
        raise ConfigError(f"output.format: expected 'yaml' or 'json', got {fmt!r}")
    return atomic_write_text(path, _with_verdicts(result, tree), overwrite)


def read_ekalibr_param(path, reference: str | None = None) -> CalibrationResult:
    """Read an ekalibr_param YAML (eKalibr's own or ours) into a CalibrationResult keyed by topic."""
    path = Path(path)
    try:
        root = yaml.safe_load(path.read_text())["CalibParam"]
        ex: dict[str, Extrinsic] = {}
        imus, cams = {}, {}
        def items(lst):
            return {d["key"]: d["value"] for d in (lst or [])}
        so3_b, pos_b = items(root["EXTRI"]["SO3_BiToBr"]), items(root["EXTRI"]["POS_BiInBr"])
        so3_c, pos_c = items(root["EXTRI"]["SO3_CjToBr"]), items(root["EXTRI"]["POS_CjInBr"])
        to_b, to_c = items(root["TEMPORAL"]["TO_BiToBr"]), items(root["TEMPORAL"]["TO_CjToBr"])
        for k in so3_b:
            ex[k] = Extrinsic(rotation_from_quat_dict(so3_b[k]), _from_col(pos_b[k], 3), float(to_b.get(k, 0.0)))
        for k in so3_c:
            ex[k] = Extrinsic(rotation_from_quat_dict(so3_c[k]), _from_col(pos_c[k], 3), float(to_c.get(k, 0.0)))
        for k, v in items(root["INTRI"]["IMU"]).items():
            d = v["ptr_wrapper"]["data"]
            imus[k] = ImuCalibration(gyro_bias=_from_col(d["GYRO"]["BIAS"], 3), accel_bias=_from_col(d["ACCE"]["BIAS"], 3),
                                     gyro_map=_from_col(d["GYRO"]["MAP_COEFF"], 6),
                                     accel_map=_from_col(d["ACCE"]["MAP_COEFF"], 6),
                                     R_g_a=rotation_from_quat_dict(d["SO3_AtoG"]))
        for k, v in items(root["INTRI"]["Camera"]).items():
            d = v["ptr_wrapper"]["data"]
            brown = v.get("polymorphic_name", "pinhole_brown_t2") == "pinhole_brown_t2"
            cams[k] = CameraCalibration(int(d["img_width"]), int(d["img_height"]),
                                        np.array(d["focal_length"] + d["principal_point"], dtype=np.float64),
                                        _veta_to_radtan(d["disto_param"]) if brown else d["disto_param"],
                                        "pinhole-radtan" if brown else v["polymorphic_name"])
        gravity = _from_col(root["GRAVITY"], 3)
    except (KeyError, TypeError, ValueError, IndexError, AttributeError, OSError, ConfigError,
            yaml.YAMLError) as exc:
        raise DataFormatError(f"{path}: not an eKalibr parameter file ({type(exc).__name__}: {exc})") from None
    if reference is None:
        zero = [k for k, e in ex.items() if np.allclose(e.R_br_sensor, np.eye(3)) and not e.p_br_sensor.any() and k in imus]
        names = zero or sorted(imus) or sorted(cams) or sorted(ex)
        if not names:
            raise DataFormatError(f"{path}: an eKalibr parameter file without any sensor")
        reference = names[0]
    return CalibrationResult(reference, ex, cams, imus, gravity)


# ------------------------------------------------------------------------------------------- Kalibr
def _mat(t: np.ndarray) -> list[list[float]]:
    return [[float(x) for x in row] for row in t]


K3_DROP_TOLERANCE_PX = 0.05  # dropping k3 (Kalibr has none) is reported when it moves an image corner more


def _k3_shift_px(cam, k3: float) -> float:
    """Image displacement (px) at the farthest image corner of the radial term k3 r^6 (normalised radius r of
    the corner without distortion: an upper bound for barrel distortion)."""
    fx, fy, cx, cy = (float(v) for v in np.asarray(cam.intrinsics, dtype=np.float64))
    u = np.array([0.0, cam.width]) - cx
    v = np.array([0.0, cam.height]) - cy
    r = float(np.sqrt(((u[:, None] / fx) ** 2 + (v[None, :] / fy) ** 2).max()))
    return abs(float(k3)) * r ** 7 * max(fx, fy)


def kalibr_camchain_dict(result: CalibrationResult) -> dict:
    """Kalibr camchain(-imucam) tree: cam0, cam1, ... in the order of ``result.cameras``."""
    out = {}
    names = list(result.cameras)
    has_imu = result.reference in result.imus
    for j, n in enumerate(names):
        c = result.cameras[n]
        d = np.asarray(c.distortion, dtype=np.float64)
        if c.model == "pinhole-radtan":
            shift = _k3_shift_px(c, d[4])
            if shift > K3_DROP_TOLERANCE_PX:  # a k3 at the noise level of its estimate moves nothing visible
                warnings.warn(f"Kalibr's radtan model has no k3: dropping k3 = {d[4]:.3g} of camera {n} moves the "
                              f"image corners by {shift:.3g} px", stacklevel=2)
            dist, dmodel = [float(x) for x in d[:4]], "radtan"
        else:
            dist, dmodel = [float(x) for x in d], "equidistant"
        entry = {"camera_model": "pinhole", "intrinsics": [float(x) for x in c.intrinsics],
                 "distortion_model": dmodel, "distortion_coeffs": dist,
                 "resolution": [int(c.width), int(c.height)], "rostopic": result.topic(n),
                 "cam_overlaps": [i for i in range(len(names)) if i != j]}
        if has_imu:
            entry["T_cam_imu"] = _mat(np.linalg.inv(result.extrinsics[n].T_br_sensor()))
            entry["timeshift_cam_imu"] = float(result.extrinsics[n].dt_sensor_to_br)
        if j > 0:
            entry["T_cn_cnm1"] = _mat(result.T_s1_s2(n, names[j - 1]))
        out[f"cam{j}"] = entry
    return out


def kalibr_imu_dict(result: CalibrationResult) -> dict:
    """Kalibr imu YAML tree: imu0 is the reference IMU, then the others."""
    names = sorted(result.imus, key=lambda n: (n != result.reference, n))
    out = {}
    for i, n in enumerate(names):
        c = result.imus[n]
        e = result.extrinsics[n]
        identity = np.allclose(c.gyro_map, [1, 1, 1, 0, 0, 0]) and np.allclose(c.accel_map, [1, 1, 1, 0, 0, 0])
        entry = {"T_i_b": _mat(np.linalg.inv(e.T_br_sensor())), "accelerometer_noise_density": c.accel_noise_density,
                 "accelerometer_random_walk": c.accel_random_walk, "gyroscope_noise_density": c.gyro_noise_density,
                 "gyroscope_random_walk": c.gyro_random_walk, "model": "calibrated" if identity else "scale-misalignment",
                 "rostopic": result.topic(n), "time_offset": float(e.dt_sensor_to_br), "update_rate": float(c.rate_hz)}
        if not identity:
            from ekalibr_torch.sensors.imu import upper_triangular
            m = lambda v: _mat(upper_triangular(torch.as_tensor(v)).numpy())  # noqa: E731
            entry["accelerometers"] = {"M": m(c.accel_map)}
            entry["gyroscopes"] = {"M": m(c.gyro_map), "A": _mat(np.zeros((3, 3))), "C_gyro_i": _mat(c.R_g_a)}
        out[f"imu{i}"] = entry
    return out


def write_kalibr_camchain(result: CalibrationResult, path, overwrite: bool = False) -> Path:
    return atomic_write_text(path, _with_verdicts(result, kalibr_camchain_dict), overwrite)


def write_kalibr_imu(result: CalibrationResult, path, overwrite: bool = False) -> Path:
    return atomic_write_text(path, _with_verdicts(result, kalibr_imu_dict), overwrite)


def read_kalibr_camchain(path, reference: str = "imu0") -> CalibrationResult:
    """Read a Kalibr camchain(-imucam) YAML into a CalibrationResult (cameras named by rostopic)."""
    path = Path(path)
    try:
        root = yaml.safe_load(path.read_text())
        cams, ex = {}, {}
        for key in sorted(root, key=lambda k: int(k[3:])):
            e = root[key]
            name = e.get("rostopic", key)
            intr = np.array(e["intrinsics"], dtype=np.float64)
            d = np.array(e["distortion_coeffs"], dtype=np.float64)
            if e["distortion_model"] == "radtan":
                cams[name] = CameraCalibration(int(e["resolution"][0]), int(e["resolution"][1]), intr, np.r_[d, 0.0])
            elif e["distortion_model"] == "equidistant":
                cams[name] = CameraCalibration(int(e["resolution"][0]), int(e["resolution"][1]), intr, d, "pinhole-equi")
            else:
                raise DataFormatError(f"{path}: {key}: unsupported distortion_model {e['distortion_model']!r}")
            if "T_cam_imu" in e:
                t = np.linalg.inv(np.array(e["T_cam_imu"], dtype=np.float64))
                ex[name] = Extrinsic(t[:3, :3], t[:3, 3], float(e.get("timeshift_cam_imu", 0.0)))
    except (KeyError, TypeError, ValueError, yaml.YAMLError) as exc:
        raise DataFormatError(f"{path}: not a Kalibr camchain file ({type(exc).__name__}: {exc})") from None
    ex.setdefault(reference, Extrinsic())
    return CalibrationResult(reference, ex, cams, {}, None)


_IMU_NOISE_KEYS = {"gyroscope_noise_density": "gyro_noise_density", "accelerometer_noise_density": "accel_noise_density",
                   "gyroscope_random_walk": "gyro_random_walk", "accelerometer_random_walk": "accel_random_walk",
                   "update_rate": "rate_hz"}


def read_kalibr_imu(path) -> dict[str, dict[str, float]]:
    """Noise model of a Kalibr IMU file: the input ``imu.yaml`` (one IMU, flat keys) or an output ``imu-*.yaml``
    (``imu0``, ``imu1``... keys). Returns {name: {gyro_noise_density, accel_noise_density, gyro_random_walk,
    accel_random_walk, rate_hz}} (continuous-time densities, Kalibr units), named by ``rostopic`` when present,
    else by the key (``imu0``; the flat file: ``imu``)."""
    path = Path(path)
    try:
        root = yaml.safe_load(path.read_text().replace("%YAML:1.0", ""))  # OpenCV-dialect files too
        entries = {"imu": root} if "gyroscope_noise_density" in root else {k: v for k, v in root.items()
                                                                              if isinstance(v, dict)}
        out = {}
        for key, e in entries.items():
            if "update_rate" not in e and "rate_hz" in e:  # EuRoC's sensor.yaml: Kalibr's keys, rate_hz
                e = {**e, "update_rate": e["rate_hz"]}
            missing = [k for k in _IMU_NOISE_KEYS if k not in e]
            if missing:
                raise DataFormatError(f"{path}: {key}: missing Kalibr IMU key(s) {missing}")
            vals = {ours: float(e[theirs]) for theirs, ours in _IMU_NOISE_KEYS.items()}
            bad = [k for k, v in vals.items() if not np.isfinite(v) or v <= 0]
            if bad:
                raise DataFormatError(f"{path}: {key}: {bad} must be positive and finite, got "
                                      f"{[vals[k] for k in bad]}")
            out[str(e.get("rostopic", key))] = vals
    except DataFormatError:
        raise
    except (OSError, AttributeError, KeyError, TypeError, ValueError, yaml.YAMLError) as exc:
        raise DataFormatError(f"{path}: not a Kalibr IMU file ({type(exc).__name__}: {exc})") from None
    if not out:
        raise DataFormatError(f"{path}: no IMU entry (expected Kalibr's imu.yaml keys {sorted(_IMU_NOISE_KEYS)})")
    return out
