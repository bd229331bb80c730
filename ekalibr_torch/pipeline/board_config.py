"""The calibration board of a config node (``data.board``, ``data.kalibr.target``): one home for the data sources
and the Kalibr inputs alike."""
from __future__ import annotations

from pathlib import Path

from ekalibr_torch.errors import ConfigError


def board_from_config(b, where: str = "data.board"):
    """CalibrationBoard from a Kalibr ``target.yaml`` path (aprilgrid, checkerboard, circlegrid;
    ``io.kalibr_target``) or a mapping {type, cols, rows, spacing, radius_rate, tag_spacing, marker_size,
    dictionary} (eKalibr's CirclePattern: Type, Cols, Rows, SpacingMeters, RadiusRate); unknown keys are refused."""
    from ekalibr_torch.data.board import CalibrationBoard

    if b is None:
        raise ConfigError(f"{where}: the calibration board is not given (a Kalibr target.yaml, or a mapping with "
                          "type, cols, rows, spacing, radius_rate)")
    if isinstance(b, (str, Path)):
        from ekalibr_torch.io.kalibr_target import read_kalibr_target

        if not Path(b).is_file():
            raise ConfigError(f"{where}: {b} is not a file (expected a Kalibr target.yaml or a board mapping)")
        return read_kalibr_target(b)
    d = dict(b)
    ints = {"cols", "rows"}
    floats = {"spacing", "radius_rate", "tag_spacing", "marker_size"}
    known = {"type", "dictionary"} | ints | floats
    if set(d) - known:
        raise ConfigError(f"{where}: unknown key(s) {sorted(set(d) - known)}; expected {sorted(known)}")
    try:
        return CalibrationBoard(**{k: (int(v) if k in ints else float(v) if k in floats else str(v))
                                   for k, v in d.items()})
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from None
