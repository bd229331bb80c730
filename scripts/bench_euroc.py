#!/usr/bin/env python
"""Real-data benchmark: EuRoC imu_april (AprilGrid detections of cam0 + ADIS16448 at 200 Hz, 72 s) calibrated
with the pipeline's settings (`data=euroc_april`), against the published Kalibr T_BS of cam0; then, with
--halves, the same calibration on each half of the recording (37 s windows) for the repeatability.

Usage: python scripts/bench_euroc.py [--data ../shared/data/euroc-imu-april] [--halves] [OVERRIDE ...]
  OVERRIDE: Hydra overrides, e.g. stages.batch.knot_dt_s=0.05 (eKalibr's fixed spacing).
Ends with one JSON line: seconds, rot_err_deg, p_err_mm, dt_ms, dt_std_ms, knot_dt_s, noise_factors
(and p_half_diff_mm, dt_half_ms with --halves).
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]


def _published(data: Path):
    """R_imu_cam0, p_imu_cam0 [m] from cam0_sensor.yaml's T_BS (EuRoC's Kalibr answer)."""
    from ekalibr_torch.io.text import _sensor_yaml

    T = np.asarray(_sensor_yaml(data / "cam0_sensor.yaml")["T_BS"]["data"], dtype=np.float64).reshape(4, 4)
    return T[:3, :3], T[:3, 3]


def _calibrate(data: Path, overrides: list):
    from hydra import compose, initialize_config_dir

    from ekalibr_torch.calib import camera_imu
    from ekalibr_torch.pipeline.data_sources import load_data

    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        cfg = compose(config_name="config", overrides=["data=euroc_april", f"data.path={data}", *overrides])
    loaded = load_data(cfg.data, 0)
    ccfg = camera_imu.CameraImuConfig.from_mapping(cfg.stages)
    sigma = cfg.stages.batch.get("camera_sigma_px")
    if sigma is not None:
        ccfg.camera_sigma_px = float(sigma)
    init = camera_imu.initialize(loaded.rig, loaded.cameras, ccfg)
    out = camera_imu.batch_optimize(loaded.rig, loaded.cameras, init, ccfg)
    return out.result


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data" / "euroc-imu-april")
    ap.add_argument("--halves", action="store_true", help="also calibrate each half and report the differences")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("overrides", nargs="*")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if not args.data.is_dir():
        raise SystemExit(f"bench_euroc: {args.data} not found (the EuRoC imu_april detections folder)")
    from ekalibr_torch.lie import so3_log

    R_pub, p_pub = _published(args.data)
    t0 = time.perf_counter()
    res = _calibrate(args.data, args.overrides)
    sec = time.perf_counter() - t0
    e = res.extrinsics["cam0"]
    rot = float(so3_log(torch.as_tensor(e.R_br_s).T @ torch.as_tensor(R_pub)).norm()) * 180 / np.pi
    dp = (np.asarray(e.p_br_s) - p_pub) * 1e3
    ks = (res.diagnostics.get("knot_spacing") or {}).get("knot_dt_s")
    print(f"T_cam0_imu vs published: rotation {rot:.4f} deg, translation {np.linalg.norm(dp):.3f} mm {dp.round(2)}, "
          f"dt {e.dt_s_to_br * 1e3:+.4f} +- {e.std_dt_ms:.4f} ms, knots {ks} s, {sec:.1f} s")
    out = {"seconds": round(sec, 1), "rot_err_deg": round(rot, 4), "p_err_mm": round(float(np.linalg.norm(dp)), 3),
           "dt_ms": round(e.dt_s_to_br * 1e3, 4), "dt_std_ms": None if e.std_dt_ms is None else round(e.std_dt_ms, 4),
           "p_std_mm": None if e.std_p_mm is None else np.round(e.std_p_mm, 3).tolist(), "knot_dt_s": ks,
           "noise_factors": res.diagnostics.get("noise_scale")}
    if args.halves:
        a = _calibrate(args.data, [*args.overrides, "data.duration_s=37"]).extrinsics["cam0"]
        b = _calibrate(args.data, [*args.overrides, "data.begin_s=35"]).extrinsics["cam0"]
        diff = (np.asarray(a.p_br_s) - np.asarray(b.p_br_s)) * 1e3
        print(f"halves: p first - second {diff.round(2)} mm (|.| {np.linalg.norm(diff):.2f}), dt "
              f"{a.dt_s_to_br * 1e3:+.4f} / {b.dt_s_to_br * 1e3:+.4f} ms")
        out["p_half_diff_mm"] = diff.round(3).tolist()
        out["dt_half_ms"] = [round(a.dt_s_to_br * 1e3, 4), round(b.dt_s_to_br * 1e3, 4)]
    print(json.dumps(out))


if __name__ == "__main__":
    main()
