#!/usr/bin/env python
"""Spline evaluation benchmark (foundation issue) and the CTraj accuracy check of ../shared/bench.

Times 10^6 random queries, float64, CPU, no grad:
  * SO(3): rotation R_w_b + body angular velocity      vs scipy RotationSpline (rotation + rate)
  * R^3:   position + second derivative                 vs scipy BSpline (value + 2nd derivative)
  * SO(3) forward + backward (gradient w.r.t. all knots)
and loads the knots CTraj produced for the shared benchmark problem, evaluates them at the 1 kHz ground
truth and prints the accuracy figures the C++ reference reports (0.0117 deg, 0.585 mm, 0.00095 rad/s).

Usage: python scripts/bench_spline.py [--queries N] [--backend compiled|eager] [--threads T]
Ends with one JSON line: so3_ns_per_query, r3_ns_per_query, so3_grad_ns_per_query, so3_vs_scipy, r3_vs_scipy.
"""
from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation, RotationSpline

from ekalibr_torch.lie import quat_to_matrix, quat_xyzw_to_wxyz, so3_log
from ekalibr_torch.spline import RnSpline, SO3Spline, set_backend

DT_NS = 50_000_000
N_KNOTS = 1203


def best_of(fn, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def ctraj_check(bench: Path) -> dict:
    prob = np.load(bench / "spline_fit_problem.npz")
    ref = np.load(bench / "reference_knots.npz")
    so3 = SO3Spline(quat_xyzw_to_wxyz(torch.as_tensor(ref["dogleg_b_q_xyzw"])), 0, DT_NS)
    pos = RnSpline(torch.as_tensor(ref["dogleg_b_p"]), 0, DT_NS)
    t = torch.as_tensor(prob["t_gt"])
    with torch.no_grad():
        ev = so3.evaluate(t, derivatives=1)
        p, a = pos.evaluate_orders(t, orders=(0, 2))
    r_gt = quat_to_matrix(quat_xyzw_to_wxyz(torch.as_tensor(prob["gt_q_xyzw"])))
    rms = lambda e: float(e.norm(dim=-1).pow(2).mean().sqrt())  # noqa: E731
    return {
        "rot_rms_deg": rms(so3_log(ev.R.transpose(-1, -2) @ r_gt)) * 180 / np.pi,
        "pos_rms_mm": rms(p - torch.as_tensor(prob["gt_p"])) * 1e3,
        "rate_rms_rad_s": rms(ev.omega_b - torch.as_tensor(prob["gt_omega_b"])),
        "acc_rms_m_s2": rms(a - torch.as_tensor(prob["gt_a_w"])),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--queries", type=int, default=1_000_000)
    ap.add_argument("--backend", default="compiled", choices=["compiled", "eager"])
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    set_backend(args.backend)
    n = args.queries
    gen = torch.Generator().manual_seed(0)
    so3 = SO3Spline(torch.randn(N_KNOTS, 4, dtype=torch.float64, generator=gen), 0, DT_NS)
    with torch.no_grad():  # a realistic, smooth trajectory: small steps between knots
        phi = torch.cumsum(0.05 * torch.randn(N_KNOTS, 3, dtype=torch.float64, generator=gen), 0)
        from ekalibr_torch.lie import so3_exp
        so3.set_knots(so3_exp(phi))
    pos = RnSpline(torch.randn(N_KNOTS, 3, dtype=torch.float64, generator=gen), 0, DT_NS)
    t_max = so3.t_max_ns
    t_ns = torch.randint(0, t_max, (n,), generator=gen)
    t_s = t_ns.double() * 1e-9

    t0 = time.perf_counter()
    with torch.no_grad():
        so3.evaluate(t_ns, derivatives=1)
        pos.evaluate_orders(t_ns, orders=(0, 2))
    warmup = time.perf_counter() - t0

    with torch.no_grad():
        t_so3 = best_of(lambda: so3.evaluate(t_ns, derivatives=1), args.repeats)
        t_r3 = best_of(lambda: pos.evaluate_orders(t_ns, orders=(0, 2)), args.repeats)

    def fwd_bwd():
        so3.delta.grad = None
        ev = so3.evaluate(t_ns, derivatives=1)
        (ev.R.sum() + ev.omega_b.sum()).backward()

    set_backend("eager")  # gradients: eager autograd through the same kernel
    t_grad = best_of(fwd_bwd, max(1, args.repeats // 2))
    set_backend(args.backend)

    # scipy doing the same work
    key_t = so3.knot_times_ns().double().numpy() * 1e-9
    key_r = Rotation.from_matrix(so3.knot_rotations().detach().numpy())
    rs = RotationSpline(key_t, key_r)
    ts_np = np.clip(t_s.numpy(), key_t[0], key_t[-1])
    t_scipy_so3 = best_of(lambda: (rs(ts_np).as_matrix(), rs(ts_np, 1)), 2)
    bs = pos.to_scipy()
    t_scipy_r3 = best_of(lambda: (bs(t_s.numpy()), bs(t_s.numpy(), nu=2)), 2)

    res = {
        "so3_ns_per_query": t_so3 / n * 1e9,
        "r3_ns_per_query": t_r3 / n * 1e9,
        "so3_grad_ns_per_query": t_grad / n * 1e9,
        "so3_vs_scipy": t_scipy_so3 / t_so3,
        "r3_vs_scipy": t_scipy_r3 / t_r3,
    }
    print(f"queries: {n}, backend: {args.backend}, threads: {args.threads}, warm-up (incl. compile): {warmup:.1f} s")
    print(f"SO(3) rotation + body rate      : {res['so3_ns_per_query']:8.1f} ns/query   (scipy {t_scipy_so3 / n * 1e9:8.1f}, "
          f"x{res['so3_vs_scipy']:.1f}; C++ CTraj reference 583)")
    print(f"R^3 value + 2nd derivative      : {res['r3_ns_per_query']:8.1f} ns/query   (scipy {t_scipy_r3 / n * 1e9:8.1f}, "
          f"x{res['r3_vs_scipy']:.1f}; C++ CTraj reference 27)")
    print(f"SO(3) forward + backward (knots): {res['so3_grad_ns_per_query']:8.1f} ns/query")
    bench = Path(__file__).resolve().parents[1].parent / "shared" / "bench"
    if (bench / "spline_fit_problem.npz").exists():
        acc = ctraj_check(bench)
        print(f"CTraj knots in our splines at 1 kHz ground truth: rotation {acc['rot_rms_deg']:.5f} deg RMS (ref 0.0117), "
              f"position {acc['pos_rms_mm']:.4f} mm (ref 0.585), rate {acc['rate_rms_rad_s']:.6f} rad/s (ref 0.00095), "
              f"accel {acc['acc_rms_m_s2']:.4f} m/s^2 (ref 0.0292)")
    else:
        print(f"(shared benchmark not found at {bench}: CTraj accuracy check skipped)")
    print(json.dumps(res))


if __name__ == "__main__":
    main()
