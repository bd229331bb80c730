"""jAER AEDAT 2.0 reader (DVS128, DAVIS240/346/640 recorded with jAER or cAER's AEDAT 2 output), numpy-vectorised.

File layout:
    text header lines starting with ``#`` (first ``#!AER-DAT2.0``; jAER may write ``# AEChip: <java class>``),
    then one 8-byte record per address-event: big-endian int32 address, big-endian int32 timestamp (us).
Address layouts (jAER's event extractors):
    DVS128   polarity = bit 0, x_raw = bits 1-7, y_raw = bits 8-14, bit 15 = external/special event.
             jAER: x = 127 - x_raw, y = y_raw with y pointing up (origin bottom-left).
    DAVIS    bit 31 set: APS (frame ADC) or IMU sample (bits 10-11 = 3), not decoded here.
             bit 31 clear: bits 10-11 = 01 is an external input (trigger) event, otherwise a DVS event with
             polarity = bit 11, x_raw = bits 12-21, y_raw = bits 22-30. jAER: x = width-1 - x_raw, y = y_raw up.
Output convention: ``EventStream`` image coordinates (origin top-left, rows down), so
    column = jAER x and row = height-1 - jAER y, i.e. the sensor image as the user sees it.
Timestamps: int32 us that wrap at 2^31 us (~36 min); they are unwrapped, converted to int64 ns.
"""
from __future__ import annotations

import numpy as np

from ekalibr_torch.data import RigData
from ekalibr_torch.errors import DataFormatError
from ekalibr_torch.io._assemble import finish_rig, make_event_stream
from ekalibr_torch.io._common import DropCounts, existing_file, read_header_lines

MAGIC = b"#!AER-DAT2"
RECORD = np.dtype([("addr", ">u4"), ("t", ">i4")])

#: sensor -> (width, height, layout). "davis" covers every DAVIS chip (same bit layout, different size).
SENSORS: dict[str, tuple[int, int, str]] = {
    "dvs128": (128, 128, "dvs128"),
    "davis240": (240, 180, "davis"),
    "davis346": (346, 260, "davis"),
    "davis640": (640, 480, "davis"),
}
# jAER chip class name fragments (the ``# AEChip:`` header line) -> sensor
_CHIP_NAMES = (("dvs128", "dvs128"), ("davis346", "davis346"), ("davis640", "davis640"),
               ("davis240", "davis240"), ("davis208", "davis240"), ("davis", "davis240"))
# a backward timestamp step larger than this (and not a 32-bit wrap) is a timestamp reset or corruption
_MAX_BACKSTEP_US = 1_000_000


def _sensor_from_header(lines: list[str]) -> str | None:
    for line in lines:
        low = line.lower().replace(" ", "")
        if low.startswith("#aechip:"):
            chip = low.split(":", 1)[1].rsplit(".", 1)[-1]
            for frag, sensor in _CHIP_NAMES:
                if frag in chip:
                    return sensor
    return None


def _guess_sensor_bytes(raw: np.ndarray, rec: np.ndarray) -> str:
    """Sensor from the addresses alone: DVS128 addresses fit in 16 bits; DAVIS sizes from the largest x, y."""
    if len(raw) == 0 or not bool(((raw[:, 0] | raw[:, 1]) != 0).any()):
        return "dvs128"
    addr = rec["addr"].astype(np.uint32)
    dvs = addr[(addr & 0x80000000) == 0]
    if len(dvs) == 0:
        return "davis240"
    xmax = int(((dvs >> 12) & 0x3FF).max())
    ymax = int(((dvs >> 22) & 0x1FF).max())
    for name in ("davis240", "davis346", "davis640"):
        w, h, _ = SENSORS[name]
        if xmax < w and ymax < h:
            return name
    return "davis640"


def unwrap_us(t_us: np.ndarray, where: str, offset0: int, stride: int) -> tuple[np.ndarray, bool]:
    """int32 microsecond stamps -> (int64 stamps with 2^32 added at every wrap, whether they are non-decreasing).

    DataFormatError at a backward jump of more than 1 s; ``offset0``/``stride`` give the byte offset of record i
    (offset0 + i * stride) for the message.
    """
    if len(t_us) < 2 or not np.any(t_us[1:] < t_us[:-1]):
        return t_us.astype(np.int64), True  # the common case: non-decreasing, no wrap (one comparison pass)
    t = t_us.astype(np.int64)
    d = np.diff(t)
    wraps = d < -(1 << 31)
    if wraps.any():
        d[wraps] += 1 << 32
    back = np.nonzero(d < -_MAX_BACKSTEP_US)[0]
    if len(back):
        i = int(back[0]) + 1
        raise DataFormatError(
            f"{where}: timestamp jumps back by {-int(d[i - 1]) / 1e6:.3f} s at byte {offset0 + i * stride} "
            f"(event {i}); a timestamp reset inside the recording or a corrupted file")
    out = np.empty_like(t)
    out[0] = t[0]
    np.cumsum(d, out=out[1:])
    out[1:] += t[0]
    return out, not bool(np.any(d < 0))


def decode_aedat2(data, where: str, sensor: str = "auto"):
    """Decode the bytes of an AEDAT 2.0 file.

    Returns:
        dict with ``x``, ``y`` (int16 image coordinates), ``t_us`` (int64), ``polarity`` (bool) of the DVS
        events, ``trigger_t_us`` (int64) of external-input events, ``sensor`` (a key of SENSORS),
        ``skipped`` (APS/IMU records), ``invalid`` (records that are no events of the sensor), ``sorted``,
        ``header`` (list of str) and ``data_offset`` (byte).

    Raises:
        DataFormatError: not AEDAT 2.0, truncated record, unknown sensor, timestamp jumping back.
    """
    if not bytes(data[:len(MAGIC)]) == MAGIC:
        raise DataFormatError(f"{where}: not a jAER AEDAT 2.0 file (magic {bytes(data[:12])!r} at byte 0, "
                              f"expected {MAGIC.decode()}...)")
    lines, p = read_header_lines(data, b"#", where)
    body = len(data) - p
    if body % RECORD.itemsize:
        good = p + (body // RECORD.itemsize) * RECORD.itemsize
        raise DataFormatError(f"{where}: truncated: {body} bytes of events after the header (byte {p}) is not a "
                              f"whole number of 8-byte records; the last record starts at byte {good} and is cut "
                              f"at byte {len(data)}")
    rec = np.frombuffer(data, dtype=RECORD, offset=p)
    raw = np.frombuffer(data, dtype=np.uint8, offset=p).reshape(-1, RECORD.itemsize)  # big-endian bytes
    if sensor == "auto":
        sensor = _sensor_from_header(lines) or _guess_sensor_bytes(raw, rec)
    if sensor not in SENSORS:
        raise DataFormatError(f"{where}: unknown sensor {sensor!r}; expected 'auto' or one of {list(SENSORS)}")
    w, h, layout = SENSORS[sensor]
    t_all, is_sorted = unwrap_us(rec["t"], where, p, RECORD.itemsize)
    n_rec = len(rec)
    if layout == "dvs128":
        # 15 address bits: byte 3 = x_raw << 1 | polarity, byte 2 = special << 7 | y_raw; bytes 0-1 must be 0
        # (working on bytes moves a quarter of the data of u32 arithmetic)
        b2, b3 = raw[:, 2], raw[:, 3]
        bad = (raw[:, 0] | raw[:, 1]) != 0
        special = (b2 & 0x80) != 0
        if bad.any() or special.any():
            dvs = ~special & ~bad
            trig = special & ~bad
            b2, b3 = b2[dvs], b3[dvs]
        else:
            dvs, trig = slice(None), np.zeros(n_rec, bool)
        x = ((w - 1) - (b3 >> 1)).astype(np.int16)
        y = ((h - 1) - (b2 & 0x7F)).astype(np.int16)
        pol = (b3 & 1).view(np.bool_)  # a new contiguous 0/1 array
        n_dvs = len(x)
        t_dvs = t_all if n_dvs == n_rec else t_all[dvs]
    else:
        addr = rec["addr"].astype(np.uint32)
        dvs_word = (addr & 0x80000000) == 0
        trig = dvs_word & ((addr & 0xC00) == 0x400)
        xr = (addr >> 12) & 0x3FF
        yr = (addr >> 22) & 0x1FF
        # APS / IMU words are skipped; DVS addresses beyond the sensor (wrong sensor= or corruption) are invalid
        bad = dvs_word & ~trig & ((xr >= w) | (yr >= h))
        dvs = dvs_word & ~trig & ~bad
        x = ((w - 1) - xr[dvs]).astype(np.int16)
        y = ((h - 1) - yr[dvs]).astype(np.int16)
        pol = ((addr[dvs] >> 11) & 1) != 0
        n_dvs = len(x)
        t_dvs = t_all[dvs]
    n_bad = int(np.count_nonzero(bad))
    n_trig = int(np.count_nonzero(trig))
    return {"x": x, "y": y, "t_us": t_dvs, "polarity": pol, "sorted": is_sorted, "trigger_t_us": t_all[trig],
            "sensor": sensor, "width": w, "height": h, "skipped": n_rec - n_dvs - n_trig - n_bad, "invalid": n_bad,
            "header": lines, "data_offset": p,
            "first_invalid_byte": (p + RECORD.itemsize * int(np.argmax(bad))) if n_bad else None}


def read_aedat2(path, *, sensor: str = "auto", name: str = "events", max_drop_fraction: float = 0.05) -> RigData:
    """Read the DVS events of a jAER AEDAT 2.0 file (``.aedat``, ``.dat``) into a RigData.

    Args:
        path: the file (opened read-only, read once).
        sensor: 'auto' (the ``# AEChip`` header line, else guessed from the addresses), or one of
            'dvs128', 'davis240', 'davis346', 'davis640'.
        name: sensor name of the event stream in the RigData.
        max_drop_fraction: largest fraction of invalid / out-of-resolution records dropped before the file is
            called corrupted.

    Returns:
        RigData with ``events[name]`` (EventStream, image coordinates, t_ns int64 ns = us * 1000 on the
        camera clock). APS frames and IMU samples of DAVIS files are not decoded (counted in
        ``rig.load_log[name]``). ``rig.triggers[name]`` = {"t_ns", "edge", "id"} of the external-input events if any.

    Raises:
        DataFormatError: naming the file and byte offset: not AEDAT 2.0, truncated, corrupted, no events.
    """
    p = existing_file(path, "AEDAT 2.0 file")
    where = str(p)
    data = p.read_bytes()
    dec = decode_aedat2(data, where, sensor)
    dc = DropCounts()
    dc.total = len(dec["x"]) + dec["invalid"]
    if dec["invalid"]:
        dc.out_of_bounds += dec["invalid"]
        if dec["invalid"] > max_drop_fraction * dc.total:
            raise DataFormatError(f"{where}: {dec['invalid']} of {dc.total} records have addresses that are not "
                                  f"{dec['sensor']} events (first at byte {dec['first_invalid_byte']}); the file "
                                  f"is corrupted or not from a {dec['sensor']} (pass sensor=...)")
    if len(dec["x"]) == 0:
        raise DataFormatError(f"{where}: no DVS events after the header (byte {dec['data_offset']}); "
                              f"{dec['skipped']} APS/IMU records")
    t_ns = dec["t_us"] * 1000
    # the decoder builds coordinates inside the sensor by construction; only the order needs a check
    ev = make_event_stream(dec["x"], dec["y"], t_ns, dec["polarity"], dec["width"], dec["height"], name, where,
                           dc, max_drop_fraction, bounds=(0, dec["width"] - 1, 0, dec["height"] - 1),
                           is_sorted=dec["sorted"])
    triggers = {}
    if len(dec["trigger_t_us"]):
        nt = len(dec["trigger_t_us"])  # jAER's external-input events carry no edge or channel
        triggers[name] = {"t_ns": dec["trigger_t_us"] * 1000, "edge": np.ones(nt, bool), "id": np.zeros(nt, np.int16)}
    return finish_rig(where, {name: dc}, events={name: ev}, triggers=triggers)
