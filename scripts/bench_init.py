"""Benchmark of the composed initialiser on a 30 s simulated rig (2 IMUs at 200 Hz, 2 cameras).

Prints per-stage timings and accuracy, and ends with one JSON line:
{"seconds", "rot_err_deg_max", "dt_err_ms_max", "p_imu_err_mm_max", "p_cam_err_mm_max", "gravity_err_deg"}.
Usage: python scripts/bench_init.py [--noise-free] [--threads N] [--poses]
"""
import argparse
import json
import math
import time

import torch

from ekalibr_torch.align import initialize
from ekalibr_torch.sim import make_synthetic_rig
from ekalibr_torch.lie import so3_log


def errors(sim, est) -> dict:
    rot, dts, pi, pc = [], [], [], []
    for n in sim.R_br_bi:
        rot.append(float(so3_log(est.R_br_bi[n].T @ sim.R_br_bi[n]).norm()) * 180 / math.pi)
        dts.append(abs(est.dt_bi_to_br[n] - sim.dt_bi_to_br[n]) * 1e3)
        pi.append(float((est.p_br_bi[n] - sim.p_br_bi[n]).norm()) * 1e3)
    for c in sim.R_br_cj:
        rot.append(float(so3_log(est.R_br_cj[c].T @ sim.R_br_cj[c]).norm()) * 180 / math.pi)
        dts.append(abs(est.dt_cj_to_br[c] - sim.dt_cj_to_br[c]) * 1e3)
        pc.append(float((est.p_br_cj[c] - sim.p_br_cj[c]).norm()) * 1e3)
    g = est.gravity_w
    cosang = float(g @ sim.gravity_w / (g.norm() * sim.gravity_w.norm()))
    return {"rot_err_deg_max": max(rot), "dt_err_ms_max": max(dts), "p_imu_err_mm_max": max(pi),
            "p_cam_err_mm_max": max(pc), "gravity_err_deg": math.degrees(math.acos(max(-1.0, min(1.0, cosang))))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--noise-free", action="store_true")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads (1 is fastest on a busy box)")
    ap.add_argument("--poses", action="store_true", help="feed ground-truth poses instead of PnP on detections")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    sim = make_synthetic_rig(duration_s=30.0, n_imus=2, noise=not args.noise_free, seed=args.seed,
                             detections=not args.poses)
    obs = None
    if args.poses:
        from ekalibr_torch.align import CameraPoses
        obs = {c: CameraPoses(*sim.poses[c], name=c) for c in sim.poses}
    t0 = time.perf_counter()
    est = initialize(sim.rig, obs, cameras=sim.cameras)
    seconds = time.perf_counter() - t0
    for k, v in est.diagnostics["timings_s"].items():
        print(f"  {k:28s} {v:7.3f} s")
    out = {"seconds": round(seconds, 3)}
    out.update({k: float(f"{v:.6g}") for k, v in errors(sim, est).items()})
    print(json.dumps(out))


if __name__ == "__main__":
    main()
