#!/usr/bin/env python
"""Per-stage wall time on the CPU and (when present) on CUDA: event front end, intrinsics, init, batch.

One simulated recording of the default scenario (``--duration`` s, events rendered for the front end), the
same inputs for both devices; each stage is timed on its own (the later stages start from the simulator's
detections and intrinsics, so a front-end difference does not change what the batch solves):

  frontend   ``events.extract_grids`` on camera 0 (FrontEndConfig.device: the batched circle/ellipse fits)
  intrinsics ``calib.intrinsics.calibrate_intrinsics`` of camera 0 from the front end's grids (CPU: its
             bundle adjustment has no device argument; timed on the CPU only, *_cuda is null)
  init       ``calib.camera_imu.initialize`` (runs on the CPU by design, see its docstring: *_cuda is null)
  batch      ``calib.camera_imu.batch_optimize(device=...)``: residuals, Jacobians and the normal equations on
             the device; the banded Cholesky of the knot block runs in scipy/LAPACK on the host (measured
             faster than a dense device factorisation for these band widths, and torch has no banded one)

Usage: python scripts/bench_device.py [--duration 10] [--seed 0] [--threads 1] [--stages 3]
Ends with one JSON line: frontend_s_cpu, frontend_s_cuda, intrinsics_s_cpu, intrinsics_s_cuda, init_s_cpu,
init_s_cuda, batch_s_cpu, batch_s_cuda (null where no GPU or not applicable), batch_max_p_diff_mm (CPU vs
CUDA, null without GPU), device (the CUDA device name or null), duration_s.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from ekalibr_torch.calib.camera_imu import CameraImuConfig, batch_optimize, initialize
from ekalibr_torch.calib.intrinsics import calibrate_intrinsics
from ekalibr_torch.events import FrontEndConfig, extract_grids
from ekalibr_torch.sim import default_scenario, simulate


def _timed(fn):
    if torch.cuda.is_available():
        torch.cuda.synchronize()
    t = time.perf_counter()
    out = fn()
    if torch.cuda.is_available():
        torch.cuda.synchronize()
    return out, time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--stages", type=int, default=3)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    sc = default_scenario(a.duration)
    sc.detection_noise_px = 0.2
    sim = simulate(sc, seed=a.seed)
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    cam0 = sorted(sim.rig.events)[0]
    ev = sim.rig.events[cam0]
    out: dict = {}
    grids = None
    for d in devices:
        fcfg = FrontEndConfig(device=None if d == "cpu" else d)
        extract_grids(ev.slice_time(int(ev.t_ns[0]), int(ev.t_ns[0]) + 200_000_000), sc.board, fcfg)  # warm-up
        (det, _), s = _timed(lambda: extract_grids(ev, sc.board, fcfg))
        out[f"frontend_s_{d}"] = round(s, 3)
        grids = det if grids is None else grids
        print(f"frontend on {d}: {s:.2f} s for {a.duration:g} s of events ({len(det)} observations)")
    _, s = _timed(lambda: calibrate_intrinsics(grids))
    out["intrinsics_s_cpu"], out["intrinsics_s_cuda"] = round(s, 3), None
    print(f"intrinsics on cpu: {s:.2f} s")
    cams = {n: c.model for n, c in sim.truth.cameras.items()}
    rig = sim.rig
    cfg = CameraImuConfig(batch_stages=a.stages, camera_sigma_px=0.2, circle_radius_m=sc.board.spacing / sc.board.radius_rate)
    init, s = _timed(lambda: initialize(rig, cams, cfg))
    out["init_s_cpu"], out["init_s_cuda"] = round(s, 3), None
    print(f"init on cpu: {s:.2f} s")
    res = {}
    for d in devices:
        r, s = _timed(lambda: batch_optimize(rig, cams, init, cfg, device=d))
        res[d] = r.result
        out[f"batch_s_{d}"] = round(s, 3)
        print(f"batch on {d}: {s:.2f} s")
    for d in ("cuda",):
        out.setdefault(f"frontend_s_{d}", None)
        out.setdefault(f"batch_s_{d}", None)
    out["batch_max_p_diff_mm"] = (round(1e3 * max(float(np.abs(np.asarray(res["cuda"].extrinsics[k].p_br_sensor)
                                                               - np.asarray(res["cpu"].extrinsics[k].p_br_sensor)).max())
                                                   for k in res["cpu"].extrinsics), 9) if "cuda" in res else None)
    out["device"] = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    out["duration_s"] = a.duration
    keys = ["frontend_s_cpu", "frontend_s_cuda", "intrinsics_s_cpu", "intrinsics_s_cuda", "init_s_cpu", "init_s_cuda",
            "batch_s_cpu", "batch_s_cuda", "batch_max_p_diff_mm", "device", "duration_s"]
    print(json.dumps({k: out[k] for k in keys}))


if __name__ == "__main__":
    main()
