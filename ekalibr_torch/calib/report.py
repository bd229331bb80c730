"""Human-readable calibration report: parameter table with standard deviations (and errors against a
known truth when there is one), residual statistics in sigma units, diagnostics."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ekalibr_torch.calib.observability import format_limits
from ekalibr_torch.data.result import CalibrationResult
from ekalibr_torch.calib.unobservable import format_verdicts
from ekalibr_torch.lie import so3_log


def _rotvec_deg(r: np.ndarray) -> np.ndarray:
    return so3_log(torch.as_tensor(r, dtype=torch.float64)).numpy() * 180.0 / np.pi


def _angle_deg(r_a: np.ndarray, r_b: np.ndarray) -> float:
    return float(np.linalg.norm(_rotvec_deg(r_a.T @ r_b)))


def parameter_errors(result: CalibrationResult, truth: CalibrationResult) -> dict:
    """Per sensor: rotation error (deg), translation error (mm), offset error (ms); plus gravity (deg)."""
    out = {}
    for name, e in result.extrinsics.items():
        if name not in truth.extrinsics or name == result.reference:
            continue
        t = truth.extrinsics[name]
        out[name] = {"rot_deg": _angle_deg(e.R_br_sensor, t.R_br_sensor),
                     "p_mm": float(np.linalg.norm(e.p_br_sensor - t.p_br_sensor) * 1e3),
                     "dt_ms": float(abs(e.dt_sensor_to_br - t.dt_sensor_to_br) * 1e3)}
    if result.gravity_w is not None and truth.gravity_w is not None:
        g, gt = result.gravity_w, truth.gravity_w
        c = float(np.dot(g, gt) / (np.linalg.norm(g) * np.linalg.norm(gt)))
        out["gravity_deg"] = float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))
    for name, cam in result.cameras.items():
        if name in truth.cameras:
            tc = truth.cameras[name]
            out.setdefault(name, {})
            out[name]["f_pct"] = float(np.max(np.abs(cam.intrinsics[:2] / tc.intrinsics[:2] - 1)) * 100)
            out[name]["c_px"] = float(np.max(np.abs(cam.intrinsics[2:] - tc.intrinsics[2:])))
    return out


def _fmt3(v, scale=1.0, prec=3) -> str:
    return "[" + ", ".join(f"{x * scale:+.{prec}f}" for x in np.asarray(v).reshape(-1)) + "]"


def format_parameter_table(result: CalibrationResult, truth: CalibrationResult | None = None) -> str:
    """A fixed-width table: rotation vector (deg), translation (mm), time offset (ms) with 1-sigma, errors."""
    errs = parameter_errors(result, truth) if truth is not None else {}
    lines = [f"reference frame br = {result.reference!r}; R_br_sensor as rotation vector [deg], p_br_sensor [mm], "
             f"dt_sensor_to_br [ms] (t_br = t_sensor + dt)"]
    hdr = f"{'sensor':<18} {'rotation [deg]':<30} {'p [mm]':<30} {'dt [ms]':>9}"
    lines += [hdr, "-" * len(hdr)]
    for name, e in result.extrinsics.items():
        if name == result.reference:
            continue
        lines.append(f"{name:<18} {_fmt3(_rotvec_deg(e.R_br_sensor)):<30} {_fmt3(e.p_br_sensor, 1e3, 2):<30} {e.dt_sensor_to_br * 1e3:+9.3f}")
        if e.std_rot_deg is not None or e.std_p_mm is not None or e.std_dt_ms is not None:
            s_r = _fmt3(e.std_rot_deg, 1.0, 4) if e.std_rot_deg is not None else "-"
            s_p = _fmt3(e.std_p_mm, 1.0, 3) if e.std_p_mm is not None else "-"
            s_t = f"{e.std_dt_ms:9.4f}" if e.std_dt_ms is not None else "        -"
            lines.append(f"{'  ± 1 sigma':<18} {s_r:<30} {s_p:<30} {s_t}")
        if name in errs and "rot_deg" in errs[name]:
            er = errs[name]
            lines.append(f"{'  error vs truth':<18} {er['rot_deg']:<30.4f} {er['p_mm']:<30.3f} {er['dt_ms']:9.4f}")
    if result.gravity_w is not None:
        g = result.gravity_w
        sg = (result.diagnostics or {}).get("gravity_std_deg")
        prior = " (prior, not estimated)" if "gravity" in ((result.diagnostics or {}).get("not_estimated") or {}) else ""
        lines.append(f"gravity in w [m/s^2]{prior}: {_fmt3(g, 1.0, 4)} (|g| = {np.linalg.norm(g):.4f})"
                     + (f", direction 1 sigma {float(np.linalg.norm(sg)):.4f} deg" if sg is not None else "")
                     + (f", direction error vs truth {errs['gravity_deg']:.4f} deg" if "gravity_deg" in errs else ""))
    for name, cam in result.cameras.items():
        std = f" ± {_fmt3(cam.std_intrinsics, 1.0, 3)}" if cam.std_intrinsics is not None else ""
        err = ""
        if name in errs and "f_pct" in errs[name]:
            err = f"; error vs truth: f {errs[name]['f_pct']:.3f} %, c {errs[name]['c_px']:.3f} px"
        lines.append(f"camera {name} ({cam.model}, {cam.width}x{cam.height}): fx, fy, cx, cy = "
                     f"{_fmt3(cam.intrinsics, 1.0, 3)}{std}, dist = {_fmt3(cam.distortion, 1.0, 5)}{err}")
    not_est = (result.diagnostics or {}).get("not_estimated", {})
    for name, imu in result.imus.items():
        ne = not_est.get(name, {})
        gb = "not estimated" if "gyro_bias" in ne else f"{_fmt3(imu.gyro_bias, 1.0, 5)} rad/s"
        ab = "not estimated" if "accel_bias" in ne else f"{_fmt3(imu.accel_bias, 1.0, 4)} m/s^2"
        why = f" ({'; '.join(sorted(set(ne.values())))})" if ne else ""
        lines.append(f"imu {name}: gyro bias {gb}, accel bias {ab}{why}")
    return "\n".join(lines)


def format_covariance(cov: dict, factor: float = 2.0) -> list[str]:
    """Report lines of the batch covariance diagnostics: the method and, per parameter whose reported std dev
    differs from the inverse-Hessian one by more than ``factor``, both std devs' ratio."""
    if cov.get("method") != "hac":
        return ["std devs: inverse Gauss-Newton Hessian (stages.batch.covariance=hessian)"]
    lines = [f"std devs: HAC sandwich (residual scores in {cov.get('n_bins')} time bins of {cov.get('bin_s')} s, "
             f"Newey-West over {cov.get('bandwidth_s')} s; accounts for time-correlated residuals and model error, "
             "never below the inverse Hessian)"]
    big = {k: max(v) for k, v in (cov.get("std_ratio_to_hessian") or {}).items() if v and max(v) > factor}
    if big:
        lines.append(f"  reported std / inverse-Hessian std, where more than {factor:g}x (the plain inverse Hessian "
                     "would understate these):")
        lines += [f"    {k:<26} x{v:.3g}" for k, v in sorted(big.items(), key=lambda kv: -kv[1])]
    else:
        lines.append(f"  within {factor:g}x of the inverse-Hessian std devs for every parameter")
    return lines


def format_report(result: CalibrationResult, truth: CalibrationResult | None = None) -> str:
    parts = ["ekalibr_torch calibration report", "=" * 32, ""]
    from ekalibr_torch.calib.verdicts import verdicts

    unobs = (result.diagnostics or {}).get("unobservable") or []
    if unobs:
        parts += format_verdicts(unobs) + [""]
    vs = verdicts(result)
    if vs:  # OK / WARNING with the reason and what to do (batch health warnings included)
        parts += ["verdicts"] + [f"  {v}" for v in vs] + [""]
    parts += [format_parameter_table(result, truth), ""]
    cov = (result.diagnostics or {}).get("covariance")
    if cov:
        parts += format_covariance(cov) + [""]
    if result.residual_stats:
        parts.append("residuals (rms in rad/s, m/s^2, px; normalised = in units of the configured noise sigma, ~1 means "
                     "the noise model fits; noise factor = the batch's re-estimation of that sigma, used for the std devs)")
        parts.append(f"{'group':<28} {'count':>8} {'rms':>12} {'normalised rms':>15} {'noise factor':>13}")
        for g, st in result.residual_stats.items():
            parts.append(f"{g:<28} {int(st.get('count', 0)):>8d} {st.get('rms', float('nan')):>12.5g} "
                         f"{st.get('normalised_rms', float('nan')):>15.3f} {st.get('noise_factor', 1.0):>13.3g}")
        parts.append("")
    diag = dict(result.diagnostics or {})
    limits, excitation = diag.pop("limits", None), diag.pop("excitation", None)
    diag.pop("unobservable", None), diag.pop("covariance", None)
    if limits or excitation:
        parts += format_limits(limits or [], excitation) + [""]
    diag.pop("warnings", None)  # shown as verdicts
    if diag:
        parts.append("diagnostics")
        parts += format_diagnostics(diag, indent="  ")
    return "\n".join(parts) + "\n"


def _value(v) -> str:
    """A diagnostic value as text: numbers to 4-5 significant digits, numpy scalars as plain numbers."""
    if isinstance(v, (bool, np.bool_)):
        return str(bool(v)).lower()
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return f"{float(v):.5g}"
    if isinstance(v, np.ndarray):
        v = v.tolist()
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k}: {_value(x)}" for k, x in v.items()) + "}"
    if isinstance(v, (list, tuple)):
        if len(v) > 8 and all(isinstance(x, (int, float, np.number)) for x in v):
            return "[" + ", ".join(_value(x) for x in v[:8]) + f", ... ({len(v)} values)]"
        return "[" + ", ".join(_value(x) for x in v) + "]"
    return str(v)


def format_diagnostics(diag: dict, indent: str = "") -> list[str]:
    """Diagnostics as readable lines: nested mappings as indented key: value blocks, lists of records (same
    keys) as small tables, numbers rounded (no numpy reprs)."""
    lines = []
    for k, v in diag.items():
        if isinstance(v, dict) and v:
            if all(isinstance(x, dict) for x in v.values()) and len({tuple(x) for x in v.values()}) == 1:
                cols = list(next(iter(v.values())))
                lines += _records_table(k, [{"": name, **x} for name, x in v.items()], [""] + cols, indent)
            else:
                lines.append(f"{indent}{k}:")
                lines += format_diagnostics(v, indent + "  ")
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v) and len({tuple(x) for x in v}) == 1:
            lines += _records_table(k, v, list(v[0]), indent)
        else:
            lines.append(f"{indent}{k}: {_value(v)}")
    return lines


def _records_table(title: str, records: list[dict], cols: list[str], indent: str) -> list[str]:
    cells = [[_value(r.get(c, "")) for c in cols] for r in records]
    widths = [max(len(str(c)), *(len(row[i]) for row in cells)) for i, c in enumerate(cols)]
    fmt = lambda row: indent + "  " + "  ".join(str(x).ljust(w) for x, w in zip(row, widths)).rstrip()  # noqa: E731
    return [f"{indent}{title}:", fmt(cols), fmt(["-" * w for w in widths])] + [fmt(r) for r in cells]


def write_report(result: CalibrationResult, path, truth: CalibrationResult | None = None,
                 overwrite: bool = False) -> Path:
    from ekalibr_torch._atomic import atomic_write_text

    return atomic_write_text(path, format_report(result, truth), overwrite)
