"""report.html / report.pdf of a short default-rig run (quiet): every section and figure is there, the images
are real PNGs, and the numbers of the parameter tables equal those of ekalibr_param.yaml; the console stays
quiet while app.log keeps everything; verdicts say what to do."""
import base64
import subprocess
import sys
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

from ekalibr_torch.calib.report import _rotvec_deg
from ekalibr_torch.calib.verdicts import coverage_cells, verdicts
from ekalibr_torch.data.result import CalibrationResult, CameraCalibration, Extrinsic, ImuCalibration
from ekalibr_torch.io.calib_files import read_ekalibr_param


class _Doc(HTMLParser):
    def __init__(self):
        super().__init__()
        self.sections, self.images, self.rows = [], {}, {}
        self._section, self._row = None, None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "section":
            self._section = a.get("id")
            self.sections.append(self._section)
        elif tag == "img":
            self.images[self._section] = a["src"]
        elif tag == "tr":
            key = next((f"{k}:{v}" for k, v in a.items() if k.startswith("data-")), None)
            self._row = key
            if key:
                self.rows[key] = []
        elif tag == "td" and self._row and "data-value" in a:
            self.rows[self._row].append(float(a["data-value"]))


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("report") / "run"
    cmd = [sys.executable, "-m", "ekalibr_torch.pipeline.app", f"hydra.run.dir={out}", "data.detections=truth",
           "data.intrinsics=truth", "data.duration_s=4", "stages.batch.stages=1", "output.rerun=false", "quiet=true",
           "output.exports=[vins]"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=out.parent)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    return out, proc


@pytest.mark.slow
def test_quiet_console_and_full_log(run):
    out, proc = run
    assert proc.stdout.strip() == ""
    log = (out / "app.log").read_text()
    assert "outputs written to" in log and "init: done" in log and "reference frame br" in log
    assert (out / "export" / "vins" / "vins_config.yaml").exists()


@pytest.mark.slow
def test_report_html_sections_images_and_numbers(run):
    out, _ = run
    doc = _Doc()
    doc.feed((out / "report.html").read_text())
    for sid in ("verdicts", "parameters", "residuals", "excitation", "limits", "camera-cam_left", "camera-cam_right",
                "imu-imu_left", "imu-imu_right", "biases", "text"):
        assert sid in doc.sections, sid
    for sid in ("camera-cam_left", "camera-cam_right", "imu-imu_left", "imu-imu_right", "biases"):
        png = base64.b64decode(doc.images[sid].split(",", 1)[1])
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000, sid
    res = read_ekalibr_param(out / "ekalibr_param.yaml")
    for name, e in res.extrinsics.items():
        if name == res.reference:
            continue
        want = np.r_[_rotvec_deg(e.R_br_sensor), e.p_br_sensor * 1e3, e.dt_sensor_to_br * 1e3]
        np.testing.assert_allclose(doc.rows[f"data-sensor:{name}"], want, rtol=1e-9, atol=1e-9)
    for name, c in res.cameras.items():
        np.testing.assert_allclose(doc.rows[f"data-camera:{name}"], c.intrinsics, rtol=1e-12)
    for name, m in res.imus.items():
        np.testing.assert_allclose(doc.rows[f"data-imu:{name}"], np.r_[m.gyro_bias, m.accel_bias], rtol=1e-12)
    pdf = (out / "report.pdf").read_bytes()
    assert pdf[:5] == b"%PDF-" and pdf.count(b"/Type /Page\n") + pdf.count(b"/Type /Page ") >= 6
    txt = (out / "report.txt").read_text()
    assert "verdicts" in txt and "np.float64" not in txt and "diagnostics" in txt


def test_verdicts_say_what_to_do():
    res = CalibrationResult("imu0", {"imu0": Extrinsic(), "cam0": Extrinsic()},
                            {"cam0": CameraCalibration(100, 100, [90, 90, 50, 50], [0, 0, 0, 0, 0])},
                            {"imu0": ImuCalibration()},
                            residual_stats={"gyro imu0": {"normalised_rms": 6.0}, "reprojection cam0":
                                            {"normalised_rms": 1.1}},
                            diagnostics={"excitation": {"imu0": {"duration_s": 60.0, "tilt_rms_deg": 20.0,
                                                                 "tilt_max_deg": 40.0,
                                                                 "angular_rate_rms_rad_s": [0.05, 0.9, 0.8]}}})
    rng = np.random.default_rng(0)
    px = rng.uniform(0, 100, (3000, 2))
    px = px[~((px[:, 0] >= 200 / 3) & (px[:, 1] < 100 / 3))]  # nothing in the top-right cell
    cells = coverage_cells(px, 100, 100)
    assert cells[0, 2] == 0 and cells.sum() == pytest.approx(1.0)
    text = [str(v) for v in verdicts(res, {"cam0": cells})]
    assert any(t.startswith("WARNING gyro imu0") and "noise density" in t for t in text)
    assert any(t.startswith("OK      reprojection cam0") for t in text)
    assert any("rotate more about the x axis" in t for t in text)
    assert any("top-right" in t and t.startswith("WARNING coverage cam0") for t in text)


def test_html_and_pdf_share_one_build_of_the_figures(tmp_path, monkeypatch):
    """write_reports draws each figure once for both documents; the HTML equals report_html's, the PDF has the
    text page(s) and one page per figure."""
    import ekalibr_torch.viz.report_figures as figs_mod
    from ekalibr_torch.viz.report_doc import report_html, write_reports

    rng = np.random.default_rng(1)
    res = CalibrationResult("imu0", {"imu0": Extrinsic(), "cam0": Extrinsic()},
                            {"cam0": CameraCalibration(100, 80, [90, 90, 50, 40], [0, 0, 0, 0, 0])},
                            {"imu0": ImuCalibration()})
    t_ns = np.arange(200) * 5_000_000
    extras = {"residuals": {"reprojection cam0": (None, rng.normal(0, 0.2, (500, 2))),
                            "gyro imu0": (t_ns, rng.normal(0, 1e-3, (200, 3))),
                            "accel imu0": (t_ns, rng.normal(0, 1e-2, (200, 3)))},
              "sigmas": {"reprojection cam0": 0.2}}
    calls = []
    for name in ("camera_figure", "imu_figure", "bias_figure"):
        fn = getattr(figs_mod, name)
        monkeypatch.setattr(figs_mod, name, lambda *a, _fn=fn, _n=name, **k: calls.append(_n) or _fn(*a, **k))
    h, p = write_reports(tmp_path / "r.html", tmp_path / "r.pdf", res, None, extras, None)
    assert sorted(calls) == ["bias_figure", "camera_figure", "imu_figure"]
    assert h.read_text() == report_html(res, None, extras, None)
    pdf = p.read_bytes()
    assert pdf[:5] == b"%PDF-" and pdf.count(b"/Type /Page\n") + pdf.count(b"/Type /Page ") == 1 + 3
