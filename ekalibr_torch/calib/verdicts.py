"""Verdict lines for the report: OK, or WARNING with the reason and what to do about it.

Each check reads numbers the calibration already produced (normalised residual RMS, excitation, what limits
each estimate, the batch's health warnings, and the detections' coverage of each image) and states a plain
next step: more rotation about an axis, a longer recording, a noise model that is far off, too few views in a
part of an image. Thresholds are rules of thumb and are named here once.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

NOISE_RATIO_RANGE = (0.5, 2.0)   # normalised residual RMS outside this: the configured noise is far off
MIN_AXIS_RATE_RAD_S = 0.2       # angular-rate RMS per axis below this: rotate more about that axis
MIN_TILT_DEG = 5.0               # gravity-direction spread below this: accelerometer biases vs gravity weak
MIN_DURATION_S = 20.0            # shorter recordings: calibrate with a longer one
MAX_CORRELATION = 0.99           # a canonical correlation above this: the estimate is nearly unobservable alone
COVERAGE_GRID = 3                # image split into COVERAGE_GRID^2 cells for the coverage check
MIN_CELL_FRACTION = 0.02         # a cell holding less than this fraction of the points is "too few views"


@dataclass
class Verdict:
    """level: "OK" or "WARNING"; topic: what it is about; text: the finding and, for a warning, what to do."""

    level: str
    topic: str
    text: str

    def __str__(self) -> str:
        return f"{self.level:<7} {self.topic}: {self.text}"


def coverage_cells(pixels: np.ndarray, width: int, height: int, n: int = COVERAGE_GRID) -> np.ndarray:
    """(n, n) fraction of the points in each image cell (row = v, column = u). pixels: (M, 2) u, v."""
    p = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    counts = np.zeros((n, n))
    if len(p):
        iu = np.clip((p[:, 0] / width * n).astype(int), 0, n - 1)
        iv = np.clip((p[:, 1] / height * n).astype(int), 0, n - 1)
        np.add.at(counts, (iv, iu), 1)
        counts /= len(p)
    return counts


def _cell_name(i: int, j: int, n: int) -> str:
    rows = {0: "top", n - 1: "bottom"}
    cols = {0: "left", n - 1: "right"}
    r, c = rows.get(i, "middle"), cols.get(j, "centre")
    return "centre" if (r, c) == ("middle", "centre") else f"{r}-{c}"


def verdicts(result, coverage: dict | None = None) -> list[Verdict]:
    """All verdicts of a CalibrationResult. coverage: camera -> (n, n) fractions from :func:`coverage_cells`."""
    out: list[Verdict] = []
    diag = result.diagnostics or {}
    for w in diag.get("warnings", []):
        out.append(Verdict("WARNING", "batch", str(w)))
    lo, hi = NOISE_RATIO_RANGE
    for group, st in (result.residual_stats or {}).items():
        if "regularisation" in group:
            continue
        r = float(st.get("normalised_rms", float("nan")))
        ratio = r  # normalised_rms is in units of the configured noise sigma
        if not np.isfinite(ratio):
            continue
        if lo <= ratio <= hi:
            out.append(Verdict("OK", group, f"residual RMS {ratio:.2f} sigma of the configured noise"))
        else:
            what = ("the IMU noise density" if group.split()[0] in ("gyro", "accel")
                    else "stages.batch.camera_sigma_px")
            out.append(Verdict("WARNING", group, f"residual RMS is {ratio:.2f} x the configured noise: the noise "
                               f"model is far off; set {what} about {ratio:.2g} x its value (or check the data)"))
    for name, e in (diag.get("excitation") or {}).items():
        rate = np.asarray(e["angular_rate_rms_rad_s"], dtype=float)
        weak = [ax for ax, v in zip("xyz", rate) if v < MIN_AXIS_RATE_RAD_S]
        if weak:
            out.append(Verdict("WARNING", f"excitation {name}", f"angular rate RMS {np.round(rate, 2).tolist()} rad/s: "
                               f"rotate more about the {'/'.join(weak)} axis (> {MIN_AXIS_RATE_RAD_S} rad/s RMS)"))
        else:
            out.append(Verdict("OK", f"excitation {name}", f"angular rate RMS {np.round(rate, 2).tolist()} rad/s"))
        if float(e["tilt_rms_deg"]) < MIN_TILT_DEG:
            out.append(Verdict("WARNING", f"excitation {name}", f"tilt RMS {float(e['tilt_rms_deg']):.1f} deg: tilt "
                               "the rig more (accelerometer biases and gravity are hard to separate)"))
        if float(e["duration_s"]) < MIN_DURATION_S:
            out.append(Verdict("WARNING", f"duration {name}", f"{float(e['duration_s']):.0f} s of data: record a "
                               f"longer sequence (>= {MIN_DURATION_S:.0f} s) for tighter estimates"))
    for d in diag.get("limits") or []:
        # the same kind of parameter of two cameras (p_br_cj of both) moves together through the shared board
        # trajectory: their relative value is still determined, so that correlation is no verdict
        same_kind = str(d.get("limited_by") or "").split(" ")[0] == str(d["parameter"]).split(" ")[0]
        if d.get("limited_by") and not same_kind and float(d.get("correlation", 0.0)) > MAX_CORRELATION:
            out.append(Verdict("WARNING", str(d["parameter"]), f"{float(d['correlation']):.3f} correlated with "
                               f"{d['limited_by']}: nearly unobservable on its own; excite the motion that separates "
                               "them or fix one with a prior"))
    for cam, cells in (coverage or {}).items():
        n = cells.shape[0]
        empty = [_cell_name(i, j, n) for i in range(n) for j in range(n) if cells[i, j] < MIN_CELL_FRACTION]
        if empty:
            out.append(Verdict("WARNING", f"coverage {cam}", f"too few views in the {', '.join(empty)} part(s) of "
                               "the image: move the board there (distortion is poorly constrained where no point is)"))
        else:
            out.append(Verdict("OK", f"coverage {cam}", f"every {n}x{n} image cell holds >= "
                               f"{100 * MIN_CELL_FRACTION:.0f} % of the points"))
    return out
