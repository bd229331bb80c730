"""`data=recording` and the `frontend` stage: a ROS1 bag of raw events + IMU goes through the event front end
inside the pipeline; the stage's cache (npz + CSV) is lossless against calling the front end directly and
serves `resume_from`; bad recording configs fail with typed, named errors."""
from pathlib import Path

import numpy as np
import pytest

from ekalibr_torch.data import ImuSamples, RigData
from ekalibr_torch.errors import ConfigError, DataFormatError
from ekalibr_torch.events import extract_grids
from ekalibr_torch.sim import generate_sequence
from ekalibr_torch.io import read_detections_csv, write_rosbag1

ROOT = Path(__file__).resolve().parents[2]
TOPICS = "data.topics={/dvs/left/events: DVS_EVENT, /imu0: SENSOR_IMU}"


def _compose(*overrides):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    """0.3 s of synthetic board events (camera '/dvs/left/events') and a 200 Hz IMU over the same span."""
    seq = generate_sequence(duration_s=0.3, seed=2, name="/dvs/left/events")
    ev = seq.events
    t = np.arange(ev.t_ns[0] - 5_000_000, ev.t_ns[-1] + 5_000_000, 5_000_000, dtype=np.int64)
    rng = np.random.default_rng(0)
    imu = ImuSamples(t, rng.normal(0, 0.01, (t.size, 3)), rng.normal(0, 0.01, (t.size, 3)) + [0, 0, 9.81], "/imu0")
    path = tmp_path_factory.mktemp("bag") / "rig.bag"
    write_rosbag1(RigData(imus={"/imu0": imu}, events={ev.name: ev}), path)
    return path, seq


@pytest.mark.slow
def test_frontend_stage_on_a_bag_matches_the_front_end_and_caches(bag, tmp_path):
    from ekalibr_torch.io import read_any, read_npz
    from ekalibr_torch.pipeline.runner import run_pipeline

    path, seq = bag
    cfg = _compose("data=recording", f"data.path={path}", TOPICS, "stages.run=[frontend]", "output.rerun=false")
    run_pipeline(cfg, tmp_path / "run")
    stage = tmp_path / "run" / "stages" / "frontend"
    cached = read_npz(stage / "dvs_left_events_detections.npz").detections["/dvs/left/events"]
    # independent reference: the front end called directly on the same (rebased) event stream
    rig = RigData(**{k: v for k, v in vars(read_any(path, {"/dvs/left/events": "DVS_EVENT", "/imu0": "SENSOR_IMU"})).items()
                     if k in ("imus", "events")}).rebased()
    direct, _ = extract_grids(rig.events["/dvs/left/events"], seq.board)
    assert len(direct) > 5
    np.testing.assert_array_equal(cached.t_ns, direct.t_ns)
    np.testing.assert_array_equal(cached.valid, direct.valid)
    np.testing.assert_allclose(cached.pixels, direct.pixels, atol=0)
    np.testing.assert_allclose(cached.center_velocity, direct.center_velocity, atol=0)
    # the CSV export reads back with the detections reader (the data=detections layout) to 1e-6 px
    csv = read_detections_csv(stage / "dvs_left_events_detections.csv.gz", stage / "board_points.csv",
                              "cam", cached.width, cached.height)
    np.testing.assert_array_equal(csv.t_ns, cached.t_ns)
    np.testing.assert_array_equal(csv.valid, cached.valid)
    np.testing.assert_allclose(csv.pixels[csv.valid], cached.pixels[cached.valid], atol=1e-6)
    np.testing.assert_allclose(csv.board_points, seq.board.points(), atol=1e-9)
    summary = (stage / "summary.yaml").read_text()
    assert "/dvs/left/events" in summary and "complete" in summary

    # resume_from: a run without the frontend stage loads the cache instead of extracting again
    import ekalibr_torch.events as events

    def boom(*a, **k):
        raise AssertionError("the front end must not run when its stage is skipped")

    orig, events.extract_grids = events.extract_grids, boom
    try:
        from ekalibr_torch.pipeline.data_sources import load_data
        from ekalibr_torch.pipeline.runner import _frontend_stage

        cfg2 = _compose("data=recording", f"data.path={path}", TOPICS, "stages.run=[intrinsics]",
                        f"resume_from={tmp_path / 'run'}")
        data = load_data(cfg2.data, 0)
        _frontend_stage(cfg2, tmp_path / "run2", data, ["intrinsics"], {})
    finally:
        events.extract_grids = orig
    np.testing.assert_array_equal(data.rig.detections["/dvs/left/events"].pixels, cached.pixels)


@pytest.mark.slow
def test_recording_config_errors(bag, tmp_path):
    from ekalibr_torch.pipeline.runner import run_pipeline

    path, _ = bag
    with pytest.raises(ConfigError, match="data.topics"):  # a bag without topics lists what it has
        run_pipeline(_compose("data=recording", f"data.path={path}"), tmp_path / "a")
    with pytest.raises(DataFormatError, match="/nope"):
        run_pipeline(_compose("data=recording", f"data.path={path}", "data.topics={/nope: DVS_EVENT}"), tmp_path / "b")
    with pytest.raises(ConfigError, match="data.board.*unknown key"):
        run_pipeline(_compose("data=recording", f"data.path={path}", TOPICS, "+data.board.colour=red"), tmp_path / "c")
    with pytest.raises(ConfigError, match="symmetric circle grid cannot be used for a camera-IMU"):
        run_pipeline(_compose("data=recording", f"data.path={path}", TOPICS, "data.board.type=symmetric_grid"),
                     tmp_path / "d")
    with pytest.raises(ConfigError, match="data.imu_noise.*imu9"):
        run_pipeline(_compose("data=recording", f"data.path={path}", TOPICS, "data.imu_noise={imu9: [1e-4, 1e-3]}"),
                     tmp_path / "e")
    with pytest.raises(ConfigError, match="stages.frontend: unknown key"):
        run_pipeline(_compose("data=recording", f"data.path={path}", TOPICS, "+stages.frontend.decay=0.01"),
                     tmp_path / "f")
    with pytest.raises(ConfigError, match="resume_from"):  # skipping the front end needs a previous run
        run_pipeline(_compose("data=recording", f"data.path={path}", TOPICS, "stages.run=[intrinsics]"), tmp_path / "g")
    with pytest.raises(ConfigError, match="data.path"):
        run_pipeline(_compose("data=recording"), tmp_path / "h")


def test_wrong_board_size_is_reported_not_a_crash(bag, tmp_path):
    """A board of the wrong size in the config: the front end finds no grid, and the run stops with an
    UnobservableError naming the camera and the board, after writing what it computed (summary.yaml)."""
    from ekalibr_torch.errors import UnobservableError
    from ekalibr_torch.pipeline.runner import run_pipeline

    path, _ = bag
    with pytest.raises(UnobservableError, match=r"no board observation for camera\(s\) \['/dvs/left/events'\]"):
        run_pipeline(_compose("data=recording", f"data.path={path}", TOPICS, "data.board.rows=9"), tmp_path / "w")
    assert "windows" in (tmp_path / "w" / "stages" / "frontend" / "summary.yaml").read_text()


def test_frontend_stage_runs_the_cameras_concurrently_with_the_same_detections(tmp_path, monkeypatch):
    """Two event cameras: their front ends overlap in time (one thread each, on >= 2 cores) and give exactly
    the detections of the front end called on each stream alone."""
    import os
    import threading
    import types

    import ekalibr_torch.events as events
    from ekalibr_torch.pipeline.runner import _frontend_stage

    seqs = [generate_sequence(duration_s=0.3, seed=s, name=f"cam{s}") for s in (2, 3)]
    direct = {q.events.name: extract_grids(q.events, q.board)[0] for q in seqs}
    concurrent = len(os.sched_getaffinity(0)) >= 2
    barrier = threading.Barrier(2, timeout=60)
    orig = events.extract_grids

    def meeting(*a, **k):  # both cameras must be inside the front end at the same time
        if concurrent:
            barrier.wait()
        return orig(*a, **k)

    monkeypatch.setattr(events, "extract_grids", meeting)
    rig = RigData(events={q.events.name: q.events for q in seqs})
    data = types.SimpleNamespace(rig=rig, board=seqs[0].board, extra={})
    timings = {}
    _frontend_stage(_compose("output.rerun=false"), tmp_path, data, ["frontend"], timings)
    assert timings["frontend_s"] > 0 and timings["frontend_cpu_s"] > 0
    for name, det in direct.items():
        got = data.rig.detections[name]
        assert len(det) > 5
        np.testing.assert_array_equal(got.t_ns, det.t_ns)
        np.testing.assert_array_equal(got.pixels, det.pixels)
