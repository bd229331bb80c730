"""Targetless refinement benchmark: contrast maximisation of a simulated textured scene.

    python scripts/bench_refine.py [--duration S] [--seed N] [--iterations K] [--out PATH]

Simulates a textured scene at infinity (``texture_scenario``: one 240x180 event camera, one noisy 200 Hz
IMU) for a few seconds, fits the rotation spline to the IMU's gyroscope (``align.fit_gyro_spline``, not the
ground truth), perturbs the true camera-IMU rotation by 2 deg and the time offset by 5 ms, and refines
both by contrast maximisation. Writes the contrast-versus-offset curve (before and after) as a PNG next
to ``--out`` (default: a new temporary folder), prints the figures, and ends with one JSON line
{"rot_err_deg", "dt_err_ms", "seconds", ...}.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=3.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--iterations", type=int, default=40)
    ap.add_argument("--out", default=None, help="PNG path (its folder is created); default a temp dir")
    args = ap.parse_args()

    import numpy as np
    import torch

    torch.set_num_threads(1)
    from ekalibr_torch.align import fit_gyro_spline
    from ekalibr_torch.lie import so3_exp, so3_log
    from ekalibr_torch.refine import RefineConfig, contrast_curve, refine_camera_imu_rotation
    from ekalibr_torch.sim import simulate, texture_scenario

    out = args.out or os.path.join(tempfile.mkdtemp(prefix="bench_refine_"), "contrast_curve.png")
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    t_all = time.perf_counter()
    res = simulate(texture_scenario(duration_s=args.duration), seed=args.seed)
    t_sim = time.perf_counter() - t_all
    ev = res.rig.events["cam0"]
    imu = res.rig.imus["imu0"]
    truth = res.truth.cameras["cam0"]
    print(f"simulated {args.duration} s: {len(ev)} events, {len(imu)} IMU samples in {t_sim:.1f} s", file=sys.stderr)
    t = time.perf_counter()
    spline, diag = fit_gyro_spline(torch.as_tensor(imu.t_ns), torch.as_tensor(imu.gyro), dt_ns=20_000_000)
    print(f"gyro spline: {spline.num_knots} knots, rms {diag['rms_rad_s']:.2e} rad/s, "
          f"{time.perf_counter() - t:.2f} s", file=sys.stderr)

    R_true = torch.as_tensor(truth.R_br_cj)
    dt_true = float(truth.dt_cj_to_br)
    axis = torch.tensor([0.6, -0.5, 0.62], dtype=torch.float64)
    R0 = R_true @ so3_exp(axis / axis.norm() * math.radians(2.0))
    dt0 = dt_true + 0.005
    cfg = RefineConfig(iterations=args.iterations)  # LBFGS
    r = refine_camera_imu_rotation(ev, spline, truth.model, R0, dt0, cfg)
    rot_err = math.degrees(float(so3_log(torch.as_tensor(r.R_br_cj).T @ R_true).norm()))
    dt_err_ms = (r.dt_cj_to_br - dt_true) * 1e3
    print(f"refinement: {r.n_events} events in {r.n_windows} windows, {len(r.loss_history) - 1} steps, "
          f"{r.seconds:.1f} s; focus {r.focus_init:.4f} -> {r.focus_final:.4f}", file=sys.stderr)
    print(f"start: rotation error 2.000 deg, time offset error +5.000 ms; "
          f"end: {rot_err:.4f} deg, {dt_err_ms:+.4f} ms", file=sys.stderr)

    t = time.perf_counter()
    dts = dt_true + 1e-3 * np.linspace(-10, 10, 41)
    curve_cfg = RefineConfig(events_per_window=8000, coverage_margin_s=0.0)
    _, f_ref = contrast_curve(ev, spline, truth.model, r.R_br_cj, dts, curve_cfg)
    _, f_ini = contrast_curve(ev, spline, truth.model, R0.numpy(), dts, curve_cfg)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot((dts - dt_true) * 1e3, f_ref, label="refined R_br_cj")
    ax.plot((dts - dt_true) * 1e3, f_ini, label="initial R_br_cj (2 deg off)")
    ax.axvline(0.0, color="k", lw=0.8, ls="--", label="true offset")
    ax.axvline(dt_err_ms, color="r", lw=0.8, ls=":", label="refined offset")
    ax.set_xlabel("dt_cj_to_br - true [ms]")
    ax.set_ylabel("IWE variance (mean over windows)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    peak_ms = (dts[int(np.argmax(f_ref))] - dt_true) * 1e3
    print(f"contrast curve ({time.perf_counter() - t:.1f} s): peak at {peak_ms:+.2f} ms from the truth; "
          f"written to {out}", file=sys.stderr)
    seconds = time.perf_counter() - t_all
    print(json.dumps({"rot_err_deg": rot_err, "dt_err_ms": dt_err_ms, "seconds": seconds,
                      "simulate_seconds": t_sim, "refine_seconds": r.seconds, "events": int(len(ev)),
                      "events_used": r.n_events, "curve_png": out}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
