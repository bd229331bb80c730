"""Prophesee RAW (EVT 3.0 via the evt3 package, EVT 2.0 numpy) and event_camera_msgs/EventPacket bags.

References: the raw words themselves (time state, per-word Python decode of EVT 2.0), expelliarmus's decoded copy
of the EVT 3.0 sample, and the upstream decoder's (event_camera_py) expected counts and time sums.
"""
from __future__ import annotations

import time

import numpy as np
import pytest
from ekio_helpers import file_fingerprint
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ekalibr_torch.errors import DataFormatError
from ekalibr_torch.io import detect_format, read_any, read_prophesee_raw, read_rosbag
from ekalibr_torch.io import event_packet as ep
from ekalibr_torch.io import prophesee as pr

FUZZ = settings(max_examples=120, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
TOPIC = "/event_camera/events"


def _sample(shared_data, name):
    p = shared_data / "prophesee-evt-samples" / name
    if not p.exists():
        pytest.skip(f"{p} is absent")
    return p


def _body(path):
    data = path.read_bytes()
    lines, off = pr.read_header_lines(data, b"%", str(path))
    return data, off


def test_evt3_sample_against_decoded_copy_and_raw_time_words(shared_data):
    raw = _sample(shared_data, "evt3_sample.raw")
    ref = np.load(raw.with_suffix(".npy"))
    before = file_fingerprint(raw)
    rig = read_any(raw)
    assert file_fingerprint(raw) == before
    ev = rig.events["events"]
    assert (ev.width, ev.height) == (1280, 720) and len(ev) == len(ref) == 219_596
    # every event's x, y and polarity equals the decoded copy, in the same order
    assert np.array_equal(ev.x, ref["x"]) and np.array_equal(ev.y, ref["y"])
    assert np.array_equal(ev.polarity, ref["p"] == 1)
    # time: the decoded copy (expelliarmus) advances TIME_HIGH by 4096 us where the raw words do not; the raw
    # TIME_HIGH words of the file only take the values 0xb2d, 0xb2e, 0xb2f, so every true stamp lies in
    # [0xb2d000, 0xb2ffff] us, which our stamps do and the copy's (up to 0xb3a261) do not.
    data, off = _body(raw)
    words = np.frombuffer(data, "<u2", offset=off)
    highs = np.unique(words[(words >> 12) == 8] & 0xFFF)
    assert list(highs) == [0xB2D, 0xB2E, 0xB2F]
    t_us = ev.t_ns // 1000
    assert t_us.min() >= 0xB2D000 and t_us.max() <= 0xB2FFFF
    assert ref["t"].max() > 0xB2FFFF
    diff = ref["t"] - t_us
    assert np.all(diff % 4096 == 0)  # the two disagree only in whole TIME_HIGH steps
    k = int(np.argmax(diff != 0))
    assert k > 20000 and np.array_equal(ref["t"][:k], t_us[:k])  # and agree exactly before the copy's first slip
    # every stamp equals an independent decode of the raw words: the TIME_HIGH|TIME_LOW in force at each event
    # word, repeated by the word's event count (ADDR_X: 1, VECT_12 / VECT_8: the set bits of the mask)
    t_state, valid = pr.evt3_time_state(words)
    typ = words >> 12
    bits12 = np.unpackbits((words & 0xFFF).astype("<u2").view(np.uint8).reshape(-1, 2), axis=1).sum(1)
    bits8 = np.unpackbits((words & 0xFF).astype(np.uint8)[:, None], axis=1).sum(1)
    count = (np.where(typ == 2, 1, 0) + np.where(typ == 4, bits12, 0) + np.where(typ == 5, bits8, 0)).astype(np.int64)
    count[~valid] = 0
    assert np.array_equal(np.repeat(t_state, count), t_us)


def _evt2_reference(words):
    """Per-word Python decode of EVT 2.0 (the Prophesee spec), for a slice of the file."""
    out, high = [], None
    for w in words.tolist():
        typ = w >> 28
        if typ == 8:
            high = w & 0x0FFFFFFF
        elif typ <= 1 and high is not None:
            out.append(((high << 6) | ((w >> 22) & 0x3F), (w >> 11) & 0x7FF, w & 0x7FF, typ))
    return np.array(out, np.int64).reshape(-1, 4)


def test_evt2_sample_against_per_word_decode(shared_data):
    raw = _sample(shared_data, "evt2_sample.raw")
    assert detect_format(raw) == "prophesee_raw"
    rig = read_prophesee_raw(raw)
    ev = rig.events["events"]
    assert (ev.width, ev.height) == (640, 480) and len(ev) == 539_481
    data, off = _body(raw)
    words = np.frombuffer(data, "<u4", offset=off)
    n_cd = int(np.count_nonzero((words >> 28) <= 1))
    assert len(ev) == n_cd  # the file starts with a TIME_HIGH: every CD word is an event
    ref = _evt2_reference(words[:40000])
    m = len(ref)
    assert np.array_equal(ev.t_ns[:m], ref[:, 0] * 1000)
    assert np.array_equal(ev.x[:m], ref[:, 1]) and np.array_equal(ev.y[:m], ref[:, 2])
    assert np.array_equal(ev.polarity[:m], ref[:, 3] == 1)


def test_evt2_triggers_rollover_and_events_before_time(tmp_path):
    def cd(t_low, x, y, on):
        return (int(on) << 28) | (t_low << 22) | (x << 11) | y

    words = [cd(5, 1, 1, 1),  # before any TIME_HIGH: no time, dropped
             (8 << 28) | 0x0FFFFFFF, cd(63, 2, 3, 0), (0xA << 28) | (7 << 22) | (3 << 8) | 1,
             (8 << 28) | 0x1, cd(1, 4, 5, 1), (0xE << 28)]
    path = tmp_path / "t.raw"
    path.write_bytes(b"% evt 2.0\n% format EVT2;height=10;width=10\n% end\n" + np.array(words, "<u4").tobytes())
    rig = read_prophesee_raw(path)
    ev = rig.events["events"]
    assert list(ev.x) == [2, 4] and list(ev.y) == [3, 5] and list(ev.polarity) == [False, True]
    assert list(ev.t_ns // 1000) == [(0x0FFFFFFF << 6) | 63, ((1 << 28) + 1 << 6) | 1]  # 28-bit TIME_HIGH wrap
    tr = rig.triggers["events"]
    assert list(tr["t_ns"] // 1000) == [(0x0FFFFFFF << 6) | 7] and list(tr["id"]) == [3] and tr["edge"][0]
    assert rig.load_log["events"].non_increasing == 1


def test_raw_bad_input(tmp_path, shared_data):
    raw = _sample(shared_data, "evt3_sample.raw")
    data, off = _body(raw)
    cut = tmp_path / "cut.raw"
    cut.write_bytes(data[:off + 1001])
    with pytest.raises(DataFormatError, match=r"cut\.raw.*byte \d+"):
        read_prophesee_raw(cut)
    bad = bytearray(data)
    bad[off + 2001] = 0x90  # a word of undefined type 9
    p = tmp_path / "bad.raw"
    p.write_bytes(bytes(bad))
    with pytest.raises(DataFormatError, match=r"bad\.raw.*undefined type.*byte \d+"):
        read_prophesee_raw(p)
    for head, msg in ((b"% evt 2.1\n% geometry 10x10\n", "not supported"), (b"% plugin_name x\n", "encoding"),
                      (b"% evt 3.0\n", "geometry"), (b"junk", "not a Prophesee RAW")):
        q = tmp_path / "h.raw"
        q.write_bytes(head + bytes(64))
        with pytest.raises(DataFormatError, match=msg):
            read_prophesee_raw(q)
    e2 = _sample(shared_data, "evt2_sample.raw")
    d2, off2 = _body(e2)
    q = tmp_path / "cut2.raw"
    q.write_bytes(d2[:off2 + 4 * 1000 + 3])
    with pytest.raises(DataFormatError, match=r"cut2\.raw.*truncated.*byte \d+"):
        read_prophesee_raw(q)


@FUZZ
@given(enc=st.sampled_from(["evt2", "evt3"]), edits=st.lists(st.tuples(st.integers(0, 10**5), st.integers(0, 255)),
                                                             max_size=8),
       cut=st.one_of(st.none(), st.integers(0, 3000)), noise=st.binary(max_size=400), use_noise=st.booleans())
def test_fuzz_raw_decoders(enc, edits, cut, noise, use_noise):
    rng = np.random.default_rng(0)
    if enc == "evt2":
        w = np.concatenate([[8 << 28 | 100], (rng.integers(0, 2, 300) << 28) | (rng.integers(0, 64, 300) << 22)
                            | (rng.integers(0, 640, 300) << 11) | rng.integers(0, 480, 300)]).astype("<u4")
    else:
        w = np.array([0x8B2D, 0x6000] + [0x0000 | 5, 0x2000 | 7, 0x6001, 0x3000 | 10, 0x4FFF, 0x5FF] * 50, "<u2")
    base = w.tobytes()
    if use_noise:
        data = noise
    else:
        b = bytearray(base)
        for pos, val in edits:
            b[pos % len(b)] = val
        data = bytes(b[:cut]) if cut is not None else bytes(b)
    t = time.perf_counter()
    try:
        if enc == "evt2":
            x, y, tt, p, trig, _, _ = pr.decode_evt2(data, "fuzz.raw")
        else:
            x, y, tt, p, trig = pr.decode_evt3(data, 640, 480, "fuzz.raw")  # bounds: make_event_stream
        assert len(x) == len(y) == len(tt) == len(p)
    except DataFormatError as err:
        assert "fuzz.raw" in str(err)
    assert time.perf_counter() - t < 5.0


# ---------------------------------------------------------------------------------------- EventPacket bags
def _bags(shared_data):
    d = shared_data / "event-camera-msgs-bags"
    if not d.is_dir():
        pytest.skip("event-camera-msgs-bags is absent")
    return d


@pytest.mark.parametrize("which", ["test_events_1.bag", "test_events_1"])
def test_event_packet_evt3_bags_match_upstream_counts(shared_data, which):
    path = _bags(shared_data) / which
    before = file_fingerprint(path)
    rig = read_rosbag(path, {TOPIC: "PROPHESEE_EVENT"})
    assert file_fingerprint(path) == before
    ev = rig.events[TOPIC]
    assert int((~ev.polarity).sum()) == 218_291 and int(ev.polarity.sum()) == 125_183
    tr = rig.triggers[TOPIC]
    # upstream's counter names p == 0 "rise" (2,078) and never checks the other count (its fall assertion
    # re-checks rise); Prophesee's EXT_TRIGGER value bit is 1 on a rising edge
    assert int((~tr["edge"]).sum()) == 2_078 and int(tr["edge"].sum()) == 2_079
    # the upstream time sum (sensor us of all CD + trigger events): our bag-clock stamps minus the one offset
    first_stamp = 1675956550_318678998
    first_sensor = 7_139_840  # the first TIME_HIGH|TIME_LOW of the first packet
    t_us = (ev.t_ns - first_stamp) // 1000 + first_sensor
    tt_us = (tr["t_ns"] - first_stamp) // 1000 + first_sensor
    assert int(t_us.sum()) + int(tt_us.sum()) == 2_885_601_049_874


def test_event_packet_libcaer_cmp_mcap_matches_upstream_counts(shared_data):
    path = _bags(shared_data) / "test_events_2"  # metadata.yaml names no storage plugin: the .mcap is read
    rig = read_any(path, topics={TOPIC: "DVS_EVENT"})
    ev = rig.events[TOPIC]
    assert (ev.width, ev.height) == (346, 260)
    assert int((~ev.polarity).sum()) == 360_223 and int(ev.polarity.sum()) == 211_043
    assert TOPIC not in rig.triggers
    first_time_base_us = 1_744_227_144_732_712  # upstream's first sensor time of this bag
    assert int(ev.t_ns[0]) // 1000 == first_time_base_us
    assert int((ev.t_ns // 1000 - first_time_base_us).sum()) == 335_555_680_277


class _Msg:
    def __init__(self, payload, enc="libcaer", tb=0, w=10, h=10, big=False):
        self.events = np.frombuffer(payload, np.uint8)
        self.encoding = enc
        self.time_base = tb
        self.width, self.height, self.is_bigendian = w, h, big

        class S:
            sec, nanosec = 1, 0

        class H:
            stamp = S()

        self.header = H()


def test_libcaer_encoding_and_bad_packets():
    rec = np.zeros(3, dtype=[("d", "<u4"), ("t", "<i4")])
    rec["d"] = [1 | (1 << 1) | (4 << 2) | (7 << 17), 1 | (2 << 2) | (3 << 17), 0]  # the third is not valid
    rec["t"] = [(1 << 31) - 2, 5, 6]  # a rollover inside the packet
    d = ep.decode_event_packets([_Msg(rec.tobytes(), tb=1000)], "f.bag, topic /e")
    assert list(d.x) == [7, 3] and list(d.y) == [4, 2] and list(d.polarity) == [True, False]
    assert list(d.t_ns) == [1000 + ((1 << 31) - 2) * 1000, 1000 + ((1 << 31) + 5) * 1000]
    for msgs, pat in (([_Msg(b"\x00" * 7)], "8-byte"), ([_Msg(b"", enc="mono")], "'mono' is not supported"),
                      ([_Msg(b"", enc="evt3"), _Msg(b"")], "mixed"), ([_Msg(b"\x00" * 8, big=True)], "big-endian"),
                      ([_Msg(b"\x00" * 3, enc="evt3")], "16-bit"), ([_Msg(b"\x00" * 3, enc="libcaer_cmp")], "16-bit")):
        with pytest.raises(DataFormatError, match=pat) as ei:
            ep.decode_event_packets(msgs, "f.bag, topic /e")
        assert "f.bag, topic /e" in str(ei.value)


@FUZZ
@given(enc=st.sampled_from(["libcaer", "libcaer_cmp", "evt3"]), payload=st.binary(max_size=600),
       split=st.integers(0, 600))
def test_fuzz_event_packet_payloads(enc, payload, split):
    msgs = [_Msg(payload[:split], enc, w=64, h=48), _Msg(payload[split:], enc, w=64, h=48)]
    try:
        d = ep.decode_event_packets(msgs, "fuzz.bag, topic /e")
        assert len(d.x) == len(d.y) == len(d.t_ns) == len(d.polarity)
        if len(d.x):
            assert d.x.min() >= 0 and d.x.max() < 64 and d.y.min() >= 0 and d.y.max() < 48
    except DataFormatError as err:
        assert "fuzz.bag, topic /e" in str(err)
