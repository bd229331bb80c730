"""Fleet outputs: run/sweep directories are found and read, and summarise_runs' statistics are the sample ones."""
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from ekalibr_torch.calib.runs import find_runs, load_run
from ekalibr_torch.data.result import CalibrationResult, Extrinsic, ImuCalibration
from ekalibr_torch.errors import InvalidValueError
from ekalibr_torch.io.calib_files import write_ekalibr_param
from ekalibr_torch.lie import so3_exp

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "scripts"))
import summarise_runs  # noqa: E402


def _sweep(tmp_path: Path, n: int = 3) -> tuple[Path, np.ndarray, np.ndarray]:
    import torch

    rng = np.random.default_rng(0)
    p = np.array([0.06, 0.004, -0.003]) + 1e-3 * rng.standard_normal((n, 3))
    dt = 0.004 + 1e-5 * rng.standard_normal(n)
    for k in range(n):
        d = tmp_path / "sweep" / str(k)
        (d / ".hydra").mkdir(parents=True)
        R = so3_exp(torch.tensor([0.1, -0.2, 0.05 + 1e-3 * k], dtype=torch.float64)).numpy()
        res = CalibrationResult("imu0", {"imu0": Extrinsic(np.eye(3), np.zeros(3), 0.0),
                                         "imu1": Extrinsic(R, p[k], float(dt[k]))},
                                imus={"imu0": ImuCalibration(), "imu1": ImuCalibration()})
        write_ekalibr_param(res, d / "ekalibr_param.yaml")
        (d / ".hydra" / "overrides.yaml").write_text(f"- seed={k}\n- data.duration_s=4\n")
        (d / "run_summary.json").write_text(json.dumps({"timings": {"init_s": 1.0, "batch_s": 2.0 + k}}))
    (tmp_path / "sweep" / "multirun.yaml").write_text("{}\n")
    return tmp_path / "sweep", p, dt


def test_find_and_summarise_a_sweep(tmp_path, capsys):
    sweep, p, dt = _sweep(tmp_path)
    files = find_runs([sweep])
    assert [f.parent.name for f in files] == ["0", "1", "2"]
    rec = load_run(files[1])
    assert rec.overrides == ["seed=1", "data.duration_s=4"] and rec.timings["batch_s"] == 3.0
    rows, stats = summarise_runs.summarise([load_run(f) for f in files])
    s = stats["extrinsics"]["imu1"]
    np.testing.assert_allclose(s["p_mean_mm"], p.mean(0) * 1e3, atol=1e-3)
    np.testing.assert_allclose(s["p_std_mm"], p.std(0, ddof=1) * 1e3, atol=1e-3)
    assert s["dt_mean_ms"] == pytest.approx(dt.mean() * 1e3, abs=1e-4)
    assert rows[2]["seconds"] == 5.0 and stats["seconds"]["max"] == 5.0
    # a rotation spread of 1e-3 rad steps about one axis: RMS angle from the mean ~ 0.047 deg
    assert 0.02 < s["rot_spread_deg"] < 0.08
    assert summarise_runs.main([str(sweep), "--plot", str(tmp_path / "runs.png")]) == 0
    assert (tmp_path / "runs.png").stat().st_size > 1000
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["runs"] == 3


def test_a_folder_without_runs_is_named(tmp_path):
    (tmp_path / "empty" / "0").mkdir(parents=True)
    with pytest.raises(InvalidValueError, match="empty"):
        find_runs([tmp_path / "empty"])
