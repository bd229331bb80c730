#!/usr/bin/env python
"""Is the reported uncertainty honest? Calibrate the default simulated rig over many seeds and count how
often the true error of each parameter lies within 3 reported standard deviations.

Counted per scalar: each rotation-vector component of R_br_s^T R_true (deg), each translation component
(mm) and each time offset (ms), for every non-reference sensor. Detections = the simulator's true ellipse
centres + noise; the reprojection sigma is set to that noise.

Usage: python scripts/bench_consistency.py [--seeds 20] [--duration 30] [--stages 3]
Ends with one JSON line: fraction_within_3sigma, seeds (plus per-kind fractions).
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from ekalibr_torch.calib.camera_imu import CameraImuConfig, batch_optimize, initialize
from ekalibr_torch.lie import so3_log
from ekalibr_torch.pipeline.data_sources import truth_to_result
from ekalibr_torch.sim import default_scenario, simulate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--stages", type=int, default=3)
    ap.add_argument("--noise-px", type=float, default=0.2)
    args = ap.parse_args()
    torch.set_num_threads(1)
    inside = {"rot": [], "p": [], "dt": []}
    t0 = time.perf_counter()
    for seed in range(args.seeds):
        sc = default_scenario(args.duration)
        sc.detection_noise_px = args.noise_px
        sim = simulate(sc, seed=seed, render=False)
        cams = {n: c.model for n, c in sim.truth.cameras.items()}
        cfg = CameraImuConfig(batch_stages=args.stages, camera_sigma_px=args.noise_px)
        out = batch_optimize(sim.rig, cams, initialize(sim.rig, cams, cfg), cfg)
        truth = truth_to_result(sim.truth)
        for name, e in out.result.extrinsics.items():
            if name == out.result.reference or e.std_rot_deg is None:
                continue
            t = truth.extrinsics[name]
            d_rot = so3_log(torch.as_tensor(t.R_br_s.T @ e.R_br_s)).numpy() * 180 / np.pi
            inside["rot"] += list(np.abs(d_rot) <= 3 * e.std_rot_deg)
            inside["p"] += list(np.abs((e.p_br_s - t.p_br_s) * 1e3) <= 3 * e.std_p_mm)
            inside["dt"].append(abs((e.dt_s_to_br - t.dt_s_to_br) * 1e3) <= 3 * e.std_dt_ms)
        frac = np.mean(sum(inside.values(), []))
        print(f"seed {seed}: running fraction within 3 sigma {frac:.3f} ({time.perf_counter() - t0:.0f} s)", flush=True)
    res = {"fraction_within_3sigma": float(np.mean(sum(inside.values(), []))), "seeds": args.seeds,
           **{f"fraction_{k}": float(np.mean(v)) for k, v in inside.items()}}
    print(json.dumps(res))


if __name__ == "__main__":
    main()
