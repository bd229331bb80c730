"""AEDAT 3.1: polarity / special / IMU6 / frame packets of files written to the cAER layout, bad input, fuzzing."""
from __future__ import annotations

import time

import numpy as np
import pytest
from ekio_helpers import aedat3_frame, aedat3_imu6, aedat3_packet, aedat3_polarity, build_aedat3, file_fingerprint
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ekalibr_torch.errors import DataFormatError
from ekalibr_torch.io import detect_format, read_aedat3, read_any
from ekalibr_torch.io import aedat3 as a3

FUZZ = settings(max_examples=150, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


def _recording(seed=0):
    rng = np.random.default_rng(seed)
    n = 3000
    t = np.sort(rng.integers((1 << 31) - 5000, (1 << 31) + 5000, n))  # crosses the 31-bit overflow
    x, y, on = rng.integers(0, 346, n), rng.integers(0, 260, n), rng.integers(0, 2, n)
    lo = t < (1 << 31)
    pk = [aedat3_packet(1, aedat3_polarity(x[lo], y[lo], t[lo], on[lo]), 8, int(lo.sum()), 0),
          aedat3_packet(1, aedat3_polarity(x[~lo], y[~lo], t[~lo], on[~lo]), 8, int((~lo).sum()), 1)]
    ti = (1 << 31) - 4000 + np.arange(8) * 1000
    acc, gyr = rng.normal(size=(8, 3)).astype(np.float32), rng.normal(size=(8, 3)).astype(np.float32)
    pk.append(aedat3_packet(3, aedat3_imu6(ti[:4], acc[:4], gyr[:4]), 36, 4, 0))
    pk.append(aedat3_packet(3, aedat3_imu6(ti[4:], acc[4:], gyr[4:]), 36, 4, 1))
    img = rng.integers(0, 1 << 16, (260, 346), dtype=np.uint16)
    fr = aedat3_frame(1000, 3000, img)
    pk.append(aedat3_packet(2, fr, len(fr), 1, 0))
    special = np.zeros(3, dtype=[("d", "<u4"), ("t", "<i4")])
    special["d"] = [1 | (2 << 1), 1 | (3 << 1), 1 | (0 << 1)]  # rising, falling, timestamp wrap (not a trigger)
    special["t"] = [100, 200, 300]
    pk.append(aedat3_packet(0, special.tobytes(), 8, 3, 0))
    return build_aedat3(pk), dict(t=t, x=x, y=y, on=on, ti=ti, acc=acc, gyr=gyr, img=img)


def test_roundtrip_all_packet_types(tmp_path):
    data, ref = _recording()
    path = tmp_path / "rec.aedat"
    path.write_bytes(data)
    before = file_fingerprint(path)
    assert detect_format(path) == "aedat3"
    rig = read_any(path)
    assert file_fingerprint(path) == before and sorted(p.name for p in tmp_path.iterdir()) == ["rec.aedat"]
    ev = rig.events["events"]
    assert (ev.width, ev.height) == (346, 260)
    assert np.array_equal(ev.t_ns, ref["t"] * 1000)
    assert np.array_equal(ev.x, ref["x"]) and np.array_equal(ev.y, ref["y"]) and np.array_equal(ev.polarity,
                                                                                                ref["on"] == 1)
    imu = rig.imus["imu"]
    assert np.array_equal(imu.t_ns, ref["ti"] * 1000)
    assert np.allclose(imu.gyro, ref["gyr"].astype(np.float64) * np.pi / 180.0)
    assert np.allclose(imu.accel, ref["acc"].astype(np.float64) * 9.81)
    fr = rig.frames["frames"]
    assert list(fr.t_ns) == [2000 * 1000] and list(fr.exposure_ns) == [2000 * 1000]
    assert np.array_equal(fr.images[0], (ref["img"] >> 8).astype(np.uint8))
    tr = rig.triggers["events"]
    assert list(tr["t_ns"]) == [100_000, 200_000] and list(tr["edge"]) == [True, False]


def test_invalid_events_and_unknown_device(tmp_path):
    pol = aedat3_polarity([1, 2, 3], [1, 2, 3], [10, 20, 30], [1, 1, 0], valid=[1, 0, 1])
    path = tmp_path / "v.aedat"
    path.write_bytes(build_aedat3([aedat3_packet(1, pol, 8, 3)], device="DVS128"))
    ev = read_aedat3(path).events["events"]
    assert list(ev.x) == [1, 3] and (ev.width, ev.height) == (128, 128)
    path.write_bytes(build_aedat3([aedat3_packet(1, pol, 8, 3)], device="Mystery"))
    with pytest.raises(DataFormatError, match=r"v\.aedat.*unknown resolution"):
        read_aedat3(path)
    assert len(read_aedat3(path, width=10, height=10).events["events"]) == 2


def test_truncated_and_corrupted(tmp_path):
    data, _ = _recording(1)
    for cut in (8, 60, 110, 200, len(data) // 3, len(data) - 5):
        p = tmp_path / f"t{cut}.aedat"
        p.write_bytes(data[:cut])
        with pytest.raises(DataFormatError) as ei:
            read_aedat3(p)
        assert str(p) in str(ei.value) and "byte" in str(ei.value), str(ei.value)
    rng = np.random.default_rng(4)
    outcomes = []
    for k in range(20):
        bad = bytearray(data)
        pos = int(rng.integers(100, len(bad) - 8))
        bad[pos:pos + 8] = rng.integers(0, 256, 8, dtype=np.uint8).tobytes()
        p = tmp_path / f"c{k}.aedat"
        p.write_bytes(bytes(bad))
        t = time.perf_counter()
        try:
            read_aedat3(p, max_drop_fraction=1.0)
            outcomes.append("decoded")
        except DataFormatError as err:
            assert str(p) in str(err)
            outcomes.append("error")
        assert time.perf_counter() - t < 5.0
    with pytest.raises(DataFormatError, match="not an AEDAT 3"):
        (tmp_path / "w.aedat").write_bytes(b"#!AER-DAT2.0\r\n" + bytes(16))
        read_aedat3(tmp_path / "w.aedat")


@pytest.mark.slow
@FUZZ
@given(edits=st.lists(st.tuples(st.integers(0, 10**5), st.integers(0, 255)), max_size=6),
       cut=st.one_of(st.none(), st.integers(0, 4000)), noise=st.binary(max_size=300), use_noise=st.booleans())
def test_fuzz_aedat3(tmp_path, edits, cut, noise, use_noise):
    rng = np.random.default_rng(0)
    pol = aedat3_polarity(rng.integers(0, 346, 100), rng.integers(0, 260, 100), np.arange(100), np.ones(100))
    base = build_aedat3([aedat3_packet(1, pol, 8, 100), aedat3_packet(3, aedat3_imu6(np.arange(3), np.ones((3, 3)),
                                                                                   np.ones((3, 3))), 36, 3)])
    if use_noise:
        data = base[:base.index(b"#!END-HEADER") + 14] + noise
    else:
        b = bytearray(base)
        for pos, val in edits:
            b[pos % len(b)] = val
        data = bytes(b[:cut]) if cut is not None else bytes(b)
    p = tmp_path / "fuzz.aedat"
    p.write_bytes(data)
    t = time.perf_counter()
    try:
        rig = read_aedat3(p, max_drop_fraction=1.0)
        for e in rig.events.values():
            assert len(e.x) == len(e.t_ns)
    except DataFormatError as err:
        assert str(p) in str(err)
    assert time.perf_counter() - t < 5.0
    try:  # the packet scanner alone on the same bytes: a typed error or a packet list inside the file
        _, packets = a3.scan_aedat3(data, "fuzz.aedat")
        assert all(start <= len(data) for *_, start in packets)
    except DataFormatError as err:
        assert "fuzz.aedat" in str(err)
