"""Kalibr's calibration-target file (``target.yaml``) as a :class:`~ekalibr_torch.data.CalibrationBoard`.

Kalibr's three target types and the keys read (camelCase as Kalibr writes them; the snake_case spelling of
yac / other tools, e.g. ``tag_rows``, is accepted too):

* ``aprilgrid``: ``tagCols``, ``tagRows``, ``tagSize`` (tag edge, metres, black border included),
  ``tagSpacing`` (gap between tags / tagSize). Kalibr's 36h11 family with a 2-bit border; point ids
  ``4 * tag_id + corner`` (CalibrationBoard's AprilGrid order).
* ``checkerboard``: ``targetCols``, ``targetRows`` (inner corners), ``rowSpacingMeters``, ``colSpacingMeters``
  (must be equal: CalibrationBoard has one pitch).
* ``circlegrid``: ``targetCols``, ``targetRows``, ``spacingMeters``, ``asymmetricGrid``. Kalibr's asymmetric
  grid puts centres at ``((2c + r mod 2) s, r s)``, the same convention (and spacing) as CalibrationBoard's.
  Kalibr has no circle radius; ``radius_rate`` (spacing / radius) is taken from the argument.

Point coordinates follow CalibrationBoard (OpenCV's x along a row); Kalibr's checkerboard and symmetric grid
swap x and y, which relabels the board frame but not the point ids, and changes no intrinsics or extrinsics.
"""
from __future__ import annotations

from pathlib import Path

import yaml

from ekalibr_torch.data.board import BoardType, CalibrationBoard
from ekalibr_torch.errors import ConfigError, DataFormatError

__all__ = ["read_kalibr_target", "kalibr_target_from_mapping"]

_KEYS = {  # our field -> accepted spellings
    "tag_cols": ("tagCols", "tag_cols"), "tag_rows": ("tagRows", "tag_rows"),
    "tag_size": ("tagSize", "tag_size"), "tag_spacing": ("tagSpacing", "tag_spacing"),
    "cols": ("targetCols", "target_cols"), "rows": ("targetRows", "target_rows"),
    "row_spacing": ("rowSpacingMeters", "row_spacing_meters", "row_spacing"),
    "col_spacing": ("colSpacingMeters", "col_spacing_meters", "col_spacing"),
    "spacing": ("spacingMeters", "spacing_meters", "spacing"),
    "asymmetric": ("asymmetricGrid", "asymmetric_grid"),
}


def _get(d: dict, key: str, where: str, cast, default=None):
    for k in _KEYS[key]:
        if k in d:
            try:
                return cast(d[k])
            except (TypeError, ValueError):
                raise ConfigError(f"{where}: {k}: expected {cast.__name__}, got {d[k]!r}") from None
    if default is not None:
        return default
    raise ConfigError(f"{where}: missing key {_KEYS[key][0]!r} (Kalibr target.yaml)")


def _as_bool(v) -> bool:
    if isinstance(v, bool):
        return v
    if isinstance(v, str) and v.strip().lower() in ("true", "false"):
        return v.strip().lower() == "true"
    raise ValueError(v)


_as_bool.__name__ = "bool"


def kalibr_target_from_mapping(d: dict, where: str = "target", radius_rate: float = 2.5) -> CalibrationBoard:
    """CalibrationBoard from the parsed content of a Kalibr target.yaml (see the module docstring).

    Raises:
        ConfigError: unknown ``target_type``, missing or ill-typed keys, unequal checkerboard spacings.
    """
    if not isinstance(d, dict):
        raise ConfigError(f"{where}: expected a mapping with target_type, got {type(d).__name__}")
    kind = str(d.get("target_type", d.get("targetType", ""))).strip().strip("'\"").lower()
    if kind == "aprilgrid":
        return CalibrationBoard(BoardType.APRILGRID, _get(d, "tag_cols", where, int), _get(d, "tag_rows", where, int),
                                _get(d, "tag_size", where, float), tag_spacing=_get(d, "tag_spacing", where, float))
    if kind == "checkerboard":
        rs, cs = _get(d, "row_spacing", where, float), _get(d, "col_spacing", where, float)
        if abs(rs - cs) > 1e-9 * max(abs(rs), abs(cs)):
            raise ConfigError(f"{where}: rowSpacingMeters {rs} != colSpacingMeters {cs}: only square checkerboard "
                              "cells are supported")
        return CalibrationBoard(BoardType.CHESSBOARD, _get(d, "cols", where, int), _get(d, "rows", where, int), rs)
    if kind == "circlegrid":
        asym = _get(d, "asymmetric", where, _as_bool, default=False) if any(
            k in d for k in _KEYS["asymmetric"]) else False
        return CalibrationBoard(BoardType.ASYMMETRIC_GRID if asym else BoardType.SYMMETRIC_GRID,
                                _get(d, "cols", where, int), _get(d, "rows", where, int),
                                _get(d, "spacing", where, float), radius_rate=float(radius_rate))
    raise ConfigError(f"{where}: target_type {kind or None!r} is not one of Kalibr's 'aprilgrid', 'checkerboard', "
                      "'circlegrid'")


def read_kalibr_target(path, radius_rate: float = 2.5) -> CalibrationBoard:
    """Read a Kalibr ``target.yaml`` (aprilgrid, checkerboard or circlegrid) as a CalibrationBoard.

    Args:
        path: the target file.
        radius_rate: circle grids only: spacing / circle radius (Kalibr's file does not give the radius).

    Raises:
        DataFormatError: the file cannot be read or is not YAML.
        ConfigError: the YAML is not a valid Kalibr target (message names the file and key).
    """
    p = Path(path)
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise DataFormatError(f"{p}: cannot read the Kalibr target file ({type(exc).__name__}: {exc})") from None
    try:
        d = yaml.safe_load(text.replace("%YAML:1.0", ""))
    except yaml.YAMLError as exc:
        raise DataFormatError(f"{p}: not a YAML Kalibr target file ({exc})") from None
    return kalibr_target_from_mapping(d, where=str(p), radius_rate=radius_rate)
