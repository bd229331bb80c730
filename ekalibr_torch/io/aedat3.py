"""AEDAT 3.1 reader (cAER / jAER 3.x; DAVIS, DVS128, DVXplorer recorded with cAER or DV's legacy output).

File layout: text header lines starting with ``#`` (``#!AER-DAT3.1``, ``#Source <id>: <device name>``, ...),
ended by ``#!END-HEADER``; then packets, little-endian:
    28-byte header: i16 eventType, i16 eventSource, i32 eventSize, i32 eventTSOffset, i32 eventTSOverflow,
    i32 eventCapacity, i32 eventNumber, i32 eventValid; then eventCapacity * eventSize bytes of events.
Event types decoded (every event: u32 info/data with bit 0 = valid, i32 timestamp in us; the full stamp is
``eventTSOverflow << 31 | timestamp``):
    0 SPECIAL   (8 B)  type = bits 1-7; 2/3/4 = external input rising / falling / pulse -> triggers.
    1 POLARITY  (8 B)  polarity = bit 1, y = bits 2-16, x = bits 17-31 (image convention, origin top-left).
    2 FRAME            i32 ts start/end of frame, start/end of exposure, lengthX, lengthY, positionX, positionY,
                       then u16 pixels (channels = info bits 1-3), kept as 8-bit (>> 8).
    3 IMU6     (36 B)  f32 accel xyz (g), gyro xyz (deg/s), temperature.
Other packet types (IMU9, samples, config, ...) are skipped. Sensor size from the ``#Source`` name (or the
``width``/``height`` arguments). Packets are split in a Python loop (O(packets)); events are decoded with numpy.
"""
from __future__ import annotations

import re
import struct

import numpy as np

from ekalibr_torch.data import RigData
from ekalibr_torch.errors import DataFormatError
from ekalibr_torch.io._assemble import finish_rig, make_event_stream, make_frames, make_imu_samples
from ekalibr_torch.io._common import GRAVITY_NORM, DropCounts, existing_file, imu_factors, read_header_lines

MAGIC = b"#!AER-DAT3"
PACKET_HEADER = struct.Struct("<hhiiiiii")
POLARITY = np.dtype([("d", "<u4"), ("t", "<i4")])
IMU6 = np.dtype([("d", "<u4"), ("t", "<i4"), ("a", "<f4", 3), ("g", "<f4", 3), ("temp", "<f4")])
_TYPES = {0: "special", 1: "polarity", 2: "frame", 3: "imu6"}
_SIZES = {0: 8, 1: 8, 3: 36}
#: device-name fragment (lower case) -> DVS resolution
_DEVICE_SIZES = (("davis346", (346, 260)), ("davis240", (240, 180)), ("davis640", (640, 480)),
                 ("davis208", (208, 192)), ("davis128", (128, 128)), ("dvs128", (128, 128)),
                 ("dvxplorer_lite", (320, 240)), ("dvxplorer", (640, 480)))
_MAX_BYTES = 1 << 30


def _sources(lines: list[str]) -> dict[int, str]:
    out = {}
    for line in lines:
        m = re.match(r"#-?Source\s+(\d+):\s*(.*)", line)
        if m:
            out[int(m.group(1))] = m.group(2).strip()
    return out


def _size_of(device: str) -> tuple[int, int] | None:
    low = device.lower().replace(" ", "")
    for frag, size in _DEVICE_SIZES:
        if frag in low:
            return size
    return None


def scan_aedat3(data, where: str) -> tuple[list[str], list[tuple]]:
    """Header lines and packets ``(type, source, size, ts_overflow, number, byte offset of the events)``."""
    if bytes(data[:len(MAGIC)]) != MAGIC:
        raise DataFormatError(f"{where}: not an AEDAT 3.x file (magic {bytes(data[:12])!r} at byte 0, expected "
                              f"{MAGIC.decode()}.1)")
    lines, p = read_header_lines(data, b"#", where, end_marker=b"#!END-HEADER")
    if not lines or not lines[-1].startswith("#!END-HEADER"):
        raise DataFormatError(f"{where}: the header has no '#!END-HEADER' line (ends at byte {p}); the file is "
                              f"truncated or not AEDAT 3.1")
    packets = []
    n = len(data)
    while p < n:
        if p + PACKET_HEADER.size > n:
            raise DataFormatError(f"{where}: truncated packet header at byte {p} ({n - p} of "
                                  f"{PACKET_HEADER.size} bytes)")
        typ, src, size, ts_off, ovf, cap, num, _valid = PACKET_HEADER.unpack_from(data, p)
        if size <= 0 or cap < 0 or num < 0 or num > cap or ts_off < 0 or ts_off + 4 > size or ovf < 0:
            raise DataFormatError(f"{where}: corrupted packet header at byte {p} (type {typ}, eventSize {size}, "
                                  f"tsOffset {ts_off}, capacity {cap}, number {num})")
        if typ in _SIZES and size != _SIZES[typ]:
            raise DataFormatError(f"{where}: packet at byte {p}: {_TYPES[typ]} events of {size} bytes, expected "
                                  f"{_SIZES[typ]}")
        nbytes = cap * size
        start = p + PACKET_HEADER.size
        if nbytes > _MAX_BYTES or start + nbytes > n:
            raise DataFormatError(f"{where}: packet at byte {p} ({cap} x {size} bytes) runs past the end of the "
                                  f"file ({n} bytes); the file is truncated or corrupted")
        packets.append((typ, src, size, ovf, num, start))
        p = start + nbytes
    return lines, packets


def _gather(data, packets, dtype, typ, src):
    parts, ovfs = [], []
    for t, s, size, ovf, num, start in packets:
        if t == typ and s == src and num:
            parts.append(np.frombuffer(data, dtype=dtype, count=num, offset=start))
            ovfs.append(np.full(num, ovf, np.int64))
    if not parts:
        return np.zeros(0, dtype), np.zeros(0, np.int64)
    return np.concatenate(parts), np.concatenate(ovfs)


def _frames(data, packets, src, where):
    stamps, expo, images = [], [], []
    for t, s, size, ovf, num, start in packets:
        if t != 2 or s != src:
            continue
        for k in range(num):
            q = start + k * size
            info, _t0, _t1, eb, ee, lx, ly, _px, _py = struct.unpack_from("<Iiiiiiiii", data, q)
            if not info & 1:
                continue
            ch = (info >> 1) & 0x7
            if lx <= 0 or ly <= 0 or ch not in (1, 3, 4) or 36 + 2 * lx * ly * ch > size:
                raise DataFormatError(f"{where}: frame at byte {q}: {lx}x{ly}x{ch} pixels do not fit the "
                                      f"{size}-byte event")
            px = np.frombuffer(data, "<u2", count=lx * ly * ch, offset=q + 36)
            img = (px >> 8).astype(np.uint8).reshape(ly, lx, ch)
            images.append(img[:, :, 0] if ch == 1 else np.ascontiguousarray(img[:, :, 2::-1]))  # RGB(A) -> BGR
            base = ovf << 31
            stamps.append((base + (eb + ee) // 2) * 1000)  # mid-exposure, as DV's frame stamp
            expo.append((ee - eb) * 1000)
    return stamps, expo, images


def read_aedat3(path, *, width: int | None = None, height: int | None = None, gravity_norm: float = GRAVITY_NORM,
                imu_type: str = "SENSOR_IMU_DEG_G", max_drop_fraction: float = 0.05) -> RigData:
    """Read the polarity, frame and IMU6 packets of an AEDAT 3.1 file into a RigData.

    Args:
        path: the file (opened read-only, read once).
        width, height: DVS resolution when the ``#Source`` line names no known device.
        gravity_norm, imu_type: IMU units; cAER stores g and deg/s (SENSOR_IMU_DEG_G).
        max_drop_fraction: largest fraction of invalid / out-of-resolution items tolerated.

    Returns:
        RigData with ``events`` / ``frames`` / ``imu`` (suffixed ``_<source id>`` when the file holds several
        sources); int64 ns stamps (us * 1000); ``rig.triggers[events name]`` = {"t_ns", "edge", "id"} from
        the external-input special events (a pulse counts as a rising edge).

    Raises:
        DataFormatError: naming the file and byte offset: not AEDAT 3.x, truncated, corrupted packet headers,
            unknown resolution, no decodable data.
    """
    p = existing_file(path, "AEDAT 3.1 file")
    where = str(p)
    data = p.read_bytes()
    lines, packets = scan_aedat3(data, where)
    devices = _sources(lines)
    srcs = sorted({s for t, s, *_ in packets if t in _TYPES})
    events, imus, frames, log, triggers = {}, {}, {}, {}, {}
    gf, af = imu_factors(imu_type, gravity_norm)
    for src in srcs:
        sfx = "" if len(srcs) == 1 else f"_{src}"
        sw = f"{where}, source {src}"
        pol, ovf = _gather(data, packets, POLARITY, 1, src)
        if len(pol):
            size = (int(width), int(height)) if width and height else _size_of(devices.get(src, ""))
            if size is None:
                raise DataFormatError(f"{sw}: the header names device {devices.get(src, '?')!r} of unknown "
                                      f"resolution; pass width= and height=")
            d = pol["d"]
            valid = (d & 1) != 0
            t = ((ovf << 31) | pol["t"].astype(np.int64))[valid] * 1000
            dc = DropCounts()
            dc.total = len(d)
            x = ((d >> 17) & 0x7FFF).astype(np.int32)[valid]
            y = ((d >> 2) & 0x7FFF).astype(np.int32)[valid]
            name = "events" + sfx
            events[name] = make_event_stream(x, y, t, ((d >> 1) & 1)[valid] != 0, size[0], size[1], name, sw, dc,
                                             max_drop_fraction)
            log[name] = dc
            sp, sovf = _gather(data, packets, POLARITY, 0, src)
            if len(sp):
                kind = (sp["d"] >> 1) & 0x7F
                is_t = ((sp["d"] & 1) != 0) & np.isin(kind, (2, 3, 4))
                if is_t.any():
                    triggers[name] = {"t_ns": ((sovf << 31) | sp["t"].astype(np.int64))[is_t] * 1000,
                                      "edge": kind[is_t] != 3, "id": np.zeros(int(is_t.sum()), np.int16)}
        imu, iovf = _gather(data, packets, IMU6, 3, src)
        if len(imu):
            ok = (imu["d"] & 1) != 0
            dc = DropCounts()
            name = "imu" + sfx
            t = ((iovf << 31) | imu["t"].astype(np.int64))[ok] * 1000
            imus[name] = make_imu_samples(t, imu["g"][ok].astype(np.float64) * gf,
                                          imu["a"][ok].astype(np.float64) * af, name, sw, dc, max_drop_fraction)
            log[name] = dc
        stamps, expo, images = _frames(data, packets, src, sw)
        if images:  # region-of-interest frames of other sizes are refused by make_frames
            dc = DropCounts()
            name = "frames" + sfx
            frames[name] = make_frames(stamps, images, name, sw, dc, max_drop_fraction, expo)
            log[name] = dc
    if not (events or imus or frames):
        raise DataFormatError(f"{where}: no polarity, frame or IMU6 events in the file ({len(packets)} packets)")
    return finish_rig(where, log, imus=imus, events=events, frames=frames, triggers=triggers)
