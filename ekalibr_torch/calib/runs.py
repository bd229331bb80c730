"""Many run directories at once (Hydra multirun sweeps, fleets): find them and read what each one wrote.

A run directory holds ekalibr_param.yaml (the calibration), optionally run_summary.json (stage timings,
errors against a simulator's truth) and .hydra/overrides.yaml (the command-line overrides that made it). A
sweep directory (``multirun/<date>/<time>``, or a launcher's output folder) holds numbered run directories;
either can be given.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from ekalibr_torch.data.result import CalibrationResult
from ekalibr_torch.errors import InvalidValueError

PARAM_NAMES = ("ekalibr_param.yaml", "ekalibr_param.all.yaml")


@dataclass
class RunRecord:
    """One run: its directory, calibration, overrides (["seed=3", ...]), timings {stage_s: s}, errors vs truth."""

    path: Path
    result: CalibrationResult
    overrides: list = field(default_factory=list)
    timings: dict = field(default_factory=dict)
    errors: dict = field(default_factory=dict)


def _param_file(p: Path) -> Path | None:
    if p.is_file():
        return p
    for name in PARAM_NAMES:
        if (p / name).is_file():
            return p / name
    return None


def find_runs(paths) -> list[Path]:
    """The calibration files of the given run directories, sweep directories (searched one and two levels
    down, in natural order of the numbered subdirectories) or ekalibr_param YAML files.

    Raises InvalidValueError naming a path that holds no run."""
    def key(q: Path):
        return (0, int(q.name), "") if q.name.isdigit() else (1, 0, q.name)

    out: list[Path] = []
    for p in map(Path, paths):
        f = _param_file(p)
        if f is not None:
            out.append(f)
            continue
        found = []
        if p.is_dir():
            for sub in sorted((q for q in p.iterdir() if q.is_dir()), key=key):
                g = _param_file(sub)
                if g is not None:
                    found.append(g)
                elif sub.is_dir():
                    found += [h for h in (_param_file(s2) for s2 in sorted((q for q in sub.iterdir() if q.is_dir()), key=key)) if h]
        if not found:
            raise InvalidValueError(f"{p}: no ekalibr_param.yaml in it or in its subdirectories (is it a run or sweep "
                                    "directory of ekalibr-torch?)")
        out += found
    return out


def load_run(param_file: Path) -> RunRecord:
    """The RunRecord of one calibration file (the overrides/timings next to it when present)."""
    from ekalibr_torch.io.calib_files import read_ekalibr_param

    param_file = Path(param_file)
    d = param_file.parent
    rec = RunRecord(d, read_ekalibr_param(param_file))
    ov = d / ".hydra" / "overrides.yaml"
    if ov.is_file():
        import yaml

        rec.overrides = [str(x) for x in (yaml.safe_load(ov.read_text()) or [])]
    js = d / "run_summary.json"
    if js.is_file():
        s = json.loads(js.read_text())
        rec.timings, rec.errors = s.get("timings", {}), s.get("errors", {})
    return rec
