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

import numpy as np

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


#: a gyroscope whose rate reads this many times the camera's (or 1 / it) is in deg/s (or declared deg/s wrongly)
_DEG = 180.0 / 3.141592653589793


def _unit_fix(source: str, topics: dict | None, imu: str, typ: str) -> str:
    if source == "recording" and topics and imu in topics:
        return f"set the topic's type: data.topics={{{imu}: {typ}}}"
    return f"set data.imu_units={typ}"


def check_scales(rig, cameras: dict, board, source: str, topics: dict | None, board_where: str, say,
                 tolerance: float = 0.05, poses_out: dict | None = None) -> dict:
    """Gyroscope units of every IMU and the board scale against the reference IMU, from one camera's PnP poses
    (``calib.scale_check``); raise DataFormatError naming the fix. Returns {imu: ScaleCheck dict}; the poses
    go to ``poses_out[camera]`` (the init stage reuses them)."""
    from ekalibr_torch.align import board_poses
    from ekalibr_torch.calib.scale_check import check_imu_camera_scales
    from ekalibr_torch.errors import EkalibrError

    cams = [c for c in sorted(rig.detections, key=lambda c: -len(rig.detections[c])) if cameras.get(c) is not None]
    if not cams or not rig.imus:
        return {}
    cam = cams[0]
    try:
        poses = board_poses(rig.detections[cam], cameras[cam])
    except EkalibrError as exc:  # too few poses: the init stage reports it with its own wording
        say(f"scale check: skipped ({exc})")
        return {}
    if poses_out is not None:
        poses_out[cam] = poses
    out = {}
    for name in sorted(rig.imus, key=lambda n: n != rig.reference_imu):
        imu = rig.imus[name]
        chk = check_imu_camera_scales(imu.t_ns, imu.gyro, imu.accel, poses)
        out[name] = chk.as_dict()
        r = chk.gyro_ratio
        if 0.7 * _DEG < r < 1.4 * _DEG:
            raise DataFormatError(f"{name}: the gyroscope reads {r:.1f} x the rotation rate of camera {cam}'s board "
                                  f"poses: it is in deg/s, not rad/s -> {_unit_fix(source, topics, name, 'SENSOR_IMU_DEG')}"
                                  f" (SENSOR_IMU_DEG_G if the accelerometer is in g)")
        if 0.7 / _DEG < r < 1.4 / _DEG:
            raise DataFormatError(f"{name}: the gyroscope reads 1/{1 / r:.1f} of the rotation rate of camera {cam}'s "
                                  f"board poses: it is in rad/s but was converted from deg/s -> "
                                  f"{_unit_fix(source, topics, name, 'SENSOR_IMU')}")
        if name != rig.reference_imu or not np.isfinite(chk.board_scale):
            continue
        if chk.rate_correlation < 0.5 or abs(chk.dt_s) > 0.29:  # camera and IMU rates not aligned: no verdict
            say(f"scale check ({name} vs {cam}): board scale not checked (the angular speeds correlate "
                f"{chk.rate_correlation:.2f} at a time offset of {chk.dt_s:+.3f} s)")
            continue
        s, sd = chk.board_scale, chk.board_scale_std
        say(f"scale check ({name} vs {cam}): gyro / camera rate {r:.3f}; board scale {s:.3f} ± {sd:.3f} "
            f"(1 expected; {chk.n_triplets} pose triplets)")
        if abs(np.log(s)) > np.log1p(tolerance) and abs(s - 1.0) > 3.0 * sd:
            raise DataFormatError(
                f"{board_where}: the board's PnP positions of camera {cam} accelerate {1 / s:.3g} x as much as the "
                f"accelerometer of {name} says (board scale {s:.3f} ± {sd:.3f}, more than {100 * tolerance:.0f} % "
                f"off 1): the board size is wrong; the board points would have to be scaled by {s:.3g}")
        if sd > tolerance:
            say(f"scale check: board scale known to ± {100 * sd:.0f} % only (little acceleration); not refused")
    return out


def board_key(data_cfg, board) -> str:
    """Where the board size of this data source is set (named by the board-scale refusal)."""
    src = data_cfg.get("source")
    if src == "detections":
        return f"{data_cfg.get('path')}/board_points.csv (the board points, metres)"
    if board is not None and src == "recording" and isinstance(getattr(board, "spacing", None), (int, float)):
        return f"data.board.spacing (= {board.spacing:g} m)"
    if board is not None and src == "recording":
        return "data.board (its size)"
    return "the board size"


def check_knot_spacing(rig, knot_dt, key: str = "stages.batch.knot_dt_s", factor: float = 3.0) -> dict | None:
    """A fixed knot spacing that cannot follow the motion (its gyro-only spline misfits the reference gyro more
    than ``factor`` x the finer grids do) is refused naming ``key``; returns the evidence, None for 'auto'."""
    from ekalibr_torch.calib.knot_spacing import DEFAULT_CANDIDATES_S, select_knot_spacing
    from ekalibr_torch.errors import ConfigError, EkalibrError

    if knot_dt in (None, "auto") or not rig.imus:
        return None
    dt = float(knot_dt)
    imu = rig.imus[rig.reference_imu]
    cands = (dt,) + tuple(c for c in DEFAULT_CANDIDATES_S if c < dt and c >= 0.0125)
    try:
        ch = select_knot_spacing(imu.t_ns, imu.gyro, candidates_s=cands)
    except EkalibrError:  # too short for these grids: the init stage says so in its own words
        return None
    if dt not in ch.candidates_s or len(ch.candidates_s) < 2:
        return None
    mine = ch.sigma_rad_s[ch.candidates_s.index(dt)]
    best = min(ch.sigma_rad_s)
    if mine > factor * best:
        raise ConfigError(f"{key}={knot_dt:g}: a spline with {dt:g} s knots cannot follow this recording's motion: "
                          f"its fit misses the gyroscope of {rig.reference_imu} by {mine:.3g} rad/s RMS, "
                          f"{mine / best:.0f} x the {ch.dt_s:g} s grid's {best:.3g} rad/s; use {key}=auto "
                          f"(or <= {ch.dt_s:g})")
    return ch.as_dict()


def check_before_init(cfg, data, cameras: dict, board, say) -> dict:
    """The checks between the camera stages and the init: units and board scale, fixed knot spacing."""
    topics = dict(cfg.data.get("topics") or {})
    poses = data.extra.setdefault("pnp_poses", {})
    out = {"scale_check": check_scales(data.rig, cameras, board, cfg.data.source, topics, board_key(cfg.data, board),
                                       say, poses_out=poses)}
    batch = cfg.stages.get("batch") or {}
    out["knot_spacing_check"] = check_knot_spacing(data.rig, batch.get("knot_dt_s", "auto"))
    return out


_INTERNAL = re.compile(r"^[a-z_][a-z0-9_]*(\[[^\]]*\])?: ")


def stage_error(exc, stage: str, rig):
    """The same typed error with the stage and sensors as context instead of the library function's name
    (``xcorr_time_offset: ...`` -> ``init stage (reference IMU imu0, cameras ['cam0']): ...``)."""
    from ekalibr_torch.errors import UnobservableError

    msg = _INTERNAL.sub("", str(exc), count=1)
    where = f"{stage} stage (reference IMU {rig.reference_imu}, cameras {sorted(rig.detections)})"
    new = (UnobservableError(f"{where}: {msg}", getattr(exc, "diagnostics", None)) if isinstance(exc, UnobservableError)
           else type(exc)(f"{where}: {msg}"))
    return new
