"""AEDAT4 (iniVation DV) reader: the ``aedat`` package (Rust) decodes the packets when installed (measured faster,
scripts/bench_io.py); our own numpy decoder of the container reports the byte offset of a truncated or corrupted
packet (the package names none) and is the fallback without the package.

File layout:
    ``#!AER-DAT4.0\\r\\n``, u32 n, n bytes IOHeader flatbuffer ("IOHE": compression i32 (0 none, 1/2 LZ4, 3/4 ZSTD),
    file_data_position i64 (-1 if absent), description string = XML listing the streams: id, typeIdentifier
    EVTS / FRME / IMUS / TRIG, sizeX / sizeY), then packets {i32 stream id, u32 size, size bytes of a
    (compressed) flatbuffer} up to ``file_data_position`` (the file data table, ignored here).
Streams:
    Every packet holds a size-prefixed flatbuffer (u32 size, then the buffer).
    EVTS: vector of 16-byte structs {i64 t (us), i16 x, i16 y, bool on}  -> one np.frombuffer per file.
    IMUS: vector of tables {t i64 us, temperature, accel xyz (g), gyro xyz (deg/s), magnetometer xyz (uT)}
          -> decoded with vectorised vtable look-ups (no per-sample Python).
    FRME: one table per packet {t, begin_t, end_t, exposure_begin_t, exposure_end_t (us), format (0 gray8,
          16 bgr8, 24 bgra8; 2/18/26 = 16-bit, scaled to 8 bit by >> 8), width, height, offset x/y, pixels}.
Units on output: stamps int64 ns (us * 1000); IMU gyro rad/s, accel m/s^2 with +g up at rest (DV stores g and
deg/s, i.e. eKalibr's SENSOR_IMU_DEG_G convention).
"""
from __future__ import annotations

import struct
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field

import numpy as np

from ekalibr_torch.data import RigData
from ekalibr_torch.errors import DataFormatError
from ekalibr_torch.io._assemble import finish_rig, make_event_stream, make_frames, make_imu_samples
from ekalibr_torch.io._common import GRAVITY_NORM, DropCounts, existing_file, imu_factors
from ekalibr_torch.io._images import mono_or_bgr
from ekalibr_torch.io._ros_decode import _gather

MAGIC = b"#!AER-DAT4.0\r\n"
EVENT_DTYPE = np.dtype({"names": ["t", "x", "y", "on"], "formats": ["<i8", "<i2", "<i2", "u1"],
                        "offsets": [0, 8, 10, 12], "itemsize": 16})
_MAX_PACKET = 1 << 30


def _zstd_decompress(data: bytes) -> bytes:
    try:
        from compression import zstd  # Python >= 3.14
    except ImportError:
        try:
            from backports import zstd  # installed with rosbags
        except ImportError:  # pragma: no cover
            import zstandard

            return zstandard.ZstdDecompressor().decompressobj().decompress(data)
    return zstd.decompress(data)


def _decompress(data, compression: int, where: str) -> bytes:
    try:
        if compression == 0:
            return bytes(data)
        if compression in (1, 2):
            import lz4.frame

            return lz4.frame.decompress(bytes(data))
        if compression in (3, 4):
            return _zstd_decompress(bytes(data))
    except Exception as err:  # noqa: BLE001 - lz4/zstd raise RuntimeError, ZstdError, ...
        raise DataFormatError(f"{where}: packet does not decompress ({type(err).__name__}: {err})") from None
    raise DataFormatError(f"{where}: unknown compression code {compression}; expected 0..4")


class _FB:
    """Bounds-checked reader of one flatbuffer."""

    __slots__ = ("b", "n", "where")

    def __init__(self, buf: bytes, where: str):
        self.b = buf
        self.n = len(buf)
        self.where = where

    def _u(self, fmt: str, pos: int):
        size = struct.calcsize(fmt)
        if pos < 0 or pos + size > self.n:
            raise DataFormatError(f"{self.where}: corrupted flatbuffer (offset {pos} outside {self.n} bytes)")
        return struct.unpack_from(fmt, self.b, pos)[0]

    def root(self, ident: bytes) -> int:
        if self.n < 8 or self.b[4:8] != ident:
            raise DataFormatError(f"{self.where}: expected a {ident.decode()} flatbuffer, found identifier "
                                  f"{bytes(self.b[4:8])!r}")
        return self._u("<I", 0)

    def field(self, table: int, fid: int) -> int:
        vt = table - self._u("<i", table)
        vsize = self._u("<H", vt)
        slot = 4 + 2 * fid
        if slot + 2 > vsize:
            return 0
        off = self._u("<H", vt + slot)
        return table + off if off else 0

    def scalar(self, table: int, fid: int, fmt: str, default):
        pos = self.field(table, fid)
        return self._u(fmt, pos) if pos else default

    def vector(self, table: int, fid: int, elem_size: int) -> tuple[int, int]:
        """(position of the first element, element count); (0, 0) when absent."""
        pos = self.field(table, fid)
        if not pos:
            return 0, 0
        start = pos + self._u("<I", pos)
        count = self._u("<I", start)
        if start + 4 + count * elem_size > self.n:
            raise DataFormatError(f"{self.where}: corrupted flatbuffer vector ({count} x {elem_size} bytes at "
                                  f"{start} in {self.n} bytes)")
        return start + 4, count

    def string(self, table: int, fid: int) -> str:
        start, count = self.vector(table, fid, 1)
        try:
            return bytes(self.b[start:start + count]).decode("utf-8")
        except UnicodeDecodeError:
            raise DataFormatError(f"{self.where}: string is not UTF-8") from None


def decode_imu_packet(buf: bytes, where: str) -> np.ndarray:
    """One IMUS flatbuffer -> (n, 11) float64: t_us, temperature, accel xyz (g), gyro xyz (deg/s), mag xyz.

    The table offsets and vtables of all n samples are resolved at once with numpy gathers.
    """
    fb = _FB(buf, where)
    root = fb.root(b"IMUS")
    start, n = fb.vector(root, 0, 4)
    out = np.zeros((n, 11), np.float64)
    if n == 0:
        return out
    u8 = np.frombuffer(buf, dtype=np.uint8)
    elem = start + 4 * np.arange(n, dtype=np.int64)
    tab = elem + _gather(u8, elem, 4, where).view("<u4").ravel().astype(np.int64)
    vt = tab - _gather(u8, tab, 4, where).view("<i4").ravel().astype(np.int64)
    vsize = _gather(u8, vt, 2, where).view("<u2").ravel().astype(np.int64)
    for fid in range(11):
        slot = 4 + 2 * fid
        has = slot + 2 <= vsize
        off = np.zeros(n, np.int64)
        if has.any():
            off[has] = _gather(u8, vt[has] + slot, 2, where).view("<u2").ravel()
        present = off > 0
        if not present.any():
            continue
        pos = tab[present] + off[present]
        if fid == 0:
            out[present, 0] = _gather(u8, pos, 8, where).view("<i8").ravel()
        else:
            out[present, fid] = _gather(u8, pos, 4, where).view("<f4").ravel()
    return out


def decode_event_packet(buf: bytes, where: str) -> tuple[int, int]:
    """(byte offset, count) of the Event structs of one EVTS flatbuffer (decode with EVENT_DTYPE)."""
    fb = _FB(buf, where)
    root = fb.root(b"EVTS")
    return fb.vector(root, 0, EVENT_DTYPE.itemsize)


_FRAME_CHANNELS = {0: (1, 1), 2: (1, 2), 16: (3, 1), 18: (3, 2), 24: (4, 1), 26: (4, 2)}


def decode_frame_packet(buf: bytes, where: str) -> tuple[int, int, int, np.ndarray]:
    """One FRME flatbuffer -> (t_us, exposure_begin_us, exposure_end_us, (H, W) or (H, W, 3) uint8 image)."""
    fb = _FB(buf, where)
    root = fb.root(b"FRME")
    t = fb.scalar(root, 0, "<q", 0)
    eb = fb.scalar(root, 3, "<q", 0)
    ee = fb.scalar(root, 4, "<q", 0)
    fmt = fb.scalar(root, 5, "<b", 0)
    w = fb.scalar(root, 6, "<h", 0)
    h = fb.scalar(root, 7, "<h", 0)
    if fmt not in _FRAME_CHANNELS:
        raise DataFormatError(f"{where}: unsupported frame format {fmt}")
    ch, depth = _FRAME_CHANNELS[fmt]
    start, count = fb.vector(root, 10, 1)
    if w <= 0 or h <= 0 or count != w * h * ch * depth:
        raise DataFormatError(f"{where}: frame {w}x{h}x{ch} (x{depth} bytes) does not match {count} pixel bytes")
    px = np.frombuffer(buf, dtype=np.uint8 if depth == 1 else "<u2", count=w * h * ch, offset=start)
    return t, eb, ee, mono_or_bgr(px.reshape(h, w, ch), where)


@dataclass
class Aedat4Stream:
    """One stream of the XML description."""

    id: int
    type: str  # EVTS, FRME, IMUS, TRIG
    name: str
    width: int = 0
    height: int = 0
    packets: list = field(default_factory=list)


def _parse_description(xml: str, where: str) -> dict[int, Aedat4Stream]:
    try:
        root = ET.fromstring(xml)
    except ET.ParseError as err:
        raise DataFormatError(f"{where}: the XML stream description is malformed ({err})") from None
    out_info = next((n for n in root.iter("node") if n.get("name") == "outInfo"), None)
    if out_info is None:
        raise DataFormatError(f"{where}: the stream description has no outInfo node")
    streams: dict[int, Aedat4Stream] = {}
    for node in out_info.findall("node"):
        try:
            sid = int(node.get("name", ""))
        except ValueError:
            raise DataFormatError(f"{where}: stream id {node.get('name')!r} is not an integer") from None
        attrs = {a.get("key"): (a.text or "") for a in node.findall("attr")}
        info = {a.get("key"): (a.text or "") for n in node.findall("node") if n.get("name") == "info"
                for a in n.findall("attr")}
        typ = attrs.get("typeIdentifier", "")
        try:
            w, h = int(info.get("sizeX", 0) or 0), int(info.get("sizeY", 0) or 0)
        except ValueError:
            raise DataFormatError(f"{where}: stream {sid}: sizeX/sizeY are not integers") from None
        if sid in streams:
            raise DataFormatError(f"{where}: duplicated stream id {sid}")
        streams[sid] = Aedat4Stream(sid, typ, attrs.get("originalOutputName", "") or f"stream{sid}", w, h)
    if not streams:
        raise DataFormatError(f"{where}: the stream description lists no stream")
    return streams


def parse_aedat4_header(data: bytes, where: str) -> tuple[int, int, dict[int, Aedat4Stream], int]:
    """(compression, file data table position, streams of the XML description, byte offset of the first packet)."""
    if not data.startswith(MAGIC):
        raise DataFormatError(f"{where}: not an AEDAT4 file (magic {bytes(data[:14])!r}, expected {MAGIC!r})")
    p = len(MAGIC)
    if len(data) < p + 4:
        raise DataFormatError(f"{where}: truncated AEDAT4 header")
    hlen = struct.unpack_from("<I", data, p)[0]
    p += 4
    if p + hlen > len(data):
        raise DataFormatError(f"{where}: truncated AEDAT4 header ({hlen} bytes announced)")
    fb = _FB(data[p:p + hlen], f"{where}, IO header")
    root = fb.root(b"IOHE")
    compression = fb.scalar(root, 0, "<i", 0)
    data_table = fb.scalar(root, 1, "<q", -1)
    streams = _parse_description(fb.string(root, 2), where)
    return compression, data_table, streams, p + hlen


def scan_aedat4(data: bytes, where: str) -> dict[int, Aedat4Stream]:
    """Parse the header and split the packets (decompressed) per stream. ``data`` is the whole file."""
    compression, data_table, streams, p = parse_aedat4_header(data, where)
    k = 0
    end = len(data)
    while p < end:
        if 0 <= data_table == p:
            break
        if p + 8 > end:
            raise DataFormatError(f"{where}: truncated packet header at byte {p}")
        sid, size = struct.unpack_from("<iI", data, p)
        if size > _MAX_PACKET or p + 8 + size > end:
            raise DataFormatError(f"{where}: packet {k} (stream {sid}) of {size} bytes runs past the end of the "
                                  f"file at byte {p}; the file is truncated or corrupted")
        if sid not in streams:
            raise DataFormatError(f"{where}: packet {k} at byte {p} names unknown stream id {sid}; the "
                                  f"description lists {sorted(streams)}")
        pw = f"{where}, packet {k} (stream {sid})"
        pkt = _decompress(memoryview(data)[p + 8:p + 8 + size], compression, pw)
        # every packet is a size-prefixed flatbuffer: u32 size, then the buffer (offsets relative to it)
        inner = struct.unpack_from("<I", pkt, 0)[0] if len(pkt) >= 4 else -1
        if inner < 8 or inner > len(pkt) - 4:
            raise DataFormatError(f"{pw}: bad flatbuffer size prefix {inner} for {len(pkt)} bytes")
        streams[sid].packets.append(pkt[4:4 + inner])
        p += 8 + size
        k += 1
    if data_table > 0 and p < data_table:
        raise DataFormatError(f"{where}: the file ends at byte {end} but its header announces data up to byte "
                              f"{data_table}; the file is truncated")
    return streams


def read_aedat4(path, *, gravity_norm: float = GRAVITY_NORM, imu_type: str = "SENSOR_IMU_DEG_G",
                max_drop_fraction: float = 0.05, decoder: str = "auto") -> RigData:
    """Read every event, frame and IMU stream of an AEDAT4 file into a RigData.

    Args:
        path: ``.aedat4`` file (opened read-only, read once).
        gravity_norm: m/s^2 per g for the accelerometer.
        imu_type: eKalibr unit convention of the stored IMU values; DV writes g and deg/s (SENSOR_IMU_DEG_G).
        max_drop_fraction: see ``read_rosbag``.
        decoder: 'package' decodes the packets with the ``aedat`` package (Rust, measured 2.5-5x faster than our
            numpy decoder on the shared DAVIS346 / DVXplorer files, scripts/bench_io.py), 'ours' with the
            decoder of this module, 'auto' the package when installed. When the package fails on a file, our
            decoder runs on it to report the error with its byte offset (the package names none).

    Returns:
        RigData; sensor names are DV's output names ("events", "frames", "imu"; ``stream<id>`` if missing,
        suffixed ``_<id>`` when two streams share one). Stamps int64 ns on the camera clock (absolute, us
        resolution). Frames: ``t`` of DV (mid-exposure) and exposure_ns = exposure end - begin.

    Raises:
        DataFormatError: not AEDAT4, truncated, corrupted packets, unknown stream ids.
    """
    p = existing_file(path, "AEDAT4 file")
    data = p.read_bytes()
    where = str(p)
    if decoder not in ("auto", "package", "ours"):
        raise DataFormatError(f"{where}: decoder must be 'auto', 'package' or 'ours', got {decoder!r}")
    if decoder != "ours":
        try:
            import aedat
        except ImportError:
            if decoder == "package":
                raise DataFormatError(f"{where}: decoder='package' needs the aedat package (pip install aedat)")
            aedat = None
        if aedat is not None:
            return _read_with_package(aedat, p, data, gravity_norm, imu_type, max_drop_fraction)
    return _read_ours(data, where, gravity_norm, imu_type, max_drop_fraction)


def _read_with_package(aedat, p, data: bytes, gravity_norm, imu_type, max_drop_fraction) -> RigData:
    """The packets decoded by the aedat package; names, units and checks as ``_read_ours``."""
    where = str(p)
    _, table, streams, _ = parse_aedat4_header(data, where)  # our header parse: stream names, sizes, typed errors
    ev, imu, fr = {}, {}, {}
    try:
        for pk in aedat.Decoder(str(p)):
            sid = pk["stream_id"]
            if "events" in pk:
                ev.setdefault(sid, []).append(pk["events"])
            elif "imus" in pk:
                imu.setdefault(sid, []).append(pk["imus"])
            elif "frame" in pk:
                fr.setdefault(sid, []).append(pk["frame"])
    except Exception as err:  # noqa: BLE001 - the package raises RuntimeError / OSError without an offset
        _read_ours(data, where, gravity_norm, imu_type, max_drop_fraction)  # raises with the byte offset
        raise DataFormatError(f"{where}: the aedat package cannot decode the file ({type(err).__name__}: {err}); "
                              f"it is truncated or corrupted") from None
    if 0 <= table and len(data) < table:
        _read_ours(data, where, gravity_norm, imu_type, max_drop_fraction)  # raises: truncated before the table
    decoded = {}
    for s in streams.values():
        if s.type == "EVTS" and s.id in ev:
            e = np.concatenate(ev[s.id])
            decoded[s.id] = (e["x"].astype(np.int16), e["y"].astype(np.int16), e["t"].astype(np.int64), e["on"])
        elif s.type == "IMUS" and s.id in imu:
            v = np.concatenate(imu[s.id])
            cols = lambda k: np.stack([v[f"{k}_{a}"] for a in "xyz"], 1).astype(np.float64)  # noqa: E731
            decoded[s.id] = (v["t"].astype(np.int64), cols("gyroscope"), cols("accelerometer"))
        elif s.type == "FRME" and s.id in fr:
            decoded[s.id] = [(f["t"], f["exposure_end_t"] - f["exposure_begin_t"],
                              _bgr(f["pixels"], str(f.get("format", "")))) for f in fr[s.id]]
    return _assemble(streams, decoded, where, gravity_norm, imu_type, max_drop_fraction)


def _assemble(streams, decoded, where, gravity_norm, imu_type, max_drop_fraction) -> RigData:
    """RigData from per-stream decoded arrays: events (x, y, t_us, on), IMU (t_us, gyro deg/s, accel g),
    frames [(t_us, exposure_us, image)]; streams without data are left out."""
    gf, af = imu_factors(imu_type, gravity_norm)
    events, imus, frames, log = {}, {}, {}, {}
    names = [s.name for s in streams.values()]
    for s in streams.values():
        name = s.name if names.count(s.name) == 1 else f"{s.name}_{s.id}"
        sw = f"{where}, stream {s.id} ({name}, {s.type})"
        dc = DropCounts()
        dec = decoded.get(s.id)
        if s.type == "EVTS":
            if s.width <= 0 or s.height <= 0:
                raise DataFormatError(f"{sw}: the description gives no sizeX/sizeY for the event stream")
            x, y, t, on = dec if dec is not None else (np.zeros(0, np.int16),) * 2 + (np.zeros(0, np.int64),
                                                                                        np.zeros(0, bool))
            events[name] = make_event_stream(x, y, t * 1000, on, s.width, s.height, name, sw, dc, max_drop_fraction)
        elif s.type == "IMUS" and dec is not None and len(dec[0]):
            imus[name] = make_imu_samples(dec[0] * 1000, dec[1] * gf, dec[2] * af, name, sw, dc, max_drop_fraction)
        elif s.type == "FRME" and dec:
            t = np.array([d[0] for d in dec], np.int64) * 1000
            expo = np.array([d[1] for d in dec], np.int64) * 1000
            frames[name] = make_frames(t, [d[2] for d in dec], name, sw, dc, 1.0, expo)
        else:
            continue  # triggers and unknown streams are not calibration inputs
        log[name] = dc
    if not (events or imus or frames):
        raise DataFormatError(f"{where}: no event, frame or IMU data in the file")
    return finish_rig(where, log, imus=imus, events=events, frames=frames)


def _bgr(px: np.ndarray, fmt: str, where: str = "aedat4 frame") -> np.ndarray:
    """The package's frame pixels as our Frames hold them: 8-bit mono or BGR (DV stores BGR; RGB is flipped)."""
    return mono_or_bgr(px, where, "rgb" if fmt.upper().startswith("RGB") else "bgr")


def _read_ours(data: bytes, where: str, gravity_norm, imu_type, max_drop_fraction) -> RigData:
    streams = scan_aedat4(data, where)
    decoded = {}
    for s in streams.values():
        sw = f"{where}, stream {s.id} ({s.name}, {s.type})"
        if s.type == "EVTS":
            spans = [decode_event_packet(b, f"{sw}, packet {i}") for i, b in enumerate(s.packets)]
            payload = b"".join(memoryview(b)[o:o + 16 * n] for b, (o, n) in zip(s.packets, spans))
            ev = np.frombuffer(payload, dtype=EVENT_DTYPE)
            decoded[s.id] = (ev["x"], ev["y"], ev["t"].astype(np.int64), ev["on"] != 0)
        elif s.type == "IMUS":
            parts = [decode_imu_packet(b, f"{sw}, packet {i}") for i, b in enumerate(s.packets)]
            v = np.concatenate(parts) if parts else np.zeros((0, 11))
            decoded[s.id] = (v[:, 0].astype(np.int64), v[:, 5:8], v[:, 2:5])
        elif s.type == "FRME":
            dec = [decode_frame_packet(b, f"{sw}, packet {i}") for i, b in enumerate(s.packets)]
            decoded[s.id] = [(d[0], d[2] - d[1], d[3]) for d in dec]
    return _assemble(streams, decoded, where, gravity_norm, imu_type, max_drop_fraction)
