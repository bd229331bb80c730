"""One typed error, naming file / key / sensor, for each user mistake of issue 17 that used to end in a raw
traceback or a misleading message."""
import numpy as np
import pytest

from ekalibr_torch.errors import ConfigError, DataFormatError, UnobservableError

from .conftest import run_pipeline


@pytest.mark.parametrize("name", ["imu0.csv", "cam0_detections.csv", "board_points.csv"])
def test_a_directory_where_a_file_is_expected(folder_copy, tmp_path, name):
    p = folder_copy.path / name
    p.unlink()
    p.mkdir()
    with pytest.raises(DataFormatError, match=rf"{name}: expected a .*file, found a directory"):
        run_pipeline(*folder_copy.args("stages.run=[init]"), out=tmp_path / "run")


@pytest.mark.parametrize("edit,pattern", [(("intrinsics: [", "intrinsics: [-"), r"fx must be finite and > 0"),
                                          (("resolution: [346, 260]", "resolution: [0, 0]"), r"width must be")])
def test_bad_sensor_yaml_names_the_file_and_the_camera(folder_copy, tmp_path, edit, pattern):
    y = folder_copy.path / "cam0_sensor.yaml"
    y.write_text(y.read_text().replace(*edit))
    with pytest.raises(DataFormatError, match=rf"cam0_sensor\.yaml \(camera cam0\): {pattern}") as e:
        run_pipeline(*folder_copy.args("stages.run=[init]"), out=tmp_path / "run")
    assert "PinholeRadtan" not in str(e.value)


@pytest.mark.slow
@pytest.mark.parametrize("stages", ["full", "init_only"])
def test_imu_only_rig_from_detections_is_a_typed_error_before_any_stage(sim_folder, tmp_path, stages):
    """data.cameras=[] with one IMU: no TypeError after writing stages/init, no zero biases reported as a result
    (two or more IMUs and no camera take the IMU-only calibration, calib.multi_imu)."""
    with pytest.raises(ConfigError, match=r"IMU-only calibration needs two or more IMUs \(got \['imu0'\]\)"):
        run_pipeline(*sim_folder.args("data.cameras=[]", f"stages={stages}", "output.rerun=false"), out=tmp_path / "r")
    assert not (tmp_path / "r" / "stages" / "init").exists()
    assert not (tmp_path / "r" / "ekalibr_param.yaml").exists()
    with pytest.raises(ConfigError, match=r"stages\.run=\['intrinsics'\]: the rig has IMUs \['imu0'\] and no camera"):
        run_pipeline(*sim_folder.args("data.cameras=[]", "stages.run=[intrinsics]"), out=tmp_path / "r2")


@pytest.mark.slow
def test_knot_spacing_that_cannot_follow_the_motion_names_the_key(sim_folder, tmp_path):
    with pytest.raises(ConfigError, match=r"stages\.batch\.knot_dt_s=1: a spline with 1 s knots cannot follow"):
        run_pipeline(*sim_folder.args("stages.run=[init]", "stages.batch.knot_dt_s=1"), out=tmp_path / "run")


def test_damaged_resume_from_npz_is_a_typed_error(sim_folder, tmp_path):
    from ekalibr_torch.data.result import CalibrationResult, CameraCalibration, Extrinsic, ImuCalibration
    from ekalibr_torch.io.calib_files import write_ekalibr_param

    prev = tmp_path / "prev"
    ex = {n: Extrinsic(np.eye(3), np.zeros(3), 0.0) for n in ("imu0", "cam0")}
    write_ekalibr_param(CalibrationResult("imu0", ex, imus={"imu0": ImuCalibration()}, cameras={
        "cam0": CameraCalibration(346, 260, np.array([300.0, 300, 173, 130]), np.zeros(5), "pinhole-radtan")}, gravity_w=np.array([0, 0, -9.81])),
                        prev / "stages" / "init" / "ekalibr_param.yaml")
    (prev / "stages" / "init" / "so3_spline.npz").write_bytes(b"PK\x03\x04 this is not a zip")
    with pytest.raises(DataFormatError, match=r"resume_from: .*so3_spline\.npz is damaged"):
        run_pipeline(*sim_folder.args("stages.run=[batch]", f"resume_from={prev}"), out=tmp_path / "run")


def test_stage_errors_name_the_stage_and_sensors_not_library_functions():
    from ekalibr_torch.data import RigData, ImuSamples
    from ekalibr_torch.pipeline.input_checks import stage_error

    t = np.arange(10) * 5_000_000
    rig = RigData(imus={"imu0": ImuSamples(t, np.zeros((10, 3)), np.tile([0, 0, 9.81], (10, 1)), "imu0")})
    e = stage_error(UnobservableError("xcorr_time_offset: a signal is constant (no motion)", {"n": 3}), "init", rig)
    assert isinstance(e, UnobservableError) and e.diagnostics == {"n": 3}
    assert str(e) == "init stage (reference IMU imu0, cameras []): a signal is constant (no motion)"


@pytest.fixture(scope="module")
def bag3s(tmp_path_factory):
    """A 3 s ROS1 bag: 0.3 s of board events and a 200 Hz IMU over 3 s."""
    from ekalibr_torch.data import ImuSamples, RigData
    from ekalibr_torch.events._synthetic import generate_sequence
    from ekalibr_torch.io import write_rosbag1

    ev = generate_sequence(duration_s=0.3, seed=2, name="/dvs").events
    t = np.arange(ev.t_ns[0], ev.t_ns[0] + 3_000_000_000, 5_000_000, dtype=np.int64)
    rng = np.random.default_rng(0)
    imu = ImuSamples(t, rng.normal(0, 0.01, (t.size, 3)), rng.normal(0, 0.01, (t.size, 3)) + [0, 0, 9.81], "/imu0")
    path = tmp_path_factory.mktemp("bag") / "rig.bag"
    write_rosbag1(RigData(imus={"/imu0": imu}, events={ev.name: ev}), path)
    return path


@pytest.mark.slow
def test_bag_window_past_the_end_is_refused_like_every_other_format(bag3s, tmp_path):
    with pytest.raises(ConfigError, match=r"begin=100 s is past the end of the bag, which spans [23]\.\d+ s.*data\.begin_s"):
        run_pipeline("data=recording", f"data.path={bag3s}", "data.topics={/dvs: DVS_EVENT, /imu0: SENSOR_IMU}",
                     "data.begin_s=100", out=tmp_path / "run")
