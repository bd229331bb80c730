#!/usr/bin/env python
"""End-to-end camera-IMU calibration from raw simulated events (issue 6): event front end -> intrinsics ->
init -> batch, through the pipeline itself (``data.detections=events data.intrinsics=estimate``: the pipeline's
``frontend`` stage runs ``ekalibr_torch.events.extract_grids`` with its default ``FrontEndConfig`` on every
simulated event camera, then ``runner.run_pipeline`` runs the other three stages).

Too slow for CI: the default scenario (30 s, 2 event cameras of ~1.4 M events/s each, 2 IMUs) takes minutes to
simulate and about a minute of front end per camera. ``--duration`` gives a shorter (different) recording;
``--cache DIR`` keeps the simulation (pickle, ~1 GB for 30 s) so that reruns skip it.

Acceptance (issue 6): camera-IMU rotation < 0.05 deg, translation < 2 mm, time offset < 0.1 ms (every camera and
the second IMU against the simulator truth); fx, fy within 0.3 %, cx, cy within 1 px.

Usage: python scripts/bench_e2e_events.py [--duration 30] [--seed 0] [--cache DIR] [--out DIR] [--threads 1]
Prints the parameter table and per-sensor errors, then one JSON line: rot_err_deg_max, p_err_mm_max,
dt_err_ms_max, fx_err_pct_max, cx_err_px_max, per-camera grid counts, timings, pass.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import pickle
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]


def _install_cache(cache_dir: Path | None, stats: dict) -> None:
    """Wrap ekalibr_torch.sim.simulate (what load_sim calls) with an on-disk pickle cache."""
    import ekalibr_torch.sim as sim

    original = sim.simulate

    def simulate(scenario, seed=0, **kw):
        t0 = time.perf_counter()
        key = None
        if cache_dir is not None:
            blob = pickle.dumps((sim.scenario_to_dict(scenario), int(seed), sorted(kw.items())))
            key = cache_dir / f"e2e_sim_{hashlib.sha1(blob).hexdigest()[:16]}.pkl"
            if key.exists():
                with open(key, "rb") as f:
                    res = pickle.load(f)
                stats["simulate_s"] = time.perf_counter() - t0
                stats["simulate_cached"] = True
                return res
        kw.setdefault("workers", 2)
        res = original(scenario, seed=seed, **kw)
        stats["simulate_s"] = time.perf_counter() - t0
        stats["simulate_cached"] = False
        if key is not None:
            cache_dir.mkdir(parents=True, exist_ok=True)
            tmp = key.with_suffix(".tmp")
            with open(tmp, "wb") as f:
                pickle.dump(res, f, protocol=pickle.HIGHEST_PROTOCOL)
            tmp.rename(key)
        return res

    sim.simulate = simulate


def _install_frontend_probe(stats: dict) -> None:
    """Record the front end's per-camera diagnostics and wall/CPU time."""
    import ekalibr_torch.events as events

    original = events.extract_grids

    def extract_grids(ev, board, config=None):
        w0, c0 = time.perf_counter(), time.process_time()
        det, diag = original(ev, board, config)
        stats.setdefault("frontend", {})[ev.name] = {
            "events": len(ev), "wall_s": round(time.perf_counter() - w0, 2), "cpu_s": round(time.process_time() - c0, 2),
            "windows": diag.num_windows, "complete": diag.num_complete, "tracked": diag.num_tracked,
            "dropped": diag.num_dropped, "messages": list(diag.messages)}
        print(f"front end {ev.name}: {len(ev)} events, {diag.num_windows} windows, {diag.num_complete} complete, "
              f"{diag.num_tracked} tracked, {time.perf_counter() - w0:.1f} s", flush=True)
        return det, diag

    events.extract_grids = extract_grids


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=30.0, help="simulated seconds (default: the 30 s scenario)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cache", type=Path, default=None, help="folder caching the simulation between runs")
    ap.add_argument("--out", type=Path, default=None, help="run directory (default: a temporary folder)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest on a busy 2-core box)")
    ap.add_argument("--override", action="append", default=[], help="extra Hydra override, e.g. stages.batch.stages=2")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    from hydra import compose, initialize_config_dir

    stats: dict = {}
    _install_cache(args.cache, stats)
    _install_frontend_probe(stats)
    overrides = ["data=sim", "data.detections=events", "data.intrinsics=estimate", f"data.duration_s={args.duration}",
                 f"seed={args.seed}", "output.plots=false", "output.rerun=false", "print_table=true", *args.override]
    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        cfg = compose(config_name="config", overrides=overrides)

    from ekalibr_torch.pipeline.runner import run_pipeline

    out_dir = args.out or Path(tempfile.mkdtemp(prefix="e2e_events_"))
    t0 = time.perf_counter()
    summary = run_pipeline(cfg, out_dir)
    total = time.perf_counter() - t0
    err = summary.get("errors", {})

    cams = sorted(stats.get("frontend", {}))
    ext = {k: v for k, v in err.items() if isinstance(v, dict) and "rot_deg" in v}
    intr = {k: v for k, v in err.items() if isinstance(v, dict) and "f_pct" in v}
    print("\nerrors vs truth (the reference IMU is the frame br):")
    for k, v in ext.items():
        print(f"  {k:<12} rotation {v['rot_deg']:.4f} deg, translation {v['p_mm']:.3f} mm, time offset {v['dt_ms']:.4f} ms")
    for k, v in intr.items():
        print(f"  {k:<12} focal {v['f_pct']:.4f} % (max of fx, fy), principal point {v['c_px']:.3f} px (max of cx, cy)")
    res = {
        "duration_s": args.duration, "seed": args.seed,
        "rot_err_deg_max": round(max(v["rot_deg"] for v in ext.values()), 5) if ext else None,
        "p_err_mm_max": round(max(v["p_mm"] for v in ext.values()), 4) if ext else None,
        "dt_err_ms_max": round(max(v["dt_ms"] for v in ext.values()), 5) if ext else None,
        "fx_err_pct_max": round(max(v["f_pct"] for v in intr.values()), 4) if intr else None,
        "cx_err_px_max": round(max(v["c_px"] for v in intr.values()), 4) if intr else None,
        "gravity_err_deg": None if err.get("gravity_deg") is None else round(err["gravity_deg"], 5),
        "grids": {c: {k: stats["frontend"][c][k] for k in ("windows", "complete", "tracked")} for c in cams},
        "frontend_cpu_s": {c: stats["frontend"][c]["cpu_s"] for c in cams},
        "simulate_s": round(stats.get("simulate_s", float("nan")), 1), "total_s": round(total, 1),
        "timings_s": {k: round(v, 1) for k, v in summary.get("timings", {}).items()},
    }
    ok = (ext and intr and res["rot_err_deg_max"] < 0.05 and res["p_err_mm_max"] < 2.0 and res["dt_err_ms_max"] < 0.1
          and res["fx_err_pct_max"] < 0.3 and res["cx_err_px_max"] < 1.0)
    res["pass"] = bool(ok)
    print(json.dumps(res))


if __name__ == "__main__":
    main()
