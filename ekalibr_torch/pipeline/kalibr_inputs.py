"""Kalibr files as inputs (``data.kalibr.*``), applied to any data source after it is loaded:

* ``camchain``: a Kalibr ``camchain.yaml`` / ``camchain-imucam.yaml`` (ours included): every camera's intrinsics,
  held fixed (the intrinsics stage is skipped). With ``camchain_priors: true`` its ``T_cam_imu`` and
  ``timeshift_cam_imu`` also become spatiotemporal priors of each camera relative to the reference IMU
  (``calib.priors`` semantics: relative to the reference IMU a prior fixes the parameter).
* ``imu``: Kalibr's ``imu.yaml`` (one IMU, flat keys) or an ``imu-*.yaml`` / our ``imu.yaml`` (imu0, imu1 ...):
  noise densities and random walks for the IMUs (a single flat entry applies to every IMU).
* ``target``: Kalibr's ``target.yaml`` (aprilgrid / checkerboard / circlegrid) as the board (``io.kalibr_target``).

Kalibr names sensors by ``rostopic``; they are matched to the recording's sensors by name (with or without the
leading '/'), else by order (cam0, cam1 ... = the recording's cameras in order) when the counts agree.
"""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from ekalibr_torch.errors import ConfigError


def _match(file_names: list[str], rig_names: list[str], what: str, path) -> dict[str, str]:
    """file sensor name -> rig sensor name."""
    def key(s: str) -> str:
        return s.strip("/").replace("/", "_")

    out = {}
    for f in file_names:
        hit = [r for r in rig_names if r == f or key(r) == key(f)]
        if len(hit) == 1:
            out[f] = hit[0]
    if len(out) == len(file_names):
        return out
    if len(file_names) == len(rig_names):
        return dict(zip(file_names, rig_names))
    raise ConfigError(f"data.kalibr.{what} ({path}): its sensors {file_names} match neither the names nor the number "
                      f"of the recording's {what == 'imu' and 'IMUs' or 'cameras'} {rig_names}")


def apply_kalibr_inputs(kcfg, data) -> list[str]:
    """Apply ``data.kalibr`` (a mapping or None) to a pipeline LoadedData in place; returns one line per file."""
    if not kcfg:
        return []
    kcfg = dict(kcfg)
    known = {"camchain", "camchain_priors", "imu", "target"}
    if set(kcfg) - known:
        raise ConfigError(f"data.kalibr: unknown key(s) {sorted(set(kcfg) - known)}; expected {sorted(known)}")
    msgs = []
    rig = data.rig
    if kcfg.get("target"):
        from ekalibr_torch.pipeline.board_config import board_from_config

        data.board = board_from_config(str(kcfg["target"]), "data.kalibr.target")
        msgs.append(f"data.kalibr.target: board {data.board} from {kcfg['target']}")
    if kcfg.get("imu"):
        from ekalibr_torch.io.calib_files import read_kalibr_imu

        path = Path(str(kcfg["imu"]))
        if not path.is_file():
            raise ConfigError(f"data.kalibr.imu: {path} is not a file (expected Kalibr's imu.yaml)")
        noise = read_kalibr_imu(path)
        names = sorted(rig.imus)
        if not names:
            raise ConfigError(f"data.kalibr.imu: {path} given but the recording has no IMU")
        if len(noise) == 1 and next(iter(noise)) not in names:  # one flat entry (Kalibr's imu.yaml): every IMU
            per = {n: next(iter(noise.values())) for n in names}
        else:
            m = _match(list(noise), names, "imu", path)
            per = {m[k]: v for k, v in noise.items()}
        imus = dict(rig.imus)
        for n, v in per.items():
            imus[n] = replace(imus[n], gyro_noise_density=v["gyro_noise_density"],
                              accel_noise_density=v["accel_noise_density"], gyro_random_walk=v["gyro_random_walk"],
                              accel_random_walk=v["accel_random_walk"])
            t = np.asarray(imus[n].t_ns, dtype=np.float64)
            rate = (len(t) - 1) / ((t[-1] - t[0]) * 1e-9) if len(t) > 1 and t[-1] > t[0] else float("nan")
            note = "" if not np.isfinite(rate) or abs(rate / v["rate_hz"] - 1) < 0.2 else \
                f" (note: its update_rate {v['rate_hz']:g} Hz differs from the recording's {rate:.0f} Hz)"
            msgs.append(f"data.kalibr.imu: {n}: gyro {v['gyro_noise_density']:.3g} rad/s/sqrt(Hz), accel "
                        f"{v['accel_noise_density']:.3g} m/s^2/sqrt(Hz), random walks {v['gyro_random_walk']:.3g} / "
                        f"{v['accel_random_walk']:.3g} from {path}{note}")
        rig.imus = imus
    if kcfg.get("camchain"):
        from ekalibr_torch.io.calib_files import read_kalibr_camchain
        from ekalibr_torch.sensors.models import from_calibration

        path = Path(str(kcfg["camchain"]))
        if not path.is_file():
            raise ConfigError(f"data.kalibr.camchain: {path} is not a file (expected Kalibr's camchain.yaml)")
        ref = rig.reference_imu or "imu0"
        chain = read_kalibr_camchain(path, reference=ref)
        rig_cams = list(data.cameras) or sorted(set(rig.detections) | set(rig.events) | set(rig.frames))
        m = _match(list(chain.cameras), rig_cams, "camchain", path)
        for f, n in m.items():
            data.cameras[n] = from_calibration(chain.cameras[f])
            c = chain.cameras[f]
            msgs.append(f"data.kalibr.camchain: {n} <- {f} ({c.model}, fx fy cx cy {np.round(c.intrinsics, 3).tolist()}"
                        f"), fixed")
        missing = [n for n in rig_cams if data.cameras.get(n) is None]
        if missing:
            raise ConfigError(f"data.kalibr.camchain ({path}) has no intrinsics for camera(s) {missing}")
        data.fixed_intrinsics = True
        if kcfg.get("camchain_priors"):
            from ekalibr_torch.calib.priors import SpatTempPrior

            if not rig.imus:
                raise ConfigError("data.kalibr.camchain_priors: the recording has no IMU to relate the cameras to")
            priors = []
            for f, n in m.items():
                e = chain.extrinsics.get(f)
                if e is None:
                    raise ConfigError(f"data.kalibr.camchain_priors: {path} has no T_cam_imu for {f}")
                priors += [SpatTempPrior("rotation", n, rig.reference_imu, e.R_br_sensor),
                           SpatTempPrior("position", n, rig.reference_imu, e.p_br_sensor),
                           SpatTempPrior("time_offset", n, rig.reference_imu, float(e.dt_sensor_to_br))]
            data.extra["priors"] = priors
            msgs.append(f"data.kalibr.camchain_priors: {len(priors)} priors (rotation, position, time offset of "
                        f"{sorted(m.values())} relative to {rig.reference_imu})")
    return msgs

