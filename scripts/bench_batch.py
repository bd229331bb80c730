#!/usr/bin/env python
"""Batch-calibration benchmark: the default simulated rig (30 s, 2 IMUs + 2 cameras), detections = the
simulator's true imaged-ellipse centres + 0.2 px noise, intrinsics known; initialisation, then the
three cumulative batch stages. Prints the parameter table with std devs and errors against the truth.

Usage: python scripts/bench_batch.py [--duration 30] [--seed 0] [--stages 3] [--threads 1]
Ends with one JSON line: seconds (batch stages, wall), cpu_seconds (their process CPU time: the figure to compare
on a shared machine), peak_mem_gb, rot_err_deg_max, p_err_mm_max, dt_err_ms_max.
"""
from __future__ import annotations

import argparse
import json
import resource
import time

import torch

from ekalibr_torch.calib.camera_imu import CameraImuConfig, batch_optimize, initialize
from ekalibr_torch.calib.report import format_parameter_table, parameter_errors
from ekalibr_torch.pipeline.data_sources import truth_to_result
from ekalibr_torch.sim import default_scenario, simulate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--stages", type=int, default=3)
    ap.add_argument("--noise-px", type=float, default=0.2)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest on a busy 2-core box)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    sc = default_scenario(args.duration)
    sc.detection_noise_px = args.noise_px
    sim = simulate(sc, seed=args.seed, render=False)
    cams = {n: c.model for n, c in sim.truth.cameras.items()}
    cfg = CameraImuConfig(batch_stages=args.stages, camera_sigma_px=max(args.noise_px, 1e-3),
                          circle_radius_m=sc.board.spacing / sc.board.radius_rate)
    t0 = time.perf_counter()
    init = initialize(sim.rig, cams, cfg)
    t_init = time.perf_counter() - t0
    t0, c0 = time.perf_counter(), time.process_time()
    out = batch_optimize(sim.rig, cams, init, cfg, progress=print)
    t_batch, cpu_batch = time.perf_counter() - t0, time.process_time() - c0
    truth = truth_to_result(sim.truth)
    print(format_parameter_table(out.result, truth))
    err = parameter_errors(out.result, truth)
    sensors = [k for k in err if isinstance(err[k], dict) and "rot_deg" in err[k]]
    peak_gb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 ** 2
    res = {"seconds": round(t_batch, 3), "cpu_seconds": round(cpu_batch, 3), "peak_mem_gb": round(peak_gb, 3),
           "rot_err_deg_max": max(err[k]["rot_deg"] for k in sensors),
           "p_err_mm_max": max(err[k]["p_mm"] for k in sensors),
           "dt_err_ms_max": max(err[k]["dt_ms"] for k in sensors),
           "gravity_err_deg": err.get("gravity_deg"), "init_seconds": round(t_init, 3)}
    print(f"init {t_init:.1f} s, batch {t_batch:.1f} s (CPU {cpu_batch:.1f} s), peak RSS {peak_gb:.2f} GB")
    print(json.dumps(res))


if __name__ == "__main__":
    main()
