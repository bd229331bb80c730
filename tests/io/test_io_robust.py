"""Bad input: truncated / corrupted / empty files, wrong topics, and fuzzing of every byte-level decoder.

Every failure must be a DataFormatError that names the file (and topic), raised in bounded time; inputs are
opened read-only and never modified.
"""
from __future__ import annotations

import time

import numpy as np
import pytest
from ekio_helpers import T0, TOPICS, build_aedat4, file_fingerprint, make_rig
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ekalibr_torch.data import EventStream, Frames, ImuSamples
from ekalibr_torch.errors import DataFormatError
from ekalibr_torch.io import (
    read_aedat4,
    read_any,
    read_detections_csv,
    read_npz,
    read_rosbag,
    write_npz,
    write_rosbag1,
    write_rosbag2,
)
from ekalibr_torch.io import _ros_decode as rd
from ekalibr_torch.io import aedat4 as a4

FUZZ = settings(max_examples=150, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
BOUND_S = 5.0  # every failure is reported within this wall time on the CI machine


def _expect_error(fn, *names):
    t = time.perf_counter()
    with pytest.raises(DataFormatError) as ei:
        fn()
    assert time.perf_counter() - t < BOUND_S
    for n in names:
        assert str(n) in str(ei.value), (n, str(ei.value))
    return str(ei.value)


def _check_rig_invariants(rig):
    for e in rig.events.values():
        assert isinstance(e, EventStream) and len(e.x) == len(e.t_ns)
    for i in rig.imus.values():
        assert isinstance(i, ImuSamples) and np.isfinite(i.gyro).all()
    for f in rig.frames.values():
        assert isinstance(f, Frames)


@pytest.fixture(scope="module")
def small_bag(tmp_path_factory):
    rig = make_rig(n_events=4000, seconds=0.5, seed=5)
    path = tmp_path_factory.mktemp("bags") / "small.bag"
    return write_rosbag1(rig, path, events_per_message=1000)


@pytest.fixture(scope="module")
def small_aedat4(tmp_path_factory):
    rng = np.random.default_rng(0)
    n = 2000
    t = np.sort(rng.integers(10**15, 10**15 + 10**6, n))
    rows = np.zeros((60, 11))
    rows[:, 0] = 10**15 + np.arange(60) * 1000
    rows[:, 1:] = rng.normal(size=(60, 10))
    rows[:, 3] = -1.0
    data = build_aedat4(t, rng.integers(0, 64, n), rng.integers(0, 48, n), rng.integers(0, 2, n), rows,
                        compression=1)
    path = tmp_path_factory.mktemp("aedat") / "small.aedat4"
    path.write_bytes(data)
    return path


def test_wrong_topic_lists_existing_topics(small_bag):
    msg = _expect_error(lambda: read_rosbag(small_bag, {"/davis/events": "DVS_EVENT"}), small_bag, "/davis/events")
    for topic, typ in (("/dvs/events", "dvs_msgs/msg/EventArray"), ("/dvs/imu", "sensor_msgs/msg/Imu"),
                       ("/dvs/image_raw", "sensor_msgs/msg/Image")):
        assert f"{topic} [{typ}]" in msg


def test_imu_topic_given_as_events(small_bag):
    msg = _expect_error(lambda: read_rosbag(small_bag, {"/dvs/imu": "DVS_EVENT"}), small_bag, "/dvs/imu")
    assert "sensor_msgs/msg/Imu" in msg and "dvs_msgs/msg/EventArray" in msg
    _expect_error(lambda: read_rosbag(small_bag, {"/dvs/events": "SENSOR_IMU_G"}), "/dvs/events", "sensor_msgs")
    _expect_error(lambda: read_rosbag(small_bag, {"/dvs/events": "NOT_A_TYPE"}), "NOT_A_TYPE")


def test_empty_topic_and_empty_window(tmp_path, small_bag):
    from rosbags.rosbag1 import Writer

    from ekalibr_torch.io._msgdefs import base_typestore

    path = tmp_path / "empty_topic.bag"
    with Writer(path) as w:
        c = w.add_connection("/imu", "sensor_msgs/msg/Imu", typestore=base_typestore(False))
        w.add_connection("/events", "dvs_msgs/msg/EventArray", typestore=base_typestore(False))
        for k, raw in enumerate(rd.encode_imus(T0 + np.arange(3), np.zeros((3, 3)), np.ones((3, 3)))):
            w.write(c, T0 + k, raw)
    _expect_error(lambda: read_rosbag(path, {"/imu": "SENSOR_IMU", "/events": "DVS_EVENT"}), path, "/events",
                  "empty")
    _expect_error(lambda: read_rosbag(small_bag, {"/dvs/imu": "SENSOR_IMU"}, begin=0.1013, duration=1e-6),
                  "/dvs/imu", "window")


@pytest.mark.parametrize("reader", ["rosbag", "aedat4", "any", "npz", "detections", "aedat2", "aedat3", "raw",
                                    "hdf5"])
def test_zero_byte_and_missing_files(tmp_path, reader):
    from ekalibr_torch.io import read_aedat2, read_aedat3, read_hdf5_events, read_prophesee_raw

    empty = tmp_path / "empty.bin"
    empty.write_bytes(b"")
    fn = {"rosbag": lambda p: read_rosbag(p, TOPICS), "aedat4": read_aedat4, "any": read_any, "npz": read_npz,
          "detections": lambda p: read_detections_csv(p, p, "cam0", 10, 10), "aedat2": read_aedat2,
          "aedat3": read_aedat3, "raw": read_prophesee_raw, "hdf5": read_hdf5_events}[reader]
    _expect_error(lambda: fn(empty), empty, "empty")
    _expect_error(lambda: fn(tmp_path / "missing.bag"), "missing.bag", "does not exist")


def test_truncated_bags(small_bag, tmp_path):
    data = small_bag.read_bytes()
    for frac in (0.02, 0.3, 0.6, 0.9, 0.999):
        p = tmp_path / f"trunc_{frac}.bag"
        p.write_bytes(data[:int(len(data) * frac)])
        _expect_error(lambda: read_rosbag(p, TOPICS), p)


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_truncated_rosbag2_storage_files(tmp_path, storage):
    rig = make_rig(n_events=2000, seconds=0.3, seed=6)
    folder = write_rosbag2(rig, tmp_path / "b2", storage=storage)
    (inner,) = [p for p in folder.iterdir() if p.suffix in (".db3", ".mcap")]
    data = inner.read_bytes()
    for frac in (0.05, 0.5, 0.99):
        p = tmp_path / f"trunc_{frac}{inner.suffix}"
        p.write_bytes(data[:int(len(data) * frac)])
        _expect_error(lambda: read_rosbag(p, TOPICS), p)


def test_corrupted_bags_raise_or_decode_consistently(small_bag, tmp_path):
    data = bytearray(small_bag.read_bytes())
    rng = np.random.default_rng(11)
    outcomes = []
    for k in range(12):
        bad = bytearray(data)
        pos = int(rng.integers(4096, len(bad) - 64))
        bad[pos:pos + 32] = rng.integers(0, 256, 32, dtype=np.uint8).tobytes()
        p = tmp_path / f"corrupt_{k}.bag"
        p.write_bytes(bytes(bad))
        t = time.perf_counter()
        try:
            _check_rig_invariants(read_rosbag(p, TOPICS, max_drop_fraction=1.0))
            outcomes.append("decoded")
        except DataFormatError as err:
            assert str(p) in str(err)
            outcomes.append("error")
        assert time.perf_counter() - t < BOUND_S
    assert "error" in outcomes  # most random 32-byte overwrites hit a length / header field


def test_event_array_length_mismatch_detected():
    raw = bytearray(rd.encode_event_array(T0, [1, 2], [3, 4], [T0, T0 + 1], [0, 1], 10, 10))
    raw[-26 - 4:-26] = (3).to_bytes(4, "little")  # count 3 but only 2 events present
    with pytest.raises(DataFormatError, match="file.bag, topic /ev"):
        rd.decode_event_arrays([bytes(raw)], "file.bag, topic /ev")


def test_truncated_and_corrupted_aedat4(small_aedat4, tmp_path, shared_data_optional):
    files = [small_aedat4] + shared_data_optional
    for src in files:
        data = src.read_bytes()
        for frac in (0.001, 0.01, 0.5, 0.97):
            p = tmp_path / f"{src.stem}_trunc_{frac}.aedat4"
            p.write_bytes(data[:max(1, int(len(data) * frac))])
            _expect_error(lambda: read_aedat4(p), p)
    data = bytearray(small_aedat4.read_bytes())
    rng = np.random.default_rng(3)
    for k in range(15):
        bad = bytearray(data)
        pos = int(rng.integers(0, len(bad) - 8))
        bad[pos:pos + 8] = rng.integers(0, 256, 8, dtype=np.uint8).tobytes()
        p = tmp_path / f"corrupt_{k}.aedat4"
        p.write_bytes(bytes(bad))
        t = time.perf_counter()
        try:
            _check_rig_invariants(read_aedat4(p, max_drop_fraction=1.0))
        except DataFormatError as err:
            assert str(p) in str(err)
        assert time.perf_counter() - t < BOUND_S


@pytest.fixture
def shared_data_optional():
    from ekio_helpers import SHARED_DATA

    p = SHARED_DATA / "davis346-aestream" / "davis.aedat4"
    return [p] if p.exists() else []


def test_inputs_are_never_modified(tmp_path):
    rig = make_rig(n_events=2000, seconds=0.3, seed=9)
    bag1 = write_rosbag1(rig, tmp_path / "a.bag")
    bag2 = write_rosbag2(rig, tmp_path / "b", storage="sqlite3")
    bag3 = write_rosbag2(rig, tmp_path / "c", storage="mcap")
    npz = write_npz(rig, tmp_path / "d.npz")
    for path in (bag1, bag2, bag3, npz):
        before = file_fingerprint(path)
        time.sleep(0.01)
        read_any(path, topics=TOPICS) if path.suffix != ".npz" else read_any(path)
        assert file_fingerprint(path) == before, path
    assert sorted(p.name for p in bag2.iterdir()) == ["b.db3", "metadata.yaml"]  # no journal / lock left


# ------------------------------------------------------------------------------------------------------ fuzz
def _valid_messages():
    rng = np.random.default_rng(0)
    out = {}
    for cdr in (False, True):
        out[("events", cdr)] = rd.encode_event_array(T0, rng.integers(0, 50, 5), rng.integers(0, 50, 5),
                                                     T0 + np.arange(5), [1, 0, 1, 0, 1], 50, 50, frame_id="f",
                                                     cdr=cdr)
        out[("imu", cdr)] = bytes(rd.encode_imus(T0 + np.arange(1), np.ones((1, 3)), np.ones((1, 3)), "i", cdr)[0])
        out[("image", cdr)] = rd.encode_image(T0, np.zeros((3, 4), np.uint8), cdr=cdr)
    out[("cimage", False)] = rd.encode_compressed_image(T0, np.zeros((3, 4), np.uint8))
    return out


VALID = _valid_messages()


def _decode(kind, cdr, raw):
    if kind == "events":
        a = rd.decode_event_arrays([raw, raw], "fuzz.bag, topic /ev", cdr)
        assert len(a.x) == len(a.t_ns) == int(a.counts.sum()) and a.stamp_ns.shape == (2,)
    elif kind == "imu":
        t, v = rd.decode_imus([raw], "fuzz.bag, topic /imu", cdr)
        assert t.shape == (1,) and v.shape == (1, rd.IMU_NF64)
    elif kind == "image":
        _, img = rd.decode_image(raw, "fuzz.bag, topic /img", cdr)
        assert img.dtype == np.uint8 and img.ndim in (2, 3)
    else:
        _, img = rd.decode_compressed_image(raw, "fuzz.bag, topic /img", cdr)
        assert img.dtype == np.uint8


def _mutate(data: bytes, edits, cut):
    b = bytearray(data)
    for pos, val in edits:
        if b:
            b[pos % len(b)] = val
    return bytes(b[:cut]) if cut is not None else bytes(b)


@FUZZ
@given(key=st.sampled_from(sorted(VALID)), edits=st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 255)),
                                                          max_size=6),
       cut=st.one_of(st.none(), st.integers(0, 400)), noise=st.binary(max_size=80), use_noise=st.booleans())
def test_fuzz_ros_decoders(key, edits, cut, noise, use_noise):
    kind, cdr = key
    raw = noise if use_noise else _mutate(VALID[key], edits, cut)
    try:
        _decode(kind, cdr, raw)
    except DataFormatError as err:
        assert "fuzz.bag, topic /" in str(err)


@pytest.fixture(scope="module")
def aedat_packets(small_aedat4):
    streams = a4.scan_aedat4(small_aedat4.read_bytes(), "x")
    return {"EVTS": streams[0].packets[0], "IMUS": streams[1].packets[0]}


@FUZZ
@given(which=st.sampled_from(["EVTS", "IMUS", "FRME", "file"]),
       edits=st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 255)), min_size=1, max_size=6),
       cut=st.one_of(st.none(), st.integers(0, 5000)), noise=st.binary(max_size=200), use_noise=st.booleans())
def test_fuzz_aedat4_decoders(aedat_packets, small_aedat4, which, edits, cut, noise, use_noise):
    if which == "file":
        base = small_aedat4.read_bytes()
        data = (a4.MAGIC + noise) if use_noise else _mutate(base, edits, cut)
        try:
            streams = a4.scan_aedat4(data, "fuzz.aedat4")
            for s in streams.values():
                for pk in s.packets:
                    fn = {"EVTS": a4.decode_event_packet, "IMUS": a4.decode_imu_packet,
                          "FRME": a4.decode_frame_packet}.get(s.type)
                    if fn:
                        fn(pk, "fuzz.aedat4")
        except DataFormatError as err:
            assert "fuzz.aedat4" in str(err)
        return
    base = aedat_packets.get(which, aedat_packets["EVTS"])
    data = noise if use_noise else _mutate(base, edits, cut)
    fn = {"EVTS": a4.decode_event_packet, "IMUS": a4.decode_imu_packet, "FRME": a4.decode_frame_packet}[which]
    try:
        out = fn(data, "fuzz.aedat4, packet 0")
        if which == "EVTS":
            off, n = out
            assert 0 <= off and off + 16 * n <= len(data)
        elif which == "IMUS":
            assert out.ndim == 2 and out.shape[1] == 11
    except DataFormatError as err:
        assert "fuzz.aedat4" in str(err)


@settings(max_examples=40, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(noise=st.binary(min_size=1, max_size=300), prefix=st.sampled_from([b"", b"#ROSBAG V2.0\n", b"PK\x03\x04",
                                                                          b"#!AER-DAT4.0\r\n", b"#!AER-DAT2.0\r\n",
                                                                          b"#!AER-DAT3.1\r\n#!END-HEADER\r\n",
                                                                          b"% evt 3.0\n% geometry 64x48\n",
                                                                          b"% evt 2.0\n% geometry 64x48\n",
                                                                          b"\x89HDF\r\n\x1a\n"]))
def test_fuzz_file_readers(tmp_path, noise, prefix):
    p = tmp_path / "fuzz.bin"
    p.write_bytes(prefix + noise)
    try:
        read_any(p, topics=TOPICS)
    except DataFormatError as err:
        assert str(p) in str(err)
    try:
        read_detections_csv(p, p, "cam0", 10, 10)
    except DataFormatError as err:
        assert str(p) in str(err)
