"""``ekalibr-torch-export RUN_DIR --to CONSUMER [--imu NAME] [--out DIR]``: VIO configs from a finished run.

Reads the run's ekalibr_param.yaml (+ imu.yaml for the noise model) and writes the consumer's files into
``RUN_DIR/export/<consumer>/`` (or ``--out``); existing files are never overwritten. Warnings (a consumer
without a time-offset field, a dropped k3...) are printed as ``warning:`` lines.
"""
from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

from ekalibr_torch.errors import EkalibrError


def main(argv=None) -> int:
    from ekalibr_torch.io.export import EXPORTERS, ExportWarning, export, read_run

    ap = argparse.ArgumentParser(prog="ekalibr-torch-export", description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dir", type=Path, help="a run directory of ekalibr-torch (holds ekalibr_param.yaml)")
    ap.add_argument("--to", required=True, action="append", choices=sorted(EXPORTERS) + ["all"],
                    help="consumer (repeatable; 'all' for every one)")
    ap.add_argument("--imu", default=None, help="body IMU of a multi-IMU rig (default: the reference IMU)")
    ap.add_argument("--out", type=Path, default=None, help="output folder (default RUN_DIR/export/<consumer>)")
    a = ap.parse_args(argv)
    targets = sorted(EXPORTERS) if "all" in a.to else a.to
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", ExportWarning)
            result = read_run(a.run_dir)
            for to in targets:
                out = a.out / to if (a.out and len(targets) > 1) else (a.out or a.run_dir / "export" / to)
                for p in export(result, out, to, imu=a.imu):
                    print(p)
        for w in caught:
            print(f"warning: {w.message}", file=sys.stderr)
    except EkalibrError as exc:
        print(f"ekalibr-torch-export: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
