"""``event_camera_msgs/EventPacket`` (metavision_driver, libcaer_driver): payload decoding, numpy-vectorised.

Message: header, height, width, seq, time_base, encoding, is_bigendian, uint8[] events (an opaque payload).
Encodings:
    ``evt3``     Prophesee EVT 3.0 words. The payloads of one topic form one continuous EVT 3.0 stream (the
                 upstream decoder keeps its time state from packet to packet), decoded at once by the ``evt3``
                 package; triggers with numpy (``prophesee.evt3_time_state``). Stamps are sensor time; they
                 are put on the bag clock with one offset per topic, header stamp of the first packet minus its
                 first sensor time, so the sensor clock's spacing is kept exactly.
    ``libcaer``  libcaer polarity events, 8 bytes each (u32 data: valid bit 0, polarity bit 1, y bits 2-16,
                 x bits 17-31; i32 timestamp us). Host time = time_base (ns) + timestamp * 1000, plus 2^31 us
                 at a rollover inside the packet (the upstream rule).
    ``libcaer_cmp`` libcaer_driver's compressed 16-bit words (code = bits 12-15: 0 TIME_HIGH (time bits
                 12-23), 1 TIME_LOW (bits 0-11), 2 ADDR_X (x = bits 0-10), 3 ADDR_Y (y = bits 0-10, polarity
                 bit 11: one event at the current x), 4 VECT_BASE_Y (y base, polarity), 5 VECT_8 (8-bit mask
                 of events at y base + i; the base moves by 8 after each)). The time restarts at 0 in every
                 packet: host time = time_base (ns) + time (us) * 1000. x / polarity / y base carry over.
    The deprecated ``mono`` is refused with an error naming it.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ekalibr_torch.errors import DataFormatError

MSGTYPE = "event_camera_msgs/msg/EventPacket"
MSGDEF = ("std_msgs/Header header\nuint32 height\nuint32 width\nuint64 seq\nuint64 time_base\nstring encoding\n"
          "bool is_bigendian\nuint8[] events\n")
ENCODINGS = ("evt3", "libcaer", "libcaer_cmp")


@dataclass
class DecodedPackets:
    """Events of one topic (message order), with the triggers; stamps int64 ns on the bag clock."""

    x: np.ndarray
    y: np.ndarray
    t_ns: np.ndarray
    polarity: np.ndarray
    width: int
    height: int
    trigger_t_ns: np.ndarray
    trigger_edge: np.ndarray
    trigger_id: np.ndarray
    sensor_t_us: np.ndarray | None = None  # evt3: decoder time (us), before the offset to the bag clock
    trigger_sensor_t_us: np.ndarray | None = None


def decode_event_packets(msgs: list, where: str) -> DecodedPackets:
    """Decode the deserialised EventPacket messages of one topic (rosbags message objects, bag order).

    Raises:
        DataFormatError: unsupported or mixed encodings, big-endian payloads, sizes that do not match the
            encoding, undecodable EVT 3.0 data (naming the message and byte offset inside its payload).
    """
    if not msgs:
        raise DataFormatError(f"{where}: no EventPacket messages")
    encs = {str(m.encoding) for m in msgs}
    if len(encs) > 1:
        raise DataFormatError(f"{where}: mixed payload encodings {sorted(encs)} in one topic")
    enc = encs.pop()
    if enc not in ENCODINGS:
        raise DataFormatError(f"{where}: EventPacket encoding {enc!r} is not supported (supported: "
                              f"{list(ENCODINGS)})")
    if any(bool(m.is_bigendian) for m in msgs):
        raise DataFormatError(f"{where}: big-endian EventPacket payloads are not supported")
    width = max(int(m.width) for m in msgs)
    height = max(int(m.height) for m in msgs)
    payloads = [np.asarray(m.events, dtype=np.uint8).ravel() for m in msgs]
    stamps = np.array([int(m.header.stamp.sec) * 1_000_000_000 + int(m.header.stamp.nanosec) for m in msgs],
                      np.int64)
    if width <= 0 or height <= 0:
        raise DataFormatError(f"{where}: the EventPacket messages carry no width/height")
    if enc == "evt3":
        _whole_words(payloads, 2, "EVT 3.0", "16-bit words", where)
        return _evt3(payloads, stamps, width, height, where)
    time_base = np.array([int(m.time_base) for m in msgs], np.uint64).astype(np.int64)
    if enc == "libcaer_cmp":
        _whole_words(payloads, 2, "libcaer_cmp", "16-bit words", where)
        return _libcaer_cmp(payloads, time_base, width, height, where)
    _whole_words(payloads, 8, "libcaer", "8-byte polarity events", where)
    return _libcaer(payloads, time_base, width, height, where)


def _whole_words(payloads, size: int, encoding: str, unit: str, where: str) -> None:
    """Refuse the first payload whose length is not a multiple of ``size`` bytes, naming the message."""
    for i, pl in enumerate(payloads):
        if len(pl) % size:
            raise DataFormatError(f"{where}, message {i}: {encoding} payload of {len(pl)} bytes is not a whole "
                                  f"number of {unit}")


def _evt3(payloads, stamps, width, height, where) -> DecodedPackets:
    from ekalibr_torch.io.prophesee import decode_evt3, evt3_time_state

    stream = np.concatenate(payloads) if len(payloads) > 1 else payloads[0]
    x, y, t_us, pol, trig = decode_evt3(stream.tobytes(), width, height, where)
    # bag-clock offset: the first packet's stamp against the first valid sensor time of the stream
    t_state, valid = evt3_time_state(stream.view("<u2"))
    if not valid.any():
        raise DataFormatError(f"{where}: the EventPacket payloads carry no EVT 3.0 time (TIME_HIGH + TIME_LOW)")
    t0_us = int(t_state[int(np.argmax(valid))])
    off = int(stamps[0]) - t0_us * 1000
    inside = (x < width) & (y < height)  # the upstream decoder drops events outside the geometry
    if not inside.all():
        x, y, t_us, pol = x[inside], y[inside], t_us[inside], pol[inside]
    return DecodedPackets(x, y, t_us * 1000 + off, pol, width, height, trig["t_us"] * 1000 + off, trig["edge"],
                          trig["id"], t_us, trig["t_us"])


def _libcaer(payloads, time_base, width, height, where) -> DecodedPackets:
    sizes = np.array([len(p) for p in payloads], np.int64)
    raw = np.concatenate(payloads) if payloads else np.zeros(0, np.uint8)
    rec = raw.view(np.dtype([("d", "<u4"), ("t", "<i4")]))
    counts = sizes // 8
    pkt = np.repeat(np.arange(len(payloads)), counts)
    ts = rec["t"].astype(np.int64)
    # a rollover of the 31-bit us counter inside a packet bumps the rest of that packet by 2^31 us
    roll = np.zeros(len(ts), np.int64)
    if len(ts) > 1:
        step = (ts[1:] < ts[:-1]) & (pkt[1:] == pkt[:-1])
        roll[1:] = np.cumsum(step)
        first = np.concatenate([[0], np.cumsum(counts)[:-1]])[counts > 0]
        roll -= np.repeat(roll[first], counts[counts > 0])
    t_ns = time_base[pkt] + (ts + (roll << 31)) * 1000
    d = rec["d"]
    valid = (d & 1) != 0
    x = ((d >> 17) & 0x7FFF).astype(np.int32)[valid]
    y = ((d >> 2) & 0x7FFF).astype(np.int32)[valid]
    e = np.zeros(0, np.int64)
    return DecodedPackets(x, y, t_ns[valid], ((d >> 1) & 1)[valid] != 0, width, height, e, np.zeros(0, bool),
                          np.zeros(0, np.int16))


def _last_index(mask: np.ndarray) -> np.ndarray:
    """Index of the last True at or before every position (-1 before the first)."""
    return np.maximum.accumulate(np.where(mask, np.arange(len(mask)), -1))


def _libcaer_cmp(payloads, time_base, width, height, where) -> DecodedPackets:
    sizes = np.array([len(p) // 2 for p in payloads], np.int64)
    w = (np.concatenate(payloads) if len(payloads) > 1 else payloads[0]).view("<u2")
    n = len(w)
    code = w >> 12
    val = (w & 0xFFF).astype(np.int64)
    pkt = np.repeat(np.arange(len(payloads)), sizes)
    pkt_start = (np.cumsum(sizes) - sizes)[pkt]
    # time: the last TIME_HIGH / TIME_LOW of the same packet (0 when none yet)
    lh = _last_index(code == 0)
    ll = _last_index(code == 1)
    high = np.where(lh >= pkt_start, val[np.maximum(lh, 0)], 0)
    low = np.where(ll >= pkt_start, val[np.maximum(ll, 0)], 0)
    t_ns = time_base[pkt] + ((high << 12) | low) * 1000
    lx = _last_index(code == 2)
    ex = np.where(lx >= 0, val[np.maximum(lx, 0)] & 0x7FF, 0)
    # single events
    iy = np.flatnonzero(code == 3)
    xs, ys = ex[iy], val[iy] & 0x7FF
    ps, ts = (val[iy] >> 11) & 1, t_ns[iy]
    # vector events: y = base + 8 * (VECT_8 words since the base) + bit
    is_b = code == 4
    is_v = code == 5
    lb = _last_index(is_b)
    v_since = np.cumsum(is_v)
    v_at_base = np.where(lb >= 0, v_since[np.maximum(lb, 0)], 0)
    iv = np.flatnonzero(is_v)
    k = v_since[iv] - 1 - v_at_base[iv]
    base = np.where(lb[iv] >= 0, val[np.maximum(lb[iv], 0)] & 0x7FF, 0) + 8 * k
    pol_v = np.where(lb[iv] >= 0, (val[np.maximum(lb[iv], 0)] >> 11) & 1, 0)
    bits = np.unpackbits((val[iv] & 0xFF).astype(np.uint8)[:, None], axis=1, bitorder="little")
    r, b = np.nonzero(bits)
    xv, yv, pv, tv = ex[iv][r], base[r] + b, pol_v[r], t_ns[iv][r]
    # word order of all events (singles and vector bits), as the upstream decoder emits them
    key = np.concatenate([iy * 8, iv[r] * 8 + b])
    order = np.argsort(key, kind="stable")
    x = np.concatenate([xs, xv])[order]
    y = np.concatenate([ys, yv])[order]
    p = np.concatenate([ps, pv])[order] != 0
    t = np.concatenate([ts, tv])[order]
    inside = (x < width) & (y < height)
    e = np.zeros(0, np.int64)
    del n
    return DecodedPackets(x[inside].astype(np.int32), y[inside].astype(np.int32), t[inside], p[inside], width,
                          height, e, np.zeros(0, bool), np.zeros(0, np.int16))
