"""Wrong units and a wrong board size are refused with the fix named, instead of a wrong calibration (issue 17:
accelerometer in g gave a 1 m lever arm and a -8 m/s^2 bias; a board 10x too large gave a 1.5 m lever arm)."""
import numpy as np
import pytest

from ekalibr_torch.errors import DataFormatError

from .conftest import run_pipeline


def test_accelerometer_in_g_is_refused_naming_data_imu_units(make_folder, tmp_path):
    f = make_folder(accel_factor=1 / 9.81)
    with pytest.raises(DataFormatError, match=r"imu0.*looks like g units.*data\.imu_units=SENSOR_IMU_G"):
        run_pipeline(*f.args("stages.run=[init]"), out=tmp_path / "run")
    # the fix named in the message makes the same folder pass the load-time checks (|a| at rest back to g)
    from ekalibr_torch.pipeline.data_sources import load_data
    from ekalibr_torch.pipeline.input_checks import check_loaded

    from .conftest import compose

    cfg = compose(*f.args("data.imu_units=SENSOR_IMU_G"))
    data = load_data(cfg.data, 0)
    summary = check_loaded(data, "detections", None, 0.05, lambda m: None)
    assert abs(summary["sensors"]["imu0"]["accel_rest_norm"] - 9.81) < 0.3


def test_gyroscope_in_deg_per_s_is_refused(make_folder, tmp_path):
    f = make_folder(gyro_factor=180 / np.pi)
    with pytest.raises(DataFormatError, match=r"imu0.*deg/s.*data\.imu_units=SENSOR_IMU_DEG"):
        run_pipeline(*f.args("stages.run=[init]"), out=tmp_path / "run")


@pytest.mark.slow
def test_slow_gyroscope_in_deg_per_s_is_caught_by_the_camera_rate_ratio(sim_folder):
    """Below the +-2000 deg/s range test, the gyro vs PnP angular speed ratio (57.3) still names the unit."""
    from ekalibr_torch.calib.scale_check import check_imu_camera_scales
    from ekalibr_torch.pipeline.input_checks import check_scales
    from ekalibr_torch.testing.inputs import simulated_rig

    rig, truth = simulated_rig()
    cam = {"cam_left": truth.cameras["cam_left"].model}
    from ekalibr_torch.data import RigData

    imu = rig.imus["imu_left"]
    deg = type(imu)(imu.t_ns, np.rad2deg(imu.gyro), imu.accel, imu.name)
    r = RigData(imus={"imu_left": deg}, detections={"cam_left": rig.detections["cam_left"]})
    with pytest.raises(DataFormatError, match=r"imu_left.*reads 5\d\.\d x the rotation rate.*SENSOR_IMU_DEG"):
        check_scales(r, cam, None, "detections", None, "board", lambda m: None)
    # and the right units give a ratio of 1 and a board scale of 1 (simulator truth), within 2 sigma
    from ekalibr_torch.align import board_poses

    chk = check_imu_camera_scales(imu.t_ns, imu.gyro, imu.accel, board_poses(rig.detections["cam_left"], cam["cam_left"]))
    assert abs(chk.gyro_ratio - 1) < 0.01
    assert abs(chk.board_scale - 1) < max(2 * chk.board_scale_std, 0.05)
    assert abs(chk.gravity_norm - 9.81) < 0.3


@pytest.mark.slow
def test_board_ten_times_too_large_is_refused_naming_the_board(make_folder, tmp_path):
    f = make_folder(board_scale=10.0)
    with pytest.raises(DataFormatError, match=r"board_points\.csv.*board scale 0\.1\d*.*board size is wrong"):
        run_pipeline(*f.args("stages.run=[init]"), out=tmp_path / "run")
    assert not (tmp_path / "run" / "stages" / "init").exists()  # refused before the init wrote anything


def test_board_scale_key_for_recordings_names_data_board_spacing():
    from ekalibr_torch.data.board import CalibrationBoard
    from ekalibr_torch.pipeline.input_checks import board_key

    b = CalibrationBoard(type="asymmetric_grid", cols=4, rows=11, spacing=0.05, radius_rate=2.5)
    assert board_key({"source": "recording"}, b) == "data.board.spacing (= 0.05 m)"


def test_huge_imu_values_are_refused_not_a_linalg_error(make_folder, tmp_path):
    f = make_folder(imu_rows=lambda t, w, a: (t, w, np.where((np.arange(len(a)) % 7 == 0)[:, None], 1e30, a)))
    with pytest.raises(DataFormatError, match=r"imu0: \d+ of \d+ samples exceed any IMU's range"):
        run_pipeline(*f.args("stages.run=[init]"), out=tmp_path / "run")
    f = make_folder(accel_factor=1e30, gyro_factor=1e30)
    with pytest.raises(DataFormatError, match=r"exceed any IMU's range"):
        run_pipeline(*f.args("stages.run=[init]"), out=tmp_path / "run2")
