"""Benchmark: decoding a ROS1 bag of ~20 M events (dvs_msgs/EventArray) with ekalibr_torch.io.read_rosbag.

Builds the bag in a temporary folder (realistic arrays of ``--per-message`` events, a 1 kHz IMU), reads it
once to warm the page cache, then times ``--repeats`` further reads and reports the best. Prints events/s
and MB/s (bag bytes per second) and ends with one JSON line:
    {"events_per_second": ..., "mb_per_second": ..., "events_total": ...}

Usage: python scripts/bench_io.py [--events 20000000] [--per-message 30000] [--repeats 2]
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from ekalibr_torch.data import EventStream, ImuSamples, RigData
from ekalibr_torch.io import read_rosbag, write_rosbag1


def build_rig(n_events: int, seconds: float, seed: int = 0) -> RigData:
    rng = np.random.default_rng(seed)
    t0 = 1_600_000_000_000_000_000
    t = np.sort(rng.integers(t0, t0 + int(seconds * 1e9), n_events))
    ev = EventStream(rng.integers(0, 346, n_events, dtype=np.int16), rng.integers(0, 260, n_events, dtype=np.int16),
                     t, rng.random(n_events) < 0.5, 346, 260, "/dvs/events")
    ti = t0 + np.arange(0, int(seconds * 1e9), 1_000_000)
    imu = ImuSamples(ti, rng.normal(size=(len(ti), 3)), rng.normal(size=(len(ti), 3)) + [0, 0, 9.81], "/dvs/imu")
    return RigData(imus={imu.name: imu}, events={ev.name: ev})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--events", type=int, default=20_000_000)
    ap.add_argument("--per-message", type=int, default=30_000)
    ap.add_argument("--seconds", type=float, default=20.0, help="recording length (1 M events/s by default)")
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args()
    topics = {"/dvs/events": "DVS_EVENT", "/dvs/imu": "SENSOR_IMU"}
    with tempfile.TemporaryDirectory(prefix="ekalibr_bench_io_") as tmp:
        path = Path(tmp) / "bench.bag"
        t = time.perf_counter()
        rig = build_rig(args.events, args.seconds)
        write_rosbag1(rig, path, events_per_message=args.per_message)
        del rig
        size = path.stat().st_size
        print(f"built {path.name}: {size / 1e6:.1f} MB, {args.events} events in arrays of ~{args.per_message} "
              f"({time.perf_counter() - t:.1f} s)")
        read_rosbag(path, topics)  # first read: fills the page cache
        best = best_cpu = float("inf")
        n = 0
        for _ in range(max(1, args.repeats)):
            t, c = time.perf_counter(), time.process_time()
            out = read_rosbag(path, topics)
            best = min(best, time.perf_counter() - t)
            best_cpu = min(best_cpu, time.process_time() - c)
            n = len(out.events["/dvs/events"])
            del out
    eps = n / best
    mbps = size / 1e6 / best
    print(f"decoded {n} events + IMU in {best:.3f} s wall (page cache): {eps / 1e6:.1f} M events/s, "
          f"{mbps:.0f} MB/s; CPU time {best_cpu:.3f} s = {n / best_cpu / 1e6:.1f} M events/s per core "
          f"(wall-clock figures drop when other jobs share the CPU)")
    print(json.dumps({"events_per_second": round(eps, 1), "mb_per_second": round(mbps, 1), "events_total": int(n)}))


if __name__ == "__main__":
    main()
