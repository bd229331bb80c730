#!/usr/bin/env python
"""Per-stage wall time on the CPU and (when present) on CUDA: front end, intrinsics, init, batch, refinement.

One simulated recording of the default scenario (``--duration`` s, events rendered for the front end) and one
of the textured scene (refinement); the same inputs for both devices. Each stage is timed on its own, and the
later stages start from the simulator's detections and intrinsics, so that a front-end difference does not
change what they solve:

  frontend    ``events.extract_grids`` on camera 0 (``FrontEndConfig.device``: on the CPU the circle/ellipse fits
              are compiled per-circle kernels, on CUDA the batched torch solver; SAE, normal flow and clustering
              are compiled kernels on the host either way)
  intrinsics  ``calib.intrinsics.calibrate_intrinsics(device=...)`` of camera 0 from the front end's grids: the
              bundle adjustment, the circle-centre correction and the HAC covariance on the device, the OpenCV
              initial guess and PnP on the host
  init        ``calib.camera_imu.initialize(device=...)``: gyro spline fit, hand-eye, inertial and visual-inertial
              alignments and the PnP refinement on the device (cross-correlation and OpenCV PnP on the host)
  batch       ``calib.camera_imu.batch_optimize(device=...)``: residuals, Jacobians and the normal equations on
              the device; the banded Cholesky of the knot block runs in scipy/LAPACK on the host (torch has no
              banded factorisation and a dense one of the knot block is slower for these band widths)
  refine      ``refine.refine_camera_imu_rotation`` (``RefineConfig.device``, float32 per event by default): the
              textured scene, rotation and time offset from a 1 deg / 3 ms wrong start

float32 of the refinement is measured against float64 on the CPU (``refine_f32_vs_f64_rot_deg`` /
``_dt_ms``: how far the float32 optimum is from the float64 one, next to ``refine_rot_err_deg`` /
``refine_dt_err_ms``, the float32 result's error against the truth).

Usage: python scripts/bench_device.py [--duration 6] [--seed 0] [--threads 1] [--stages 3]
Ends with one JSON line: frontend_s_cpu, frontend_s_cuda, intrinsics_s_cpu, intrinsics_s_cuda, init_s_cpu,
init_s_cuda, batch_s_cpu, batch_s_cuda, refine_s_cpu, refine_s_cuda (CUDA null without a GPU),
batch_max_p_diff_mm and intrinsics_max_f_diff_px (CPU vs CUDA, null without GPU), refine_rot_err_deg,
refine_dt_err_ms, refine_f32_vs_f64_rot_deg, refine_f32_vs_f64_dt_ms, device (the CUDA device name or null),
duration_s.
"""
from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np
import torch

from ekalibr_torch.align import fit_gyro_spline
from ekalibr_torch.calib.camera_imu import CameraImuConfig, batch_optimize, initialize
from ekalibr_torch.calib.intrinsics import IntrinsicsConfig, calibrate_intrinsics
from ekalibr_torch.events import FrontEndConfig, extract_grids
from ekalibr_torch.lie import so3_exp, so3_log
from ekalibr_torch.refine import RefineConfig, refine_camera_imu_rotation
from ekalibr_torch.sim import default_scenario, simulate, texture_scenario

STAGES = ("frontend", "intrinsics", "init", "batch", "refine")


def _timed(fn):
    if torch.cuda.is_available():
        torch.cuda.synchronize()
    t = time.perf_counter()
    out = fn()
    if torch.cuda.is_available():
        torch.cuda.synchronize()
    return out, time.perf_counter() - t


def _refine_inputs(seed: int):
    """Textured scene (1.2 s, 160 x 120), gyro spline, true and wrong (1 deg, +3 ms) camera-IMU rotation / offset."""
    res = simulate(texture_scenario(duration_s=1.2, width=160, height=120, fx=135.0), seed=seed)
    imu = res.rig.imus["imu0"]
    sp, _ = fit_gyro_spline(torch.as_tensor(imu.t_ns), torch.as_tensor(imu.gyro), dt_ns=20_000_000)
    ct = res.truth.cameras["cam0"]
    ax = torch.tensor([0.6, -0.5, 0.62], dtype=torch.float64)
    R0 = torch.as_tensor(ct.R_br_cj) @ so3_exp(ax / ax.norm() * math.radians(1.0))
    return res.rig.events["cam0"], sp, ct, R0, ct.dt_cj_to_br + 0.003


def _rot_deg(A, B) -> float:
    return math.degrees(float(so3_log(torch.as_tensor(np.asarray(A).T @ np.asarray(B))).norm()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=6.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--stages", type=int, default=3)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    out: dict = {f"{s}_s_{d}": None for s in STAGES for d in ("cpu", "cuda")}
    sc = default_scenario(a.duration)
    sc.detection_noise_px = 0.2
    sim = simulate(sc, seed=a.seed)
    cam0 = sorted(sim.rig.events)[0]
    ev = sim.rig.events[cam0]
    grids = None
    for d in devices:
        fcfg = FrontEndConfig(device=None if d == "cpu" else d)
        extract_grids(ev.slice_time(int(ev.t_ns[0]), int(ev.t_ns[0]) + 200_000_000), sc.board, fcfg)  # warm-up
        (det, _), s = _timed(lambda: extract_grids(ev, sc.board, fcfg))
        out[f"frontend_s_{d}"] = round(s, 3)
        grids = det if grids is None else grids
        print(f"frontend on {d}: {s:.2f} s for {a.duration:g} s of events ({len(det)} observations)")
    icfg = IntrinsicsConfig(circle_radius_m=sc.board.spacing / sc.board.radius_rate)
    intr = {}
    for d in devices:
        r, s = _timed(lambda: calibrate_intrinsics(grids, config=icfg, device=d))
        intr[d] = r.camera.intrinsics.detach().numpy()
        out[f"intrinsics_s_{d}"] = round(s, 3)
        print(f"intrinsics on {d}: {s:.2f} s (fx fy cx cy {np.round(intr[d], 3).tolist()}, RMS {r.rms_px:.3f} px)")
    cams = {n: c.model for n, c in sim.truth.cameras.items()}
    rig = sim.rig
    cfg = CameraImuConfig(batch_stages=a.stages, camera_sigma_px=0.2, circle_radius_m=sc.board.spacing / sc.board.radius_rate)
    init = None
    for d in devices:
        i, s = _timed(lambda: initialize(rig, cams, cfg, device=d))
        init = init or i
        out[f"init_s_{d}"] = round(s, 3)
        print(f"init on {d}: {s:.2f} s")
    res = {}
    for d in devices:
        r, s = _timed(lambda: batch_optimize(rig, cams, init, cfg, device=d))
        res[d] = r.result
        out[f"batch_s_{d}"] = round(s, 3)
        print(f"batch on {d}: {s:.2f} s")
    ev_r, sp, ct, R0, dt0 = _refine_inputs(a.seed)
    ref = {}
    for d in devices:
        sp_d = sp.to(d)
        r, s = _timed(lambda: refine_camera_imu_rotation(ev_r, sp_d, ct.model, R0, dt0, RefineConfig(device=d)))
        ref[d] = r
        out[f"refine_s_{d}"] = round(s, 3)
        print(f"refine on {d} (float32): {s:.2f} s, {r.n_events} events in {r.n_windows} windows")
    r64 = refine_camera_imu_rotation(ev_r, sp, ct.model, R0, dt0, RefineConfig(dtype=torch.float64))
    r32 = ref["cpu"]
    out["refine_rot_err_deg"] = round(_rot_deg(r32.R_br_cj, ct.R_br_cj), 5)
    out["refine_dt_err_ms"] = round(abs(r32.dt_cj_to_br - ct.dt_cj_to_br) * 1e3, 5)
    out["refine_f32_vs_f64_rot_deg"] = round(_rot_deg(r32.R_br_cj, r64.R_br_cj), 6)
    out["refine_f32_vs_f64_dt_ms"] = round(abs(r32.dt_cj_to_br - r64.dt_cj_to_br) * 1e3, 6)
    print(f"refine float32 vs float64 (CPU): {out['refine_f32_vs_f64_rot_deg']:.2e} deg, "
          f"{out['refine_f32_vs_f64_dt_ms']:.2e} ms apart; float32 error vs truth {out['refine_rot_err_deg']:.4f} deg, "
          f"{out['refine_dt_err_ms']:.4f} ms (float64 run {r64.seconds:.2f} s)")
    out["batch_max_p_diff_mm"] = (round(1e3 * max(float(np.abs(np.asarray(res["cuda"].extrinsics[k].p_br_sensor)
                                                               - np.asarray(res["cpu"].extrinsics[k].p_br_sensor)).max())
                                                   for k in res["cpu"].extrinsics), 9) if "cuda" in res else None)
    out["intrinsics_max_f_diff_px"] = (round(float(np.abs(intr["cuda"] - intr["cpu"]).max()), 9)
                                       if "cuda" in intr else None)
    out["device"] = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    out["duration_s"] = a.duration
    keys = [f"{s}_s_{d}" for s in STAGES for d in ("cpu", "cuda")] + [
        "batch_max_p_diff_mm", "intrinsics_max_f_diff_px", "refine_rot_err_deg", "refine_dt_err_ms",
        "refine_f32_vs_f64_rot_deg", "refine_f32_vs_f64_dt_ms", "device", "duration_s"]
    print(json.dumps({k: out[k] for k in keys}))


if __name__ == "__main__":
    main()
