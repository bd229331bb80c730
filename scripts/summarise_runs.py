#!/usr/bin/env python
"""A table and plots of many calibration runs (a Hydra multirun sweep, a Ray/SLURM fleet, or run folders).

Usage: python scripts/summarise_runs.py RUN_OR_SWEEP_DIR [...] [--plot runs.png] [--csv runs.csv]

Per run (one row): its directory, the overrides that made it (.hydra/overrides.yaml), the stage times from
run_summary.json, and per sensor the extrinsic (p_br in mm, rotation angle from the mean over the runs in
deg, dt in ms); for simulated runs also the largest errors against the truth. Then mean and std of every
column. ``--plot`` draws each sensor's lever arm and time offset per run (viz.plots.plot_runs).
Ends with one JSON line: runs, sensors, mean/std per sensor (p_mm, dt_ms, rot_spread_deg), seconds (total per
run: mean, max), and max errors against the truth where known.
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np

from ekalibr_torch.calib.repeatability import mean_rotation
from ekalibr_torch.calib.runs import find_runs, load_run
from ekalibr_torch.errors import EkalibrError


def _angle_deg(ra: np.ndarray, rb: np.ndarray) -> float:
    c = (np.trace(ra.T @ rb) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def summarise(runs: list) -> tuple[list[dict], dict]:
    """(rows, stats) of RunRecords: one flat dict per run, and the JSON summary."""
    sensors = sorted(set.intersection(*(set(r.result.extrinsics) for r in runs)))
    mean_r = {s: mean_rotation(np.stack([np.asarray(r.result.extrinsics[s].R_br_sensor) for r in runs])) for s in sensors}
    rows = []
    for r in runs:
        row = {"run": str(r.path), "overrides": " ".join(r.overrides),
               "seconds": round(float(sum(v for k, v in r.timings.items() if k.endswith("_s"))), 3) if r.timings else None}
        for s in sensors:
            e = r.result.extrinsics[s]
            p = np.asarray(e.p_br_sensor, dtype=float) * 1e3
            row.update({f"{s}.px_mm": p[0], f"{s}.py_mm": p[1], f"{s}.pz_mm": p[2], f"{s}.dt_ms": e.dt_sensor_to_br * 1e3,
                        f"{s}.rot_from_mean_deg": _angle_deg(mean_r[s], np.asarray(e.R_br_sensor))})
        for s, err in (r.errors or {}).items():
            if isinstance(err, dict):
                for k, v in err.items():
                    row[f"err.{s}.{k}"] = v
        rows.append(row)
    stats = {"runs": len(runs), "sensors": sensors, "extrinsics": {}}
    for s in sensors:
        p = np.array([[row[f"{s}.p{a}_mm"] for a in "xyz"] for row in rows])
        t = np.array([row[f"{s}.dt_ms"] for row in rows])
        rot = np.array([row[f"{s}.rot_from_mean_deg"] for row in rows])
        stats["extrinsics"][s] = {"p_mean_mm": p.mean(0).round(4).tolist(), "p_std_mm": p.std(0, ddof=1 if len(rows) > 1 else 0).round(4).tolist(),
                                  "dt_mean_ms": round(float(t.mean()), 5), "dt_std_ms": round(float(t.std(ddof=1 if len(rows) > 1 else 0)), 5),
                                  "rot_spread_deg": round(float(np.sqrt((rot ** 2).mean())), 5)}
    secs = [row["seconds"] for row in rows if row["seconds"] is not None]
    stats["seconds"] = {"mean": round(float(np.mean(secs)), 3), "max": round(float(np.max(secs)), 3)} if secs else None
    errs = {}
    for key in ("rot_deg", "p_mm", "dt_ms"):
        vals = [v for row in rows for k, v in row.items() if k.startswith("err.") and k.endswith("." + key)
                and isinstance(v, (int, float))]
        if vals:
            errs[f"max_{key}"] = round(float(np.max(np.abs(vals))), 6)
    if errs:
        stats["errors_vs_truth"] = errs
    return rows, stats


def _table(rows: list[dict], sensors: list) -> str:
    head = ["run", "seconds"] + [f"{s} p [mm]" for s in sensors] + [f"{s} dt [ms]" for s in sensors]
    common = set.intersection(*(set(row["overrides"].split()) for row in rows)) if rows else set()
    lines = [f"overrides of every run: {' '.join(sorted(common)) or '-'}", " | ".join(head)]
    for row in rows:
        own = " ".join(o for o in row["overrides"].split() if o not in common)
        cells = [Path(row["run"]).name + (f" ({own})" if own else ""),
                 "-" if row["seconds"] is None else f"{row['seconds']:.1f}"]
        cells += [" ".join(f"{row[f'{s}.p{a}_mm']:+8.2f}" for a in "xyz") for s in sensors]
        cells += [f"{row[f'{s}.dt_ms']:+.3f}" for s in sensors]
        lines.append(" | ".join(cells))
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("inputs", nargs="+", type=Path)
    ap.add_argument("--plot", type=Path, default=None, help="PNG of every sensor's lever arm and offset per run")
    ap.add_argument("--csv", type=Path, default=None, help="the table as CSV (one row per run)")
    a = ap.parse_args(argv)
    try:
        runs = [load_run(p) for p in find_runs(a.inputs)]
    except (EkalibrError, OSError) as exc:
        print(f"summarise_runs: error: {exc}", file=sys.stderr)
        return 2
    rows, stats = summarise(runs)
    print(_table(rows, stats["sensors"]))
    if a.csv:
        keys = sorted({k for row in rows for k in row}, key=lambda k: (k not in ("run", "overrides", "seconds"), k))
        with open(a.csv, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=keys)
            w.writeheader()
            w.writerows(rows)
    if a.plot:
        from ekalibr_torch.viz.plots import plot_runs

        labels = [Path(row["run"]).name for row in rows]
        series = {}
        for s in stats["sensors"]:
            if all(row[f"{s}.p{c}_mm"] == 0 for row in rows for c in "xyz") and all(row[f"{s}.dt_ms"] == 0 for row in rows):
                continue  # the reference sensor (identity, zero offset)
            series[f"{s} p_br [mm]"] = [[row[f"{s}.p{c}_mm"] for c in "xyz"] for row in rows]
            series[f"{s} dt [ms]"] = [[row[f"{s}.dt_ms"]] for row in rows]
        plot_runs(a.plot, labels, series, title=f"{len(rows)} runs")
        print(f"plot written to {a.plot}")
    print(json.dumps(stats))
    return 0


if __name__ == "__main__":
    sys.exit(main())
