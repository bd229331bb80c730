"""Time windows of any recording (`data.begin_s` / `data.duration_s`, `RigData.window`): every stream keeps
exactly its samples inside the window (checked against numpy masks of the original stamps), windows that leave
a sensor without data are refused with the sensor named, and the detections source honours the window."""
from pathlib import Path

import numpy as np
import pytest

from ekalibr_torch.errors import ConfigError
from ekalibr_torch.sim import default_scenario, simulate

ROOT = Path(__file__).resolve().parents[2]
EUROC = ROOT.parent / "shared" / "data" / "euroc-imu-april"


@pytest.fixture(scope="module")
def rig():
    return simulate(default_scenario(3.0), seed=0, render=False).rig


@pytest.mark.slow
def test_window_keeps_exactly_the_samples_inside(rig):
    spans = [(int(s.t_ns[0]), int(s.t_ns[-1])) for s in list(rig.imus.values()) + list(rig.detections.values())]
    t_first = min(a for a, _ in spans)
    lo, hi = t_first + 1_000_000_000, t_first + 2_000_000_000
    w = rig.window(1.0, 1.0)
    for kind in ("imus", "detections"):
        for name, s in getattr(rig, kind).items():
            inside = (s.t_ns >= lo) & (s.t_ns < hi)
            got = getattr(w, kind)[name]
            assert np.array_equal(got.t_ns, s.t_ns[inside]), (kind, name)
    for name, s in rig.imus.items():
        inside = (s.t_ns >= lo) & (s.t_ns < hi)
        np.testing.assert_array_equal(w.imus[name].gyro, s.gyro[inside])
    for name, d in rig.detections.items():
        inside = (d.t_ns >= lo) & (d.t_ns < hi)
        np.testing.assert_array_equal(w.detections[name].pixels, d.pixels[inside])
    # duration 0 = to the end
    tail = rig.window(2.5)
    for name, s in rig.imus.items():
        assert np.array_equal(tail.imus[name].t_ns, s.t_ns[s.t_ns >= t_first + 2_500_000_000])
    assert w.reference_imu == rig.reference_imu


def test_window_refusals_name_the_problem(rig):
    with pytest.raises(ConfigError, match="begin_s"):
        rig.window(-1.0)
    with pytest.raises(ConfigError, match="leaves no data for") as e:
        rig.window(50.0, 1.0)
    assert "imu_left" in str(e.value) and "spans" in str(e.value)


@pytest.mark.slow
@pytest.mark.skipif(not EUROC.is_dir(), reason="needs ../shared/data/euroc-imu-april")
def test_detections_source_honours_the_window():
    from hydra import compose, initialize_config_dir

    from ekalibr_torch.pipeline.data_sources import load_data

    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        full_cfg = compose(config_name="config", overrides=["data=euroc_april", f"data.path={EUROC}"])
        cfg = compose(config_name="config", overrides=["data=euroc_april", f"data.path={EUROC}", "data.begin_s=10",
                                                        "data.duration_s=20"])
    full = load_data(full_cfg.data, 0).rig
    part = load_data(cfg.data, 0)
    d, df = part.rig.detections["cam0"], full.detections["cam0"]
    # the same observations as a numpy cut of the full recording (both are rebased to their own start)
    t_abs = df.t_ns + full.time_origin_ns
    # the window counts from the first stamp of the raw files (the IMU starts before the camera)
    import gzip

    with gzip.open(EUROC / "cam0_detections.csv.gz", "rt") as f:
        f.readline()
        t_cam0 = int(f.readline().split(",")[0])
    with open(EUROC / "imu0.csv") as f:
        t_imu0 = int(next(line for line in f if not line.startswith("#")).split(",")[0])
    t_first = min(t_cam0, t_imu0)
    inside = (t_abs >= t_first + 10 * 10**9) & (t_abs < t_first + 30 * 10**9)
    assert np.array_equal(d.t_ns + part.rig.time_origin_ns, t_abs[inside])
    span = (part.rig.imus["imu0"].t_ns[-1] - part.rig.imus["imu0"].t_ns[0]) * 1e-9
    assert 19.9 < span <= 20.0 and "window 10 s + 20 s" in part.description
