"""Benchmark of the event front end (ekalibr_torch.events.extract_grids) on a synthetic event stream.

Source of events (``--source``):
  sim        the project simulator (ekalibr_torch.sim): one DAVIS346-like event camera, DVS threshold model,
             lens distortion, hand-held trajectory; truth = the simulator's true ellipse centres;
  synthetic  the front end's own analytic generator (ekalibr_torch.events._synthetic): exact disc centres;
  auto       sim when ekalibr_torch.sim exposes simulate/default_scenario, else synthetic (default).

Prints events/s and seconds per 20 ms window, then one JSON line:
  events_per_second, realtime_factor (stream seconds / wall seconds; > 1 is faster than real time),
  cpu_realtime_factor (the same with process CPU time, less sensitive to a shared machine),
  grid_rate (windows with an observation / windows where the whole board is visible and moving faster than
  --min-speed px/s), center_rms_px (valid points against truth), wrong_grids (observations with a point more
  than 0.3 grid pitch from its true centre), fx_err_pct and cx_err_px (null: intrinsics are not part of the
  front end).

Usage: python scripts/bench_frontend.py [--duration 3] [--source auto|sim|synthetic] [--seed 1]
                                       [--sim-angular-rate 1.0] [--min-speed 100]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time

import numpy as np

from ekalibr_torch.events import FrontEndConfig, extract_grids


def _sim_source(duration: float, seed: int, angular_rate: float | None):
    from ekalibr_torch import sim

    sc = sim.default_scenario(duration_s=duration)
    traj = sc.trajectory if angular_rate is None else dataclasses.replace(sc.trajectory,
                                                                          angular_rate_rms=angular_rate)
    sc = dataclasses.replace(sc, cameras=[sc.cameras[0]], imus=[], trajectory=traj)
    res = sim.simulate(sc, seed=seed)
    name = sc.cameras[0].name
    truth = res.truth.detections[name]

    def truth_at(t_ns):
        j = np.clip(np.searchsorted(truth.t_ns, t_ns), 1, len(truth) - 1)
        j = np.where(np.abs(truth.t_ns[j - 1] - t_ns) < np.abs(truth.t_ns[j] - t_ns), j - 1, j)
        dt = (t_ns - truth.t_ns[j]) * 1e-9
        c = truth.pixels[j] + truth.center_velocity[j] * dt[:, None, None]
        return c, truth.valid[j], np.linalg.norm(truth.center_velocity[j], axis=2)

    label = (f"ekalibr_torch.sim (cam 0, DVS model, radtan distortion, hand-held motion "
             f"{sc.trajectory.angular_rate_rms} rad/s RMS)")
    return res.rig.events[name], sc.board, truth_at, label


def _synthetic_source(duration: float, seed: int, angular_rate: float | None = None):
    from ekalibr_torch.events._synthetic import generate_sequence

    seq = generate_sequence(duration_s=duration, seed=seed)
    w, h = seq.events.width, seq.events.height

    def truth_at(t_ns):
        c = seq.true_centers(t_ns)
        valid = (c[..., 0] > 8) & (c[..., 0] < w - 8) & (c[..., 1] > 8) & (c[..., 1] < h - 8)
        return c, valid, np.linalg.norm(seq.true_velocities(t_ns), axis=2)

    return seq.events, seq.board, truth_at, "analytic synthetic generator (exact disc centres)"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=3.0, help="stream length, seconds (2-5 recommended)")
    ap.add_argument("--source", choices=("auto", "sim", "synthetic"), default="auto")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--sim-angular-rate", type=float, default=1.0,
                    help="RMS angular rate of the simulated hand-held motion, rad/s (the simulator's default 0.5 "
                         "moves the board image at <= ~150 px/s, at the edge of what eKalibr's front-end defaults "
                         "need; eKalibr recordings move faster). Negative: keep the simulator default.")
    ap.add_argument("--min-speed", type=float, default=100.0,
                    help="a window counts as 'moving' when the mean true centre speed exceeds this, px/s")
    args = ap.parse_args()

    source = args.source
    if source == "auto":
        try:
            from ekalibr_torch import sim

            source = "sim" if hasattr(sim, "simulate") and hasattr(sim, "default_scenario") else "synthetic"
        except ImportError:
            source = "synthetic"
    t0 = time.perf_counter()
    rate = None if args.sim_angular_rate < 0 else args.sim_angular_rate
    events, board, truth_at, label = (_sim_source if source == "sim" else _synthetic_source)(args.duration, args.seed,
                                                                                          rate)
    t_gen = time.perf_counter() - t0
    span_s = (events.t_ns[-1] - events.t_ns[0]) * 1e-9
    print(f"source: {label}; {len(events)} events over {span_s:.2f} s ({len(events) / span_s:,.0f} ev/s), "
          f"board {board.cols}x{board.rows} {board.type.value}; generated in {t_gen:.1f} s")

    # warm-up on the first 0.2 s (first-call costs of torch/OpenCV are not part of the steady-state rate)
    extract_grids(events.slice_time(int(events.t_ns[0]), int(events.t_ns[0]) + 200_000_000), board)
    wall0, cpu0 = time.perf_counter(), time.process_time()
    det, diag = extract_grids(events, board, FrontEndConfig())
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0

    n_win = max(diag.num_windows, 1)
    print(f"front end: {wall:.2f} s wall, {cpu:.2f} s CPU -> {len(events) / wall:,.0f} events/s, "
          f"{wall / n_win * 1e3:.1f} ms wall ({cpu / n_win * 1e3:.1f} ms CPU) per 20 ms window")
    print("  per stage (s): " + ", ".join(f"{k} {v:.3f}" for k, v in diag.timings_s.items()))
    print(f"  windows {diag.num_windows}: complete {diag.num_complete} (prior {diag.num_grids_from_prior}), "
          f"tracked {diag.num_tracked}, dropped {diag.num_dropped}")
    for m in diag.messages:
        print("  note:", m)

    # score against the truth
    c_win, v_win, speed_win = truth_at(diag.window_t_ns)
    eligible = v_win.all(1) & (speed_win.mean(1) > args.min_speed)
    has_obs = np.isin(diag.window_t_ns, det.t_ns)
    grid_rate = float(has_obs[eligible].mean()) if eligible.any() else None
    rms, wrong = None, 0
    if len(det):
        c, v, _ = truth_at(det.t_ns)
        ok = det.valid & v
        err = np.linalg.norm(det.pixels - c, axis=2)
        pitch = float(np.median(np.linalg.norm(c[:, 0] - c[:, 1], axis=1)))
        rms = float(np.sqrt(np.mean(err[ok] ** 2))) if ok.any() else None
        wrong = int((np.where(ok, err, 0.0) > 0.3 * pitch).any(1).sum())
    print(f"  eligible windows (board visible, speed > {args.min_speed:.0f} px/s): {int(eligible.sum())}; "
          f"grid rate {grid_rate}; centre RMS {rms} px; wrong grids {wrong}")
    out = {
        "events_per_second": round(len(events) / wall, 1),
        "realtime_factor": round(span_s / wall, 3),
        "cpu_realtime_factor": round(span_s / cpu, 3),
        "grid_rate": None if grid_rate is None else round(grid_rate, 4),
        "center_rms_px": None if rms is None else round(rms, 4),
        "wrong_grids": wrong,
        "fx_err_pct": None,
        "cx_err_px": None,
        "source": source,
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
