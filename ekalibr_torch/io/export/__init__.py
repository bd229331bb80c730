"""Calibration exports for downstream estimators, one module per consumer (formats_and_exports.md §5.3-5.6).

Each writer takes a CalibrationResult and a folder, writes atomically (never overwriting unless asked) and
returns the paths. ``imu`` chooses the body IMU of a multi-IMU rig (default: the reference IMU). Consumers that
cannot hold part of the calibration say so with an :class:`ExportWarning`.

    from ekalibr_torch.io.export import export, read_run
    export(read_run("outputs/run"), "outputs/run/export/openvins", "openvins")

Command line: ``ekalibr-torch-export RUN_DIR --to openvins|vins|orbslam3|basalt|okvis|camera_info``.
"""
from __future__ import annotations

from pathlib import Path

from ekalibr_torch.data.result import exportable
from ekalibr_torch.errors import ConfigError
from ekalibr_torch.io.export._common import ExportWarning, RigView, read_run, rig_view, warn
from ekalibr_torch.io.export.basalt import write_basalt
from ekalibr_torch.io.export.camera_info import write_camera_info
from ekalibr_torch.io.export.okvis import write_okvis
from ekalibr_torch.io.export.openvins import write_openvins
from ekalibr_torch.io.export.orbslam3 import write_orbslam3
from ekalibr_torch.io.export.vins import write_vins

EXPORTERS = {"openvins": write_openvins, "vins": write_vins, "orbslam3": write_orbslam3, "basalt": write_basalt,
             "okvis": write_okvis, "camera_info": write_camera_info}


def export(result, out_dir, to: str, imu: str | None = None, overwrite: bool = False) -> list[Path]:
    """Write the files of consumer ``to`` (a key of EXPORTERS) into ``out_dir``."""
    if to not in EXPORTERS:
        raise ConfigError(f"export: unknown consumer {to!r}; expected one of {sorted(EXPORTERS)}")
    # an UNOBSERVABLE parameter is handed on as its prior, never as an estimate (docs/accuracy.md)
    result, notes = exportable(result)
    if notes:
        warn(f"{to}: " + " ".join(n.strip() for n in notes))
    return EXPORTERS[to](result, Path(out_dir), imu=imu, overwrite=overwrite)


__all__ = ["EXPORTERS", "ExportWarning", "RigView", "export", "read_run", "rig_view", "write_basalt",
           "write_camera_info", "write_okvis", "write_openvins", "write_orbslam3", "write_vins"]
