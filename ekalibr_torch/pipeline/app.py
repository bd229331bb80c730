"""`ekalibr-torch`: the Hydra application that takes a recording (or the simulator) to calibration files.

    ekalibr-torch                                   # calibrate the built-in simulated rig
    ekalibr-torch data=euroc_april                  # EuRoC camera-IMU detections (../shared/data)
    ekalibr-torch stages.run=[init] seed=3          # a subset of stages
    ekalibr-torch stages.run=[batch] resume_from=outputs/2026-12-14/10-00-00
    ekalibr-torch --multirun seed=0,1,2,3           # many runs (see docs/pipeline.md for parallel launchers)

Each run writes to its own directory (Hydra's run dir; never an existing one): ekalibr_param.yaml,
camchain-imucam.yaml, imu.yaml, report.txt, residuals.png, calibration.rrd and stages/<stage>/ files.
Hydra is imported here only; the library below takes plain arguments.

Before Hydra writes anything, the command line is checked (``pipeline.preflight``: unknown keys with the
nearest valid one, types, ranges, paths, an existing run directory). Exit codes:
    0  the run finished and wrote its results
    2  a user error (bad config, bad or unsuitable input data): one line on stderr naming the key/file/sensor
    3  an internal error: one line on stderr plus the log file holding the traceback
    130  interrupted (Ctrl-C): one line; what was written so far stays in the run directory
"""
from __future__ import annotations

import sys
from pathlib import Path

from ekalibr_torch.errors import EkalibrError

CONFIG_DIR = Path(__file__).resolve().parents[2] / "configs"


def run(cfg, out_dir: Path) -> dict:
    """Run the configured stages; every stage's result is written as soon as it exists."""
    from ekalibr_torch.pipeline.runner import run_pipeline

    return run_pipeline(cfg, out_dir)


EXIT_USER_ERROR, EXIT_INTERNAL_ERROR, EXIT_INTERRUPTED = 2, 3, 130


def _log_traceback(out_dir: Path) -> Path:
    """Write the current exception's traceback to the run's log file (Hydra's job log when configured, else
    ``<run>/ekalibr-torch.log``), not to the console; return the file."""
    import logging
    import traceback

    text = traceback.format_exc()
    for h in logging.getLogger().handlers:
        if isinstance(h, logging.FileHandler):
            h.handle(logging.makeLogRecord({"name": "ekalibr_torch", "levelno": logging.ERROR, "levelname": "ERROR",
                                            "msg": "internal error:\n%s", "args": (text,)}))
            h.flush()
            return Path(h.baseFilename)
    path = out_dir / "ekalibr-torch.log"
    out_dir.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as f:
        f.write(text)
    return path


def _hydra_main(cfg) -> None:
    from hydra.core.hydra_config import HydraConfig

    out_dir = Path(HydraConfig.get().runtime.output_dir)
    try:
        run(cfg, out_dir)
    except EkalibrError as exc:
        # a user-facing failure: one readable line, what was computed so far stays in out_dir
        print(f"ekalibr-torch: error: {exc}\n(partial results, if any, are in {out_dir})", file=sys.stderr)
        sys.exit(EXIT_USER_ERROR)
    except KeyboardInterrupt:
        print(f"ekalibr-torch: interrupted; partial results, if any, are in {out_dir}", file=sys.stderr)
        sys.exit(EXIT_INTERRUPTED)
    except Exception as exc:  # anything else is a bug: one line here, the traceback in the log file
        log = _log_traceback(out_dir)
        print(f"ekalibr-torch: internal error: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
              f" (traceback in {log}; please report it)", file=sys.stderr)
        sys.exit(EXIT_INTERNAL_ERROR)


def main() -> None:
    import hydra

    if not CONFIG_DIR.is_dir():
        print(f"ekalibr-torch: error: config directory {CONFIG_DIR} not found (install with `pip install -e .` "
              "from a checkout)", file=sys.stderr)
        sys.exit(2)
    try:
        from ekalibr_torch.pipeline.preflight import main_preflight

        main_preflight()  # before Hydra writes <run>/.hydra: config and run-directory checks
        app = hydra.main(version_base="1.3", config_path=str(CONFIG_DIR), config_name="config")(_hydra_main)
        app()
    except KeyboardInterrupt:
        print("ekalibr-torch: interrupted", file=sys.stderr)
        sys.exit(EXIT_INTERRUPTED)


if __name__ == "__main__":
    main()
