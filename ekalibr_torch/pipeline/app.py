"""`ekalibr-torch` entry point.

Until the full calibration pipeline lands, the default job is the foundation demo: a simulated hand-held
IMU trajectory, 200 Hz IMU synthesis through the eKalibr measurement model, splines fitted back from noisy
samples, and the recovered rates/specific force compared with the truth.
"""
from __future__ import annotations

import argparse
import time

import torch

from ekalibr_torch.lie import so3_exp
from ekalibr_torch.sensors import predict_accel, predict_gyro
from ekalibr_torch.spline import fit_rn_spline, fit_so3_spline


def demo(duration_s: float = 20.0, seed: int = 0) -> dict:
    """Run the foundation demo and return its error figures."""
    gen = torch.Generator().manual_seed(seed)
    dt_ns = 50_000_000
    t_pose = torch.arange(0, int(duration_s * 1e9), 10_000_000)  # 100 Hz "motion capture"
    ts = t_pose.double() * 1e-9
    f = torch.tensor([0.31, 0.53, 0.77], dtype=torch.float64)
    phi = 0.6 * torch.sin(2 * torch.pi * f * ts[:, None] + torch.tensor([0.0, 1.0, 2.0]))
    p = 0.3 * torch.sin(2 * torch.pi * f.flip(0) * ts[:, None] + torch.tensor([0.5, 1.5, 2.5]))
    r_noisy = so3_exp(phi) @ so3_exp(1e-3 * torch.randn(len(ts), 3, dtype=torch.float64, generator=gen))
    p_noisy = p + 1e-3 * torch.randn(len(ts), 3, dtype=torch.float64, generator=gen)
    t0 = time.perf_counter()
    so3 = fit_so3_spline(t_pose, r_noisy, 0, dt_ns, iterations=3)
    pos = fit_rn_spline(t_pose, p_noisy, 0, dt_ns, reg=1e-6)
    fit_s = time.perf_counter() - t0
    so3_true = fit_so3_spline(t_pose, so3_exp(phi), 0, dt_ns // 5, iterations=3)
    pos_true = fit_rn_spline(t_pose, p, 0, dt_ns // 5)
    t_imu = torch.arange(int(0.5e9), int((duration_s - 0.5) * 1e9), 5_000_000)
    g = torch.tensor([0.0, 0.0, -9.81], dtype=torch.float64)
    with torch.no_grad():
        gyro_err = predict_gyro(so3, t_imu) - predict_gyro(so3_true, t_imu)
        acc_err = predict_accel(so3, pos, t_imu, g) - predict_accel(so3_true, pos_true, t_imu, g)
    rms = lambda e: float(e.norm(dim=-1).pow(2).mean().sqrt())  # noqa: E731
    return {"fit_seconds": fit_s, "gyro_rms_rad_s": rms(gyro_err), "accel_rms_m_s2": rms(acc_err),
            "knots": so3.num_knots}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="ekalibr-torch", description="ekalibr_torch calibration (foundation demo)")
    ap.add_argument("--duration", type=float, default=20.0, help="simulated seconds")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    res = demo(args.duration, args.seed)
    print(f"ekalibr-torch foundation demo: {args.duration:.0f} s of simulated 6-DoF motion, 0.05 s knots "
          f"({res['knots']} per spline)")
    print(f"  splines fitted from 100 Hz noisy poses in {res['fit_seconds']:.2f} s")
    print(f"  IMU predicted through the eKalibr model vs truth: gyro {res['gyro_rms_rad_s']:.4f} rad/s RMS, "
          f"accel {res['accel_rms_m_s2']:.3f} m/s^2 RMS")


if __name__ == "__main__":
    main()
