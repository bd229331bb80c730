"""Benchmark of the event front end (ekalibr_torch.events.extract_grids) on a synthetic event stream.

Source of events (``--source``):
  sim        the project simulator's default scenario (ekalibr_torch.sim.default_scenario, camera 0 only): a
             DAVIS346-like event camera, DVS threshold model, radtan distortion, hand-held trajectory; truth = the
             simulator's true imaged-ellipse centres (50 Hz, with velocities), cubic-Hermite interpolated to the
             observation times;
  synthetic  the analytic generator of ekalibr_torch.sim (generate_sequence): exact disc centres;
  auto       sim when ekalibr_torch.sim exposes simulate/default_scenario, else synthetic (default).

Prints events/s and CPU per 20 ms window, then one JSON line:
  events_per_second, realtime_factor (stream seconds / wall seconds; > 1 is faster than real time),
  cpu_realtime_factor (the same with process CPU time, less sensitive to a shared machine), cpu_ms_per_window,
  grid_rate (windows with an observation / windows where the whole board is visible and moving faster than
  --min-speed px/s), num_complete / num_tracked (complete and tracked-incomplete grids), center_rms_px (valid
  points against the true ellipse centres), center_bias_along_motion_px (mean error along the true centre
  velocity), wrong_grids (observations with a point more than 0.3 grid pitch from its true centre),
  edge_offset_px (the front end's estimate), threads (FrontEndConfig.threads, resolved), warmup_s (the first
  call, on 0.2 s of events: includes compiling the numba kernels when their cache is cold), and for the
  simulator the intrinsics calibrated from the extracted grids (ekalibr_torch.calib.intrinsics
  .calibrate_intrinsics) against the truth: fx_err_pct, fy_err_pct, cx_err_px, cy_err_px (absolute errors;
  issue 6 acceptance on the 30 s scenario: 0.3 %, 1 px).

Usage: python scripts/bench_frontend.py [--duration 30] [--source auto|sim|synthetic] [--seed 1]
                                       [--sim-angular-rate R] [--min-speed 100] [--cache DIR] [--ratio 0.6]
                                       [--threads N]
A shorter --duration simulates a different (shorter) recording, not the first seconds of the 30 s one.
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import pickle
import time
from pathlib import Path

import numpy as np
import torch

from ekalibr_torch._threads import resolve_threads
from ekalibr_torch.data import GridDetections
from ekalibr_torch.events import FrontEndConfig, extract_grids


def _hermite_truth(truth: GridDetections):
    """truth_at(t_ns) -> (centres (N, P, 2), valid (N, P), speed (N, P), velocity (N, P, 2)) by cubic Hermite
    interpolation of the 50 Hz true centres and velocities (error ~ h^4 |c^(4)| / 384: far below 1e-3 px)."""
    tt = truth.t_ns
    px, vel, val = truth.pixels, truth.center_velocity, truth.valid

    def truth_at(t_ns):
        t_ns = np.asarray(t_ns, dtype=np.int64)
        j = np.clip(np.searchsorted(tt, t_ns, side="right") - 1, 0, len(tt) - 2)
        h = ((tt[j + 1] - tt[j]) * 1e-9)[:, None, None]
        s = np.clip((t_ns - tt[j]) * 1e-9 / h[:, 0, 0], 0.0, 1.0)[:, None, None]
        h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2
        c = h00 * px[j] + h10 * h * vel[j] + h01 * px[j + 1] + h11 * h * vel[j + 1]
        dc = (6 * (s - s**2) / h * (px[j + 1] - px[j]) + (3 * s**2 - 4 * s + 1) * vel[j]
              + (3 * s**2 - 2 * s) * vel[j + 1])
        # outside the sampled range: linear from the nearest sample
        for m, k in ((t_ns < tt[0], 0), (t_ns > tt[-1], -1)):
            if m.any():
                c[m] = px[k] + vel[k] * ((t_ns[m] - tt[k]) * 1e-9)[:, None, None]
                dc[m] = vel[k]
        v = val[j] & val[j + 1]
        return c, v, np.linalg.norm(dc, axis=2), dc

    return truth_at


def _sim_source(duration: float, seed: int, angular_rate: float | None, cache: Path | None):
    from ekalibr_torch import sim

    sc = sim.default_scenario(duration_s=duration)
    traj = sc.trajectory if angular_rate is None else dataclasses.replace(sc.trajectory,
                                                                          angular_rate_rms=angular_rate)
    sc = dataclasses.replace(sc, cameras=[sc.cameras[0]], imus=[], trajectory=traj)
    name = sc.cameras[0].name
    key = None
    if cache is not None:
        blob = pickle.dumps((sim.scenario_to_dict(sc), int(seed)))
        key = cache / f"bench_frontend_{hashlib.sha1(blob).hexdigest()[:16]}.pkl"
    if key is not None and key.exists():
        with open(key, "rb") as f:
            ev, truth, model, board = pickle.load(f)
    else:
        res = sim.simulate(sc, seed=seed)
        ev, truth, model = res.rig.events[name], res.truth.detections[name], res.truth.cameras[name].model
        board = sc.board
        if key is not None:
            cache.mkdir(parents=True, exist_ok=True)
            tmp = key.with_suffix(".tmp")
            with open(tmp, "wb") as f:
                pickle.dump((ev, truth, model, board), f, protocol=pickle.HIGHEST_PROTOCOL)
            tmp.rename(key)
    label = (f"ekalibr_torch.sim default scenario (cam 0, DVS model, radtan distortion, hand-held motion "
             f"{sc.trajectory.angular_rate_rms} rad/s RMS)")
    return ev, board, _hermite_truth(truth), label, model


def _synthetic_source(duration: float, seed: int, angular_rate: float | None = None, cache=None):
    from ekalibr_torch.sim import generate_sequence

    seq = generate_sequence(duration_s=duration, seed=seed)
    w, h = seq.events.width, seq.events.height

    def truth_at(t_ns):
        c = seq.true_centers(t_ns)
        valid = (c[..., 0] > 8) & (c[..., 0] < w - 8) & (c[..., 1] > 8) & (c[..., 1] < h - 8)
        vel = seq.true_velocities(t_ns)
        return c, valid, np.linalg.norm(vel, axis=2), vel

    return seq.events, seq.board, truth_at, "analytic synthetic generator (exact disc centres)", None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=30.0, help="stream length, seconds (default: the 30 s scenario)")
    ap.add_argument("--source", choices=("auto", "sim", "synthetic"), default="auto")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--sim-angular-rate", type=float, default=None,
                    help="override the default scenario's RMS angular rate of the hand-held motion, rad/s")
    ap.add_argument("--min-speed", type=float, default=100.0,
                    help="a window counts as 'moving' when the mean true centre speed exceeds this, px/s")
    ap.add_argument("--ratio", type=float, default=None, help="FrontEndConfig.ransac_inlier_ratio_thd (default: its)")
    ap.add_argument("--edge-offset", type=float, default=None, help="FrontEndConfig.edge_offset_px (default: estimated)")
    ap.add_argument("--cache", type=Path, default=None, help="folder caching the simulated stream between runs")
    ap.add_argument("--no-intrinsics", action="store_true", help="skip the intrinsic calibration")
    ap.add_argument("--threads", type=int, default=None,
                    help="FrontEndConfig.threads (default: the cores available to the process)")
    args = ap.parse_args()
    torch.set_num_threads(1)

    source = args.source
    if source == "auto":
        try:
            from ekalibr_torch import sim

            source = "sim" if hasattr(sim, "simulate") and hasattr(sim, "default_scenario") else "synthetic"
        except ImportError:
            source = "synthetic"
    t0 = time.perf_counter()
    events, board, truth_at, label, model = (_sim_source if source == "sim" else _synthetic_source)(
        args.duration, args.seed, args.sim_angular_rate, args.cache)
    t_gen = time.perf_counter() - t0
    span_s = (events.t_ns[-1] - events.t_ns[0]) * 1e-9
    print(f"source: {label}; {len(events)} events over {span_s:.2f} s ({len(events) / span_s:,.0f} ev/s), "
          f"board {board.cols}x{board.rows} {board.type.value}; generated/loaded in {t_gen:.1f} s")

    kw = {}
    if args.ratio is not None:
        kw["ransac_inlier_ratio_thd"] = args.ratio
    if args.edge_offset is not None:
        kw["edge_offset_px"] = args.edge_offset
    if args.threads is not None:
        kw["threads"] = args.threads
    config = FrontEndConfig(**kw)
    threads = resolve_threads(config.threads)
    # warm-up on the first 0.2 s: first-call costs (torch/OpenCV initialisation, loading the compiled kernels, or
    # compiling them when numba's cache is cold: NUMBA_CACHE_DIR=<empty folder> measures that) are not part of the
    # steady-state rate
    t_warm = time.perf_counter()
    extract_grids(events.slice_time(int(events.t_ns[0]), int(events.t_ns[0]) + 200_000_000), board, config)
    t_warm = time.perf_counter() - t_warm
    print(f"warm-up (first call on 0.2 s of events, kernels loaded or compiled): {t_warm:.1f} s; {threads} threads")
    wall0, cpu0 = time.perf_counter(), time.process_time()
    det, diag = extract_grids(events, board, config)
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0

    n_win = max(diag.num_windows, 1)
    print(f"front end: {wall:.2f} s wall, {cpu:.2f} s CPU -> {len(events) / wall:,.0f} events/s, "
          f"{wall / n_win * 1e3:.1f} ms wall ({cpu / n_win * 1e3:.1f} ms CPU) per 20 ms window")
    print("  per stage (s, wall; normal_flow and clusters summed over the worker threads): "
          + ", ".join(f"{k} {v:.3f}" for k, v in diag.timings_s.items()))
    print(f"  windows {diag.num_windows}: complete {diag.num_complete} (prior {diag.num_grids_from_prior}), "
          f"tracked {diag.num_tracked}, dropped {diag.num_dropped}; edge offset {diag.edge_offset_px} px")
    for m in diag.messages:
        print("  note:", m)

    # score against the truth
    c_win, v_win, speed_win, _ = truth_at(diag.window_t_ns)
    eligible = v_win.all(1) & (speed_win.mean(1) > args.min_speed)
    has_obs = np.isin(diag.window_t_ns, det.t_ns)
    grid_rate = float(has_obs[eligible].mean()) if eligible.any() else None
    rms, wrong, along = None, 0, None
    if len(det):
        c, v, _, vel = truth_at(det.t_ns)
        ok = det.valid & v
        d = det.pixels - c
        err = np.linalg.norm(d, axis=2)
        pitch = float(np.median(np.linalg.norm(c[:, 0] - c[:, 1], axis=1)))
        rms = float(np.sqrt(np.mean(err[ok] ** 2))) if ok.any() else None
        u = vel / np.maximum(np.linalg.norm(vel, axis=2, keepdims=True), 1e-9)
        along = float((d * u).sum(2)[ok].mean()) if ok.any() else None
        wrong = int((np.where(ok, err, 0.0) > 0.3 * pitch).any(1).sum())
    print(f"  eligible windows (board visible, speed > {args.min_speed:.0f} px/s): {int(eligible.sum())}; "
          f"grid rate {grid_rate}; centre RMS {rms} px (mean along the motion {along}); wrong grids {wrong}")

    intr = {"fx_err_pct": None, "fy_err_pct": None, "cx_err_px": None, "cy_err_px": None}
    if model is not None and not args.no_intrinsics and len(det):
        from ekalibr_torch.calib.intrinsics import calibrate_intrinsics

        t1 = time.perf_counter()
        try:
            res = calibrate_intrinsics(det)
            est = res.camera.intrinsics.detach().cpu().numpy()
            tru = model.intrinsics.detach().cpu().numpy()
            intr = {"fx_err_pct": abs(est[0] / tru[0] - 1) * 100, "fy_err_pct": abs(est[1] / tru[1] - 1) * 100,
                    "cx_err_px": abs(est[2] - tru[2]), "cy_err_px": abs(est[3] - tru[3])}
            intr = {k: round(float(v), 4) for k, v in intr.items()}
            print(f"  intrinsics from {len(det)} grids ({int(det.complete.sum())} complete): fx fy cx cy = "
                  f"{np.round(est, 3).tolist()} vs truth {np.round(tru, 3).tolist()}; RMS {res.rms_px:.3f} px "
                  f"({time.perf_counter() - t1:.1f} s)")
        except Exception as exc:  # report a failed calibration in the output instead of hiding it
            print(f"  intrinsics: failed: {type(exc).__name__}: {exc}")
    out = {
        "events_per_second": round(len(events) / wall, 1),
        "realtime_factor": round(span_s / wall, 3),
        "cpu_realtime_factor": round(span_s / cpu, 3),
        "cpu_ms_per_window": round(cpu / n_win * 1e3, 2),
        "grid_rate": None if grid_rate is None else round(grid_rate, 4),
        "num_windows": diag.num_windows,
        "num_complete": diag.num_complete,
        "num_tracked": diag.num_tracked,
        "center_rms_px": None if rms is None else round(rms, 4),
        "center_bias_along_motion_px": None if along is None else round(along, 4),
        "wrong_grids": wrong,
        "edge_offset_px": None if diag.edge_offset_px is None else round(diag.edge_offset_px, 4),
        **intr,
        "threads": threads,
        "warmup_s": round(t_warm, 2),
        "source": source,
        "duration_s": args.duration,
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
