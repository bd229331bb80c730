"""Benchmark of the readers: ROS1 bag of ~20 M events, Prophesee EVT 3.0 / EVT 2.0, jAER AEDAT 2.0, and our
AEDAT4 decoder side by side with the ``aedat`` package (iniVation's format, Rust).

ROS1 bag: built in a temporary folder (arrays of ``--per-message`` events, a 1 kHz IMU), read once to warm the
page cache, then ``--repeats`` timed reads, best reported. EVT 3.0 / EVT 2.0: the real samples of
../shared/data/prophesee-evt-samples repeated until ~``--events`` events, with their TIME_HIGH words shifted
so time keeps increasing (real word statistics, monotonic time); ``expelliarmus`` (C) is timed on the same
EVT 2.0 file when installed (a figure to compare with, not a dependency). AEDAT 2.0: ``--events`` DVS128
events. AEDAT4: every file of ../shared/data/{davis346-aestream,davis346-faery,dvxplorer-tonic}, ours
(RigData of events + IMU + frames) against ``aedat.Decoder`` (packets, then the same arrays concatenated).
Wall-clock figures drop when other jobs share the CPU. Ends with one JSON line:
    {"events_per_second": ..., "mb_per_second": ..., "events_total": ..., "evt3_events_per_second": ...,
     "evt2_events_per_second": ..., "aedat2_events_per_second": ..., "aedat4_ours_events_per_second": ...,
     "aedat4_package_events_per_second": ..., ...}

Usage: python scripts/bench_io.py [--events 20000000] [--per-message 30000] [--repeats 2] [--skip-bag]
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from ekalibr_torch.data import EventStream, ImuSamples, RigData
from ekalibr_torch.io import read_aedat2, read_aedat4, read_prophesee_raw, read_rosbag, write_rosbag1
from ekalibr_torch.io._common import read_header_lines

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def build_rig(n_events: int, seconds: float, seed: int = 0) -> RigData:
    rng = np.random.default_rng(seed)
    t0 = 1_600_000_000_000_000_000
    t = np.sort(rng.integers(t0, t0 + int(seconds * 1e9), n_events))
    ev = EventStream(rng.integers(0, 346, n_events, dtype=np.int16), rng.integers(0, 260, n_events, dtype=np.int16),
                     t, rng.random(n_events) < 0.5, 346, 260, "/dvs/events")
    ti = t0 + np.arange(0, int(seconds * 1e9), 1_000_000)
    imu = ImuSamples(ti, rng.normal(size=(len(ti), 3)), rng.normal(size=(len(ti), 3)) + [0, 0, 9.81], "/dvs/imu")
    return RigData(imus={imu.name: imu}, events={ev.name: ev})


CPU_S: dict = {}  # label -> best CPU seconds of the last _best call (wall-clock suffers from shared CPUs)


def _best(fn, repeats: int, label: str = "") -> tuple[float, object]:
    fn()  # warm-up: page cache, imports
    best, best_cpu, out = float("inf"), float("inf"), None
    for _ in range(max(1, repeats)):
        t, c = time.perf_counter(), time.process_time()
        out = fn()
        best = min(best, time.perf_counter() - t)
        best_cpu = min(best_cpu, time.process_time() - c)
    CPU_S[label] = best_cpu
    return best, out


def _record(out: dict, key: str, n: int, wall: float, what: str) -> None:
    cpu = CPU_S.get(key, wall)
    out[key] = round(n / wall, 1)
    out[key + "_cpu"] = round(n / cpu, 1)
    print(f"{what}: {wall:.3f} s wall = {n / wall / 1e6:.1f} M events/s; CPU {cpu:.3f} s = {n / cpu / 1e6:.1f} M "
          f"events/s per core")


def tiled_evt3(src: Path, n_events: int, n_in_src: int) -> bytes:
    """The EVT 3.0 sample repeated, each copy's TIME_HIGH values shifted past the previous copy's."""
    data = src.read_bytes()
    lines, off = read_header_lines(data, b"%", str(src), end_marker=b"% end")
    w = np.frombuffer(data, "<u2", offset=off).copy()
    is_h = (w >> 12) == 8
    span = int((w[is_h] & 0xFFF).max() - (w[is_h] & 0xFFF).min()) + 1
    copies = max(1, -(-n_events // n_in_src))
    out = [data[:off]]
    for k in range(copies):
        c = w.copy()
        c[is_h] = 0x8000 | (((c[is_h] & 0xFFF) + k * span) & 0xFFF)
        out.append(c.tobytes())
    return b"".join(out)


def tiled_evt2(src: Path, n_events: int, n_in_src: int) -> bytes:
    data = src.read_bytes()
    lines, off = read_header_lines(data, b"%", str(src), end_marker=b"% end")
    w = np.frombuffer(data, "<u4", offset=off).copy()
    is_h = (w >> 28) == 8
    hv = w[is_h] & 0x0FFFFFFF
    span = int(hv.max() - hv.min()) + 1
    copies = max(1, -(-n_events // n_in_src))
    out = [data[:off]]
    for k in range(copies):
        c = w.copy()
        c[is_h] = (8 << 28) | ((hv + k * span) & 0x0FFFFFFF)
        out.append(c.tobytes())
    return b"".join(out)


def synthetic_aedat2(n: int, seed: int = 0) -> bytes:
    rng = np.random.default_rng(seed)
    rec = np.empty(n, dtype=[("a", ">u4"), ("t", ">i4")])
    rec["a"] = (rng.integers(0, 2, n) | (rng.integers(0, 128, n) << 1) | (rng.integers(0, 128, n) << 8))
    rec["t"] = np.sort(rng.integers(0, max(1, n // 2), n))  # ~2 M events/s
    return b"#!AER-DAT2.0\r\n# synthetic DVS128\r\n" + rec.tobytes()


def _aedat_package(path: Path):
    """The same arrays as read_aedat4 (events, IMU, frames) from the aedat package's packets."""
    import aedat

    ev, imu, frames = [], [], []
    for pk in aedat.Decoder(str(path)):
        if "events" in pk:
            ev.append(pk["events"])
        elif "imus" in pk:
            imu.append(pk["imus"])
        elif "frame" in pk:
            frames.append(pk["frame"]["pixels"])
    e = np.concatenate(ev) if ev else np.zeros(0)
    return (e["t"].astype(np.int64) * 1000, e["x"].astype(np.int16), e["y"].astype(np.int16), e["on"],
            np.concatenate(imu) if imu else None, frames)


def bench_readers(n_events: int, repeats: int, tmp: Path) -> dict:
    out: dict = {}
    samples = SHARED / "prophesee-evt-samples"
    if (samples / "evt3_sample.raw").exists():
        p = tmp / "evt3.raw"
        p.write_bytes(tiled_evt3(samples / "evt3_sample.raw", n_events, 219_596))
        dt, rig = _best(lambda: read_prophesee_raw(p), repeats, "evt3_events_per_second")
        n = len(rig.events["events"])
        _record(out, "evt3_events_per_second", n, dt, f"EVT 3.0 ({p.stat().st_size / 1e6:.0f} MB, {n} events; evt3 "
                f"package + our trigger pass + EventStream checks)")
        p.unlink()
    if (samples / "evt2_sample.raw").exists():
        p = tmp / "evt2.raw"
        p.write_bytes(tiled_evt2(samples / "evt2_sample.raw", n_events, 539_481))
        dt, rig = _best(lambda: read_prophesee_raw(p), repeats, "evt2_events_per_second")
        n = len(rig.events["events"])
        del rig
        _record(out, "evt2_events_per_second", n, dt, f"EVT 2.0 ({p.stat().st_size / 1e6:.0f} MB, {n} events; numpy)")
        try:
            import expelliarmus

            wz = expelliarmus.Wizard(encoding="evt2")
            wz.set_file(str(p))
            dt2, arr = _best(wz.read, repeats, "evt2_expelliarmus_events_per_second")
            _record(out, "evt2_expelliarmus_events_per_second", len(arr), dt2,
                    "  expelliarmus EVT 2.0 on the same file (structured array only, no validation)")
        except ImportError:
            print("  expelliarmus not installed: no comparison")
        p.unlink()
    p = tmp / "dvs128.aedat"
    p.write_bytes(synthetic_aedat2(n_events))
    dt, rig = _best(lambda: read_aedat2(p), repeats, "aedat2_events_per_second")
    n = len(rig.events["events"])
    del rig
    _record(out, "aedat2_events_per_second", n, dt, f"AEDAT 2.0 ({p.stat().st_size / 1e6:.0f} MB, {n} DVS128 events)")
    p.unlink()
    bags = SHARED / "event-camera-msgs-bags"
    for rel, key in (("test_events_1.bag", "eventpacket_evt3_events_per_second"),
                     ("test_events_2", "eventpacket_libcaer_cmp_events_per_second")):
        if (bags / rel).exists():
            dt, rig = _best(lambda rel=rel: read_rosbag(bags / rel, {"/event_camera/events": "DVS_EVENT"}), repeats,
                            key)
            _record(out, key, len(rig.events["/event_camera/events"]), dt, f"EventPacket bag {rel}")
    try:
        import h5py

        from ekalibr_torch.io import read_hdf5_events

        m = n_events // 4
        rng = np.random.default_rng(1)
        p = tmp / "events.h5"
        with h5py.File(p, "w") as f:  # DSEC layout, uncompressed (DSEC itself is Blosc: decompression not timed)
            f["events/x"] = rng.integers(0, 640, m).astype(np.uint16)
            f["events/y"] = rng.integers(0, 480, m).astype(np.uint16)
            f["events/t"] = np.sort(rng.integers(0, m // 2, m)).astype(np.uint32)
            f["events/p"] = rng.integers(0, 2, m).astype(np.uint8)
            f["t_offset"] = np.int64(0)
        dt, rig = _best(lambda: read_hdf5_events(p, width=640, height=480), repeats, "hdf5_events_per_second")
        _record(out, "hdf5_events_per_second", len(rig.events["events"]), dt, f"HDF5 DSEC layout ({m} events)")
        del rig
        p.unlink()
    except ImportError:
        print("h5py not installed: no HDF5 figure")
    files = sorted(f for d in ("davis346-aestream", "davis346-faery", "dvxplorer-tonic")
                   for f in (SHARED / d).glob("*.aedat4"))
    if files:
        try:
            import aedat  # noqa: F401

            have_pkg = True
        except ImportError:
            have_pkg = False
        tot_ours = tot_pkg = 0.0
        n_tot = 0
        for f in files:
            dt, rig = _best(lambda f=f: read_aedat4(f), max(3, repeats))
            n = sum(len(e) for e in rig.events.values())
            n_tot += n
            tot_ours += dt
            line = f"AEDAT4 {f.parent.name}/{f.name} ({n} events): ours {dt * 1e3:.1f} ms"
            if have_pkg:
                dp, res = _best(lambda f=f: _aedat_package(f), max(3, repeats))
                tot_pkg += dp
                same = np.array_equal(res[0], rig.events[next(iter(rig.events))].t_ns)
                line += f", aedat package {dp * 1e3:.1f} ms (same event stamps: {same})"
            print(line)
        out["aedat4_ours_events_per_second"] = round(n_tot / tot_ours, 1)
        if have_pkg:
            out["aedat4_package_events_per_second"] = round(n_tot / tot_pkg, 1)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--events", type=int, default=20_000_000)
    ap.add_argument("--per-message", type=int, default=30_000)
    ap.add_argument("--seconds", type=float, default=20.0, help="recording length (1 M events/s by default)")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--skip-bag", action="store_true", help="only the file readers (EVT, AEDAT)")
    args = ap.parse_args()
    result: dict = {}
    with tempfile.TemporaryDirectory(prefix="ekalibr_bench_io_") as tmp:
        result.update(bench_readers(args.events, args.repeats, Path(tmp)))
    if args.skip_bag:
        print(json.dumps(result))
        return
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
    print(json.dumps({"events_per_second": round(eps, 1), "mb_per_second": round(mbps, 1), "events_total": int(n),
                      **result}))


if __name__ == "__main__":
    main()
