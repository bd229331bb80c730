#!/usr/bin/env python
"""End-to-end camera-IMU calibration from raw simulated events (issue 6): event front end -> intrinsics ->
init -> batch, through the pipeline itself (``data.detections=events data.intrinsics=estimate``: the pipeline's
``frontend`` stage runs ``ekalibr_torch.events.extract_grids`` with its default ``FrontEndConfig`` on every
simulated event camera, then ``runner.run_pipeline`` runs the other three stages).

Too slow for CI: the default scenario (30 s, 2 event cameras of ~1.3 M events/s each, 2 IMUs) takes about a minute
on 2 cores (half of it simulation). ``--duration`` gives a shorter (different) recording;
``--cache DIR`` keeps the simulation (pickle, ~1 GB for 30 s) so that reruns skip it.

Acceptance (issue 6): camera-IMU rotation < 0.05 deg, translation < 2 mm, time offset < 0.1 ms (every camera and
the second IMU against the simulator truth); fx, fy within 0.3 %, cx, cy within 1 px.

Usage: python scripts/bench_e2e_events.py [--duration 30] [--seed 0] [--seeds N] [--cache DIR] [--out DIR]
                                         [--threads 1] [--cold-numba] [--override KEY=VALUE ...]
Prints the parameter table and per-sensor errors, then one JSON line: rot_err_deg_max, p_err_mm_max,
dt_err_ms_max, dt_err_ms (signed, per sensor), dt_z (time-offset error / reported sigma), dt_z_abs_max,
fx_err_pct_max, cx_err_px_max, noise_scale, warnings, per-camera grid counts, pass, and the timings: total_s (the
whole run, simulation included), cpu_s (its user + system CPU, worker processes included: the figure to compare
on a shared machine), simulate_s, timings_s (the runner's stages: load_s = simulate, input_check_s, frontend_s with
frontend_cpu_s (the cameras' front ends run concurrently), intrinsics_s, init_s, batch_s, outputs_s),
frontend_wall_s per camera, numba_compile_s (this process's numba compilation; ``--cold-numba`` compiles every
kernel, as the first run after an install does; numba_cache says which) and load_average_1min. With ``--seeds N``
(seeds seed .. seed + N - 1, run one after the other) the line holds the maxima over the seeds, a per-seed list
and ``pass`` = every seed passes and every time offset is within 3 reported sigma. Issue 14 acceptance (seed 0,
30 s): dt_err_ms_max <= 0.02, rot_err_deg_max <= 0.02, p_err_mm_max <= 0.6; seeds 0-4 within 3 sigma.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import pickle
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]


def pickle_atomic(path: Path, obj) -> None:
    """Pickle ``obj`` to ``path`` through a temporary file (a killed run leaves no truncated cache entry)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    with open(tmp, "wb") as f:
        pickle.dump(obj, f, protocol=pickle.HIGHEST_PROTOCOL)
    tmp.rename(path)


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
        res = original(scenario, seed=seed, **kw)
        stats["simulate_s"] = time.perf_counter() - t0
        stats["simulate_cached"] = False
        if key is not None:
            pickle_atomic(key, res)
        return res

    sim.simulate = simulate


def _frontend_key(ev, board, config) -> str:
    """Cache key of one front-end run: the events, board, config and the front end's source files."""
    h = hashlib.sha1()
    for a in (ev.t_ns, ev.x, ev.y, ev.polarity):
        h.update(memoryview(a).cast("B"))
    h.update(repr((board, config, ev.name, ev.width, ev.height)).encode())
    for f in sorted((ROOT / "ekalibr_torch" / "events").glob("*.py")):
        h.update(f.read_bytes())
    return h.hexdigest()[:16]


def _install_frontend_probe(stats: dict, cache_dir: Path | None = None) -> None:
    """Record the front end's per-camera diagnostics and wall time (the cameras run concurrently, so CPU time is
    the stage's, in the runner's timings); with ``cache_dir``, keep its output (keyed by the events, the config
    and the source of ekalibr_torch/events) so that reruns skip it."""
    import ekalibr_torch.events as events

    original = events.extract_grids

    def extract_grids(ev, board, config=None, **kw):
        w0 = time.perf_counter()
        key = None if cache_dir is None else cache_dir / f"e2e_frontend_{_frontend_key(ev, board, config)}.pkl"
        if key is not None and key.exists():
            with open(key, "rb") as f:
                det, diag = pickle.load(f)
        else:
            det, diag = original(ev, board, config, **kw)
            if key is not None:
                pickle_atomic(key, (det, diag))
        stats.setdefault("frontend", {})[ev.name] = {
            "events": len(ev), "wall_s": round(time.perf_counter() - w0, 2),
            "windows": diag.num_windows, "complete": diag.num_complete, "tracked": diag.num_tracked,
            "dropped": diag.num_dropped, "messages": list(diag.messages)}
        print(f"front end {ev.name}: {len(ev)} events, {diag.num_windows} windows, {diag.num_complete} complete, "
              f"{diag.num_tracked} tracked, {time.perf_counter() - w0:.1f} s", flush=True)
        return det, diag

    events.extract_grids = extract_grids


def _cpu_with_children() -> float:
    """User + system CPU seconds of this process and its finished children (the simulator's workers)."""
    import resource

    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


class _CompileTimer:
    """Wall seconds this process spends compiling numba kernels (the union of numba's compile events, so nested
    and concurrent compilations count once). Worker processes (the simulator's) are not seen: with a cold
    cache they compile the simulator's kernels in parallel, inside simulate_s."""

    def __enter__(self):
        from numba.core import event

        self._rec = event.install_recorder("numba:compile")
        self._buf = self._rec.__enter__()
        self.seconds = 0.0
        return self

    def __exit__(self, *exc):
        self._rec.__exit__(*exc)
        spans, depth, start = [], 0, 0.0
        for ts, ev in self._buf.buffer:
            if ev.is_start:
                if depth == 0:
                    start = ts
                depth += 1
            else:
                depth -= 1
                if depth == 0:
                    spans.append(ts - start)
        self.seconds = float(sum(spans))
        return False


def _install_result_probe(stats: dict) -> None:
    """Keep the final CalibrationResult (for the reported std devs) when the runner scores it."""
    import ekalibr_torch.pipeline.runner as runner

    original = runner.parameter_errors

    def parameter_errors(result, truth):
        stats["result"], stats["truth"] = result, truth
        return original(result, truth)

    runner.parameter_errors = parameter_errors


def _run_seed(args, seed: int, stats: dict) -> dict:
    """One pipeline run (front end -> intrinsics -> init -> batch) of the scenario with ``seed``."""
    from hydra import compose, initialize_config_dir

    from ekalibr_torch.pipeline.runner import run_pipeline

    overrides = ["data=sim", "data.detections=events", "data.intrinsics=estimate", f"data.duration_s={args.duration}",
                 f"seed={seed}", "output.plots=false", "output.rerun=false", "print_table=true", *args.override]
    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        cfg = compose(config_name="config", overrides=overrides)
    stats.pop("frontend", None)
    out_dir = (args.out / f"seed{seed}" if len(args.seeds) > 1 else args.out) if args.out else \
        Path(tempfile.mkdtemp(prefix="e2e_events_"))
    t0, c0 = time.perf_counter(), _cpu_with_children()
    with _CompileTimer() as compile_timer:
        summary = run_pipeline(cfg, out_dir)
    total = time.perf_counter() - t0
    cpu = _cpu_with_children() - c0
    err = summary.get("errors", {})
    result, truth = stats.get("result"), stats.get("truth")

    cams = sorted(stats.get("frontend", {}))
    ext = {k: v for k, v in err.items() if isinstance(v, dict) and "rot_deg" in v}
    intr = {k: v for k, v in err.items() if isinstance(v, dict) and "f_pct" in v}
    # time-offset error in reported sigmas (signed: estimate - truth)
    dt_z, dt_signed = {}, {}
    if result is not None and truth is not None:
        for k in ext:
            e, t = result.extrinsics[k], truth.extrinsics[k]
            dt_signed[k] = round((e.dt_sensor_to_br - t.dt_sensor_to_br) * 1e3, 5)
            if e.std_dt_ms:
                dt_z[k] = round(dt_signed[k] / e.std_dt_ms, 2)
    print(f"\nerrors vs truth, seed {seed} (the reference IMU is the frame br):")
    for k, v in ext.items():
        print(f"  {k:<12} rotation {v['rot_deg']:.4f} deg, translation {v['p_mm']:.3f} mm, time offset "
              f"{v['dt_ms']:.4f} ms ({dt_z.get(k, float('nan')):+.2f} sigma)")
    for k, v in intr.items():
        print(f"  {k:<12} focal {v['f_pct']:.4f} % (max of fx, fy), principal point {v['c_px']:.3f} px (max of cx, cy)")
    res = {
        "duration_s": args.duration, "seed": seed,
        "rot_err_deg_max": round(max(v["rot_deg"] for v in ext.values()), 5) if ext else None,
        "p_err_mm_max": round(max(v["p_mm"] for v in ext.values()), 4) if ext else None,
        "dt_err_ms_max": round(max(v["dt_ms"] for v in ext.values()), 5) if ext else None,
        "dt_err_ms": dt_signed, "dt_z": dt_z,
        "dt_z_abs_max": round(max(abs(z) for z in dt_z.values()), 2) if dt_z else None,
        "fx_err_pct_max": round(max(v["f_pct"] for v in intr.values()), 4) if intr else None,
        "cx_err_px_max": round(max(v["c_px"] for v in intr.values()), 4) if intr else None,
        "gravity_err_deg": None if err.get("gravity_deg") is None else round(err["gravity_deg"], 5),
        "noise_scale": (result.diagnostics.get("noise_scale") if result is not None else None),
        "warnings": (result.diagnostics.get("warnings", []) if result is not None else None),
        "grids": {c: {k: stats["frontend"][c][k] for k in ("windows", "complete", "tracked")} for c in cams},
        "frontend_wall_s": {c: stats["frontend"][c]["wall_s"] for c in cams},
        "simulate_s": round(stats.get("simulate_s", float("nan")), 1), "total_s": round(total, 1),
        "cpu_s": round(cpu, 1),
        "timings_s": {k: round(v, 1) for k, v in summary.get("timings", {}).items()},
        "numba_compile_s": round(compile_timer.seconds, 1), "numba_cache": args.numba_cache,
        "load_average_1min": round(os.getloadavg()[0], 2),
    }
    ok = (ext and intr and res["rot_err_deg_max"] < 0.05 and res["p_err_mm_max"] < 2.0 and res["dt_err_ms_max"] < 0.1
          and res["fx_err_pct_max"] < 0.3 and res["cx_err_px_max"] < 1.0)
    res["pass"] = bool(ok)
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=30.0, help="simulated seconds (default: the 30 s scenario)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--seeds", type=int, default=None,
                    help="run seeds seed .. seed + N - 1 one after the other; the JSON line then holds the maxima "
                         "over the seeds and a per-seed list (pass: every seed passes and every time offset is "
                         "within 3 reported sigma)")
    ap.add_argument("--cache", type=Path, default=None,
                    help="folder caching the simulation and the front end's output between runs")
    ap.add_argument("--out", type=Path, default=None, help="run directory (default: a temporary folder)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest on a busy 2-core box)")
    ap.add_argument("--override", action="append", default=[], help="extra Hydra override, e.g. stages.batch.stages=2")
    ap.add_argument("--cold-numba", action="store_true",
                    help="compile every numba kernel (an empty NUMBA_CACHE_DIR): the first run after an install")
    args = ap.parse_args()
    if args.cold_numba:  # before numba is imported
        os.environ["NUMBA_CACHE_DIR"] = tempfile.mkdtemp(prefix="e2e_numba_cache_")
    args.numba_cache = "cold" if args.cold_numba else "warm"
    torch.set_num_threads(args.threads)
    args.seeds = [args.seed] if args.seeds is None else list(range(args.seed, args.seed + int(args.seeds)))

    stats: dict = {}
    _install_cache(args.cache, stats)
    _install_frontend_probe(stats, args.cache)
    _install_result_probe(stats)
    runs = [_run_seed(args, s, stats) for s in args.seeds]
    if len(runs) == 1:
        print(json.dumps(runs[0]))
        return
    keys = ("rot_err_deg_max", "p_err_mm_max", "dt_err_ms_max", "dt_z_abs_max", "fx_err_pct_max", "cx_err_px_max")
    out = {"duration_s": args.duration, "seeds": args.seeds}
    for k in keys:
        vals = [r[k] for r in runs if r[k] is not None]
        out[k] = max(vals) if vals else None
    out["per_seed"] = [{k: r[k] for k in ("seed", "rot_err_deg_max", "p_err_mm_max", "dt_err_ms", "dt_z", "pass")}
                       for r in runs]
    out["warnings"] = sum(len(r["warnings"] or []) for r in runs)
    out["pass"] = bool(all(r["pass"] for r in runs) and out["dt_z_abs_max"] is not None and out["dt_z_abs_max"] <= 3.0)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
