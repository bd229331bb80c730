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
from ekalibr_torch.io._common import DropCounts, existing_file, read_header_lines
from ekalibr_torch.io.rosbag import make_event_stream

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


def _guess_sensor(addr: np.ndarray) -> str:
    """Sensor from the addresses alone: DVS128 addresses fit in 16 bits; DAVIS sizes from the largest x, y."""
    if len(addr) == 0 or int(addr.max()) <= 0xFFFF:
        return "dvs128"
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


def unwrap_us(t_us: np.ndarray, where: str, offset0: int, stride: int) -> np.ndarray:
    """int32 microsecond stamps -> int64, adding 2^32 at every wrap; DataFormatError at a large backward jump.

    ``offset0``/``stride`` give the byte offset of record i (offset0 + i * stride) for the error message.
    """
    t = t_us.astype(np.int64)
    if len(t) < 2:
        return t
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
    return out


def decode_aedat2(data, where: str, sensor: str = "auto"):
    """Decode the bytes of an AEDAT 2.0 file.

    Returns:
        dict with ``x``, ``y`` (int32 image coordinates), ``t_us`` (int64), ``polarity`` (bool) of the DVS
        events, ``trigger_t_us`` (int64) of external-input events, ``sensor`` (a key of SENSORS),
        ``skipped`` (APS/IMU/invalid records), ``header`` (list of str) and ``data_offset`` (byte).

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
    addr = rec["addr"].astype(np.uint32)
    if sensor == "auto":
        sensor = _sensor_from_header(lines) or _guess_sensor(addr)
    if sensor not in SENSORS:
        raise DataFormatError(f"{where}: unknown sensor {sensor!r}; expected 'auto' or one of {list(SENSORS)}")
    w, h, layout = SENSORS[sensor]
    t_all = unwrap_us(rec["t"], where, p, RECORD.itemsize)
    if layout == "dvs128":
        special = (addr & 0x8000) != 0
        bad = (addr >> 16) != 0
        dvs = ~special & ~bad
        a = addr[dvs]
        x = ((w - 1) - ((a >> 1) & 0x7F)).astype(np.int16)
        y = ((h - 1) - ((a >> 8) & 0x7F)).astype(np.int16)
        pol = (a & 1) != 0
        trig = special & ~bad
    else:
        dvs_word = (addr & 0x80000000) == 0
        trig = dvs_word & ((addr & 0xC00) == 0x400)
        xr = (addr >> 12) & 0x3FF
        yr = (addr >> 22) & 0x1FF
        # APS / IMU words are skipped; DVS addresses beyond the sensor (wrong sensor= or corruption) are invalid
        bad = dvs_word & ~trig & ((xr >= w) | (yr >= h))
        dvs = dvs_word & ~trig & ~bad
        a = addr[dvs]
        x = ((w - 1) - xr[dvs]).astype(np.int16)
        y = ((h - 1) - yr[dvs]).astype(np.int16)
        pol = ((a >> 11) & 1) != 0
    return {"x": x, "y": y, "t_us": t_all[dvs], "polarity": pol, "trigger_t_us": t_all[trig], "sensor": sensor,
            "width": w, "height": h, "skipped": int(len(addr) - dvs.sum() - trig.sum() - bad.sum()),
            "invalid": int(np.count_nonzero(bad)), "header": lines, "data_offset": p,
            "first_invalid_byte": (p + 8 * int(np.argmax(bad))) if np.any(bad) else None}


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
        ``rig.load_log[name]``). ``rig.triggers[name]`` holds the external-input stamps (int64 ns) if any.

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
                           dc, max_drop_fraction, bounds=(0, dec["width"] - 1, 0, dec["height"] - 1))
    rig = RigData(events={name: ev})
    rig.load_log = {name: dc}
    rig.source = where
    if len(dec["trigger_t_us"]):
        rig.triggers = {name: dec["trigger_t_us"] * 1000}
    return rig
