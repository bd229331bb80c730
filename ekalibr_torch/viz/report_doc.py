"""report.html (one self-contained file: inline CSS, figures as base64 PNG) and report.pdf (matplotlib PdfPages,
as Kalibr's report-imucam.pdf): the parameter table with 1 sigma and, when the truth is known, the errors; the
verdicts (calib.verdicts); residual statistics; excitation and "what limits each estimate" tables; per camera the
reprojection scatter, error histogram and coverage; per IMU the residuals over time; the biases.

Every number of the parameter tables carries its full-precision value in a ``data-value`` attribute, so the
HTML can be checked against ekalibr_param.yaml by a parser.
"""
from __future__ import annotations

import base64
import html
import io
from pathlib import Path

import numpy as np

from ekalibr_torch.calib.report import _rotvec_deg, format_report, parameter_errors
from ekalibr_torch.calib.verdicts import coverage_cells, verdicts

_CSS = """body{font-family:sans-serif;margin:2em;max-width:1200px}table{border-collapse:collapse;margin:0.5em 0}
td,th{border:1px solid #ccc;padding:2px 6px;font-size:12px;text-align:right}th{background:#eee}
td.l,th.l{text-align:left}.OK{color:#1a7f37}.WARNING{color:#b35900;font-weight:bold}img{max-width:100%}
h2{border-bottom:1px solid #999}"""


def _camera_inputs(result, extras: dict, detections: dict):
    out = {}
    res = (extras or {}).get("residuals") or {}
    sig = (extras or {}).get("sigmas") or {}
    for n, c in result.cameras.items():
        r = res.get(f"reprojection {n}")
        det = (detections or {}).get(n)
        px = det.pixels[det.valid] if det is not None else None
        out[n] = (None if r is None else np.asarray(r[1]).reshape(-1, 2), px, c.width, c.height,
                  sig.get(f"reprojection {n}"))
    return out


def report_verdicts(result, detections: dict | None):
    cov = {}
    for n, c in result.cameras.items():
        det = (detections or {}).get(n)
        if det is not None and det.valid.any():
            cov[n] = coverage_cells(det.pixels[det.valid], c.width, c.height)
    return verdicts(result, cov)


def _num(v, prec: int) -> str:
    return f'<td data-value="{float(v)!r}">{float(v):+.{prec}f}</td>'


def _table(head: list[str], rows: list[str], cls: str = "") -> str:
    return (f'<table class="{cls}"><tr>' + "".join(f'<th class="l">{html.escape(h)}</th>' if i == 0 else
                                                   f"<th>{html.escape(h)}</th>" for i, h in enumerate(head))
            + "</tr>" + "".join(rows) + "</table>")


def _png_base64(fig) -> str:
    """The figure as a base64 PNG (80 dpi); the figure stays open."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=80)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _figure_png(fig) -> str:
    png = _png_base64(fig)
    _close(fig)
    return png


def _figures(result, extras: dict, detections: dict):
    """[(section id, title, Figure)] in report order."""
    from ekalibr_torch.viz.report_figures import bias_figure, camera_figure, imu_figure

    figs = []
    for n, (r, px, w, h, s) in _camera_inputs(result, extras, detections).items():
        figs.append((f"camera-{n}", f"camera {n}", camera_figure(n, r, px, w, h, s)))
    res = (extras or {}).get("residuals") or {}
    for n in result.imus:
        g, a = res.get(f"gyro {n}"), res.get(f"accel {n}")
        if g is not None or a is not None:
            figs.append((f"imu-{n}", f"IMU {n}", imu_figure(n, g, a, (extras or {}).get("sigmas"))))
    if result.imus:
        figs.append(("biases", "IMU biases", bias_figure(result.imus)))
    return figs


def report_html(result, truth=None, extras: dict | None = None, detections: dict | None = None) -> str:
    """The self-contained HTML report (figures as base64 PNG)."""
    figs = [(sid, title, _figure_png(fig)) for sid, title, fig in _figures(result, extras or {}, detections or {})]
    return _report_html(result, truth, report_verdicts(result, detections), figs, format_report(result, truth))


def _report_html(result, truth, vs, figure_pngs, text: str) -> str:
    """report.html from the verdicts ``vs``, [(section id, title, base64 PNG)] and the text report."""
    errs = parameter_errors(result, truth) if truth is not None else {}
    e = html.escape
    parts = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>ekalibr_torch calibration report</title>"
             f"<style>{_CSS}</style></head><body><h1>ekalibr_torch calibration report</h1>"]
    parts.append('<section id="verdicts"><h2>Verdicts</h2><ul>' + "".join(
        f'<li class="{v.level}"><b>{v.level}</b> {e(v.topic)}: {e(v.text)}</li>' for v in vs) + "</ul></section>")
    # extrinsics
    rows = []
    for name, x in result.extrinsics.items():
        if name == result.reference:
            continue
        rv = _rotvec_deg(x.R_br_sensor)
        cells = [f'<td class="l">{e(name)}</td>'] + [_num(v, 4) for v in rv] + [_num(v * 1e3, 3) for v in x.p_br_sensor]
        cells.append(_num(x.dt_sensor_to_br * 1e3, 4))
        std = (list(x.std_rot_deg) if x.std_rot_deg is not None else [np.nan] * 3) + \
              (list(x.std_p_mm) if x.std_p_mm is not None else [np.nan] * 3) + \
              [x.std_dt_ms if x.std_dt_ms is not None else np.nan]
        cells.append("<td>" + " / ".join("-" if not np.isfinite(s) else f"{s:.4g}" for s in std) + "</td>")
        er = errs.get(name, {})
        cells.append("<td>" + (f"{er['rot_deg']:.4f} deg, {er['p_mm']:.3f} mm, {er['dt_ms']:.4f} ms"
                               if "rot_deg" in er else "-") + "</td>")
        rows.append(f'<tr data-sensor="{e(name)}">' + "".join(cells) + "</tr>")
    parts.append(f'<section id="parameters"><h2>Parameters</h2><p>reference frame br = {e(result.reference)}; '
                 "R_br_sensor as a rotation vector [deg], p_br_sensor [mm], dt_sensor_to_br [ms] with t_br = t_sensor + dt; 1 sigma as "
                 "rx/ry/rz [deg] / px/py/pz [mm] / dt [ms]</p>" + _table(
                     ["sensor", "rx", "ry", "rz", "px", "py", "pz", "dt", "1 sigma", "error vs truth"], rows,
                     "extrinsics"))
    crow = []
    for name, c in result.cameras.items():
        cells = [f'<td class="l">{e(name)}</td><td class="l">{e(c.model)}</td>'] + [_num(v, 3) for v in c.intrinsics]
        cells.append("<td>" + ("-" if c.std_intrinsics is None else " / ".join(f"{s:.3g}" for s in c.std_intrinsics))
                     + "</td>")
        cells.append("<td>" + ", ".join(f"{d:+.5f}" for d in c.distortion) + "</td>")
        er = errs.get(name, {})
        cells.append("<td>" + (f"f {er['f_pct']:.3f} %, c {er['c_px']:.3f} px" if "f_pct" in er else "-") + "</td>")
        crow.append(f'<tr data-camera="{e(name)}">' + "".join(cells) + "</tr>")
    parts.append(_table(["camera", "model", "fx", "fy", "cx", "cy", "1 sigma", "distortion", "error vs truth"], crow,
                        "intrinsics"))
    irow = []
    not_est = (result.diagnostics or {}).get("not_estimated") or {}  # priors of an IMU-only rig (calib.multi_imu)
    for name, m in result.imus.items():
        ne = not_est.get(name, {})
        gb = '<td colspan="3">not estimated</td>' if "gyro_bias" in ne else "".join(_num(v, 5) for v in m.gyro_bias)
        ab = '<td colspan="3">not estimated</td>' if "accel_bias" in ne else "".join(_num(v, 4) for v in m.accel_bias)
        irow.append(f'<tr data-imu="{e(name)}"><td class="l">{e(name)}</td>' + gb + ab + "</tr>")
    if irow:
        parts.append(_table(["IMU", "bg x", "bg y", "bg z", "ba x", "ba y", "ba z"], irow, "biases"))
    if result.gravity_w is not None:
        prior = " (prior, not estimated)" if "gravity" in not_est else ""
        parts.append(f"<p>gravity in w{prior}: {', '.join(f'{g:+.4f}' for g in result.gravity_w)} m/s^2 "
                     f"(|g| = {np.linalg.norm(result.gravity_w):.4f})</p>")
    parts.append("</section>")
    if result.residual_stats:
        rr = [f'<tr><td class="l">{e(g)}</td><td>{int(s.get("count", 0))}</td><td>{s.get("rms", np.nan):.5g}</td>'
              f'<td>{s.get("normalised_rms", np.nan):.3f}</td><td>{s.get("noise_factor", 1.0):.3g}</td></tr>'
              for g, s in result.residual_stats.items()]
        parts.append('<section id="residuals"><h2>Residuals</h2>' + _table(
            ["group", "count", "rms", "normalised rms", "noise factor"], rr) + "</section>")
    diag = result.diagnostics or {}
    exc = diag.get("excitation") or {}
    if exc:
        er_ = [f'<tr><td class="l">{e(n)}</td><td>{x["duration_s"]:.1f}</td>'
               + "".join(f"<td>{v:.2f}</td>" for v in x["angular_rate_rms_rad_s"])
               + f'<td>{x["tilt_rms_deg"]:.1f}</td><td>{x["tilt_max_deg"]:.1f}</td></tr>' for n, x in exc.items()]
        parts.append('<section id="excitation"><h2>Excitation</h2>' + _table(
            ["IMU", "duration [s]", "rate RMS x [rad/s]", "y", "z", "tilt RMS [deg]", "tilt max [deg]"], er_)
            + "</section>")
    lim = diag.get("limits") or []
    if lim:
        lr = [f'<tr><td class="l">{e(d["parameter"])}</td><td>{np.linalg.norm(d["std"]):.4g} {e(d["unit"])}</td>'
              f'<td class="l">{e(str(d["limited_by"]))}</td><td>{float(d.get("correlation") or 0):.2f}</td>'
              f'<td>{np.linalg.norm(d["std_if_known"]):.4g} {e(d["unit"])}</td></tr>' for d in lim]
        parts.append('<section id="limits"><h2>What limits each estimate</h2>' + _table(
            ["parameter", "1 sigma", "limited by", "correlation", "1 sigma if that were known"], lr) + "</section>")
    for sid, title, png in figure_pngs:
        parts.append(f'<section id="{e(sid)}"><h2>{e(title)}</h2><img alt="{e(title)}" '
                     f'src="data:image/png;base64,{png}"></section>')
    parts.append('<section id="text"><h2>Text report</h2><pre>' + e(text) + "</pre></section>")
    parts.append("</body></html>\n")
    return "".join(parts)


def write_report_html(path, result, truth=None, extras=None, detections=None, overwrite: bool = False) -> Path:
    return write_reports(path, None, result, truth, extras, detections, overwrite)[0]


def write_report_pdf(path, result, truth=None, extras=None, detections=None, overwrite: bool = False) -> Path:
    """Text pages (verdicts + the text report) then the figures, one per page."""
    return write_reports(None, path, result, truth, extras, detections, overwrite)[1]


def write_reports(html_path, pdf_path, result, truth=None, extras=None, detections=None,
                  overwrite: bool = False) -> tuple[Path | None, Path | None]:
    """report.html and/or report.pdf (a path None: not written) from one build of the figures, verdicts and text
    report: each figure is drawn once into the HTML's PNG and once onto the PDF's page. Returns both paths."""
    from ekalibr_torch._atomic import atomic_write_bytes, atomic_write_text

    vs = report_verdicts(result, detections)
    text = format_report(result, truth)
    figs = _figures(result, extras or {}, detections or {})
    pngs = []
    pdf_buf, pdf = None, None
    if pdf_path is not None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from matplotlib.backends.backend_pdf import PdfPages

        pdf_buf = io.BytesIO()
        pdf = PdfPages(pdf_buf)
        lines = [str(v) for v in vs] + [""] + text.splitlines()
        per_page = 70
        for k in range(0, len(lines), per_page):
            page = plt.figure(figsize=(8.27, 11.69))
            page.text(0.04, 0.97, "\n".join(ln[:150] for ln in lines[k:k + per_page]), family="monospace",
                      fontsize=5.5, va="top")
            pdf.savefig(page)
            plt.close(page)
    try:
        for sid, title, fig in figs:
            if html_path is not None:
                pngs.append((sid, title, _png_base64(fig)))
            if pdf is not None:
                fig.suptitle(title, fontsize=10)  # (after the PNG: the HTML section has the title)
                pdf.savefig(fig)
            _close(fig)
    finally:
        if pdf is not None:
            pdf.close()
    out_html = None if html_path is None else atomic_write_text(html_path, _report_html(result, truth, vs, pngs, text),
                                                                overwrite)
    out_pdf = None if pdf_path is None else atomic_write_bytes(pdf_path, pdf_buf.getvalue(), overwrite)
    return out_html, out_pdf


def _close(fig) -> None:
    import matplotlib.pyplot as plt

    plt.close(fig)
