"""Load-time validation report and the ekalibr-torch-convert CLI."""
from __future__ import annotations

import numpy as np
import pytest
from ekio_helpers import T0, TOPICS, assert_rig_equal, make_rig

from ekalibr_torch.data import EventStream, ImuSamples, RigData
from ekalibr_torch.data.validate import accel_rest_norm, validate_rig
from ekalibr_torch.errors import DataFormatError
from ekalibr_torch.io import read_npz, read_rosbag, write_rosbag1
from ekalibr_torch.io import _ros_decode as rd
from ekalibr_torch.io.convert import main


def _imu(scale=1.0, gyro_scale=1.0, t0=T0, n=400, name="imu"):
    rng = np.random.default_rng(0)
    t = t0 + np.arange(n) * 5_000_000
    acc = (np.array([0.0, 0.0, 9.81]) + 0.01 * rng.normal(size=(n, 3))) * scale
    gyro = 0.5 * rng.normal(size=(n, 3)) * gyro_scale
    return ImuSamples(t, gyro, acc, name)


def test_report_table_and_clean_rig():
    rig = make_rig(n_events=5000)
    rep = validate_rig(rig)
    assert rep.ok and rep.issues == []
    text = str(rep)
    for token in ("sensor", "rate [Hz]", "/dvs/events", "/dvs/imu", "346x260", "common interval", "issues: none"):
        assert token in text
    assert str(rig.validate()) == text  # RigData.validate delegates to validate_rig
    imu = next(s for s in rep.sensors if s.name == "/dvs/imu")
    assert imu.count == 200 and abs(imu.rate_hz - 200) < 1e-6 and imu.gaps == 0


def test_wrong_accel_units_suggest_convention():
    rep = validate_rig(RigData(imus={"imu": _imu(scale=1 / 9.81)}))
    assert not rep.ok and "looks like g units: use SENSOR_IMU_G" in str(rep)
    rep = validate_rig(RigData(imus={"imu": _imu(scale=9.81)}))
    assert not rep.ok and "use SENSOR_IMU (not a *_G type)" in str(rep)
    rep = validate_rig(RigData(imus={"imu": _imu(gyro_scale=180 / np.pi * 20)}))
    assert "looks like deg/s: use SENSOR_IMU_DEG" in str(rep)
    with pytest.raises(DataFormatError, match="SENSOR_IMU_G"):
        validate_rig(RigData(imus={"imu": _imu(scale=1 / 9.81)})).raise_on_error()
    assert abs(accel_rest_norm(_imu().accel) - 9.81) < 0.01


def test_clock_domain_mismatch_and_gaps():
    ev = EventStream([1, 2, 3], [1, 2, 3], [10, 20, 30], [True, False, True], 8, 8, "ev")
    rig = RigData(imus={"imu": _imu(t0=T0)}, events={"ev": ev})  # IMU at epoch time, events since boot
    rep = validate_rig(rig)
    assert not rep.ok and "clock-domain mismatch" in str(rep)
    imu = _imu()
    t = imu.t_ns.copy()
    t[200:] += 2_000_000_000  # a 2 s gap
    rep = validate_rig(RigData(imus={"imu": ImuSamples(t, imu.gyro, imu.accel, "imu")}))
    s = rep.sensors[0]
    assert s.gaps == 1 and abs(s.max_gap_s - 2.005) < 1e-9 and "gap" in str(rep)


def test_reader_drop_counts_reported(tmp_path):
    from rosbags.rosbag1 import Writer

    from ekalibr_torch.io._msgdefs import base_typestore

    t = T0 + np.arange(100) * 5_000_000
    t[50] = t[49]  # duplicate stamp
    g = np.zeros((100, 3))
    g[10] = np.nan
    raws = rd.encode_imus(t, g, np.tile([0, 0, 9.81], (100, 1)), "imu")
    ev = rd.encode_event_array(T0 + 10**8, [1, 99], [1, 1], [T0 + 5, T0 + 10**8], [1, 1], 50, 50)
    path = tmp_path / "d.bag"
    with Writer(path) as w:
        c = w.add_connection("/imu", "sensor_msgs/msg/Imu", typestore=base_typestore(False))
        ce = w.add_connection("/ev", "dvs_msgs/msg/EventArray", typestore=base_typestore(False))
        for k, raw in enumerate(raws):
            w.write(c, int(t[k]), raw)
        w.write(ce, T0 + 10**8, ev)
    rig = read_rosbag(path, {"/imu": "SENSOR_IMU", "/ev": "DVS_EVENT"}, max_drop_fraction=0.6)
    assert rig.load_log["/imu"].non_finite == 1 and rig.load_log["/imu"].non_increasing == 1
    assert rig.load_log["/ev"].out_of_bounds == 1  # x=99 outside the declared 50 px width
    text = str(validate_rig(rig))
    assert "NaN/Inf samples dropped" in text and "outside the declared resolution" in text
    assert "non-increasing / duplicate stamps skipped" in text
    with pytest.raises(DataFormatError, match="outside the resolution"):
        read_rosbag(path, {"/imu": "SENSOR_IMU", "/ev": "DVS_EVENT"})  # 1 of 2 events > 5 %


def test_convert_cli_bag_and_npz(tmp_path, capsys):
    rig = make_rig(n_events=3000, seed=4)
    src = write_rosbag1(rig, tmp_path / "in.bag")
    topics = [f"{k}:{v}" for k, v in TOPICS.items()]
    assert main([str(src), str(tmp_path / "out.npz"), "--topics", *topics]) == 0
    out = capsys.readouterr().out
    assert "/dvs/events" in out and "wrote" in out
    assert_rig_equal(rig, read_npz(tmp_path / "out.npz"))
    # npz -> bag, then read back
    assert main([str(tmp_path / "out.npz"), str(tmp_path / "back.bag"), "--format", "bag", "--quiet"]) == 0
    assert_rig_equal(rig, read_rosbag(tmp_path / "back.bag", TOPICS))
    # refuses to overwrite, and reports unreadable input with a non-zero code
    before = (tmp_path / "back.bag").read_bytes()
    assert main([str(tmp_path / "out.npz"), str(tmp_path / "back.bag")]) == 2
    assert (tmp_path / "back.bag").read_bytes() == before
    (tmp_path / "junk.bag").write_bytes(b"#ROSBAG V2.0\nxx")
    assert main([str(tmp_path / "junk.bag"), str(tmp_path / "j.npz"), "--topics", "/a:DVS_EVENT"]) == 1
    assert "junk.bag" in capsys.readouterr().err and not (tmp_path / "j.npz").exists()


def test_convert_cli_aedat4_rebase(shared_data, tmp_path):
    src = shared_data / "davis346-aestream" / "davis.aedat4"
    assert main([str(src), str(tmp_path / "a.bag"), "--rebase", "--quiet"]) == 0
    back = read_rosbag(tmp_path / "a.bag", {"/events": "DVS_EVENT", "/imu": "SENSOR_IMU", "/frames": "SENSOR_IMAGE"})
    from ekalibr_torch.io import read_aedat4

    ref = read_aedat4(src).rebased()  # trimmed to the common interval (set by the 3 APS frames)
    ev = back.events["/events"]
    assert np.array_equal(ev.t_ns, ref.events["events"].t_ns + ref.time_origin_ns)
    assert len(back.frames["/frames"]) == len(ref.frames["frames"])
    assert abs(np.linalg.norm(back.imus["/imu"].accel, axis=1).mean() - 9.76) < 0.05  # SI units kept
