#!/usr/bin/env python
"""Is the reported uncertainty honest? Calibrate the default simulated rig over many seeds and count how
often the true error of each parameter lies within 3 reported standard deviations.

Counted per scalar: each rotation-vector component of R_br_sensor^T R_true (deg), each translation component
(mm) and each time offset (ms), for every non-reference sensor. Detections = the simulator's true ellipse
centres + noise; the reprojection sigma is set to that noise.

Usage: python scripts/bench_consistency.py [--seeds 20] [--duration 30] [--stages 3] [--workers 2]
Ends with one JSON line: fraction_within_3sigma, seeds (plus per-kind fractions, the worst errors over the
seeds and the fraction of seeds within the issue's targets: rotation < 0.02 deg, p < 1 mm, dt < 0.05 ms), the same fraction with the
plain inverse-Hessian std devs (fraction_within_3sigma_hessian) and the mean reported std devs (mean_std).
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from ekalibr_torch.calib.camera_imu import CameraImuConfig, batch_optimize, initialize
from ekalibr_torch.calib.report import parameter_errors
from ekalibr_torch.lie import so3_log
from ekalibr_torch.pipeline.data_sources import truth_to_result
from ekalibr_torch.sim import default_scenario, simulate


def run_seed(seed: int, duration: float, stages: int, noise_px: float) -> dict:
    """Calibrate one simulated recording; per-scalar 3-sigma flags and the error summary of that seed."""
    torch.set_num_threads(1)
    sc = default_scenario(duration)
    sc.detection_noise_px = noise_px
    sim = simulate(sc, seed=seed, render=False)
    cams = {n: c.model for n, c in sim.truth.cameras.items()}
    cfg = CameraImuConfig(batch_stages=stages, camera_sigma_px=noise_px,
                          circle_radius_m=sc.board.spacing / sc.board.radius_rate)
    out = batch_optimize(sim.rig, cams, initialize(sim.rig, cams, cfg), cfg)
    truth = truth_to_result(sim.truth)
    inside = {"rot": [], "p": [], "dt": []}
    inside_h = {"rot": [], "p": [], "dt": []}  # with the plain inverse-Hessian std devs
    std = {"rot": [], "p": [], "dt": []}
    ratio = (out.result.diagnostics.get("covariance") or {}).get("std_ratio_to_hessian") or {}
    for name, e in out.result.extrinsics.items():
        if name == out.result.reference or e.std_rot_deg is None:
            continue
        t = truth.extrinsics[name]
        kind = "cj" if name in out.result.cameras else "bi"
        d_rot = so3_log(torch.as_tensor(t.R_br_sensor.T @ e.R_br_sensor)).numpy() * 180 / np.pi
        errs = {"rot": np.abs(d_rot), "p": np.abs((e.p_br_sensor - t.p_br_sensor) * 1e3),
                "dt": np.array([abs((e.dt_sensor_to_br - t.dt_sensor_to_br) * 1e3)])}
        stds = {"rot": np.asarray(e.std_rot_deg), "p": np.asarray(e.std_p_mm), "dt": np.array([e.std_dt_ms])}
        keys = {"rot": f"R_br_{kind} {name}", "p": f"p_br_{kind} {name}", "dt": f"dt_{kind}_to_br {name}"}
        for k in inside:
            r = np.asarray(ratio.get(keys[k], np.ones_like(stds[k])))
            inside[k] += [bool(x) for x in errs[k] <= 3 * stds[k]]
            inside_h[k] += [bool(x) for x in errs[k] <= 3 * stds[k] / r]
            std[k] += stds[k].tolist()
            std.setdefault("ratio", []).extend(r.tolist())
    err = parameter_errors(out.result, truth)
    sensors = [k for k in err if isinstance(err[k], dict) and "rot_deg" in err[k]]
    diag = out.result.diagnostics
    return {"seed": seed, "inside": inside, "inside_hessian": inside_h, "std": std,
            "flags": len(diag.get("unobservable", [])) + len(diag.get("frozen_imu_maps", {})), "rot": max(err[k]["rot_deg"] for k in sensors),
            "p": max(err[k]["p_mm"] for k in sensors), "dt": max(err[k]["dt_ms"] for k in sensors),
            "g": err.get("gravity_deg")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--stages", type=int, default=3)
    ap.add_argument("--noise-px", type=float, default=0.2)
    ap.add_argument("--workers", type=int, default=1, help="parallel processes (one seed each)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    inside = {"rot": [], "p": [], "dt": []}
    inside_h = {"rot": [], "p": [], "dt": []}
    stds = {"rot": [], "p": [], "dt": []}
    rows = []
    t0 = time.perf_counter()
    jobs = [(s, args.duration, args.stages, args.noise_px) for s in range(args.seeds)]
    if args.workers > 1:
        import multiprocessing as mp
        with mp.get_context("spawn").Pool(args.workers) as pool:
            results = pool.starmap(run_seed, jobs)
    else:
        results = [run_seed(*j) for j in jobs]
    for r in results:
        for k in inside:
            inside[k] += r["inside"][k]
            inside_h[k] += r["inside_hessian"][k]
            stds[k] += r["std"][k]
        rows.append(r)
        print(f"seed {r['seed']:2d}: max rot {r['rot']:.4f} deg, p {r['p']:.3f} mm, dt {r['dt']:.4f} ms, "
              f"gravity {r['g']:.4f} deg; within 3 sigma {np.mean(sum(r['inside'].values(), [])):.3f}", flush=True)
    ok = [r["rot"] < 0.02 and r["p"] < 1.0 and r["dt"] < 0.05 for r in rows]
    res = {"fraction_within_3sigma": float(np.mean(sum(inside.values(), []))), "seeds": args.seeds,
           **{f"fraction_{k}": float(np.mean(v)) for k, v in inside.items()},
           "rot_err_deg_max": max(r["rot"] for r in rows), "p_err_mm_max": max(r["p"] for r in rows),
           "dt_err_ms_max": max(r["dt"] for r in rows), "gravity_err_deg_max": max(r["g"] for r in rows),
           "fraction_seeds_within_targets": float(np.mean(ok)),
           "fraction_within_3sigma_hessian": float(np.mean(sum(inside_h.values(), []))),
           "mean_std": {"rot_deg": round(float(np.mean(stds["rot"])), 5), "p_mm": round(float(np.mean(stds["p"])), 4),
                        "dt_ms": round(float(np.mean(stds["dt"])), 5)},
           "seeds_with_verdicts_or_frozen_maps": int(sum(r["flags"] > 0 for r in rows)),
           "std_ratio_to_hessian_mean": round(float(np.mean(sum((r["std"].get("ratio", [1.0]) for r in rows), []))), 3),
           "std_ratio_to_hessian_max": round(float(np.max(sum((r["std"].get("ratio", [1.0]) for r in rows), []))), 3), "seconds": round(time.perf_counter() - t0, 1)}
    print(json.dumps(res))


if __name__ == "__main__":
    main()
