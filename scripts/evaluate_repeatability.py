#!/usr/bin/env python
"""Repeatability of several calibrations: mean and std of extrinsics, time offsets and intrinsics.

Usage: python scripts/evaluate_repeatability.py RUN_DIR_OR_YAML [RUN_DIR_OR_YAML ...] [--json]
Each argument is an ekalibr_param YAML, a run directory containing ekalibr_param.yaml (eKalibr's own
ekalibr_param.all.yaml files work too) or a sweep directory of many runs (``ekalibr-torch --multirun``, any
launcher: its numbered run directories are read). Ends with one JSON line of the statistics.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ekalibr_torch.calib.repeatability import format_repeatability, repeatability
from ekalibr_torch.calib.runs import find_runs
from ekalibr_torch.errors import EkalibrError
from ekalibr_torch.io.calib_files import read_ekalibr_param


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("inputs", nargs="+", type=Path)
    args = ap.parse_args(argv)
    try:
        results = [read_ekalibr_param(p) for p in find_runs(args.inputs)]
        stats = repeatability(results)
    except (EkalibrError, FileNotFoundError) as exc:
        print(f"evaluate_repeatability: error: {exc}", file=sys.stderr)
        return 2
    print(format_repeatability(stats))
    print(json.dumps(stats))
    return 0


if __name__ == "__main__":
    sys.exit(main())
