"""`ekalibr-torch`: the Hydra application that takes a recording (or the simulator) to calibration files.

    ekalibr-torch                                   # calibrate the built-in simulated rig
    ekalibr-torch data=euroc_april                  # EuRoC camera-IMU detections (../shared/data)
    ekalibr-torch stages.run=[init] seed=3          # a subset of stages
    ekalibr-torch stages.run=[batch] resume_from=outputs/2026-12-14/10-00-00
    ekalibr-torch --multirun seed=0,1,2,3           # many runs (see docs/pipeline.md for parallel launchers)

Each run writes to its own directory (Hydra's run dir; never an existing one): ekalibr_param.yaml,
camchain-imucam.yaml, imu.yaml, report.txt, residuals.png, calibration.rrd and stages/<stage>/ files.
Hydra is imported here only; the library below takes plain arguments.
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


def _hydra_main(cfg) -> None:
    from hydra.core.hydra_config import HydraConfig

    out_dir = Path(HydraConfig.get().runtime.output_dir)
    try:
        run(cfg, out_dir)
    except EkalibrError as exc:
        # a user-facing failure: one readable line, what was computed so far stays in out_dir
        print(f"ekalibr-torch: error: {exc}\n(partial results, if any, are in {out_dir})", file=sys.stderr)
        sys.exit(2)


def main() -> None:
    import hydra

    if not CONFIG_DIR.is_dir():
        print(f"ekalibr-torch: error: config directory {CONFIG_DIR} not found (install with `pip install -e .` "
              "from a checkout)", file=sys.stderr)
        sys.exit(2)
    app = hydra.main(version_base="1.3", config_path=str(CONFIG_DIR), config_name="config")(_hydra_main)
    app()


if __name__ == "__main__":
    main()
