"""python -m ekalibr_torch.sim --out DIR [--duration S] [--seed N] [--format npz|bag] [--config YAML] [--workers W]

Simulates a scenario (the DAVIS346-like default, or a YAML file laid out like configs/sim/default.yaml) and
writes recording + ground truth into DIR; refuses to write into an existing non-empty folder.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ekalibr_torch.sim", description=__doc__.splitlines()[2])
    ap.add_argument("--out", required=True, help="output folder (new or empty)")
    ap.add_argument("--duration", type=float, default=None, help="recording length in seconds")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--format", choices=("npz", "bag"), default="npz")
    ap.add_argument("--config", default=None, help="scenario YAML (default: the built-in default scenario)")
    ap.add_argument("--workers", type=int, default=1, help="processes simulating cameras in parallel")
    args = ap.parse_args(argv)

    from ekalibr_torch.errors import ConfigError
    from ekalibr_torch.sim import default_scenario, load_scenario, simulate, write_result

    out = Path(args.out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        print(f"error: {out} exists and is not an empty folder; refusing to overwrite", file=sys.stderr)
        return 2
    try:
        sc = load_scenario(args.config) if args.config else default_scenario()
        if args.duration is not None:
            sc.duration_s = float(args.duration)
        res = simulate(sc, seed=args.seed, workers=args.workers)
        paths = write_result(res, out, args.format)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    summary = {"out": str(out), "files": [p.name for p in paths], "seconds": round(res.stats["seconds"], 3),
               "events_total": res.stats["events_total"], "imu_samples_total": res.stats["imu_samples_total"]}
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
