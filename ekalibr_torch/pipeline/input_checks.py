"""Load-time checks of every pipeline run: the validation table, what the readers dropped, unit refusals.

``check_loaded(data, source, topics, max_drop_fraction, say)`` runs ``data.validate.validate_rig`` on the loaded
recording, prints its table, stops the run when a reader dropped more than ``max_drop_fraction`` of one
sensor's samples / events / messages, and refuses a recording whose validation fails, naming the fix *as a
config key of this source*: ``data.topics={<topic>: SENSOR_IMU_G}`` for a bag, ``data.imu_units=SENSOR_IMU_G``
for a CSV or any other recording (the validator speaks of eKalibr types only). Returns the summary that goes
to the report (``diagnostics.input``).
"""
from __future__ import annotations

import re

from ekalibr_torch.errors import DataFormatError

#: what the validator's messages recommend -> the eKalibr IMU type in them
_TYPE_RE = re.compile(r"use (SENSOR_IMU\w*)")


def _fix(message: str, sensor: str | None, source: str, topics: dict | None) -> str:
    """The config change that fixes an IMU unit finding, for this data source."""
    m = _TYPE_RE.search(message)
    if not m or sensor is None:
        return ""
    typ = m.group(1)
    if source == "recording" and topics and sensor in topics:
        return f" -> set the topic's type: data.topics={{{sensor}: {typ}}}"
    if source == "sim":
        return ""
    return f" -> set data.imu_units={typ} (the units of this recording's IMU)"


def dropped_summary(load_log: dict) -> dict:
    """{sensor: {kind: count, ..., total: n}} of everything a reader dropped or repaired (non-zero only)."""
    out = {}
    for name, d in (load_log or {}).items():
        c = d.as_dict() if hasattr(d, "as_dict") else dict(d or {})
        nz = {k: int(v) for k, v in c.items() if k != "total" and v}
        if nz:
            out[name] = {**nz, "total": int(c.get("total", 0))}
    return out


def check_dropped(load_log: dict, max_drop_fraction: float, where: str) -> dict:
    """Raise DataFormatError when a sensor lost more than ``max_drop_fraction`` of its items; else the summary.

    Re-sorted events ('reordered') are repaired, not lost, so they do not count towards the threshold.
    """
    summary = dropped_summary(load_log)
    for name, c in summary.items():
        lost = sum(v for k, v in c.items() if k not in ("total", "reordered"))
        total = c.get("total", 0)
        if total > 0 and lost / total > max_drop_fraction:
            kinds = ", ".join(f"{v} {k.replace('_', '-')}" for k, v in c.items() if k not in ("total", "reordered"))
            raise DataFormatError(f"{where}, sensor {name}: {lost} of {total} items dropped while reading ({kinds}; "
                                  f"{100 * lost / total:.1f}% > data.max_drop_fraction={max_drop_fraction:g}): the "
                                  f"stream looks corrupted")
    return summary


def check_loaded(data, source: str, topics: dict | None, max_drop_fraction: float, say, gravity_norm: float = 9.81
                 ) -> dict:
    """Validate ``data.rig`` (a pipeline LoadedData); print the table; raise DataFormatError on a failure."""
    from ekalibr_torch.data.validate import validate_rig

    log = data.extra.get("load_log") or getattr(data.rig, "load_log", None) or {}
    where = data.description or source
    dropped = check_dropped(log, max_drop_fraction, where)
    rep = validate_rig(data.rig, load_log=log, gravity_norm=gravity_norm)
    say("input validation:\n" + str(rep))
    if dropped:
        say("dropped while reading: " + "; ".join(
            f"{n}: " + ", ".join(f"{v} {k.replace('_', '-')}" for k, v in c.items() if k != "total") + f" of {c['total']}"
            for n, c in dropped.items()))
    errors = rep.errors()
    if errors:
        raise DataFormatError(f"{where}: input validation failed: " + "; ".join(
            f"{i.sensor or '(rig)'}: {i.message}{_fix(i.message, i.sensor, source, topics)}" for i in errors))
    return {"dropped": dropped,
            "sensors": {s.name: {"kind": s.kind, "count": s.count, "span_s": round(s.span_s, 3),
                                 "rate_hz": round(s.rate_hz, 2), "gaps": s.gaps,
                                 **({"accel_rest_norm": round(s.accel_rest_norm, 4)} if s.accel_rest_norm else {})}
                        for s in rep.sensors},
            "warnings": [str(i) for i in rep.issues]}
