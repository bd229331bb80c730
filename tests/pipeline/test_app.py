"""The `ekalibr-torch` Hydra app end to end on a short simulated rig: outputs exist, are parseable, never
overwrite, the recovered extrinsics are close to the truth, and bad configs fail with one readable line."""
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from ekalibr_torch.io.calib_files import read_ekalibr_param

ROOT = Path(__file__).resolve().parents[2]


def _run(tmp_path, *overrides, name="run", sim=True):
    out = tmp_path / name
    base = ["data.duration_s=6"] if sim else []
    cmd = [sys.executable, "-m", "ekalibr_torch.pipeline.app", f"hydra.run.dir={out}", *base,
           "stages.batch.stages=1", "output.rerun=false", *overrides]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    return proc, out


@pytest.mark.slow
def test_default_simulated_rig_end_to_end(tmp_path):
    proc, out = _run(tmp_path)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    for f in ("ekalibr_param.yaml", "camchain-imucam.yaml", "imu.yaml", "report.txt", "residuals.png",
              "stages/init/ekalibr_param.yaml", "stages/init/so3_spline.npz", "stages/batch/ekalibr_param.yaml"):
        assert (out / f).exists(), f
    assert "error vs truth" in proc.stdout
    res = read_ekalibr_param(out / "ekalibr_param.yaml")
    truth = {"cam_left": [0.8, -1.1, 0.5], "cam_right": [-1.2, 2.4, -0.7]}  # default_scenario, degrees
    from ekalibr_torch.lie import so3_log
    import torch

    for cam, rv in truth.items():
        est = so3_log(torch.as_tensor(res.extrinsics[cam].R_br_sensor)).numpy() * 180 / np.pi
        assert np.abs(est - np.array(rv)).max() < 0.5, (cam, est)
    chain = yaml.safe_load((out / "camchain-imucam.yaml").read_text())
    assert set(chain) == {"cam0", "cam1"} and "T_cam_imu" in chain["cam0"]
    # resuming the batch from this run's init reproduces a run directory of its own
    proc2, out2 = _run(tmp_path, "stages.run=[batch]", f"resume_from={out}", name="resumed")
    assert proc2.returncode == 0, proc2.stdout[-3000:] + proc2.stderr[-3000:]
    assert (out2 / "ekalibr_param.yaml").exists()


@pytest.mark.slow
def test_bad_config_gives_one_readable_error(tmp_path):
    proc, _ = _run(tmp_path, "stages.run=[bogus]", name="bad")
    assert proc.returncode == 2
    assert "unknown stage" in proc.stderr and "Traceback" not in proc.stderr
    proc, _ = _run(tmp_path, "stages.run=[batch]", name="bad2")
    assert proc.returncode == 2 and "resume_from" in proc.stderr


def test_detections_source_missing_folder(tmp_path):
    proc, _ = _run(tmp_path, "data=detections", f"data.path={tmp_path / 'nope'}", name="bad3", sim=False)
    assert proc.returncode == 2 and "is not a folder" in proc.stderr


def test_intrinsics_outputs_round_trip(tmp_path):
    """The intrinsics stage's per-camera sensor.yaml reads back (data.intrinsics=file) to the same camera,
    and its stage file serves resume_from."""
    from ekalibr_torch.pipeline.data_sources import _camera_from_sensor_yaml
    from ekalibr_torch.pipeline.runner import _write_intrinsics
    from ekalibr_torch.sensors import PinholeRadtan

    cam = PinholeRadtan(346, 260, 301.2, 300.4, 175.3, 128.1, dist=(-0.32, 0.11, 4e-4, -3e-4, 7e-4))
    _write_intrinsics(tmp_path, {"cam_left": cam})
    back = _camera_from_sensor_yaml(tmp_path / "intrinsics" / "cam_left_sensor.yaml")
    np.testing.assert_allclose(back.intrinsics.detach().numpy(), cam.intrinsics.detach().numpy(), rtol=1e-10)
    np.testing.assert_allclose(back.distortion.detach().numpy(), cam.distortion.detach().numpy(), rtol=1e-9)
    res = read_ekalibr_param(tmp_path / "stages" / "intrinsics" / "ekalibr_param.yaml")
    np.testing.assert_allclose(res.cameras["cam_left"].intrinsics, [301.2, 300.4, 175.3, 128.1], rtol=1e-10)
