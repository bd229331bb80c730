"""jAER AEDAT 2.0: the real DVS128 recordings of shared/data, jAER address layouts, bad input and fuzzing."""
from __future__ import annotations

import struct
import time

import numpy as np
import pytest
from ekio_helpers import build_aedat2, file_fingerprint
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ekalibr_torch.errors import DataFormatError
from ekalibr_torch.io import detect_format, read_aedat2, read_any
from ekalibr_torch.io import aedat2 as a2

FUZZ = settings(max_examples=150, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


def _dvs128_files(shared_data):
    files = sorted((shared_data / "dvs128-blinking-checkerboard").glob("checkerboard_*.aedat"))
    if not files:
        pytest.skip("dvs128-blinking-checkerboard is absent")
    return files


def test_real_dvs128_files_against_per_record_struct_decode(shared_data):
    files = _dvs128_files(shared_data)
    assert len(files) == 11
    listing = sorted(x.name for x in files[0].parent.iterdir())
    for f in files:
        raw = f.read_bytes()
        before = file_fingerprint(f)
        rig = read_any(f)
        ev = rig.events["events"]
        assert (ev.width, ev.height) == (128, 128)
        # independent reference: the header ends at the first line not starting with '#'; SOURCE.txt's formulas
        p = 0
        while raw[p:p + 1] == b"#":
            p = raw.index(b"\n", p) + 1
        assert len(ev) == (len(raw) - p) // 8  # no special events in these files: every record is a DVS event
        for k in list(range(0, 200)) + list(range(len(ev) - 50, len(ev))):
            addr, ts = struct.unpack_from(">ii", raw, p + 8 * k)
            assert ev.t_ns[k] == ts * 1000
            assert ev.x[k] == 127 - ((addr >> 1) & 0x7F)
            assert ev.y[k] == 127 - ((addr >> 8) & 0x7F)  # jAER y up -> image row
            assert ev.polarity[k] == bool(addr & 1)
        assert file_fingerprint(f) == before
    assert sorted(x.name for x in files[0].parent.iterdir()) == listing  # nothing written next to the input


@pytest.mark.parametrize("sensor", ["dvs128", "davis240", "davis346"])
def test_synthetic_layouts_roundtrip_with_special_words_and_wrap(tmp_path, sensor):
    rng = np.random.default_rng(1)
    w, h, _ = a2.SENSORS[sensor]
    n = 5000
    x, y, on = rng.integers(0, w, n), rng.integers(0, h, n), rng.integers(0, 2, n)
    t = np.sort(rng.integers((1 << 31) - 3000, (1 << 31) + 3000, n))  # crosses the int32 wrap
    if sensor == "dvs128":
        extra = [(0x8000, int(t[100])), (0x8000, int(t[4000]))]  # external input (special) events
    else:
        extra = [(0x400, int(t[100])), (0x400, int(t[4000])),  # external input
                 (0x80000000 | (5 << 12) | 17, int(t[10])),  # APS sample
                 (0x80000C00 | (3 << 28) | (1234 << 12), int(t[20]))]  # IMU word
    chip = {"dvs128": "ch.unizh.ini.jaer.chip.retina.DVS128", "davis240": "eu.seebetter.ini.chips.davis.DAVIS240C",
            "davis346": "eu.seebetter.ini.chips.davis.Davis346B"}[sensor]
    for header in (chip, None):  # the sensor comes from the AEChip line, or is guessed from the addresses
        path = tmp_path / f"{sensor}_{header is None}.aedat"
        path.write_bytes(build_aedat2(x, y, t, on, sensor, extra, header))
        assert detect_format(path) == "aedat2"
        rig = read_aedat2(path)
        ev = rig.events["events"]
        assert (ev.width, ev.height) == (w, h)
        assert np.array_equal(ev.t_ns, t * 1000)
        assert np.array_equal(ev.x, x) and np.array_equal(ev.y, y) and np.array_equal(ev.polarity, on == 1)
        assert np.array_equal(rig.triggers["events"]["t_ns"], np.array([t[100], t[4000]]) * 1000)


def test_wrong_sensor_and_wrong_format_are_typed_errors(tmp_path):
    rng = np.random.default_rng(2)
    path = tmp_path / "d346.aedat"
    path.write_bytes(build_aedat2(rng.integers(0, 346, 100), rng.integers(0, 260, 100), np.arange(100), np.ones(100),
                                  "davis346"))
    with pytest.raises(DataFormatError, match=r"d346\.aedat.*byte \d+"):
        read_aedat2(path, sensor="dvs128")
    with pytest.raises(DataFormatError, match="unknown sensor"):
        read_aedat2(path, sensor="atis")
    other = tmp_path / "x.aedat"
    other.write_bytes(b"#!AER-DAT4.0\r\n" + bytes(50))
    with pytest.raises(DataFormatError, match=r"x\.aedat.*not a jAER AEDAT 2\.0"):
        read_aedat2(other)
    back = tmp_path / "back.aedat"
    back.write_bytes(build_aedat2([1, 2, 3], [1, 2, 3], [5_000_000, 6_000_000, 10], [1, 0, 1]))
    with pytest.raises(DataFormatError, match=r"back\.aedat.*jumps back.*byte \d+"):
        read_aedat2(back)


def test_truncated_and_corrupted(tmp_path, shared_data):
    src = _dvs128_files(shared_data)[1]
    data = src.read_bytes()
    for cut in (5, 100, 230, 1001, len(data) // 2 + 3, len(data) - 1):
        p = tmp_path / f"trunc_{cut}.aedat"
        p.write_bytes(data[:cut])
        with pytest.raises(DataFormatError) as ei:
            read_aedat2(p)
        assert str(p) in str(ei.value) and "byte" in str(ei.value)
    rng = np.random.default_rng(3)
    outcomes = []
    for k in range(20):
        bad = bytearray(data)
        pos = int(rng.integers(216, len(bad) - 8))
        bad[pos:pos + 8] = rng.integers(0, 256, 8, dtype=np.uint8).tobytes()
        p = tmp_path / f"corrupt_{k}.aedat"
        p.write_bytes(bytes(bad))
        try:
            ev = read_aedat2(p, max_drop_fraction=0.0).events["events"]
            assert len(ev) == (len(data) - 216) // 8
            outcomes.append("decoded")
        except DataFormatError as err:
            assert str(p) in str(err) and "byte" in str(err)
            outcomes.append("error")
    assert "error" in outcomes  # random bytes in the high address bits / timestamps are caught


@FUZZ
@given(edits=st.lists(st.tuples(st.integers(0, 10**5), st.integers(0, 255)), max_size=6),
       cut=st.one_of(st.none(), st.integers(0, 2000)), noise=st.binary(max_size=300), use_noise=st.booleans(),
       sensor=st.sampled_from(["auto", "dvs128", "davis346"]))
def test_fuzz_aedat2_decoder(edits, cut, noise, use_noise, sensor):
    rng = np.random.default_rng(0)
    base = build_aedat2(rng.integers(0, 128, 200), rng.integers(0, 128, 200), np.arange(200) * 10,
                        rng.integers(0, 2, 200))
    if use_noise:
        data = a2.MAGIC + noise
    else:
        b = bytearray(base)
        for pos, val in edits:
            b[pos % len(b)] = val
        data = bytes(b[:cut]) if cut is not None else bytes(b)
    t = time.perf_counter()
    try:
        out = a2.decode_aedat2(data, "fuzz.aedat", sensor)
        assert len(out["x"]) == len(out["t_us"]) == len(out["polarity"])
        if len(out["x"]):
            assert 0 <= out["x"].min() and out["x"].max() < out["width"]
            assert 0 <= out["y"].min() and out["y"].max() < out["height"]
    except DataFormatError as err:
        assert "fuzz.aedat" in str(err)
    assert time.perf_counter() - t < 5.0
