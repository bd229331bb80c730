"""Benchmark: the fixed spline-fit problem of /work/shared/bench (README there) with ekalibr_torch.optim.

fit (a): SO(3) spline from gyro only, identity knots.       Ceres reference cost 16943.54, best 0.43 s (2 thr)
fit (b): joint SO(3) + R^3 from gyro + accel + poses, from ``dogleg_b_init_*``.  48401.36, best 0.55 s

Residuals as in the README: whitened by 1/sigma, cost 0.5 sum r^2, all samples incl. t = 0; knots t0 = 0,
dt = 0.05 s, 1203 knots, order 4. Pose rotation residual Log(R(t) R_meas^-1) (the cost equals that of
eKalibr's Log(R_meas^-1 R(t))). Prints figures, ``uptime`` and ends with one JSON line.

    python scripts/bench_ceres_problem.py [--threads 1] [--repeats 3] [--radius 1e6] [--bench-dir /work/shared/bench]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import time
from pathlib import Path

import numpy as np
import torch

from ekalibr_torch import optim
from ekalibr_torch.lie import quat_to_matrix, quat_xyzw_to_wxyz

REF = {"a": 16943.54, "b": 48401.36}
CERES_BEST = {"a": 0.43, "b": 0.55}


def load(bench_dir: Path):
    prob = np.load(bench_dir / "spline_fit_problem.npz")
    ref = np.load(bench_dir / "reference_knots.npz")
    return {k: prob[k] for k in prob.files}, {k: ref[k] for k in ref.files}


def build_a(d, ref):
    n, dt_ns = 1203, 50_000_000
    q0 = torch.zeros(n, 4, dtype=torch.float64)
    q0[:, 0] = 1.0
    so3 = optim.SO3Knots(q0, 0, dt_ns, 4)
    t = torch.as_tensor(d["t_imu"])
    sig = d["sigmas"]
    costs = [optim.GyroCost(t, torch.as_tensor(d["gyro"]), so3, weight=1.0 / float(sig[0]))]
    return optim.Problem(costs), so3


def build_b(d, ref):
    dt_ns = 50_000_000
    q0 = quat_xyzw_to_wxyz(torch.as_tensor(ref["dogleg_b_init_q_xyzw"]))
    so3 = optim.SO3Knots(q0, 0, dt_ns, 4)
    pos = optim.RnKnots(torch.as_tensor(ref["dogleg_b_init_p"]), 0, dt_ns, 4)
    sig = d["sigmas"]
    t_imu = torch.as_tensor(d["t_imu"])
    t_pose = torch.as_tensor(d["t_pose"])
    r_meas = quat_to_matrix(quat_xyzw_to_wxyz(torch.as_tensor(d["pose_q_xyzw"])))
    g = torch.as_tensor(d["gravity_w"])
    costs = [
        optim.GyroCost(t_imu, torch.as_tensor(d["gyro"]), so3, weight=1.0 / float(sig[0])),
        optim.AccelCost(t_imu, torch.as_tensor(d["accel"]), so3, pos, gravity=g, weight=1.0 / float(sig[1])),
        optim.SO3Cost(t_pose, r_meas, so3, weight=1.0 / float(sig[2]), form="spline_meas_inv", name="pose_rot"),
        optim.PositionCost(t_pose, torch.as_tensor(d["pose_p"]), pos, weight=1.0 / float(sig[3]), name="pose_pos"),
    ]
    return optim.Problem(costs), (so3, pos)


def run(which: str, d, ref, repeats: int, verbose: bool, radius: float, strategy: str):
    best = None
    for i in range(repeats):
        c0 = time.process_time()
        t0 = time.perf_counter()
        problem, _ = (build_a if which == "a" else build_b)(d, ref)
        cfg = optim.SolverConfig(strategy=strategy, initial_trust_region_radius=radius, verbose=verbose and i == 0)
        sol = optim.solve(problem, config=cfg)
        wall = time.perf_counter() - t0
        cpu = time.process_time() - c0
        if best is None or wall < best[0]:
            best = (wall, sol, cpu)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bench-dir", default=os.environ.get("EKALIBR_BENCH_DIR", "/work/shared/bench"))
    ap.add_argument("--threads", type=int, default=1,
                    help="torch intra-op threads (2 = the Ceres 2-thread setting; on a shared, busy 2-vCPU "
                         "machine 1 is faster and far more stable)")
    ap.add_argument("--repeats", type=int, default=3, help="report the best of this many runs (wall time)")
    ap.add_argument("--verbose", action="store_true")
    ap.add_argument("--strategy", default="dogleg", choices=["dogleg", "levenberg_marquardt"])
    ap.add_argument("--radius", type=float, default=1e6,
                    help="initial trust-region radius (Ceres default 1e4; in our Jacobi-scaled space 1e6 lets the "
                         "first Gauss-Newton steps through: 6/3 instead of 10/4 iterations, same optimum)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    d, ref = load(Path(args.bench_dir))
    # warm-up (imports, first-call allocations) on a short problem is not needed: the repeats cover it
    out = {}
    for which in ("a", "b"):
        wall, sol, cpu = run(which, d, ref, args.repeats, args.verbose, args.radius, args.strategy)
        s = sol.summary
        rel = (s.final_cost - REF[which]) / REF[which]
        print(f"fit ({which}): {wall:.3f} s wall (solve {s.total_time:.3f} s, process CPU {cpu:.3f} s), "
              f"{s.iterations} iterations, "
              f"termination {s.termination}, final cost {s.final_cost:.4f} (Ceres {REF[which]}, rel {rel:+.2e}), "
              f"Ceres best {CERES_BEST[which]} s")
        print(f"   cost history: {[round(c, 4) for c in s.cost_history]}")
        print(f"   per-iteration ms: {[round(x * 1e3, 1) for x in s.iteration_times]}")
        print(f"   group costs: { {k: round(v, 3) for k, v in s.group_costs.items()} }")
        out[which] = (wall, s, cpu)
    load_line = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    print(f"threads {args.threads}, strategy {args.strategy}, initial radius {args.radius:g}; uptime: {load_line}")
    print(json.dumps({"a_seconds": round(out["a"][0], 4), "b_seconds": round(out["b"][0], 4),
                      "a_cost": round(out["a"][1].final_cost, 4), "b_cost": round(out["b"][1].final_cost, 4),
                      "a_iterations": out["a"][1].iterations, "b_iterations": out["b"][1].iterations,
                      "a_cpu_seconds": round(out["a"][2], 4), "b_cpu_seconds": round(out["b"][2], 4),
                      "threads": args.threads}))


if __name__ == "__main__":
    main()
