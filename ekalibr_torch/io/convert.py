"""``ekalibr-torch-convert INPUT OUTPUT [--format bag|npz] [--topics ...]``: any supported input -> ROS1 bag / npz.

Examples:
    ekalibr-torch-convert recording.aedat4 recording.bag
    ekalibr-torch-convert checkerboard.aedat checkerboard.npz          # jAER AEDAT 2.0 (DVS128 / DAVIS)
    ekalibr-torch-convert evk4.raw evk4.bag                             # Prophesee EVT 3.0 / 2.0
    ekalibr-torch-convert events.h5 dsec.npz --resolution 640 480       # DSEC / M3ED / e2calib HDF5
    ekalibr-torch-convert in.bag out.npz --topics /dvs/events:DVS_EVENT /dvs/imu:SENSOR_IMU
    ekalibr-torch-convert mav0/ euroc.bag --format bag --rebase

The output is never overwritten. A validation table is printed (``--quiet`` hides it); ``--strict`` refuses
to write when validation finds an error (e.g. a wrong IMU unit convention).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ekalibr_torch.errors import EkalibrError


def _parse_topics(items: list[str] | None) -> dict[str, str] | None:
    if not items:
        return None
    out = {}
    for it in items:
        for part in it.split(","):
            part = part.strip()
            if not part:
                continue
            topic, sep, typ = part.rpartition(":")
            if not sep or not topic:
                raise SystemExit(f"--topics: expected TOPIC:TYPE (e.g. /dvs/events:DVS_EVENT), got {part!r}")
            out[topic] = typ
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ekalibr-torch-convert", description=__doc__.split("\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("input", help="ROS1 bag, ROS2 bag (folder/.db3/.mcap), jAER .aedat (2.0 / 3.1), .aedat4, "
                                 "Prophesee .raw (EVT 2.0 / 3.0), HDF5 events (.h5/.hdf5), ECD / EuRoC / image "
                                 "folder, .npz")
    p.add_argument("output", help="output file (.bag or .npz); must not exist")
    p.add_argument("--format", choices=("bag", "npz"), default=None,
                   help="output format (default: from the output suffix, .npz -> npz, else bag)")
    p.add_argument("--topics", nargs="+", metavar="TOPIC:TYPE",
                   help="bag inputs: topics to read with their eKalibr Type (DVS_EVENT, PROPHESEE_EVENT, "
                        "SENSOR_IMU, SENSOR_IMU_G, ..., SENSOR_IMAGE, SENSOR_IMAGE_COMP, SBG_IMU)")
    p.add_argument("--begin", type=float, default=0.0, help="bag inputs: window start, s after the first message")
    p.add_argument("--duration", type=float, default=0.0, help="bag inputs: window length in s (<= 0: all)")
    p.add_argument("--rebase", action="store_true",
                   help="trim to the sensors' common interval (bag: absolute stamps; npz: re-based + time_origin_ns)")
    p.add_argument("--resolution", nargs=2, type=int, metavar=("W", "H"),
                   help="sensor size for HDF5 events / Prophesee RAW / AEDAT 3.1 files that carry none")
    p.add_argument("--events-per-message", type=int, default=30000, help="bag output: events per EventArray")
    p.add_argument("--strict", action="store_true", help="do not write when validation reports an error")
    p.add_argument("--quiet", action="store_true", help="do not print the validation table")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the process exit code (0 ok, 1 bad input / validation, 2 usage / output exists)."""
    args = build_parser().parse_args(argv)
    from ekalibr_torch.data.validate import validate_rig
    from ekalibr_torch.io import read_any, write_npz, write_rosbag1

    out = Path(args.output)
    fmt = args.format or ("npz" if out.suffix == ".npz" else "bag")
    if out.exists():
        print(f"ekalibr-torch-convert: {out} exists; refusing to overwrite", file=sys.stderr)
        return 2
    try:
        topics = _parse_topics(args.topics)
        kw = {"topics": topics, "begin": args.begin, "duration": args.duration} if topics else {}
        if args.resolution:
            kw.update(width=args.resolution[0], height=args.resolution[1])
        rig = read_any(args.input, **kw)
        report = validate_rig(rig)
        if not args.quiet:
            print(report)
        if args.strict:
            report.raise_on_error()
        if args.rebase:
            # trimmed and re-based; time_origin_ns keeps the subtracted start, so a bag gets absolute stamps
            rig = rig.rebased()
        if fmt == "npz":
            write_npz(rig, out)
        else:
            write_rosbag1(rig, out, events_per_message=args.events_per_message)
    except FileExistsError as err:
        print(f"ekalibr-torch-convert: {err}", file=sys.stderr)
        return 2
    except (EkalibrError, OSError) as err:
        print(f"ekalibr-torch-convert: {err}", file=sys.stderr)
        return 1
    if not args.quiet:
        print(f"wrote {out} ({fmt})")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
