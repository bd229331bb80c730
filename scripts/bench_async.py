#!/usr/bin/env python
"""Asynchronous event correspondences against window centres (calib.correspondences), from raw simulated events.

For each seed: simulate the default stereo event rig (2 event cameras, 2 IMUs) for ``--duration`` s with
events, run the event front end (ekalibr_torch.events.extract_grids) on every camera, then run the camera-IMU
calibration (init + 3 batch stages, intrinsics at the truth so that only the correspondences differ) twice:
``correspondences="window"`` (one centre per circle at the window time) and ``"async"`` (the time-varying
centre sampled every ``--step`` s across its events, each sample at its own time, weights 1/sqrt(n)).

Errors of every non-reference sensor (both cameras and the second IMU) against the truth: rotation (deg),
translation (mm), time offset (ms), and per component whether the error is inside 3 reported sigma.
The simulation + front end of each seed is cached (``--cache``, pickle of the detections and IMUs).

Usage: python scripts/bench_async.py [--seeds 3] [--duration 10] [--step 0.005] [--cache /tmp/bench_async]
Ends with one JSON line: {"window": {...}, "async": {...}} with rot_err_deg_max, p_err_mm_max, dt_err_ms_max,
their RMS over seeds and sensors, fraction_within_3sigma, rms_z, and seconds per batch.
"""
from __future__ import annotations

import argparse
import json
import pickle
import time
from pathlib import Path

import numpy as np
import torch

from ekalibr_torch.calib.camera_imu import CameraImuConfig, batch_optimize, initialize
from ekalibr_torch.data import RigData
from ekalibr_torch.lie import so3_log
from ekalibr_torch.pipeline.data_sources import truth_to_result
from ekalibr_torch.sim import default_scenario, simulate


def detections(seed: int, duration: float, cache: Path):
    """(rig with IMUs + front-end detections, truth CalibrationResult, camera models, circle radius)."""
    f = cache / f"async_seed{seed}_{duration:g}s.pkl"
    if f.exists():
        with open(f, "rb") as fh:
            return pickle.load(fh)
    from ekalibr_torch.events import extract_grids

    sc = default_scenario(duration)
    t0 = time.perf_counter()
    sim = simulate(sc, seed=seed)
    print(f"seed {seed}: simulated {duration:g} s in {time.perf_counter() - t0:.0f} s", flush=True)
    dets = {}
    for n, ev in sim.rig.events.items():
        t0 = time.perf_counter()
        dets[n], diag = extract_grids(ev, sc.board)
        print(f"seed {seed}: front end {n}: {diag.num_complete} complete + {diag.num_tracked} tracked of "
              f"{diag.num_windows} windows ({time.perf_counter() - t0:.0f} s)", flush=True)
    rig = RigData(imus=sim.rig.imus, detections=dets, reference_imu=sim.rig.reference_imu)
    cams = {n: c.model.copy() for n, c in sim.truth.cameras.items()}
    out = (rig, truth_to_result(sim.truth), cams, sc.board.spacing / sc.board.radius_rate)
    cache.mkdir(parents=True, exist_ok=True)
    with open(f.with_suffix(".tmp"), "wb") as fh:
        pickle.dump(out, fh, protocol=pickle.HIGHEST_PROTOCOL)
    f.with_suffix(".tmp").rename(f)
    return out


def errors(result, truth) -> list[tuple]:
    """(sensor, rot_deg, p_mm, dt_ms, z (7,), (std rot deg, std p mm, std dt ms)) of every non-reference sensor."""
    rows = []
    for n, e in result.extrinsics.items():
        if n == result.reference or n not in truth.extrinsics:
            continue
        t = truth.extrinsics[n]
        d_r = np.degrees(so3_log(torch.as_tensor(e.R_br_sensor.T @ t.R_br_sensor)).numpy())
        d_p = (t.p_br_sensor - e.p_br_sensor) * 1e3
        d_t = (t.dt_sensor_to_br - e.dt_sensor_to_br) * 1e3
        z = np.concatenate([d_r / e.std_rot_deg, d_p / e.std_p_mm, [d_t / e.std_dt_ms]])
        rows.append((n, float(np.linalg.norm(d_r)), float(np.linalg.norm(d_p)), float(abs(d_t)), z,
                     (float(np.linalg.norm(e.std_rot_deg)), float(np.linalg.norm(e.std_p_mm)), float(e.std_dt_ms))))
    return rows


def summary(rows: list, secs: list) -> dict:
    r = np.array([x[1:4] for x in rows])
    z = np.concatenate([x[4] for x in rows])
    sd = np.array([x[5] for x in rows])
    return {"rot_err_deg_max": round(float(r[:, 0].max()), 5), "p_err_mm_max": round(float(r[:, 1].max()), 4),
            "dt_err_ms_max": round(float(r[:, 2].max()), 5),
            "rot_err_deg_rms": round(float(np.sqrt(np.mean(r[:, 0] ** 2))), 5),
            "p_err_mm_rms": round(float(np.sqrt(np.mean(r[:, 1] ** 2))), 4),
            "dt_err_ms_rms": round(float(np.sqrt(np.mean(r[:, 2] ** 2))), 5),
            "fraction_within_3sigma": round(float(np.mean(np.abs(z) <= 3)), 4),
            "rms_z": round(float(np.sqrt(np.mean(z ** 2))), 3),
            "std_rot_deg_mean": round(float(sd[:, 0].mean()), 5), "std_p_mm_mean": round(float(sd[:, 1].mean()), 4),
            "std_dt_ms_mean": round(float(sd[:, 2].mean()), 5), "seconds_per_batch": round(float(np.mean(secs)), 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--step", type=float, default=0.005)
    ap.add_argument("--cache", type=Path, default=Path("/tmp/bench_async"))
    ap.add_argument("--modes", nargs="+", default=["window", "async"])
    ap.add_argument("--frontend-only", action="store_true", help="fill the cache and stop")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    rows = {m: [] for m in args.modes}
    secs = {m: [] for m in args.modes}
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        rig, truth, cams, radius = detections(seed, args.duration, args.cache)
        if args.frontend_only:
            continue
        for mode in args.modes:
            cfg = CameraImuConfig(circle_radius_m=radius, correspondences=mode, async_step_s=args.step)
            init = initialize(rig, cams, cfg)
            t0 = time.perf_counter()
            out = batch_optimize(rig, cams, init, cfg)
            secs[mode].append(time.perf_counter() - t0)
            for row in errors(out.result, truth):
                n, rot, p, dt, z, _ = row
                rows[mode].append(row)
                print(f"seed {seed} {mode:<6} {n:<10} rot {rot:.4f} deg  p {p:.3f} mm  dt {dt:.4f} ms  "
                      f"max |z| {np.abs(z).max():.2f}", flush=True)
            ns = out.result.diagnostics.get("noise_scale", {})
            print(f"seed {seed} {mode:<6} noise factors " + ", ".join(f"{k} {v:.3g}" for k, v in ns.items()), flush=True)
    if args.frontend_only:
        return
    res = {m: summary(rows[m], secs[m]) for m in args.modes}
    res.update({"seeds": args.seeds, "duration_s": args.duration, "step_s": args.step})
    print(json.dumps(res))


if __name__ == "__main__":
    main()
