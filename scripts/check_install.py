"""Build the wheel, install it into a fresh virtual environment outside the checkout and run the app there.

    python scripts/check_install.py [--keep DIR] [--full]

Steps (each must succeed): ``pip wheel`` of this checkout; ``python -m venv --system-site-packages`` in a
temporary folder (the heavy dependencies -- torch, OpenCV, rerun -- come from the system site so this takes
seconds, but the package itself must come from the wheel: the script checks that ``ekalibr_torch`` is imported
from the venv, not from a checkout or an editable install); ``ekalibr-torch --version``; ``ekalibr-torch --cfg
job`` and a short calibration (true detections and intrinsics, 4 s; ``--full``: the default job) from an empty
folder, with PYTHONPATH unset; the run directory must hold ekalibr_param.yaml. Ends with one JSON line
``{"wheel_install_ok": true, "seconds": ...}``.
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

ROOT = Path(__file__).resolve().parents[1]


def _run(cmd, cwd, env, timeout=900) -> str:
    print("$", " ".join(str(c) for c in cmd), flush=True)
    proc = subprocess.run([str(c) for c in cmd], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    if proc.returncode != 0:
        raise SystemExit(f"check_install: command failed (exit {proc.returncode}): {' '.join(map(str, cmd))}\n"
                         f"{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    return proc.stdout


def check(work: Path, full: bool = False) -> dict:
    t0 = time.perf_counter()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    env["OMP_NUM_THREADS"] = env.get("OMP_NUM_THREADS", "1")
    dist = work / "dist"
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-w", dist, ROOT], work, env)
    wheels = sorted(dist.glob("ekalibr_torch-*.whl"))
    if not wheels:
        raise SystemExit(f"check_install: no wheel in {dist}")
    venv = work / "venv"
    _run([sys.executable, "-m", "venv", "--system-site-packages", venv], work, env)
    py, bindir = venv / "bin" / "python", venv / "bin"
    _run([py, "-m", "pip", "install", "--no-input", wheels[0]], work, env)
    where = _run([py, "-c", "import ekalibr_torch, pathlib; print(pathlib.Path(ekalibr_torch.__file__).resolve())"],
                 work, env).strip()
    if not Path(where).is_relative_to(venv.resolve()):
        raise SystemExit(f"check_install: ekalibr_torch imported from {where}, not from the venv {venv}")
    empty = work / "empty"
    empty.mkdir()
    env["PATH"] = f"{bindir}{os.pathsep}{env.get('PATH', '')}"
    version = _run([bindir / "ekalibr-torch", "--version"], empty, env).strip()
    job = _run([bindir / "ekalibr-torch", "--cfg", "job"], empty, env)
    if "stages:" not in job or "data:" not in job:
        raise SystemExit(f"check_install: --cfg job printed no config:\n{job[:2000]}")
    run = ["hydra.run.dir=run"] + ([] if full else ["data.detections=truth", "data.intrinsics=truth",
                                                    "data.duration_s=4", "stages.batch.stages=1",
                                                    "output.rerun=false"])
    t_cal = time.perf_counter()
    _run([bindir / "ekalibr-torch", *run], empty, env, timeout=1800)
    for f in ("ekalibr_param.yaml", "report.txt", "app.log"):
        if not (empty / "run" / f).exists():
            raise SystemExit(f"check_install: the calibration in the venv wrote no {f}")
    return {"wheel_install_ok": True, "seconds": round(time.perf_counter() - t0, 1),
            "calibration_s": round(time.perf_counter() - t_cal, 1), "version": version, "wheel": wheels[0].name}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--keep", type=Path, help="work in this folder (kept) instead of a temporary one")
    ap.add_argument("--full", action="store_true", help="run the default calibration (minutes) instead of a short one")
    a = ap.parse_args()
    if a.keep:
        a.keep.mkdir(parents=True, exist_ok=False)
        res = check(a.keep.resolve(), a.full)
    else:
        with tempfile.TemporaryDirectory(prefix="ekalibr_install_") as d:
            res = check(Path(d), a.full)
    print(json.dumps(res))


if __name__ == "__main__":
    main()
