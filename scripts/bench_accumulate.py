#!/usr/bin/env python
"""Benchmark: camera-IMU calibration from accumulated event frames (``stages.frontend.mode=accumulate``) side by
side with eKalibr's circle-grid front end on the same simulated recording (issue 15, deliverable 3).

The recording is configs/sim/event_frame.yaml (DAVIS346-like event camera, 4 x 11 asymmetric circle grid, one
IMU) without its frame camera, simulated once (``--duration`` seconds, ``--seed``); the pipeline then runs
front end -> intrinsics (estimated) -> init -> batch three times on it:

* ``circles``: the circle-grid front end on raw events (the default);
* ``accumulate``: gyro-compensated event frames (R_c_i and the intrinsics guess from an uncompensated first
  pass) fed to OpenCV's circle-grid detector;
* ``accumulate_no_comp``: the same frames without motion compensation.

With ``--chessboard`` the same trajectory is simulated with a 7 x 6-corner chessboard (60 mm squares), which
the circle front end cannot extract, and the accumulate mode runs on it (``accumulate_chessboard``).

Prints the errors of the event camera against the simulator truth and ends with one JSON line
    {"circles": {rot_err_deg, p_err_mm, dt_err_ms, fx_err_pct, cx_err_px, views, frontend_s}, "accumulate": {...},
     "accumulate_no_comp": {...}[, "accumulate_chessboard": {...}], "duration_s", "seed"}

``accumulate_true_intrinsics`` (``--variants``) runs ``accumulate`` with the simulator's intrinsics fixed
(``data.intrinsics=truth``): the front end's camera-IMU accuracy apart from the intrinsics it gives.

Usage: python scripts/bench_accumulate.py [--duration 10] [--seed 0] [--chessboard] [--window-ms 15]
                                         [--variants circles,accumulate,...]
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
CAMERA = "cam_left"


def _scenario_file(tmp: Path, duration: float, chessboard: bool) -> Path:
    d = yaml.safe_load((ROOT / "configs" / "sim" / "event_frame.yaml").read_text())
    d["cameras"] = [c for c in d["cameras"] if c.get("kind") == "event"]
    d["duration_s"] = float(duration)
    if chessboard:
        d["board"] = {"type": "chessboard", "cols": 7, "rows": 6, "spacing": 0.06}
        d["name"] += "_chessboard"
    p = tmp / ("accumulate_chessboard.yaml" if chessboard else "accumulate.yaml")
    p.write_text(yaml.safe_dump(d, sort_keys=False))
    return p


def _memoise_simulation() -> None:
    """One simulation per (scenario, seed): the variants run on the same recording."""
    import ekalibr_torch.sim as sim

    original, memo = sim.simulate, {}

    def simulate(scenario, seed=0, **kw):
        key = (repr(sim.scenario_to_dict(scenario)), int(seed), repr(sorted(kw.items())))
        if key not in memo:
            tic = time.perf_counter()
            kw.setdefault("workers", 2)
            memo[key] = original(scenario, seed=seed, **kw)
            print(f"simulated {scenario.name} in {time.perf_counter() - tic:.1f} s", flush=True)
        return memo[key]

    sim.simulate = simulate


def _run(scenario: Path, args, overrides: list[str], label: str) -> dict:
    from hydra import compose, initialize_config_dir

    from ekalibr_torch.pipeline.runner import run_pipeline

    ov = ["data=sim", f"data.scenario={scenario}", "data.detections=events", "data.intrinsics=estimate",
          f"data.duration_s={args.duration}", f"seed={args.seed}", "output.plots=false", "output.rerun=false",
          *overrides]
    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        cfg = compose(config_name="config", overrides=ov)
    out = Path(tempfile.mkdtemp(prefix=f"bench_accumulate_{label}_"))
    tic = time.perf_counter()
    try:
        summary = run_pipeline(cfg, out)
    except Exception as exc:  # a front end that finds too few views: say so in the JSON line
        print(f"{label}: failed ({type(exc).__name__}: {exc})", flush=True)
        return {"error": f"{type(exc).__name__}: {exc}"[:300]}
    err = summary.get("errors", {})
    e = i = err.get(CAMERA, {})
    fe = yaml.safe_load((out / "stages" / "frontend" / "summary.yaml").read_text()).get(CAMERA, {})
    views = fe.get("views", fe.get("complete"))
    res = {"rot_err_deg": _r(e.get("rot_deg"), 5), "p_err_mm": _r(e.get("p_mm"), 4), "dt_err_ms": _r(e.get("dt_ms"), 5),
           "fx_err_pct": _r(i.get("f_pct"), 4), "cx_err_px": _r(i.get("c_px"), 4), "views": views,
           "frontend_s": _r(summary.get("timings", {}).get("frontend_s"), 1), "total_s": round(time.perf_counter() - tic, 1)}
    if fe.get("compensation"):
        res["compensation"] = fe["compensation"]
    print(f"{label}: {res}; front end: {fe.get('messages')}", flush=True)
    return res


def _r(v, n):
    return None if v is None else round(float(v), n)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--window-ms", type=float, default=None, help="stages.frontend.accumulate.window_ms")
    ap.add_argument("--chessboard", action="store_true", help="also: accumulate on a chessboard recording")
    ap.add_argument("--variants", default=None,
                    help="comma-separated subset of circles, accumulate, accumulate_no_comp, "
                         "accumulate_true_intrinsics, accumulate_chessboard")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    _memoise_simulation()
    tmp = Path(tempfile.mkdtemp(prefix="bench_accumulate_"))
    acc = ["stages.frontend.mode=accumulate"] + ([f"++stages.frontend.accumulate.window_ms={args.window_ms}"]
                                                 if args.window_ms else [])
    sc = _scenario_file(tmp, args.duration, False)
    variants = {"circles": (sc, []), "accumulate": (sc, acc),
                "accumulate_no_comp": (sc, acc + ["++stages.frontend.accumulate.compensation=none"]),
                # the front end's camera-IMU accuracy apart from its intrinsics (the simulator's true ones)
                "accumulate_true_intrinsics": (sc, acc + ["data.intrinsics=truth"]),
                "accumulate_chessboard": (_scenario_file(tmp, args.duration, True), acc)}
    chosen = args.variants.split(",") if args.variants else \
        ["circles", "accumulate", "accumulate_no_comp"] + (["accumulate_chessboard"] if args.chessboard else [])
    unknown = sorted(set(chosen) - set(variants))
    if unknown:
        raise SystemExit(f"bench_accumulate: unknown --variants {unknown}; choose from {sorted(variants)}")
    out = {v: _run(*variants[v][:1], args, variants[v][1], v) for v in chosen}
    out.update(duration_s=args.duration, seed=args.seed)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
