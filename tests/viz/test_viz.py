"""The rerun recording holds the expected entities; residual plots are written as PNG."""
import numpy as np
import pytest
import torch

from ekalibr_torch.data import CalibrationBoard, GridDetections
from ekalibr_torch.data.result import CalibrationResult, CameraCalibration, Extrinsic, ImuCalibration
from ekalibr_torch.lie import so3_exp
from ekalibr_torch.spline import RnSpline, SO3Spline
from ekalibr_torch.viz import log_calibration, plot_residuals


@pytest.fixture
def scene():
    res = CalibrationResult("imu0", {"imu0": Extrinsic(), "cam0": Extrinsic(so3_exp(torch.tensor([1.0, 0, 0], dtype=torch.float64)).numpy(), [0.1, 0, 0])},
                            {"cam0": CameraCalibration(346, 260, [300, 300, 173, 130], [0, 0, 0, 0, 0])},
                            {"imu0": ImuCalibration()}, gravity_w=[0, 0, -9.81])
    gen = torch.Generator().manual_seed(0)
    so3 = SO3Spline(so3_exp(0.1 * torch.randn(30, 3, dtype=torch.float64, generator=gen)), 0, 50_000_000)
    pos = RnSpline(torch.randn(30, 3, dtype=torch.float64, generator=gen), 0, 50_000_000)
    board = CalibrationBoard()
    det = GridDetections(np.array([100_000_000, 200_000_000]), np.random.default_rng(0).uniform(0, 300, (2, 44, 2)),
                         np.ones((2, 44), bool), board.points(), 346, 260, "cam0")
    return res, so3, pos, board, det


def test_rerun_recording_contains_entities(scene, tmp_path):
    res, so3, pos, board, det = scene
    t = np.arange(0, 1_000_000_000, 10_000_000)
    path = log_calibration(tmp_path / "calib.rrd", res, so3, pos, board.points(), {"cam0": det},
                           {"gyro imu0": (t, np.random.default_rng(1).normal(size=(len(t), 3)))})
    assert path.exists() and path.stat().st_size > 1000
    import shutil
    import subprocess

    exe = shutil.which("rerun")
    if exe is None:
        pytest.skip("the rerun CLI (shipped with rerun-sdk) is not on PATH; cannot decode the .rrd")
    out = subprocess.run([exe, "rrd", "print", str(path)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    ver = subprocess.run([exe, "rrd", "verify", str(path)], capture_output=True, text=True, timeout=60)
    assert ver.returncode == 0, ver.stderr
    text = out.stdout
    for expected in ["/world/board", "/world/gravity", "/world/trajectory", "/world/br", "/world/br/cam0",
                     "/cams/cam0/detections", "/residuals/gyro_imu0"]:
        assert expected in text, expected


def test_residual_plot_png(tmp_path):
    t = np.arange(0, 1_000_000_000, 10_000_000)
    p = plot_residuals(tmp_path / "r.png", {"gyro": (t, np.random.default_rng(0).normal(size=(len(t), 3)) * 0.01)},
                       {"gyro": 0.01})
    assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
