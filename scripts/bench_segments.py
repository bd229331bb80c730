#!/usr/bin/env python
"""Timeline segments (calib.segments): a recording whose board is out of view twice for ``--gap`` s against
one without gaps of the same tracked length.

The default simulated rig (2 cameras, 2 IMUs), detections = the simulator's true centres + 0.2 px, intrinsics
known. "gaps": ``--tracked`` + 2 ``--gap`` s, with every detection removed in two gaps at 1/3 and 2/3 of the
recording (the IMUs keep recording: the board is out of view); "no_gaps": ``--tracked`` s. Each is calibrated
(init + 3 batch stages); the gap recording with segments (IMU factors inside segments only, eKalibr) and with
segmentation off (one trajectory through the gaps, ``--compare-off``).

Usage: python scripts/bench_segments.py [--seeds 2] [--tracked 12] [--gap 2]
Ends with one JSON line: per variant rot_err_deg_max, p_err_mm_max, dt_err_ms_max, fraction_within_3sigma,
segments; and ratio_p_err (gaps / no_gaps, max over seeds of the per-seed max errors).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from ekalibr_torch.calib.camera_imu import CameraImuConfig, batch_optimize, initialize
from ekalibr_torch.data import RigData
from ekalibr_torch.pipeline.data_sources import truth_to_result
from ekalibr_torch.sim import default_scenario, simulate

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_async as ba  # noqa: E402  (its error / summary helpers)


def _with_gaps(rig: RigData, gaps_s: list) -> RigData:
    dets = {}
    for c, d in rig.detections.items():
        t = d.t_ns * 1e-9
        keep = np.ones(len(d), dtype=bool)
        for a, n in gaps_s:
            keep &= ~((t >= a) & (t < a + n))
        dets[c] = d.select(np.nonzero(keep)[0])
    return RigData(imus=rig.imus, detections=dets, reference_imu=rig.reference_imu)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--tracked", type=float, default=12.0)
    ap.add_argument("--gap", type=float, default=2.0)
    ap.add_argument("--compare-off", action="store_true", help="also calibrate the gap recording without segments")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    variants = ["no_gaps", "gaps"] + (["gaps_unsegmented"] if args.compare_off else [])
    rows = {v: [] for v in variants}
    nseg = {}
    for seed in range(args.seeds):
        for v in variants:
            total = args.tracked + (2 * args.gap if v != "no_gaps" else 0.0)
            sc = default_scenario(total)
            sim = simulate(sc, seed=seed, render=False)
            rig = sim.rig
            if v != "no_gaps":
                t0 = sc.start_s
                rig = _with_gaps(rig, [(t0 + total / 3 - args.gap / 2, args.gap), (t0 + 2 * total / 3 - args.gap / 2, args.gap)])
            cams = {n: c.model.copy() for n, c in sim.truth.cameras.items()}
            cfg = CameraImuConfig(circle_radius_m=sc.board.spacing / sc.board.radius_rate, camera_sigma_px=0.2,
                                  segment_max_gap_s=0.0 if v == "gaps_unsegmented" else 0.5)
            init = initialize(rig, cams, cfg)
            out = batch_optimize(rig, cams, init, cfg)
            tl = out.result.diagnostics.get("timeline")
            nseg[v] = len(tl["segments_s"]) if tl else 1
            for row in ba.errors(out.result, truth_to_result(sim.truth)):
                n, rot, p, dt, z, _ = row
                rows[v].append(row)
                print(f"seed {seed} {v:<16} {n:<10} rot {rot:.4f} deg  p {p:.3f} mm  dt {dt:.4f} ms  "
                      f"max |z| {np.abs(z).max():.2f}", flush=True)
    res = {v: dict(ba.summary(rows[v], [0.0]), segments=nseg[v]) for v in variants}
    for v in res.values():
        v.pop("seconds_per_batch", None)
    res["ratio_p_err"] = round(res["gaps"]["p_err_mm_max"] / res["no_gaps"]["p_err_mm_max"], 3)
    res["ratio_rot_err"] = round(res["gaps"]["rot_err_deg_max"] / res["no_gaps"]["rot_err_deg_max"], 3)
    res["ratio_dt_err"] = round(res["gaps"]["dt_err_ms_max"] / res["no_gaps"]["dt_err_ms_max"], 3)
    for k in ("rot_deg", "p_mm", "dt_ms"):  # precision: the reported std devs, less noisy than 3 seeds' errors
        res[f"ratio_std_{k}"] = round(res["gaps"][f"std_{k}_mean"] / res["no_gaps"][f"std_{k}_mean"], 3)
    res.update({"seeds": args.seeds, "tracked_s": args.tracked, "gap_s": args.gap})
    print(json.dumps(res))


if __name__ == "__main__":
    main()
