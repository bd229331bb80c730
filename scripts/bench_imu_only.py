#!/usr/bin/env python
"""IMU-only multi-IMU calibration benchmark (ekalibr_torch.calib.multi_imu): simulated rigs without a camera,
hand-held at 1 rad/s RMS, against the simulator's truth.

Rigs: "two" = the default scenario's two 200 Hz IMUs (60 mm apart, 4 ms offset); "three" =
configs/sim/imu_only_three.yaml (a third 400 Hz IMU, -6 ms). For every rig and seed: initialisation then the
three batch stages; errors of each non-reference IMU's rotation (deg), time offset (ms) and lever arm (mm),
and per component whether the error is inside 3 reported sigma.

The rotation's truth is what IMUs alone determine: the rotation relative to the reference's gyro triad
(calib.multi_imu.reference_triad_rotation; the simulated reference has a non-identity scale/misalignment map,
which no IMU-only calibration can see). The body-frame rotation's figures are printed next to it
(``rot_err_deg_max_body``, ``fraction_within_3sigma_body``): they differ by the second-order term of that map.

Usage: python scripts/bench_imu_only.py [--seeds 3] [--duration 20] [--rigs two three] [--knot-dt 0.05]
       python scripts/bench_imu_only.py --sweep 0.1 0.25 0.5 1.0 [--duration 10]   (how much motion is needed:
       the two-IMU rig at each angular-rate RMS, rad/s; prints the excitation report next to the 1-sigma std devs
       and errors, and a JSON line {"sweep": [...]})
Ends with one JSON line: rot_err_deg_max, dt_err_ms_max, p_err_mm_max, fraction_within_3sigma (over every
component of every estimated extrinsic), plus per-rig maxima and seconds per calibration.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from ekalibr_torch.calib.camera_imu import CameraImuConfig
from ekalibr_torch.calib.multi_imu import calibrate_multi_imu, reference_triad_rotation
from ekalibr_torch.lie import so3_log
from ekalibr_torch.pipeline.data_sources import truth_to_result
from ekalibr_torch.sim import default_scenario, load_scenario, simulate

ROOT = Path(__file__).resolve().parents[1]


def scenario(rig: str, duration_s: float):
    if rig == "two":
        sc = default_scenario(duration_s)
        sc.cameras = []
    else:
        sc = load_scenario(ROOT / "configs" / "sim" / "imu_only_three.yaml")
        sc.duration_s = duration_s
    return sc


def rot_err_deg(R_est, R_true) -> np.ndarray:
    """(3,) right-perturbation rotation error Log(R_est^T R_true) in degrees (the std devs' tangent)."""
    return np.degrees(so3_log(torch.as_tensor(R_est.T @ R_true)).numpy())


def z_scores(est, tru, R_true=None) -> np.ndarray:
    """Per component (rotation tangent x3, lever arm x3, offset) error / reported sigma; R_true: the rotation's
    truth (default tru.R_br_sensor)."""
    dR = np.radians(rot_err_deg(est.R_br_sensor, tru.R_br_sensor if R_true is None else R_true))
    z_r = np.degrees(dR) / est.std_rot_deg
    z_p = (tru.p_br_sensor - est.p_br_sensor) * 1e3 / est.std_p_mm
    z_t = (tru.dt_sensor_to_br - est.dt_sensor_to_br) * 1e3 / est.std_dt_ms
    return np.concatenate([z_r, z_p, [z_t]])


def sweep(args) -> None:
    """Lever-arm / rotation / offset std devs and errors of the two-IMU rig against the excitation."""
    from ekalibr_torch.errors import UnobservableError

    out = []
    for rate in args.sweep:
        sc = scenario("two", args.duration)
        sc.trajectory.angular_rate_rms = float(rate)
        sim = simulate(sc, seed=0, render=False)
        t = truth_to_result(sim.truth).extrinsics["imu_right"]
        row = {"angular_rate_rms_rad_s": rate}
        try:
            res = calibrate_multi_imu(sim.rig, CameraImuConfig(knot_dt_s=args.knot_dt)).result
        except UnobservableError as exc:
            row["unobservable"] = str(exc)[:200]
            out.append(row)
            print(f"rate {rate:.2f} rad/s: UNOBSERVABLE: {exc}", flush=True)
            continue
        e = res.extrinsics["imu_right"]
        ex = res.diagnostics["excitation"]["imu_left"]
        row.update({"excitation_rate_rms_rad_s": ex["angular_rate_rms_total_rad_s"], "tilt_rms_deg": ex["tilt_rms_deg"],
                    "std_p_mm": round(float(np.linalg.norm(e.std_p_mm)), 4),
                    "std_rot_deg": round(float(np.linalg.norm(e.std_rot_deg)), 5),
                    "std_dt_ms": round(float(e.std_dt_ms), 5),
                    "p_err_mm": round(float(np.linalg.norm(e.p_br_sensor - t.p_br_sensor) * 1e3), 4),
                    "rot_err_deg": round(float(np.degrees(np.linalg.norm(so3_log(torch.as_tensor(e.R_br_sensor.T @ t.R_br_sensor)).numpy()))), 5),
                    "dt_err_ms": round(float(abs(e.dt_sensor_to_br - t.dt_sensor_to_br) * 1e3), 5)})
        out.append(row)
        print(json.dumps(row), flush=True)
    print(json.dumps({"sweep": out, "duration_s": args.duration}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--rigs", nargs="+", default=["two", "three"], choices=["two", "three"])
    ap.add_argument("--knot-dt", type=float, default=0.05)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--sweep", type=float, nargs="+", default=None, help="angular-rate RMS values, rad/s")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.sweep:
        return sweep(args)
    rows, zs, zs_body, rot_body, per_rig, secs = [], [], [], [], {}, []
    for rig in args.rigs:
        for seed in range(args.seeds):
            sim = simulate(scenario(rig, args.duration), seed=seed, render=False)
            truth = truth_to_result(sim.truth)
            t0 = time.perf_counter()
            out = calibrate_multi_imu(sim.rig, CameraImuConfig(knot_dt_s=args.knot_dt))
            secs.append(time.perf_counter() - t0)
            for n, e in out.result.extrinsics.items():
                if n == out.result.reference:
                    continue
                t = truth.extrinsics[n]
                R_tri = reference_triad_rotation(t.R_br_sensor, truth.imus[n].gyro_map,
                                                 truth.imus[out.result.reference].gyro_map)
                rot = float(np.linalg.norm(rot_err_deg(e.R_br_sensor, R_tri)))
                rot_body.append(float(np.linalg.norm(rot_err_deg(e.R_br_sensor, t.R_br_sensor))))
                p = float(np.linalg.norm(e.p_br_sensor - t.p_br_sensor) * 1e3)
                dt = float(abs(e.dt_sensor_to_br - t.dt_sensor_to_br) * 1e3)
                z = z_scores(e, t, R_tri)
                zs.append(z)
                zs_body.append(z_scores(e, t))
                rows.append((rig, seed, n, rot, p, dt, float(np.abs(z).max())))
                r = per_rig.setdefault(rig, {"rot_err_deg_max": 0.0, "p_err_mm_max": 0.0, "dt_err_ms_max": 0.0})
                r["rot_err_deg_max"] = max(r["rot_err_deg_max"], rot)
                r["p_err_mm_max"] = max(r["p_err_mm_max"], p)
                r["dt_err_ms_max"] = max(r["dt_err_ms_max"], dt)
                print(f"{rig:<6} seed {seed} {n:<10} rot {rot:.4f} deg  p {p:.3f} mm  dt {dt:.4f} ms  "
                      f"(1 sigma {np.linalg.norm(e.std_rot_deg):.4f} deg, {np.linalg.norm(e.std_p_mm):.3f} mm, "
                      f"{e.std_dt_ms:.4f} ms; max |z| {np.abs(z).max():.2f}; body-frame rotation {rot_body[-1]:.4f} deg, "
                      f"max |z| {np.abs(zs_body[-1]).max():.2f})  {secs[-1]:.1f} s", flush=True)
                print(f"       z = {np.round(z, 2).tolist()}", flush=True)
    z = np.concatenate(zs)
    zc = np.stack(zs)  # (estimates, 7)
    res = {"rot_err_deg_max": round(max(r[3] for r in rows), 5), "dt_err_ms_max": round(max(r[5] for r in rows), 5),
           "p_err_mm_max": round(max(r[4] for r in rows), 4),
           "fraction_within_3sigma": round(float(np.mean(np.abs(z) <= 3.0)), 4),
           "rms_z": round(float(np.sqrt(np.mean(z ** 2))), 3), "components": int(z.size),
           "rms_z_rot": round(float(np.sqrt(np.mean(zc[:, :3] ** 2))), 3),
           "rms_z_p": round(float(np.sqrt(np.mean(zc[:, 3:6] ** 2))), 3),
           "rms_z_dt": round(float(np.sqrt(np.mean(zc[:, 6] ** 2))), 3),
           "rot_err_deg_max_body": round(max(rot_body), 5),
           "fraction_within_3sigma_body": round(float(np.mean(np.abs(np.concatenate(zs_body)) <= 3.0)), 4),
           "per_rig": {k: {kk: round(vv, 5) for kk, vv in v.items()} for k, v in per_rig.items()},
           "seeds": args.seeds, "duration_s": args.duration, "seconds_per_calibration": round(float(np.mean(secs)), 2)}
    print(json.dumps(res))


if __name__ == "__main__":
    main()
