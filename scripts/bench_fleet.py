#!/usr/bin/env python
"""Fleet benchmark: N small simulated recordings calibrated by Hydra multirun, one process vs Ray workers.

Each recording is the default simulated rig with another seed (``--duration`` s, the simulator's detections
and intrinsics, stages init + batch), run by the ``ekalibr-torch`` app itself:

  1. single process: ``ekalibr-torch --multirun seed=0,..,N-1`` (Hydra's basic launcher, one run after another);
  2. ``hydra/launcher=ray`` on a local Ray started with 1 CPU, then with 2 CPUs (``+hydra.launcher.ray.init.
     num_cpus``; every run asks for 1 CPU, so 1 or 2 run at once).

Every run writes its own directory (``<sweep>/<job number>``); the Ray runs' ekalibr_param.yaml must equal the
single-process ones (same code, one torch thread per run: bitwise equal numbers are expected).
The wall times include Ray's start-up (a few seconds) and each run's Python start-up. Needs the ``[ray]``
extra (``pip install "ekalibr-torch[ray]"``). On a shared machine the speed-up is contended: compare ratios.

Usage: python scripts/bench_fleet.py [--runs 4] [--duration 4] [--out DIR]
Ends with one JSON line: {"workers": [1, 2], "seconds": [t1, t2], "speedup": t1 / t2, "identical_results": bool,
"single_process_seconds": t0, "runs": N, "max_abs_diff": d}.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _app(args: list[str], env: dict) -> float:
    cmd = [sys.executable, "-c", "from ekalibr_torch.pipeline.app import main; main()", *args]
    t = time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    dt = time.perf_counter() - t
    if proc.returncode != 0:
        sys.stderr.write(proc.stdout[-4000:] + proc.stderr[-4000:])
        raise SystemExit(f"bench_fleet: {' '.join(args[:3])} ... failed (exit {proc.returncode})")
    return dt


def _params(sweep: Path) -> list:
    from ekalibr_torch.calib.runs import find_runs
    from ekalibr_torch.io.calib_files import read_ekalibr_param

    return [read_ekalibr_param(p) for p in find_runs([sweep])]


def _max_diff(a, b) -> float:
    d = 0.0
    for s, e in a.extrinsics.items():
        f = b.extrinsics[s]
        d = max(d, float(np.abs(np.asarray(e.R_br_sensor) - np.asarray(f.R_br_sensor)).max()),
                float(np.abs(np.asarray(e.p_br_sensor) - np.asarray(f.p_br_sensor)).max()), abs(e.dt_sensor_to_br - f.dt_sensor_to_br))
    return d


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=4)
    ap.add_argument("--duration", type=float, default=4.0)
    ap.add_argument("--out", type=Path, default=None, help="where the sweeps go (default: a temporary folder)")
    a = ap.parse_args()
    try:
        import hydra_plugins.hydra_ray_launcher  # noqa: F401
    except ImportError:
        raise SystemExit('bench_fleet: needs the Ray launcher: pip install "ekalibr-torch[ray]" '
                         "(hydra-ray-launcher and ray)") from None
    out = a.out or Path(tempfile.mkdtemp(prefix="bench_fleet_"))
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    seeds = ",".join(str(i) for i in range(a.runs))
    common = ["--multirun", f"seed={seeds}", "data.detections=truth", "data.intrinsics=truth",
              f"data.duration_s={a.duration}", "stages.run=[init,batch]", "output.rerun=false", "output.plots=false",
              "output.detection_images=false", "print_table=false"]
    t0 = _app(common + [f"hydra.sweep.dir={out / 'single'}"], env)
    print(f"single process (basic launcher): {a.runs} runs in {t0:.1f} s")
    ref = _params(out / "single")
    secs, diffs = [], []
    for w in (1, 2):
        sweep = out / f"ray_{w}"
        t = _app(common + ["hydra/launcher=ray", f"+hydra.launcher.ray.init.num_cpus={w}",
                           "+hydra.launcher.ray.remote.num_cpus=1", f"hydra.sweep.dir={sweep}"], env)
        got = _params(sweep)
        if len(got) != len(ref):
            raise SystemExit(f"bench_fleet: {sweep} holds {len(got)} runs, expected {len(ref)}")
        diffs += [_max_diff(x, y) for x, y in zip(ref, got)]
        secs.append(round(t, 2))
        print(f"ray, {w} worker(s): {a.runs} runs in {t:.1f} s; largest difference to the single process "
              f"{max(diffs):.3g}")
    res = {"workers": [1, 2], "seconds": secs, "speedup": round(secs[0] / secs[1], 3),
           "identical_results": bool(max(diffs) == 0.0), "single_process_seconds": round(t0, 2), "runs": a.runs,
           "max_abs_diff": max(diffs), "out": str(out)}
    print(json.dumps(res))


if __name__ == "__main__":
    main()
