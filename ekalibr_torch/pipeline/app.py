"""`ekalibr-torch`: the Hydra application that takes a recording (or the simulator) to calibration files.

    ekalibr-torch                                   # calibrate the built-in simulated rig
    ekalibr-torch data=euroc_april                  # EuRoC camera-IMU detections (../shared/data)
    ekalibr-torch stages.run=[init] seed=3          # a subset of stages
    ekalibr-torch stages.run=[batch] resume_from=outputs/2026-12-14/10-00-00
    ekalibr-torch --multirun seed=0,1,2,3           # many runs (see docs/pipeline.md for parallel launchers)
    ekalibr-torch --version

Each run writes to its own directory (Hydra's run dir; never an existing one): ekalibr_param.yaml,
camchain-imucam.yaml, imu.yaml, report.txt, residuals.png, calibration.rrd, app.log (everything the console
showed) and stages/<stage>/ files. Hydra is imported here only; the library below takes plain arguments.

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
from ekalibr_torch.pipeline.config_tree import config_dir

CONFIG_DIR = config_dir()


def run(cfg, out_dir: Path) -> dict:
    """Run the configured stages; every stage's result is written as soon as it exists."""
    from ekalibr_torch.pipeline.runner import run_pipeline

    return run_pipeline(cfg, out_dir)


EXIT_USER_ERROR, EXIT_INTERNAL_ERROR, EXIT_INTERRUPTED = 2, 3, 130


def _log_traceback(log: Path) -> Path:
    """Append the current exception's traceback to the run's log file ``log`` (not the console); return it."""
    import traceback

    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a", encoding="utf-8") as f:
        f.write("internal error:\n" + traceback.format_exc())
    return log


def _hydra_main(cfg) -> None:
    from hydra.core.hydra_config import HydraConfig

    from ekalibr_torch.pipeline.console import tee_console

    hc = HydraConfig.get()
    out_dir = Path(hc.runtime.output_dir)
    quiet = bool(cfg.get("quiet", False))
    if quiet:  # Hydra's console handler: warnings and errors only
        import logging

        for h in logging.getLogger().handlers:
            if isinstance(h, logging.StreamHandler) and not isinstance(h, logging.FileHandler):
                h.setLevel(logging.WARNING)
    try:
        with tee_console(out_dir / f"{hc.job.name}.log", quiet=quiet):
            run(cfg, out_dir)
    except EkalibrError as exc:
        # a user-facing failure: one readable line, what was computed so far stays in out_dir
        msg = f"ekalibr-torch: error: {exc}\n(partial results, if any, are in {out_dir})"
        with open(out_dir / f"{hc.job.name}.log", "a", encoding="utf-8") as log:
            log.write(msg + "\n")
        print(msg, file=sys.stderr)
        sys.exit(EXIT_USER_ERROR)
    except KeyboardInterrupt:
        print(f"ekalibr-torch: interrupted; partial results, if any, are in {out_dir}", file=sys.stderr)
        sys.exit(EXIT_INTERRUPTED)
    except Exception as exc:  # anything else is a bug: one line here, the traceback in the log file
        log = _log_traceback(out_dir / f"{hc.job.name}.log")
        print(f"ekalibr-torch: internal error: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
              f" (traceback in {log}; please report it)", file=sys.stderr)
        sys.exit(EXIT_INTERNAL_ERROR)


def main() -> None:
    import hydra

    from ekalibr_torch import __version__

    if "--version" in sys.argv[1:]:
        print(f"ekalibr-torch {__version__}")
        return
    if CONFIG_DIR is None:
        print("ekalibr-torch: error: the config tree (configs/config.yaml) is neither inside the installed package "
              f"({Path(__file__).resolve().parents[1] / 'configs'}) nor in a checkout; reinstall the package",
              file=sys.stderr)
        sys.exit(2)
    try:
        if any(a in ("--help", "-h") for a in sys.argv[1:]) and "--hydra-help" not in sys.argv[1:]:
            from ekalibr_torch.pipeline.cli_help import print_help

            print_help(CONFIG_DIR, __version__)
            return
        from ekalibr_torch.pipeline.cli_help import normalise_overrides
        from ekalibr_torch.pipeline.preflight import main_preflight

        sys.argv[1:] = normalise_overrides(sys.argv[1:])
        main_preflight()  # before Hydra writes <run>/.hydra: config and run-directory checks
        app = hydra.main(version_base="1.3", config_path=str(CONFIG_DIR), config_name="config")(_hydra_main)
        app()
    except KeyboardInterrupt:
        print("ekalibr-torch: interrupted", file=sys.stderr)
        sys.exit(EXIT_INTERRUPTED)


if __name__ == "__main__":
    main()
