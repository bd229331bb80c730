"""Round trips RigData -> ROS1 / ROS2 (sqlite3, mcap) / npz -> RigData, and the byte layouts against rosbags."""
from __future__ import annotations

import numpy as np
import pytest
from ekio_helpers import T0, TOPICS, assert_rig_equal, make_rig
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2

from ekalibr_torch.data import GridDetections, RigData
from ekalibr_torch.io import (
    IMU_CONVENTIONS,
    imu_factors,
    list_topics,
    read_npz,
    read_rosbag,
    write_npz,
    write_rosbag1,
    write_rosbag2,
)
from ekalibr_torch.io import _ros_decode as rd
from ekalibr_torch.io._msgdefs import base_typestore
from ekalibr_torch.io.rosbag import split_event_messages


def test_rosbag1_round_trip_bit_exact(rig, tmp_path):
    path = write_rosbag1(rig, tmp_path / "rig.bag", events_per_message=3000)
    assert list_topics(path) == {"/dvs/events": "dvs_msgs/msg/EventArray", "/dvs/imu": "sensor_msgs/msg/Imu",
                                 "/dvs/image_raw": "sensor_msgs/msg/Image", "/cam1/image": "sensor_msgs/msg/Image"}
    back = read_rosbag(path, TOPICS)
    assert_rig_equal(rig, back)
    assert all(sum(v for k, v in d.as_dict().items() if k != "total") == 0 for d in back.load_log.values())
    assert back.reference_imu == "/dvs/imu"


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_rosbag2_round_trip_bit_exact(rig, tmp_path, storage):
    path = write_rosbag2(rig, tmp_path / f"rig_{storage}", storage=storage, events_per_message=4000)
    back = read_rosbag(path, TOPICS)
    assert_rig_equal(rig, back)
    # the storage file itself (.db3 / .mcap) is accepted too
    (inner,) = [p for p in path.iterdir() if p.suffix in (".db3", ".mcap")]
    assert_rig_equal(rig, read_rosbag(inner, TOPICS))


def test_lz4_compressed_rosbag1_and_npz_round_trip(tmp_path):
    rig = make_rig(n_events=5000, seed=3)
    det = GridDetections(np.array([T0 + 1, T0 + 5]), np.arange(2 * 3 * 2, dtype=float).reshape(2, 3, 2),
                         np.array([[1, 1, 0], [1, 1, 1]], bool), np.eye(3), 34, 26, "/dvs/image_raw")
    rig.detections["/dvs/image_raw"] = det
    assert_rig_equal(rig, read_rosbag(write_rosbag1(rig, tmp_path / "c.bag", compression="lz4"), TOPICS))
    back = read_npz(write_npz(rig, tmp_path / "rig.npz"))
    assert_rig_equal(rig, back)
    d2 = back.detections["/dvs/image_raw"]
    assert np.array_equal(d2.pixels, det.pixels) and np.array_equal(d2.valid, det.valid)
    assert back.reference_imu == rig.reference_imu
    with pytest.raises(FileExistsError):
        write_npz(rig, tmp_path / "rig.npz")
    with pytest.raises(FileExistsError):
        write_rosbag1(rig, tmp_path / "c.bag")


def test_rebased_rig_written_at_absolute_time(tmp_path):
    rig = make_rig(n_events=3000, with_frames=False)
    reb = rig.rebased()
    back = read_rosbag(write_rosbag1(reb, tmp_path / "r.bag"), {"/dvs/events": "DVS_EVENT",
                                                                   "/dvs/imu": "SENSOR_IMU"})
    assert back.events["/dvs/events"].t_ns[0] == reb.events["/dvs/events"].t_ns[0] + reb.time_origin_ns


def test_encoders_match_rosbags_serialisers():
    """Our vectorised byte layouts equal rosbags' own serialisers (an independent implementation)."""
    rng = np.random.default_rng(1)
    for cdr in (False, True):
        store = base_typestore(ros2=cdr)
        ser = store.serialize_cdr if cdr else store.serialize_ros1
        des = store.deserialize_cdr if cdr else store.deserialize_ros1
        for n in (0, 1, 2, 5):
            x, y = rng.integers(0, 640, n), rng.integers(0, 480, n)
            t = np.sort(rng.integers(T0, T0 + 10**9, n))
            p = rng.random(n) < 0.5
            for pkg in ("dvs_msgs", "prophesee_event_msgs"):
                raw = rd.encode_event_array(T0, x, y, t, p, 640, 480, frame_id="cam0", cdr=cdr)
                msg = des(raw, f"{pkg}/msg/EventArray")
                assert [(e.x, e.y, e.ts.sec * 10**9 + e.ts.nanosec, e.polarity) for e in msg.events] == \
                       list(zip(x.tolist(), y.tolist(), t.tolist(), p.tolist()))
                assert bytes(ser(msg, f"{pkg}/msg/EventArray")) == raw
        ms = rd.encode_imus(T0 + np.arange(3), rng.normal(size=(3, 3)), rng.normal(size=(3, 3)), "imu_f", cdr)
        assert bytes(ser(des(bytes(ms[2]), "sensor_msgs/msg/Imu"), "sensor_msgs/msg/Imu")) == bytes(ms[2])
        for shape in ((3, 5), (3, 5, 3)):
            raw = rd.encode_image(T0, rng.integers(0, 256, shape, dtype=np.uint8), cdr=cdr)
            assert bytes(ser(des(raw, "sensor_msgs/msg/Image"), "sensor_msgs/msg/Image")) == raw


def test_split_keeps_array_stamps_strictly_increasing():
    t = np.repeat(np.arange(100), 7)
    b = split_event_messages(t, 10)
    stamps = t[b[1:] - 1]
    assert b[0] == 0 and b[-1] == len(t) and np.all(np.diff(stamps) > 0)


def _bag_with(tmp_path, name, topic, msgtype, raws, stamps=None, ros2=False):
    store = base_typestore(ros2)
    path = tmp_path / name
    if ros2:
        w = Writer2(path, version=9, storage_plugin=StoragePlugin.MCAP)
    else:
        w = Writer1(path)
    with w:
        c = w.add_connection(topic, msgtype, typestore=store)
        for i, raw in enumerate(raws):
            w.write(c, stamps[i] if stamps is not None else T0 + i, raw)
    return path


def test_event_stamp_rules(tmp_path):
    """Array stamp = header stamp, or last event ts when zero; non-increasing arrays are skipped."""
    mk = lambda stamp, t: rd.encode_event_array(stamp, [1] * len(t), [2] * len(t), t, [True] * len(t), 10, 10)  # noqa
    raws = [mk(0, [T0 + 10, T0 + 20]),          # stamp := T0+20 (last event)
            mk(T0 + 30, [T0 + 21, T0 + 25]),     # kept
            mk(T0 + 30, [T0 + 26]),              # equal stamp: skipped
            mk(T0 + 29, [T0 + 27]),              # decreasing: skipped
            mk(0, [T0 + 28, T0 + 40])]           # stamp 40: kept
    path = _bag_with(tmp_path, "ev.bag", "/ev", "dvs_msgs/msg/EventArray", raws)
    rig = read_rosbag(path, {"/ev": "DVS_EVENT"}, max_drop_fraction=0.5)
    ev = rig.events["/ev"]
    assert ev.t_ns.tolist() == [T0 + 10, T0 + 20, T0 + 21, T0 + 25, T0 + 28, T0 + 40]
    assert rig.load_log["/ev"].non_increasing == 2
    from ekalibr_torch.errors import DataFormatError

    with pytest.raises(DataFormatError, match="dropped"):
        read_rosbag(path, {"/ev": "DVS_EVENT"})  # 2/5 arrays dropped > 5 %


def test_prophesee_and_resolution_override(tmp_path):
    raw = rd.encode_event_array(T0, [0, 5, 639], [0, 7, 479], [T0, T0 + 1, T0 + 2], [0, 1, 1], 0, 0)
    path = _bag_with(tmp_path, "p.bag", "/prophesee/events", "prophesee_event_msgs/msg/EventArray", [raw])
    ev = read_rosbag(path, {"/prophesee/events": "PROPHESEE_EVENT"}, resolution={"/prophesee/events": (640, 480)})
    e = ev.events["/prophesee/events"]
    assert (e.width, e.height) == (640, 480) and e.x.tolist() == [0, 5, 639] and e.polarity.tolist() == [0, 1, 1]


@pytest.mark.parametrize("imu_type", sorted(IMU_CONVENTIONS))
def test_imu_unit_conventions(tmp_path, imu_type):
    rng = np.random.default_rng(7)
    # SBG time_stamp is a u32 microsecond counter: keep the stamps below 2^32 us for that type
    t = (10**12 if imu_type == "SBG_IMU" else T0) + np.arange(20) * 5_000_000
    g_raw, a_raw = rng.normal(size=(20, 3)), rng.normal(size=(20, 3))
    if imu_type == "SBG_IMU":
        store = base_typestore(False)
        cls = store.types
        Hdr, Time, V3 = cls["std_msgs/msg/Header"], cls["builtin_interfaces/msg/Time"], cls["geometry_msgs/msg/Vector3"]
        St = cls["sbg_driver/msg/SbgImuStatus"]
        raws = []
        for i in range(20):
            zero = i % 2 == 0  # header stamp zero -> time_stamp (us)
            s, ns = divmod(int(t[i]), 10**9)
            m = cls["sbg_driver/msg/SbgImuData"](
                Hdr(i, Time(0, 0) if zero else Time(s, ns), "sbg"), int(t[i] // 1000) if zero else 0,
                St(*([True] * 10)), V3(*a_raw[i]), V3(*g_raw[i]), 20.0, V3(0, 0, 0), V3(0, 0, 0))
            raws.append(bytes(store.serialize_ros1(m, "sbg_driver/msg/SbgImuData")))
        path = _bag_with(tmp_path, "sbg.bag", "/sbg/imu", "sbg_driver/msg/SbgImuData", raws, t.tolist())
    else:
        raws = rd.encode_imus(t, g_raw, a_raw, "imu")
        path = _bag_with(tmp_path, "imu.bag", "/sbg/imu", "sensor_msgs/msg/Imu", raws, t.tolist())
    imu = read_rosbag(path, {"/sbg/imu": imu_type}, gravity_norm=9.8).imus["/sbg/imu"]
    gf, af = imu_factors(imu_type, 9.8)
    expect_t = (t // 1000) * 1000 if imu_type == "SBG_IMU" else t
    if imu_type == "SBG_IMU":
        expect_t = np.where(np.arange(20) % 2 == 0, expect_t, t)
    assert np.array_equal(imu.t_ns, expect_t)
    np.testing.assert_array_equal(imu.gyro, g_raw * gf)
    np.testing.assert_array_equal(imu.accel, a_raw * af)


def test_imu_non_increasing_skipped_with_count(tmp_path):
    t = T0 + np.array([0, 5, 5, 10, 7, 15, 20, 25, 30, 35, 40, 45, 50, 55, 60, 65, 70, 75, 80, 85,
                       90, 95, 100, 105, 110, 115, 120, 125, 130, 135, 140, 145, 150, 155, 160, 165, 170, 175,
                       180, 185, 190]) * 1_000_000
    raws = rd.encode_imus(t, np.zeros((len(t), 3)), np.ones((len(t), 3)), "imu")
    rig = read_rosbag(_bag_with(tmp_path, "i.bag", "/imu", "sensor_msgs/msg/Imu", raws), {"/imu": "SENSOR_IMU"})
    assert len(rig.imus["/imu"]) == len(t) - 2 and rig.load_log["/imu"].non_increasing == 2


def test_compressed_images_and_window(tmp_path):
    rng = np.random.default_rng(2)
    imgs = rng.integers(0, 256, (6, 8, 10, 3), dtype=np.uint8)
    t = (T0 + np.arange(6) * 10**9).tolist()
    raws = [rd.encode_compressed_image(t[i], imgs[i]) for i in range(6)]
    path = _bag_with(tmp_path, "ci.bag", "/cam/compressed", "sensor_msgs/msg/CompressedImage", raws, t)
    fr = read_rosbag(path, {"/cam/compressed": "SENSOR_IMAGE_COMP"}).frames["/cam/compressed"]
    assert np.array_equal(fr.images, imgs) and fr.t_ns.tolist() == t
    # window relative to the first message: [2 s, 2 s + 2.5 s)
    win = read_rosbag(path, {"/cam/compressed": "SENSOR_IMAGE_COMP"}, begin=2.0, duration=2.5)
    assert win.frames["/cam/compressed"].t_ns.tolist() == t[2:5]
    assert read_rosbag(path, {"/cam/compressed": "SENSOR_IMAGE_COMP"}, begin=-1, duration=0).frames[
        "/cam/compressed"].t_ns.tolist() == t


def test_rig_data_rebased_after_reading(rig, tmp_path):
    back = read_rosbag(write_rosbag1(rig, tmp_path / "a.bag"), TOPICS).rebased()
    assert isinstance(back, RigData) and back.time_origin_ns > T0
    streams = list(back.imus.values()) + list(back.events.values()) + list(back.frames.values())
    assert min(int(s.t_ns[0]) for s in streams) == 0


def test_big_endian_cdr_decoding():
    """CDR big endian (encapsulation 0x0000), serialised by rosbags, decodes to the same values."""
    store = base_typestore(ros2=True)
    rng = np.random.default_rng(4)
    for n in (1, 2, 7):
        x, y = rng.integers(0, 640, n), rng.integers(0, 480, n)
        t = np.sort(rng.integers(T0, T0 + 10**9, n))
        p = rng.random(n) < 0.5
        le = rd.encode_event_array(T0, x, y, t, p, 640, 480, frame_id="c", cdr=True)
        msg = store.deserialize_cdr(le, "dvs_msgs/msg/EventArray")
        be = bytes(store.serialize_cdr(msg, "dvs_msgs/msg/EventArray", little_endian=False))
        assert be[:2] == b"\x00\x00"
        a = rd.decode_event_arrays([be], "be", cdr=True)
        assert np.array_equal(a.x, x) and np.array_equal(a.y, y) and np.array_equal(a.t_ns, t)
        assert np.array_equal(a.polarity, p) and a.width[0] == 640 and a.stamp_ns[0] == T0
    raw = bytes(rd.encode_imus([T0], [[1.0, 2.0, 3.0]], [[4.0, 5.0, 6.0]], "imu", cdr=True)[0])
    msg = store.deserialize_cdr(raw, "sensor_msgs/msg/Imu")
    be = bytes(store.serialize_cdr(msg, "sensor_msgs/msg/Imu", little_endian=False))
    t, v = rd.decode_imus([be, raw], "be", cdr=True)
    assert t.tolist() == [T0, T0] and v[:, rd.IMU_GYRO].tolist() == [[1, 2, 3]] * 2
    assert v[:, rd.IMU_ACCEL].tolist() == [[4, 5, 6]] * 2


def test_stored_definition_with_other_layout_is_refused(tmp_path):
    """An EventArray whose definition stored in the bag differs from dvs_msgs' layout is not decoded."""
    from ekalibr_torch.errors import DataFormatError

    other = ("std_msgs/Header header\nuint32 height\nuint32 width\ndvs_msgs/Event[] events\n" + "=" * 80 +
             "\nMSG: std_msgs/Header\nuint32 seq\ntime stamp\nstring frame_id\n" + "=" * 80 +
             "\nMSG: dvs_msgs/Event\nuint16 x\nuint16 y\ntime ts\nint8 polarity\nuint8 extra\n")
    path = tmp_path / "other.bag"
    with Writer1(path) as w:
        c = w.add_connection("/ev", "dvs_msgs/msg/EventArray", msgdef=other, md5sum="0" * 32)
        w.write(c, T0, rd.encode_event_array(T0, [1], [1], [T0], [1], 4, 4))
    with pytest.raises(DataFormatError, match="differs from the expected layout"):
        read_rosbag(path, {"/ev": "DVS_EVENT"})


def test_topic_with_two_connections_is_merged_in_time(tmp_path):
    """Two publishers on one topic (two ROS1 connections): messages come back merged in bag-time order."""
    store = base_typestore(False)
    t = T0 + np.arange(40) * 5_000_000
    raws = rd.encode_imus(t, np.arange(120.0).reshape(40, 3), np.ones((40, 3)), "imu")
    path = tmp_path / "two.bag"
    with Writer1(path) as w:
        ca = w.add_connection("/imu", "sensor_msgs/msg/Imu", typestore=store, callerid="/a")
        cb = w.add_connection("/imu", "sensor_msgs/msg/Imu", typestore=store, callerid="/b")
        for k in range(40):
            w.write(ca if k % 3 else cb, int(t[k]), raws[k])
    for kind in ("plain", "lz4"):
        p = path if kind == "plain" else tmp_path / "two_lz4.bag"
        if kind == "lz4":
            w = Writer1(p)
            w.set_compression(Writer1.CompressionFormat.LZ4)
            with w:
                ca = w.add_connection("/imu", "sensor_msgs/msg/Imu", typestore=store, callerid="/a")
                cb = w.add_connection("/imu", "sensor_msgs/msg/Imu", typestore=store, callerid="/b")
                for k in range(40):
                    w.write(ca if k % 3 else cb, int(t[k]), raws[k])
        imu = read_rosbag(p, {"/imu": "SENSOR_IMU"}).imus["/imu"]
        assert np.array_equal(imu.t_ns, t) and np.array_equal(imu.gyro, np.arange(120.0).reshape(40, 3))
