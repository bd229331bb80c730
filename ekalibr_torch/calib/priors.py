"""Spatiotemporal priors between sensors (eKalibr's ``spat-temp-priori.yaml``, pipeline §6.4).

A prior states a known relative rotation R_s2_s1 (``SO3_Sen1ToSen2``), position p_s1 in s2
(``POS_Sen1InSen2``) or time offset (``TO_Sen1ToSen2``: t_s2 = t_s1 + TO) of sensor ``first`` relative to
sensor ``second``. Semantics (as eKalibr):

* ``second`` is the reference IMU: the parameter of ``first`` is set to the prior and held fixed;
* otherwise: a soft factor of weight 1e4 ties the two sensors' parameters (PR / PP / PT):
  ``Log(R_prior^-1 R_br_s2^-1 R_br_s1)``, ``R_br_s2^-1 (p_br_s1 - p_br_s2) - p_prior``,
  ``prior - (dt_s1_to_br - dt_s2_to_br)``.

A file giving both (a, b) and (b, a) for one kind is ambiguous and refused; a prior naming a sensor that is
not in the rig is refused (eKalibr skips it silently, which hides typos in topic names).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ekalibr_torch.errors import ConfigError
from ekalibr_torch.lie import quat_to_matrix, quat_xyzw_to_wxyz, so3_log

KINDS = {"SO3_Sen1ToSen2": "rotation", "POS_Sen1InSen2": "position", "TO_Sen1ToSen2": "time_offset"}
PRIOR_WEIGHT = 1e4  # eKalibr's weight of the soft prior factors


@dataclass(frozen=True)
class SpatTempPrior:
    """One prior. kind: "rotation" (value (3, 3) R_s2_s1), "position" (value (3,) p_s1 in s2, metres) or
    "time_offset" (value float seconds, t_s2 = t_s1 + value). first, second: sensor names."""

    kind: str
    first: str
    second: str
    value: object


def _entries(section, where: str) -> list:
    """eKalibr/cereal maps are lists of {key: {first, second}, value: ...}."""
    if section is None:
        return []
    if not isinstance(section, list):
        raise ConfigError(f"{where}: expected a list of {{key: {{first, second}}, value}} entries, "
                          f"got {type(section).__name__}")
    return section


def _value(kind: str, v, where: str):
    keys = {"rotation": ("qx", "qy", "qz", "qw"), "position": ("r0c0", "r1c0", "r2c0")}
    try:
        x = np.array([float(v[k]) for k in keys[kind]]) if kind in keys else np.array([float(v)])
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        expect = {"rotation": "{qx, qy, qz, qw}", "position": "{r0c0, r1c0, r2c0}", "time_offset": "a number"}
        raise ConfigError(f"{where}: expected {expect[kind]}, got {v!r}") from exc
    if not np.all(np.isfinite(x)):
        raise ConfigError(f"{where}: the {kind} prior is not finite: {v!r}")
    if kind == "rotation":
        n = float(np.linalg.norm(x))
        if abs(n - 1.0) > 1e-3:
            raise ConfigError(f"{where}: quaternion norm {n:.6g} is not 1")
        return quat_to_matrix(quat_xyzw_to_wxyz(torch.as_tensor(x / n))).numpy()
    return x if kind == "position" else float(x[0])


def read_spat_temp_priori(path) -> list[SpatTempPrior]:
    """Read an eKalibr ``spat-temp-priori.yaml`` (root key ``SpatialTemporalPriori``).

    Raises ConfigError naming the file and entry for a missing file, a malformed entry, or an ambiguous
    pair (both directions of one kind).
    """
    import yaml

    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"spatiotemporal priors: {path} is not a file")
    try:
        doc = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ConfigError(f"spatiotemporal priors: {path} is not valid YAML ({exc})") from exc
    if not isinstance(doc, dict) or "SpatialTemporalPriori" not in doc:
        raise ConfigError(f"spatiotemporal priors: {path} has no root key 'SpatialTemporalPriori'")
    root = doc["SpatialTemporalPriori"] or {}
    unknown = sorted(set(root) - set(KINDS))
    if unknown:
        raise ConfigError(f"spatiotemporal priors: {path}: unknown section(s) {unknown}; expected {sorted(KINDS)}")
    out = []
    for section, kind in KINDS.items():
        seen = set()
        for i, e in enumerate(_entries(root.get(section), f"{path}: {section}")):
            where = f"{path}: {section}[{i}]"
            try:
                a, b = str(e["key"]["first"]), str(e["key"]["second"])
                v = e["value"]
            except (KeyError, TypeError) as exc:
                raise ConfigError(f"{where}: expected {{key: {{first, second}}, value}}") from exc
            if a == b:
                raise ConfigError(f"{where}: a prior of sensor {a!r} relative to itself")
            if (b, a) in seen:
                raise ConfigError(f"{where}: ambiguous: both {a!r}->{b!r} and {b!r}->{a!r} are given")
            if (a, b) in seen:
                raise ConfigError(f"{where}: {a!r}->{b!r} is given twice")
            seen.add((a, b))
            out.append(SpatTempPrior(kind, a, b, _value(kind, v, where)))
    return out


def check_priors(priors, sensors, reference: str) -> None:
    """Every sensor a prior names must be in the rig; ConfigError otherwise (with the known names)."""
    known = set(sensors)
    for p in priors:
        for s in (p.first, p.second):
            if s not in known:
                raise ConfigError(f"spatiotemporal prior {p.kind} {p.first!r}->{p.second!r}: sensor {s!r} is not "
                                  f"in the rig (sensors: {sorted(known)}, reference IMU {reference!r})")
        if p.first == reference:
            raise ConfigError(f"spatiotemporal prior {p.kind} {p.first!r}->{p.second!r}: the reference IMU "
                              f"{reference!r} is the gauge (identity, zero); give the prior as "
                              f"{p.second!r}->{reference!r} instead")


# ------------------------------------------------------------------------------------------- residuals
def rotation_prior_residual(R1: torch.Tensor, R2: torch.Tensor, *, prior: torch.Tensor, w: float) -> torch.Tensor:
    """(1, 3) PR: w Log(R_prior^T R_br_s2^T R_br_s1)."""
    return w * so3_log(prior.transpose(-1, -2) @ R2.transpose(-1, -2) @ R1)[None]


def position_prior_residual(R2, p1, p2, *, prior: torch.Tensor, w: float) -> torch.Tensor:
    """(1, 3) PP: w (R_br_s2^T (p_br_s1 - p_br_s2) - p_prior)."""
    return w * (R2.transpose(-1, -2) @ (p1 - p2) - prior)[None]


def time_prior_residual(t1, t2, *, prior: torch.Tensor, w: float) -> torch.Tensor:
    """(1, 1) PT: w (prior - (dt_s1_to_br - dt_s2_to_br))."""
    return w * (prior - (t1 - t2)).reshape(1, 1)
