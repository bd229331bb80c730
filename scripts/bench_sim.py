"""Time the default simulated scenario (DAVIS346-like: 2 event cameras 346x260, 2 IMUs at 200 Hz, 30 s).

    python scripts/bench_sim.py [--duration S] [--seed N] [--threads T] [--workers W] [--parallel threads|processes]
                                [--out DIR]

Prints per-camera figures (render steps, events, events per second of recording) and ends with one JSON
line: {"seconds", "cpu_s", "events_total", "events_per_second_generated", "imu_samples_total", ...}, where
events_per_second_generated is events_total / wall-clock seconds (generation throughput).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time


def _cpu_with_workers() -> float:
    """User + system CPU seconds of this process and of its finished children (the simulator's workers): the
    figure to compare on a shared machine, where wall time depends on the other processes."""
    import resource

    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1, help="torch threads while rendering")
    ap.add_argument("--workers", type=int, default=2, help="cameras simulated in parallel")
    ap.add_argument("--parallel", choices=("threads", "processes"), default="threads",
                    help="how the cameras run in parallel (simulate's parallel argument)")
    ap.add_argument("--out", default=None, help="also write the scenario (npz) into this new folder")
    args = ap.parse_args()

    from ekalibr_torch.sim import default_scenario, simulate, write_result

    sc = default_scenario(args.duration)
    t0, c0 = time.perf_counter(), _cpu_with_workers()
    res = simulate(sc, seed=args.seed, num_threads=args.threads, workers=args.workers, parallel=args.parallel)
    seconds = time.perf_counter() - t0
    cpu_s = _cpu_with_workers() - c0
    st = res.stats
    for name, c in st["cameras"].items():
        print(f"{name}: {c.get('render_steps', 0)} render steps, {c.get('events', 0)} events "
              f"({c.get('events_per_second', 0.0):.0f} events per second of recording), {c['seconds']:.1f} s",
              file=sys.stderr)
    print(f"trajectory: {st['trajectory']}", file=sys.stderr)
    print(f"board completely visible: {st['visible_fraction']}", file=sys.stderr)
    if args.out:
        tw = time.perf_counter()
        write_result(res, args.out, "npz")
        print(f"wrote {args.out} in {time.perf_counter() - tw:.1f} s", file=sys.stderr)
    out = {
        "seconds": round(seconds, 3),
        "events_total": st["events_total"],
        "events_per_second_generated": round(st["events_total"] / seconds, 1),
        "imu_samples_total": st["imu_samples_total"],
        "duration_s": args.duration,
        "events_per_second_of_recording": round(st["events_total"] / args.duration, 1),
        "workers": args.workers,
        "parallel": args.parallel,
        "cpu_seconds_main_process": round(time.process_time(), 1),
        "cpu_s": round(cpu_s, 1),  # user + system CPU of simulate, its worker processes included
        "load_average_1min": round(os.getloadavg()[0], 2),
    }
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
