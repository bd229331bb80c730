"""Repeatability statistics: known spreads are recovered; the script reads run directories."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from ekalibr_torch.calib.repeatability import mean_rotation, repeatability
from ekalibr_torch.data.result import CalibrationResult, CameraCalibration, Extrinsic, ImuCalibration
from ekalibr_torch.io.calib_files import write_ekalibr_param
from ekalibr_torch.lie import so3_exp

ROOT = Path(__file__).resolve().parents[2]


def _results(k=40, seed=0):
    rng = np.random.default_rng(seed)
    r0 = so3_exp(torch.tensor([0.3, -0.2, 1.0], dtype=torch.float64)).numpy()
    out = []
    for _ in range(k):
        dr = so3_exp(torch.as_tensor(rng.normal(scale=np.radians(0.1), size=3))).numpy()
        out.append(CalibrationResult("imu", {"imu": Extrinsic(), "cam": Extrinsic(r0 @ dr, [0.1, 0.2, 0.3] + rng.normal(scale=0.001, size=3),
                                                                                 0.01 + rng.normal(scale=1e-4))},
                                     {"cam": CameraCalibration(346, 260, [300, 301, 170, 130] + rng.normal(scale=0.5, size=4), [0] * 5)},
                                     {"imu": ImuCalibration()}, [0, 0, -9.81]))
    return out, r0


def test_statistics_recover_known_spread():
    res, r0 = _results(400)
    st = repeatability(res)
    e = st["extrinsics"]["cam"]
    # rotation-vector deviation with 0.1 deg per axis: RMS norm = 0.1 * sqrt(3) deg
    assert abs(e["rot_std_deg"] - 0.1 * np.sqrt(3)) < 0.02
    np.testing.assert_allclose(e["p_std_cm"], [0.1] * 3, rtol=0.15)
    assert abs(e["dt_std_ms"] - 0.1) < 0.015
    np.testing.assert_allclose(st["cameras"]["cam"]["intrinsics_std"], [0.5] * 4, rtol=0.15)
    rm = mean_rotation(np.stack([r.extrinsics["cam"].R_br_sensor for r in res]))
    ang = np.degrees(np.arccos(np.clip((np.trace(rm.T @ r0) - 1) / 2, -1, 1)))
    assert ang < 0.02


@pytest.mark.slow
def test_script_over_run_directories(tmp_path):
    res, _ = _results(3)
    dirs = []
    for i, r in enumerate(res):
        d = tmp_path / f"run{i}"
        write_ekalibr_param(r, d / "ekalibr_param.yaml")
        dirs.append(str(d))
    out = subprocess.run([sys.executable, str(ROOT / "scripts" / "evaluate_repeatability.py"), *dirs],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    stats = json.loads(out.stdout.strip().splitlines()[-1])
    assert stats["runs"] == 3 and "cam" in stats["extrinsics"]
    bad = subprocess.run([sys.executable, str(ROOT / "scripts" / "evaluate_repeatability.py"), str(tmp_path / "nope")],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "nope" in bad.stderr
