#!/usr/bin/env python
"""Timing of the event front end's grid observations against the simulator's truth (issue 14).

For every valid point of every observation of ``ekalibr_torch.events.extract_grids`` on a simulated event
camera, d = detected centre - true imaged-ellipse centre at the observation's stamp, and v the true centre
velocity (cubic-Hermite interpolation of the simulator's 50 Hz truth, as scripts/bench_frontend.py). A timing
error tau (the observation is where the board was at t + tau) shows as d = v tau, so

    tau = sum d.v / sum |v|^2   (least squares over the points; ms),

reported over everything, per camera, per speed bin (mean true speed of the grid) and per direction sector of
the mean velocity (image x right, y down). ``along_px`` is the mean error along the motion, ``cross_px``
across it, ``rms_px`` the centre RMS. ``tau_sem_ms`` is a block-bootstrap-free standard error from the
per-observation estimates (observations are correlated over ~0.2 s: the per-grid values are averaged in 0.2 s
blocks first).

Usage: python scripts/bench_frontend_timing.py [--seeds 0 1 2] [--duration 8] [--cache DIR]
Ends with one JSON line: tau_ms (all), tau_ms_per_camera, tau_ms_per_seed, tau_ms_by_speed, tau_ms_by_direction,
tau_abs_ms_max (largest |tau| over cameras and seeds), tau_sem_ms, along_px, cross_px, rms_px, and the joint
regression d = tau v + kappa q on the true image acceleration q: joint_tau_ms, accel_coef_s2 (kappa; -T^2 / 12 =
-3.3e-5 s^2 for a straight line fitted over a 20 ms window and read at its end), rms_after_regression_px,
along_px_by_image_radius (mean along-motion error by distance from the image centre, px).
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import pickle
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_e2e_events import pickle_atomic  # noqa: E402
from bench_frontend import _hermite_truth  # noqa: E402

from ekalibr_torch.events import FrontEndConfig, extract_grids  # noqa: E402

SPEED_BINS = (0.0, 150.0, 250.0, 400.0, 600.0, np.inf)


def _simulate(duration: float, seed: int, cache: Path | None):
    from ekalibr_torch import sim

    sc = sim.default_scenario(duration_s=duration)
    sc = dataclasses.replace(sc, imus=[])
    key = None
    if cache is not None:
        blob = pickle.dumps((sim.scenario_to_dict(sc), int(seed)))
        key = cache / f"frontend_timing_{hashlib.sha1(blob).hexdigest()[:16]}.pkl"
        if key.exists():
            with open(key, "rb") as f:
                return pickle.load(f)
    res = sim.simulate(sc, seed=seed, workers=2)
    out = {c.name: (res.rig.events[c.name], res.truth.detections[c.name]) for c in sc.cameras}, sc.board
    if key is not None:
        pickle_atomic(key, out)
    return out


def _tau(d, v, ok):
    """LS time shift (s) of d = v tau over the points ``ok``."""
    num = (d * v).sum(-1)[ok].sum()
    den = (v * v).sum(-1)[ok].sum()
    return float(num / den) if den > 0 else float("nan")


def _block_sem(t_s, tau_obs, w_obs, block_s=0.2):
    """Standard error of the weighted mean of per-observation shifts, from 0.2 s block means."""
    b = np.floor((t_s - t_s.min()) / block_s).astype(np.int64)
    wsum = np.bincount(b, w_obs)
    keep = wsum > 0
    m = np.bincount(b, w_obs * tau_obs)[keep] / wsum[keep]
    W = wsum[keep]
    if m.shape[0] < 3:
        return float("nan")
    mu = (W * m).sum() / W.sum()
    return float(np.sqrt((W ** 2 * (m - mu) ** 2).sum()) / W.sum())


def measure(det, truth_at):
    """Per-point arrays of one camera's observations: d, v, ok, obs index, t (s)."""
    c, vt, _, vel = truth_at(det.t_ns)
    h_ns = 2_000_000  # true image acceleration by central differences of the interpolated velocity
    acc = (truth_at(det.t_ns + h_ns)[3] - truth_at(det.t_ns - h_ns)[3]) / (2 * h_ns * 1e-9)
    ok = det.valid & vt
    d = np.where(ok[..., None], det.pixels - c, 0.0)
    return d, vel, ok, acc


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--duration", type=float, default=8.0)
    ap.add_argument("--cache", type=Path, default=None)
    ap.add_argument("--edge-offset", type=float, default=None, help="FrontEndConfig.edge_offset_px (default: estimated)")
    ap.add_argument("--no-curvature", action="store_true", help="FrontEndConfig(curvature_correction=False)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    kw = {} if args.edge_offset is None else {"edge_offset_px": args.edge_offset}
    if args.no_curvature:
        kw["curvature_correction"] = False
    cfg = FrontEndConfig(**kw)
    rows = []  # (seed, camera, d, v, ok, t_s)
    for seed in args.seeds:
        t0 = time.perf_counter()
        streams, board = _simulate(args.duration, seed, args.cache)
        t_sim = time.perf_counter() - t0
        for name, (ev, truth) in streams.items():
            t1 = time.perf_counter()
            det, diag = extract_grids(ev, board, cfg)
            d, v, ok, acc = measure(det, _hermite_truth(truth))
            rows.append((seed, name, d, v, ok, (det.t_ns - det.t_ns[0]) * 1e-9, diag.edge_offset_px, acc,
                         det.pixels, np.array([ev.width / 2.0, ev.height / 2.0])))
            print(f"seed {seed} {name}: {len(ev)} events, {len(det)} observations, edge offset "
                  f"{diag.edge_offset_px:.3f} px, tau {_tau(d, v, ok) * 1e3:+.4f} ms (sim {t_sim:.0f} s, front end "
                  f"{time.perf_counter() - t1:.0f} s)", flush=True)

    def summary(sel):
        d = np.concatenate([r[2].reshape(-1, 2) for r in sel])
        v = np.concatenate([r[3].reshape(-1, 2) for r in sel])
        ok = np.concatenate([r[4].reshape(-1) for r in sel])
        return _tau(d, v, ok) * 1e3

    res = {"tau_ms": round(summary(rows), 5)}
    cams = sorted({r[1] for r in rows})
    res["tau_ms_per_camera"] = {c: round(summary([r for r in rows if r[1] == c]), 5) for c in cams}
    res["tau_ms_per_seed"] = {f"{r[0]}/{r[1]}": round(summary([r]), 5) for r in rows}
    res["tau_abs_ms_max"] = round(max(abs(v) for v in res["tau_ms_per_seed"].values()), 5)
    # per speed bin / direction sector (grid-level: mean true velocity of the observation)
    allp = []
    for r in rows:
        d, v, ok, t = r[2], r[3], r[4], r[5]
        n_ok = np.maximum(ok.sum(1), 1)
        vm = (v * ok[..., None]).sum(1) / n_ok[:, None]
        allp.append((d, v, ok, t, np.linalg.norm(vm, axis=1), np.degrees(np.arctan2(vm[:, 1], vm[:, 0])) % 360))
    by_speed, by_dir = {}, {}
    for lo, hi in zip(SPEED_BINS[:-1], SPEED_BINS[1:]):
        sel = [(d[(s >= lo) & (s < hi)], v[(s >= lo) & (s < hi)], ok[(s >= lo) & (s < hi)]) for d, v, ok, _, s, _ in allp]
        n = sum(int(o.any(1).sum()) for _, _, o in sel)
        if n:
            tau = _tau(np.concatenate([a.reshape(-1, 2) for a, _, _ in sel]), np.concatenate([b.reshape(-1, 2) for _, b, _ in sel]),
                       np.concatenate([o.reshape(-1) for _, _, o in sel]))
            by_speed[f"{lo:.0f}-{hi:.0f}px/s"] = {"n": n, "tau_ms": round(tau * 1e3, 4)}
    for k in range(8):
        lo, hi = 45.0 * k - 22.5, 45.0 * k + 22.5
        sel = []
        for d, v, ok, _, _, ang in allp:
            a = (ang - lo) % 360 < 45.0
            sel.append((d[a], v[a], ok[a]))
        n = sum(int(o.any(1).sum()) for _, _, o in sel)
        if n:
            tau = _tau(np.concatenate([a.reshape(-1, 2) for a, _, _ in sel]), np.concatenate([b.reshape(-1, 2) for _, b, _ in sel]),
                       np.concatenate([o.reshape(-1) for _, _, o in sel]))
            by_dir[f"{45 * k}deg"] = {"n": n, "tau_ms": round(tau * 1e3, 4)}
    res["tau_ms_by_speed"] = by_speed
    res["tau_ms_by_direction"] = by_dir
    # standard error from 0.2 s block means of per-observation shifts (weights sum |v|^2)
    sems = []
    for d, v, ok, t, _, _ in allp:
        num = ((d * v).sum(-1) * ok).sum(1)
        den = ((v * v).sum(-1) * ok).sum(1)
        g = den > 0
        sems.append(_block_sem(t[g], num[g] / den[g], den[g]))
    res["tau_sem_ms"] = round(float(np.sqrt(np.nansum(np.square(sems))) / max(len(sems), 1)) * 1e3, 5)
    d_all = np.concatenate([r[2][r[4]] for r in rows])
    v_all = np.concatenate([r[3][r[4]] for r in rows])
    u = v_all / np.maximum(np.linalg.norm(v_all, axis=1, keepdims=True), 1e-9)
    res["along_px"] = round(float((d_all * u).sum(1).mean()), 5)
    res["cross_px"] = round(float((d_all[:, 0] * -u[:, 1] + d_all[:, 1] * u[:, 0]).mean()), 5)
    res["rms_px"] = round(float(np.sqrt((d_all ** 2).sum(1).mean())), 4)
    # along-motion error by distance from the image centre: a DVS edge offset that changes over the image (the
    # simulator once rendered the pinhole pixel footprint through a barrel lens) shows as a lead at the centre
    # and a lag at the border, whatever the speed
    c_all = np.concatenate([r[8][r[4]] for r in rows])
    rad = np.linalg.norm(c_all - np.array([r[9] for r in rows for _ in range(int(r[4].sum()))]), axis=1)
    al_all = (d_all * u).sum(1)
    res["along_px_by_image_radius"] = {f"{lo}-{lo + 40}px": round(float(al_all[(rad >= lo) & (rad < lo + 40)].mean()), 4)
                                       for lo in range(0, 200, 40) if ((rad >= lo) & (rad < lo + 40)).sum() >= 50}
    # joint least squares d = tau v + kappa q (q: true image acceleration): a line fitted over a window of length
    # T and read at its end gives kappa = -T^2 / 12 (-3.33e-5 s^2 at 20 ms); 0 once that is corrected
    a_all = np.concatenate([r[7][r[4]] for r in rows])
    A = np.stack([v_all.reshape(-1), a_all.reshape(-1)], 1)
    sol = np.linalg.lstsq(A, d_all.reshape(-1), rcond=None)[0]
    res["joint_tau_ms"] = round(float(sol[0]) * 1e3, 5)
    res["accel_coef_s2"] = float(f"{sol[1]:.4g}")
    res["rms_after_regression_px"] = round(float(np.sqrt(((d_all.reshape(-1) - A @ sol) ** 2).sum() / d_all.shape[0])), 4)
    res["edge_offset_px"] = {f"{r[0]}/{r[1]}": round(float(r[6]), 4) for r in rows}
    res.update(seeds=args.seeds, duration_s=args.duration)
    print(json.dumps(res))


if __name__ == "__main__":
    main()
