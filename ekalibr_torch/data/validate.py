"""Load-time validation of a recording: per-sensor counts, spans, rates, gaps, dropped stamps, units, clocks.

``validate_rig(rig)`` returns a ValidationReport whose ``str()`` is a readable table. Checks:
    * message / sample counts, time span, rate estimate (N-1)/span, median period;
    * gaps: IMU / frames periods > ``gap_factor`` x the median period, events silent for > ``event_gap_s``;
    * what the reader dropped (``rig.load_log``: non-increasing or duplicate stamps, events outside the
      declared resolution, NaN/Inf IMU samples, events re-sorted);
    * clock-domain mismatch: sensor spans that do not overlap (error) or overlap little (warning);
    * accelerometer magnitude at rest far from g, with the likely unit convention ("looks like g units: use
      SENSOR_IMU_G"), and gyroscope rates beyond any MEMS range ("looks like deg/s: use SENSOR_IMU_DEG").
The containers already guarantee sorted stamps, finite IMU values and in-range event coordinates; readers
drop offending items with a count (or raise DataFormatError past their ``max_drop_fraction``).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ekalibr_torch.errors import DataFormatError

_G = 9.81
_MAX_ACCEL = 2000.0  # m/s^2: about 200 g, the largest range of high-g MEMS accelerometers
_MAX_GYRO = 2500.0  # beyond any MEMS gyroscope range in rad/s and in deg/s (+-2000 deg/s)


@dataclass
class Issue:
    """One finding: ``level`` is "error", "warning" or "note" (expected on good data, e.g. an accelerometer
    bias the calibration estimates); ``sensor`` is None for rig-wide findings."""

    level: str
    sensor: str | None
    message: str

    def __str__(self) -> str:
        return f"{self.level.upper():7s} {self.sensor or '(rig)'}: {self.message}"


@dataclass
class SensorReport:
    """Statistics of one stream (times in seconds; rate in Hz, events/s for event streams)."""

    name: str
    kind: str
    count: int
    t_first_ns: int | None
    t_last_ns: int | None
    span_s: float
    rate_hz: float
    median_period_s: float
    gaps: int
    max_gap_s: float
    dropped: dict[str, int] = field(default_factory=dict)
    accel_rest_norm: float | None = None  # m/s^2, median |a| over the quietest windows (IMUs only)
    extra: str = ""


@dataclass
class ValidationReport:
    """Per-sensor table plus issues; ``ok`` is False when any issue is an error."""

    sensors: list[SensorReport]
    issues: list[Issue]
    common_interval_ns: tuple[int, int] | None
    source: str | None = None

    @property
    def ok(self) -> bool:
        return not any(i.level == "error" for i in self.issues)

    def errors(self) -> list[Issue]:
        return [i for i in self.issues if i.level == "error"]

    def raise_on_error(self) -> None:
        """Raise DataFormatError listing every error issue (no-op when ``ok``)."""
        if not self.ok:
            src = f"{self.source}: " if self.source else ""
            raise DataFormatError(src + "validation failed: " + "; ".join(str(i) for i in self.errors()))

    def __str__(self) -> str:
        head = ["sensor", "kind", "count", "first [s]", "span [s]", "rate [Hz]", "gaps", "max gap [s]",
                "dropped", "notes"]
        rows = []
        for s in self.sensors:
            dropped = sum(v for k, v in s.dropped.items() if k != "total")
            notes = s.extra
            if s.accel_rest_norm is not None:
                notes = (f"|a|rest={s.accel_rest_norm:.3f} m/s^2 " + notes).strip()
            rows.append([s.name, s.kind, str(s.count),
                         "-" if s.t_first_ns is None else f"{s.t_first_ns * 1e-9:.6f}",
                         f"{s.span_s:.3f}", f"{s.rate_hz:.1f}", str(s.gaps), f"{s.max_gap_s:.4f}", str(dropped),
                         notes])
        widths = [max(len(r[i]) for r in [head] + rows) for i in range(len(head))]
        fmt = lambda r: "  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip()  # noqa: E731
        lines = []
        if self.source:
            lines.append(f"source: {self.source}")
        lines += [fmt(head), fmt(["-" * w for w in widths])] + [fmt(r) for r in rows]
        if self.common_interval_ns is not None:
            a, b = self.common_interval_ns
            lines.append(f"common interval: [{a * 1e-9:.6f}, {b * 1e-9:.6f}] s ({(b - a) * 1e-9:.3f} s)")
        lines.append("issues: none" if not self.issues else "issues:")
        lines += [f"  {i}" for i in self.issues]
        return "\n".join(lines)


def _periods(t: np.ndarray):
    if len(t) < 2:
        return np.zeros(0), 0.0
    dt = np.diff(t).astype(np.float64) * 1e-9
    return dt, float(np.median(dt))


def accel_rest_norm(accel: np.ndarray, window: int = 50, quiet_fraction: float = 0.2) -> float | None:
    """Median |a| over the ``quiet_fraction`` of ``window``-sample windows with the least accel variation.

    Unit-agnostic (does not trust the gyroscope units); None for fewer than ``window`` samples.
    """
    n = (len(accel) // window) * window
    if n == 0:
        return None
    a = np.asarray(accel[:n], np.float64).reshape(-1, window, 3)
    spread = a.std(axis=1).sum(axis=1)
    k = max(1, int(np.ceil(quiet_fraction * len(spread))))
    quiet = np.argsort(spread)[:k]
    return float(np.median(np.linalg.norm(a[quiet], axis=2)))


def _imu_unit_issues(name: str, accel: np.ndarray, gyro: np.ndarray, g: float, tol: float, out: list[Issue]):
    m = accel_rest_norm(accel)
    if m is not None:
        r = m / g
        if abs(r - 1.0) <= tol:
            if abs(r - 1.0) > 0.02:
                out.append(Issue("note", name, f"|a| at rest = {m:.3f} m/s^2 is {100 * (r - 1):+.1f}% off g="
                                                  f"{g}: accelerometer bias/scale error (estimated later)"))
        elif abs(m - 1.0) <= tol:
            out.append(Issue("error", name, f"|a| at rest = {m:.3f} (expected {g} m/s^2): looks like g units: "
                                            f"use SENSOR_IMU_G (SENSOR_IMU_DEG_G if the gyro is in deg/s)"))
        elif abs(m / (g * g) - 1.0) <= tol:
            out.append(Issue("error", name, f"|a| at rest = {m:.1f} = g^2: the values were already m/s^2 but were "
                                            f"scaled by g: use SENSOR_IMU (not a *_G type)"))
        else:
            out.append(Issue("error", name, f"|a| at rest = {m:.3f} m/s^2 is far from g={g}: wrong unit "
                                            f"convention or the IMU never rests"))
    if len(gyro):
        # values no MEMS IMU can output (> 200 g, > 2500 rad/s or deg/s): corrupted rows, not a unit convention
        wild = (np.linalg.norm(accel, axis=1) > _MAX_ACCEL) | (np.linalg.norm(gyro, axis=1) > _MAX_GYRO)
        if wild.any():
            k = int(np.argmax(wild))
            out.append(Issue("error", name, f"{int(wild.sum())} of {len(wild)} samples exceed any IMU's range "
                                            f"(|a| > {_MAX_ACCEL:g} m/s^2 or |gyro| > {_MAX_GYRO:g} rad/s), first at "
                                            f"sample {k}: corrupted values; fix or drop these rows"))
            if wild.mean() > 0.5:
                return m
        p99 = float(np.percentile(np.linalg.norm(gyro, axis=1), 99))
        if p99 > np.deg2rad(2000.0):
            out.append(Issue("error", name, f"|gyro| reaches {p99:.1f} rad/s (beyond +-2000 deg/s): looks like "
                                            f"deg/s: use SENSOR_IMU_DEG (or SENSOR_IMU_DEG_G / _DEG_G_NEG)"))
    return m


def validate_rig(rig, *, load_log: dict | None = None, gravity_norm: float = _G, gap_factor: float = 5.0,
                 event_gap_s: float = 0.1, accel_tolerance: float = 0.1, min_overlap: float = 0.5
                 ) -> ValidationReport:
    """Validate every stream of ``rig`` (a RigData); never raises, see ``ValidationReport.raise_on_error``.

    Args:
        load_log: {sensor: DropCounts or dict} of what the reader dropped; default ``rig.load_log`` if set.
        gravity_norm: g in m/s^2.
        gap_factor: an IMU / frame period longer than this times the median period is a gap.
        event_gap_s: an event stream silent for longer than this (seconds) has a gap.
        accel_tolerance: relative tolerance of |a| at rest vs g before the unit convention is questioned.
        min_overlap: warn when the common interval is shorter than this fraction of the shortest span.
    """
    log = load_log if load_log is not None else getattr(rig, "load_log", None) or {}
    sensors: list[SensorReport] = []
    issues: list[Issue] = []
    for kind in ("imus", "events", "frames", "detections"):
        for name, s in getattr(rig, kind).items():
            t = s.t_ns
            n = len(t)
            dt, med = _periods(t)
            span = float((t[-1] - t[0]) * 1e-9) if n > 1 else 0.0
            rate = (n - 1) / span if span > 0 else 0.0
            if kind == "events":
                gaps_mask = dt > event_gap_s
            else:
                gaps_mask = dt > gap_factor * med if med > 0 else np.zeros(len(dt), bool)
            d = log.get(name)
            dropped = d.as_dict() if hasattr(d, "as_dict") else dict(d or {})
            rep = SensorReport(name, kind.rstrip("s") if kind != "imus" else "imu", n,
                               int(t[0]) if n else None, int(t[-1]) if n else None, span, rate, med,
                               int(gaps_mask.sum()), float(dt.max()) if len(dt) else 0.0, dropped)
            if n == 0:
                issues.append(Issue("error", name, "no data"))
            if kind == "events":
                rep.extra = f"{s.width}x{s.height}"
                dup = int((dt == 0).sum())
                if dup:
                    rep.extra += f" same-stamp={dup}"
            if kind == "detections":
                rep.extra = f"{int(s.valid.sum())} points"
            if rep.gaps:
                issues.append(Issue("warning", name, f"{rep.gaps} gap(s), longest {rep.max_gap_s:.4f} s "
                                                     f"(median period {med:.6f} s)"))
            for key, what in (("non_increasing", "non-increasing / duplicate stamps skipped"),
                              ("out_of_bounds", "events outside the declared resolution dropped"),
                              ("non_finite", "NaN/Inf samples dropped"),
                              ("reordered", "events re-sorted (arrays overlapping in time)")):
                if dropped.get(key):
                    issues.append(Issue("warning", name, f"{dropped[key]} {what}"))
            if kind == "imus" and n:
                rep.accel_rest_norm = _imu_unit_issues(name, s.accel, s.gyro, gravity_norm, accel_tolerance,
                                                       issues)
            sensors.append(rep)
    spans = {s.name: (s.t_first_ns, s.t_last_ns) for s in sensors if s.count > 1}
    common = None
    if spans:
        a = max(v[0] for v in spans.values())
        b = min(v[1] for v in spans.values())
        if b <= a:
            desc = ", ".join(f"{k}: [{v[0] * 1e-9:.3f}, {v[1] * 1e-9:.3f}] s" for k, v in spans.items())
            issues.append(Issue("error", None, f"clock-domain mismatch: the sensor time spans do not overlap "
                                               f"({desc})"))
        else:
            common = (a, b)
            shortest = min(v[1] - v[0] for v in spans.values())
            if len(spans) > 1 and shortest > 0 and (b - a) < min_overlap * shortest:
                issues.append(Issue("warning", None, f"the common interval ({(b - a) * 1e-9:.3f} s) covers less "
                                                     f"than {100 * min_overlap:.0f}% of the shortest stream"))
    return ValidationReport(sensors, issues, common, getattr(rig, "source", None))
