"""`ekalibr-torch ... stages.frontend.mode=blinking` on a small simulated blinking board: intrinsics close to the
truth, view images and summary written, an unknown mode refused with one readable line."""
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from ekalibr_torch.io.calib_files import read_ekalibr_param

SCENARIO = """kind: blinking
name: tiny_blinking
camera: {name: cam0, width: 160, height: 120, fx: 140.0, fy: 139.0, cx: 80.7, cy: 59.2, dist: [-0.2, 0.05, 0, 0, 0]}
board: {type: chessboard, cols: 7, rows: 5, spacing: 0.03}
views: 16
periods_per_view: 2
blink_hz: 12.0
distance_m: 0.35
max_tilt_deg: 35.0
"""


def _run(tmp_path, *overrides):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "ekalibr_torch.pipeline.app", f"hydra.run.dir={out}", "output.rerun=false",
           *overrides]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=tmp_path), out


@pytest.mark.slow
def test_blinking_mode_intrinsics_from_simulated_events(tmp_path):
    (tmp_path / "blink.yaml").write_text(SCENARIO)
    proc, out = _run(tmp_path, f"data.scenario={tmp_path / 'blink.yaml'}", "stages.frontend.mode=blinking")
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    summary = yaml.safe_load((out / "stages" / "frontend" / "summary.yaml").read_text())["cam0"]
    assert summary["mode"] == "blinking" and summary["still_segments"] == 16 and summary["views"] >= 14
    assert abs(summary["blink_period_ms"] - 1000 / 12) < 1.0
    assert len(list((out / "stages" / "frontend" / "cam0_views").glob("view_*.png"))) == 16
    cam = read_ekalibr_param(out / "ekalibr_param.yaml").cameras["cam0"]
    truth = np.array([140.0, 139.0, 80.7, 59.2])
    err = np.asarray(cam.intrinsics) - truth
    import re

    hit = re.search(r"intrinsics cam0[^\n]*?1 sigma (\[[^\]]+\])", proc.stdout)
    assert hit, proc.stdout[-2000:]
    std = np.array(yaml.safe_load(hit.group(1)))  # the intrinsics stage's std devs
    assert np.all(np.abs(err[:2]) / truth[:2] < 0.01), err
    # the principal point of 16 views of a 160 x 120 sensor is only known to ~0.5-1 px: within 4 reported sigma
    assert np.all(std > 0) and np.all(np.abs(err) < 4 * std), (err, std)


@pytest.mark.slow
def test_unknown_frontend_mode_is_refused(tmp_path):
    (tmp_path / "blink.yaml").write_text(SCENARIO.replace("views: 16", "views: 2"))
    proc, _ = _run(tmp_path, f"data.scenario={tmp_path / 'blink.yaml'}", "stages.frontend.mode=flashing")
    assert proc.returncode == 2 and "stages.frontend.mode" in proc.stderr
