#!/usr/bin/env python
"""Timeline segments (calib.segments): a recording whose board is out of view twice for ``--gap`` s against
one without gaps of the same tracked length.

The default simulated rig (2 cameras, 2 IMUs), detections = the simulator's true centres + 0.2 px, intrinsics
known. "gaps": ``--tracked`` + 2 ``--gap`` s, with every detection removed in two gaps at 1/3 and 2/3 of the
recording (the IMUs keep recording: the board is out of view); "no_gaps": ``--tracked`` s. Each is calibrated
(init + 3 batch stages); the gap recording with segments (IMU factors inside segments only, eKalibr) and with
segmentation off (one trajectory through the gaps, ``--compare-off``).

Separate splines per segment (eKalibr) against our one knot grid with a gap chain: the segments share no
factor, so the only coupling between them is the chain over the data-free gap knots
(``calib.segments.GAP_BRIDGE_WEIGHT``). Its w -> 0 limit is exactly one spline pair per segment (the data-free
knots then touch nothing the estimate depends on). ``--bridge-weights 1 0.01`` calibrates the gap recording
with each weight and reports how far the calibration moves between them, in units of its reported sigma
(``bridge_shift_sigma_max``): ~0 says the chain adds no information, i.e. the estimate is the separate
splines' one.

``--multi-camera 1 0.1``: the same for the multi-camera calibration (calib.multi_camera, the rig without IMUs,
its ``gap_bridge_weight`` at each of these weights): ``multi_camera_bridge_shift_sigma_max`` and its segment
count. (Its reprojection-only batch converges in a few iterations down to w = 0.1; at 0.01 it needs ~50 and
stops higher: the ill-conditioning the chain is there to remove, so 0.1 is the smallest weight to compare.)

Usage: python scripts/bench_segments.py [--seeds 2] [--tracked 12] [--gap 2] [--bridge-weights 1 0.01]
       [--multi-camera 1 0.1]
Ends with one JSON line: per variant rot_err_deg_max, p_err_mm_max, dt_err_ms_max, fraction_within_3sigma,
segments; ratio_p_err (gaps / no_gaps, max over seeds of the per-seed max errors), ratio_std_* (gaps / no_gaps
mean reported std devs) and bridge_shift_sigma_max.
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
from ekalibr_torch.calib import segments  # noqa: E402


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
    ap.add_argument("--bridge-weights", type=float, nargs="+", default=[1.0],
                    help="gap-chain weights of the gap recording; the first is the 'gaps' variant")
    ap.add_argument("--multi-camera", type=float, nargs="*", default=None,
                    help="gap-chain weights of the multi-camera calibration to compare (the first is the reference)")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    w_other = [w for w in args.bridge_weights[1:]]
    variants = ["no_gaps", "gaps"] + [f"gaps_w{w:g}" for w in w_other] + (["gaps_unsegmented"] if args.compare_off else [])
    weights = dict(zip(["gaps"] + [f"gaps_w{w:g}" for w in w_other], args.bridge_weights))
    rows = {v: [] for v in variants}
    nseg, shift = {}, []
    w_default = segments.GAP_BRIDGE_WEIGHT
    for seed in range(args.seeds):
        est = {}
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
            segments.GAP_BRIDGE_WEIGHT = weights.get(v, w_default)  # the camera-IMU batch reads it at the call
            try:
                init = initialize(rig, cams, cfg)
                out = batch_optimize(rig, cams, init, cfg)
            finally:
                segments.GAP_BRIDGE_WEIGHT = w_default
            tl = out.result.diagnostics.get("timeline")
            nseg[v] = len(tl["segments_s"]) if tl else 1
            est[v] = out.result
            for row in ba.errors(out.result, truth_to_result(sim.truth)):
                n, rot, p, dt, z, _ = row
                rows[v].append(row)
                print(f"seed {seed} {v:<16} {n:<10} rot {rot:.4f} deg  p {p:.3f} mm  dt {dt:.4f} ms  "
                      f"max |z| {np.abs(z).max():.2f}", flush=True)
        for v in weights:
            if v != "gaps":  # the same data, another chain weight: the estimate's move in its sigma
                zg = np.concatenate([r[4] for r in ba.errors(est["gaps"], est[v])])
                shift.append(float(np.abs(zg).max()))
                print(f"seed {seed} {v}: calibration moved by at most {shift[-1]:.2e} sigma from weight "
                      f"{weights['gaps']:g}", flush=True)
    mc_shift, mc_seg = [], None
    mc_w = args.multi_camera or []
    if len(mc_w) > 1:
        from ekalibr_torch.calib import MultiCameraConfig, calibrate_multi_camera

        for seed in range(args.seeds):
            total = args.tracked + 2 * args.gap
            sc = default_scenario(total)
            sc.imus = []
            sim = simulate(sc, seed=seed, render=False)
            t0 = sc.start_s
            rig = _with_gaps(sim.rig, [(t0 + total / 3 - args.gap / 2, args.gap), (t0 + 2 * total / 3 - args.gap / 2, args.gap)])
            cams = {n: c.model.copy() for n, c in sim.truth.cameras.items()}
            outs = [calibrate_multi_camera(rig, cams, MultiCameraConfig(camera_sigma_px=0.2, gap_bridge_weight=w))
                    for w in mc_w]
            mc_seg = outs[0].diagnostics["union_segments"]["count"]
            for w, o in zip(mc_w[1:], outs[1:]):
                zg = np.concatenate([r[4] for r in ba.errors(outs[0], o)])
                mc_shift.append(float(np.abs(zg).max()))
                b0, b1 = outs[0].diagnostics["batch"], o.diagnostics["batch"]
                print(f"seed {seed} multi-camera weight {w:g}: calibration moved by at most {mc_shift[-1]:.2e} sigma "
                      f"from weight {mc_w[0]:g} (batch: {b1['iterations']} vs {b0['iterations']} iterations, final cost "
                      f"{b1['final_cost']:.1f} vs {b0['final_cost']:.1f})", flush=True)
    res = {v: dict(ba.summary(rows[v], [0.0]), segments=nseg[v]) for v in variants}
    for v in res.values():
        v.pop("seconds_per_batch", None)
    res["ratio_p_err"] = round(res["gaps"]["p_err_mm_max"] / res["no_gaps"]["p_err_mm_max"], 3)
    res["ratio_rot_err"] = round(res["gaps"]["rot_err_deg_max"] / res["no_gaps"]["rot_err_deg_max"], 3)
    res["ratio_dt_err"] = round(res["gaps"]["dt_err_ms_max"] / res["no_gaps"]["dt_err_ms_max"], 3)
    for k in ("rot_deg", "p_mm", "dt_ms"):  # precision: the reported std devs, less noisy than 3 seeds' errors
        res[f"ratio_std_{k}"] = round(res["gaps"][f"std_{k}_mean"] / res["no_gaps"][f"std_{k}_mean"], 3)
    if shift:
        res["bridge_shift_sigma_max"] = float(f"{max(shift):.3g}")
    if mc_shift:
        res["multi_camera_bridge_shift_sigma_max"] = float(f"{max(mc_shift):.3g}")
        res["multi_camera_segments"] = mc_seg
        res["multi_camera_bridge_weights"] = mc_w
    res.update({"seeds": args.seeds, "tracked_s": args.tracked, "gap_s": args.gap,
                "bridge_weights": args.bridge_weights})
    print(json.dumps(res))


if __name__ == "__main__":
    main()
