"""Byte-level (de)serialisers of the ROS messages eKalibr reads, vectorised with numpy structured dtypes.

Two wire formats:
    ROS1: little-endian, packed (no alignment). Header = {u32 seq, u32 sec, u32 nsec, string frame_id}.
    CDR (ROS2): 4-byte encapsulation header (0x00 0x01 = little endian, 0x00 0x00 = big endian), then the
        body, each primitive aligned to its size relative to the body start. Header = {i32 sec, u32 nanosec,
        string frame_id} where a string is u32 length (including the NUL) + bytes + NUL.

Event arrays (``dvs_msgs/EventArray`` and ``prophesee_event_msgs/EventArray`` share one layout):
    header, u32 height, u32 width, u32 count, count x {u16 x, u16 y, time ts (u32/i32 sec, u32 nsec), bool p}.
    ROS1 events are 13 packed bytes. In CDR the first event starts 4-aligned and takes 13 bytes (+1 pad), every
    later one starts at 2 mod 4 and takes 16: x@0, y@2, pad 2, sec@6, nsec@10, p@14, pad 1.

Every decoder checks lengths before touching bytes and raises DataFormatError naming ``where`` (file and
topic); none loops in Python over events or IMU samples (only over messages for event arrays / images).
"""
from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

from ekalibr_torch.errors import DataFormatError
from ekalibr_torch.io._images import mono_or_bgr

_NS = 1_000_000_000
#: ROS1 packed event (13 bytes).
EVENT_ROS1 = np.dtype([("x", "<u2"), ("y", "<u2"), ("sec", "<u4"), ("nsec", "<u4"), ("polarity", "u1")])
#: Number of float64 in sensor_msgs/Imu after the header (quaternion xyzw, cov 9, gyro 3, cov 9, accel 3, cov 9).
IMU_NF64 = 37
IMU_GYRO = slice(13, 16)
IMU_ACCEL = slice(25, 28)
IMU_QUAT_XYZW = slice(0, 4)
_MAX_STRING = 1 << 16  # frame_id / encoding / format strings longer than this are treated as corruption


def _cdr_event_dtypes(endian: str) -> tuple[np.dtype, np.dtype]:
    first = np.dtype({"names": ["x", "y", "sec", "nsec", "polarity"],
                      "formats": [endian + "u2", endian + "u2", endian + "u4", endian + "u4", "u1"],
                      "offsets": [0, 2, 4, 8, 12], "itemsize": 13})
    rest = np.dtype({"names": ["x", "y", "sec", "nsec", "polarity"],
                     "formats": [endian + "u2", endian + "u2", endian + "u4", endian + "u4", "u1"],
                     "offsets": [0, 2, 6, 10, 14], "itemsize": 16})
    return first, rest


class _Cur:
    """Bounds-checked cursor over one serialised message (ROS1 or CDR)."""

    __slots__ = ("mv", "n", "p", "o", "e", "cdr", "where")

    def __init__(self, raw, where: str, cdr: bool):
        self.mv = memoryview(raw).cast("B") if not isinstance(raw, memoryview) else raw.cast("B")
        self.n = len(self.mv)
        self.where = where
        self.cdr = cdr
        if cdr:
            if self.n < 4 or self.mv[0] != 0 or self.mv[1] not in (0, 1):
                raise DataFormatError(f"{where}: not a CDR message (bad encapsulation header)")
            self.e = "<" if self.mv[1] == 1 else ">"
            self.o = self.p = 4
        else:
            self.e, self.o, self.p = "<", 0, 0

    def fail(self, what: str):
        raise DataFormatError(f"{self.where}: corrupted or truncated message: {what} "
                              f"(offset {self.p}, message length {self.n})")

    def align(self, a: int) -> None:
        if self.cdr:
            self.p = self.o + -(-(self.p - self.o) // a) * a

    def need(self, k: int) -> None:
        if k < 0 or self.p + k > self.n:
            self.fail(f"needs {k} more bytes")

    def unpack(self, fmt: str, size: int, align: int):
        self.align(align)
        self.need(size)
        v = struct.unpack_from(self.e + fmt, self.mv, self.p)
        self.p += size
        return v

    def u32(self) -> int:
        return self.unpack("I", 4, 4)[0]

    def u8(self) -> int:
        return self.unpack("B", 1, 1)[0]

    def blob(self, limit: int | None = None) -> memoryview:
        k = self.u32()
        if limit is not None and k > limit:
            self.fail(f"length field {k} exceeds the limit {limit}")
        self.need(k)
        v = self.mv[self.p:self.p + k]
        self.p += k
        return v

    def string(self) -> str:
        b = bytes(self.blob(_MAX_STRING))
        if self.cdr and b.endswith(b"\x00"):
            b = b[:-1]
        try:
            return b.decode("utf-8")
        except UnicodeDecodeError:
            self.fail("string is not UTF-8")

    def header_stamp(self) -> int:
        if self.cdr:
            sec, nsec = self.unpack("iI", 8, 4)
        else:
            _seq, sec, nsec = self.unpack("III", 12, 4)
        self.string()  # frame_id
        return int(sec) * _NS + int(nsec)

    def end(self, slack: int = 0) -> None:
        if self.n - self.p > (slack if self.cdr else 0):
            self.fail(f"{self.n - self.p} unexpected trailing bytes")


# ----------------------------------------------------------------------------------------------- event arrays
@dataclass
class EventArrays:
    """Decoded event arrays of one topic.

    stamp_ns (M,) int64 array stamps (header stamp, or the last event's stamp if the header is zero);
    counts (M,) int64 events per array; width, height (M,) int64 from the messages; x, y (N,) int16
    (values >= 32768 wrap negative);
    t_ns (N,) int64; polarity (N,) bool, N = counts.sum().
    """

    stamp_ns: np.ndarray
    counts: np.ndarray
    width: np.ndarray
    height: np.ndarray
    x: np.ndarray
    y: np.ndarray
    t_ns: np.ndarray
    polarity: np.ndarray
    xy_bounds: tuple[int, int, int, int] | None = None  # (x min, x max, y min, y max) when computed
    is_sorted: bool | None = None  # t_ns non-decreasing over all arrays, when computed


def _event_layout(raw, where: str, cdr: bool) -> tuple[int, int, int, int, int, str]:
    """(header stamp ns, height, width, count, events byte offset, endian) of one event array."""
    c = _Cur(raw, where, cdr)
    stamp = c.header_stamp()
    height, width = c.unpack("II", 8, 4)
    count = c.u32()
    if cdr:
        need = 0 if count == 0 else (13 if count == 1 else 16 * count - 3)
    else:
        need = 13 * count
    c.need(need)
    off = c.p
    c.p += need
    c.end(slack=3)
    return stamp, height, width, count, off, c.e


def _fields_into(arr: np.ndarray, x: np.ndarray, y: np.ndarray, t: np.ndarray, p: np.ndarray) -> None:
    """Write the fields of a structured event view into int16 x, y, int64 t_ns and bool p (one pass each).

    x, y >= 32768 wrap to negative int16 and are then dropped as outside the resolution.
    """
    np.multiply(arr["sec"], np.int64(_NS), out=t, dtype=np.int64)
    np.add(t, arr["nsec"], out=t)
    x[...] = arr["x"]  # casting assignment (handles byte order; u16 -> i16 wraps)
    y[...] = arr["y"]
    np.not_equal(arr["polarity"], 0, out=p)


def _fields_to_arrays(arr: np.ndarray):
    n = arr.shape[0]
    out = (np.empty(n, np.int16), np.empty(n, np.int16), np.empty(n, np.int64), np.empty(n, bool))
    _fields_into(arr, *out)
    return out


#: ROS1 event payloads are concatenated and decoded in batches of about this many bytes, so that the
#: concatenation buffer stays cache-sized and is reused (one np.frombuffer per batch of many messages).
BATCH_BYTES = 4 << 20


def decode_event_arrays(raws: list, where: str, cdr: bool = False) -> EventArrays:
    """Decode many serialised event arrays of one topic at once.

    Args:
        raws: list of M serialised ``EventArray`` messages (bytes or memoryview), in bag order.
        where: "file, topic" context for error messages.
        cdr: False for ROS1, True for CDR (ROS2).

    Returns:
        EventArrays; events are in message order (not sorted, no arrays dropped).

    The per-message loop only parses headers (O(M)). ROS1 events are decoded by ``np.frombuffer`` over the
    concatenated payloads of many messages at once (batches of ~BATCH_BYTES, so the buffer stays in cache);
    CDR events by two (first events / the rest of every array).
    """
    m = len(raws)
    stamps = np.empty(m, dtype=np.int64)
    counts = np.empty(m, dtype=np.int64)
    widths = np.empty(m, dtype=np.int64)
    heights = np.empty(m, dtype=np.int64)
    offs = []
    endian = "<"
    for i, raw in enumerate(raws):
        s, h, w, n, off, e = _event_layout(raw, f"{where}, message {i}", cdr)
        if i == 0:
            endian = e
        elif e != endian:
            raise DataFormatError(f"{where}, message {i}: mixed CDR endianness within one topic")
        stamps[i], heights[i], widths[i], counts[i] = s, h, w, n
        offs.append(off)
    total = int(counts.sum())
    if not cdr:
        x, y = np.empty(total, np.int16), np.empty(total, np.int16)
        t, p = np.empty(total, np.int64), np.empty(total, bool)
        ends = np.cumsum(counts)
        i, a = 0, 0  # next message, next output index
        # bounds and sortedness are checked batch by batch while the batch is in cache
        bx0 = by0 = np.iinfo(np.int16).max
        bx1 = by1 = np.iinfo(np.int16).min
        is_sorted = True
        while i < m:
            # a batch of whole messages holding about BATCH_BYTES of events
            j = int(np.searchsorted(ends, a + max(1, BATCH_BYTES // 13), side="right"))
            j = min(max(j, i + 1), m)
            b = int(ends[j - 1])
            payload = b"".join(memoryview(raws[k])[offs[k]:offs[k] + 13 * int(counts[k])] for k in range(i, j))
            arr = np.frombuffer(payload, dtype=EVENT_ROS1, count=b - a)
            _fields_into(arr, x[a:b], y[a:b], t[a:b], p[a:b])
            if b > a:
                xb, yb, tb = x[a:b], y[a:b], t[a:b]
                bx0, bx1 = min(bx0, int(xb.min())), max(bx1, int(xb.max()))
                by0, by1 = min(by0, int(yb.min())), max(by1, int(yb.max()))
                if is_sorted and ((a > 0 and t[a - 1] > tb[0]) or bool(np.any(tb[1:] < tb[:-1]))):
                    is_sorted = False
            i, a = j, b
        bounds = (bx0, bx1, by0, by1) if total else None
    else:
        d_first, d_rest = _cdr_event_dtypes(endian)
        nz = counts > 0
        firsts = b"".join(memoryview(r)[o:o + 13] for r, o, n in zip(raws, offs, counts) if n > 0)
        f_arr = np.frombuffer(firsts, dtype=d_first, count=int(nz.sum()))
        rest_parts = [memoryview(r)[o + 14:o + 16 * int(n) - 3] for r, o, n in zip(raws, offs, counts) if n > 1]
        rest = (b"\x00".join(rest_parts) + b"\x00") if rest_parts else b""
        r_arr = np.frombuffer(rest, dtype=d_rest, count=int(np.maximum(counts - 1, 0).sum()))
        fx, fy, ft, fp = _fields_to_arrays(f_arr)
        rx, ry, rt, rp = _fields_to_arrays(r_arr)
        first_pos = (np.cumsum(counts) - counts)[nz]
        is_first = np.zeros(total, dtype=bool)
        is_first[first_pos] = True
        x = np.empty(total, np.int16)
        y = np.empty(total, np.int16)
        t = np.empty(total, np.int64)
        p = np.empty(total, bool)
        for out, a, b in ((x, fx, rx), (y, fy, ry), (t, ft, rt), (p, fp, rp)):
            out[is_first] = a
            out[~is_first] = b
    # eKalibr: the array stamp is the header stamp, or the last event's stamp if the header stamp is zero
    zero = stamps == 0
    if zero.any():
        last_idx = np.cumsum(counts) - 1
        ok = zero & (counts > 0)
        stamps[ok] = t[last_idx[ok]]
    if cdr:
        return EventArrays(stamps, counts, widths, heights, x, y, t, p)
    return EventArrays(stamps, counts, widths, heights, x, y, t, p, bounds, is_sorted)


def encode_event_array(stamp_ns: int, x, y, t_ns, polarity, width: int, height: int, seq: int = 0,
                       frame_id: str = "", cdr: bool = False) -> bytes:
    """Serialise one EventArray (ROS1 packed or CDR little endian) from (n,) arrays; inverse of the decoder."""
    x = np.asarray(x)
    n = int(x.shape[0])
    t_ns = np.asarray(t_ns, dtype=np.int64)
    sec, nsec = np.divmod(t_ns, _NS)
    fid = frame_id.encode()
    s, ns = divmod(int(stamp_ns), _NS)
    if not cdr:
        head = struct.pack("<4I", seq & 0xFFFFFFFF, s, ns, len(fid)) + fid + struct.pack("<3I", height, width, n)
        arr = np.empty(n, dtype=EVENT_ROS1)
        arr["x"], arr["y"], arr["sec"], arr["nsec"] = x, y, sec, nsec
        arr["polarity"] = np.asarray(polarity, dtype=bool)
        return head + arr.tobytes()
    head = bytearray(b"\x00\x01\x00\x00" + struct.pack("<iII", s, ns, len(fid) + 1) + fid + b"\x00")
    head += b"\x00" * ((-(len(head) - 4)) % 4)
    head += struct.pack("<3I", height, width, n)
    if n == 0:
        return bytes(head)
    d_first, d_rest = _cdr_event_dtypes("<")
    first = np.zeros(1, dtype=d_first)
    rest = np.zeros(n - 1, dtype=d_rest)
    pol = np.asarray(polarity, dtype=bool)
    for arr, sl in ((first, slice(0, 1)), (rest, slice(1, n))):
        arr["x"], arr["y"], arr["sec"], arr["nsec"], arr["polarity"] = x[sl], y[sl], sec[sl], nsec[sl], pol[sl]
    if n == 1:
        return bytes(head) + first.tobytes()
    return bytes(head) + first.tobytes() + b"\x00" + rest.tobytes()[:-1]


# ------------------------------------------------------------------------------------------------------- IMU
def _gather(buf: np.ndarray, offsets: np.ndarray, nbytes: int, where: str) -> np.ndarray:
    """(N, nbytes) uint8 copy of buf[off:off+nbytes] for every offset (bounds-checked)."""
    if offsets.size and (offsets.min() < 0 or offsets.max() + nbytes > buf.size):
        raise DataFormatError(f"{where}: corrupted or truncated message (field outside the message)")
    return buf[offsets[:, None] + np.arange(nbytes)]


def decode_imus(raws: list, where: str, cdr: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Decode many ``sensor_msgs/Imu`` messages at once (no per-message deserialisation).

    Returns:
        (stamp_ns (N,) int64 header stamps, values (N, 37) float64): quaternion xyzw [0:4], orientation cov,
        angular velocity [13:16], its cov, linear acceleration [25:28], its cov (raw units of the driver).
    """
    m = len(raws)
    if m == 0:
        return np.zeros(0, np.int64), np.zeros((0, IMU_NF64))
    lens = np.fromiter((len(r) for r in raws), dtype=np.int64, count=m)
    starts = np.cumsum(lens) - lens
    ends = starts + lens
    buf = np.frombuffer(b"".join(raws), dtype=np.uint8)
    hdr = 16  # ROS1: seq sec nsec len(frame_id); CDR: encapsulation sec nsec len(frame_id)
    if (lens < hdr).any():
        i = int(np.argmax(lens < hdr))
        raise DataFormatError(f"{where}, message {i}: truncated IMU message ({lens[i]} bytes)")
    if cdr:
        enc = buf[starts[:, None] + np.arange(2)]
        if (enc[:, 0] != 0).any() or (enc[:, 1] > 1).any():
            raise DataFormatError(f"{where}: not a CDR message (bad encapsulation header)")
        big = enc[:, 1] == 0
    else:
        big = np.zeros(m, dtype=bool)
    stamp_ns = np.empty(m, np.int64)
    values = np.empty((m, IMU_NF64), np.float64)
    for flag in (False, True):
        sel = np.nonzero(big == flag)[0]
        if sel.size == 0:
            continue
        e = ">" if flag else "<"
        st = starts[sel]
        words = _gather(buf, st + 4, 12, where).view(e + "u4").reshape(-1, 3)  # sec, nsec, len(frame_id)
        flen = words[:, 2].astype(np.int64)
        nsec = words[:, 1].astype(np.int64)
        if cdr:
            sec = words[:, 0].view(e + "i4").astype(np.int64)
            tail = st + 4 + (-(-(12 + flen) // 8)) * 8
            slack = 7
        else:
            sec = words[:, 0].astype(np.int64)
            tail = st + 16 + flen
            slack = 0
        room = ends[sel] - (tail + 8 * IMU_NF64)
        if (room < 0).any() or (room > slack).any() or (flen > _MAX_STRING).any():
            i = int(sel[np.argmax((room < 0) | (room > slack) | (flen > _MAX_STRING))])
            raise DataFormatError(f"{where}, message {i}: IMU message length does not match sensor_msgs/Imu")
        stamp_ns[sel] = sec * _NS + nsec
        values[sel] = _gather(buf, tail, 8 * IMU_NF64, where).view(e + "f8").reshape(-1, IMU_NF64)
    return stamp_ns, values


def encode_imus(t_ns, gyro, accel, frame_id: str = "imu", cdr: bool = False,
                quat_xyzw=None) -> list[bytes]:
    """Serialise N ``sensor_msgs/Imu`` messages (covariances zero, orientation unknown = [0,0,0,1] unless given)."""
    t_ns = np.asarray(t_ns, dtype=np.int64)
    n = t_ns.shape[0]
    vals = np.zeros((n, IMU_NF64))
    vals[:, 3] = 1.0
    if quat_xyzw is not None:
        vals[:, IMU_QUAT_XYZW] = quat_xyzw
    vals[:, IMU_GYRO] = gyro
    vals[:, IMU_ACCEL] = accel
    sec, nsec = np.divmod(t_ns, _NS)
    fid = frame_id.encode()
    if cdr:
        flen = len(fid) + 1
        pad = (-(12 + flen)) % 8
        dt = np.dtype([("enc", "V4"), ("sec", "<i4"), ("nsec", "<u4"), ("flen", "<u4"), ("fid", f"V{flen}"),
                       ("pad", f"V{pad}") if pad else ("pad", "V0"), ("vals", "<f8", (IMU_NF64,))])
        arr = np.zeros(n, dtype=dt)
        arr["enc"] = np.void(b"\x00\x01\x00\x00")
        arr["fid"] = np.void(fid + b"\x00")
    else:
        dt = np.dtype([("seq", "<u4"), ("sec", "<u4"), ("nsec", "<u4"), ("flen", "<u4")]
                      + ([("fid", f"V{len(fid)}")] if fid else []) + [("vals", "<f8", (IMU_NF64,))])
        arr = np.zeros(n, dtype=dt)
        arr["seq"] = np.arange(n, dtype=np.uint64) & 0xFFFFFFFF
        if fid:
            arr["fid"] = np.void(fid)
        flen = len(fid)
    arr["sec"], arr["nsec"], arr["flen"], arr["vals"] = sec, nsec, flen, vals
    blob = arr.tobytes()
    k = dt.itemsize
    mv = memoryview(blob)
    return [mv[i * k:(i + 1) * k] for i in range(n)]


# ---------------------------------------------------------------------------------------------------- images
# encoding -> (channels, bytes per channel, channel order)
_IMAGE_LAYOUTS = {"mono8": (1, 1, "bgr"), "8uc1": (1, 1, "bgr"), "mono16": (1, 2, "bgr"), "16uc1": (1, 2, "bgr"),
                  "bgr8": (3, 1, "bgr"), "8uc3": (3, 1, "bgr"), "rgb8": (3, 1, "rgb"), "bgra8": (4, 1, "bgr"),
                  "rgba8": (4, 1, "rgb"), "8uc4": (4, 1, "bgr")}


def decode_image(raw, where: str, cdr: bool = False) -> tuple[int, np.ndarray]:
    """One ``sensor_msgs/Image`` -> (header stamp ns, (H, W) or (H, W, 3) uint8 BGR image, a copy).

    Accepted encodings: mono8 / 8UC1, mono16 / 16UC1 (top 8 bits), bgr8 / 8UC3, rgb8 (converted to BGR),
    bgra8 / rgba8 (alpha dropped); pixels as every reader gives them (io._images.mono_or_bgr).
    """
    c = _Cur(raw, where, cdr)
    stamp = c.header_stamp()
    h, w = c.unpack("II", 8, 4)
    enc = c.string()
    big_endian = bool(c.u8())
    step = c.u32()
    data = c.blob()
    c.end(slack=3)
    layout = _IMAGE_LAYOUTS.get(enc.lower())
    if layout is None:
        raise DataFormatError(f"{where}: image encoding {enc!r} is not supported; expected mono8 or bgr8 "
                              f"(also mono16, rgb8, bgra8, rgba8)")
    ch, depth, order = layout
    row = w * ch * depth
    if h == 0 or w == 0 or step < row or len(data) < step * h or h * w > (1 << 28):
        raise DataFormatError(f"{where}: inconsistent image {w}x{h} {enc} step {step} with {len(data)} bytes")
    rows = np.frombuffer(data, dtype=np.uint8, count=step * h).reshape(h, step)[:, :row]
    dtype = np.dtype(np.uint8) if depth == 1 else np.dtype(">u2" if big_endian else "<u2")
    img = np.ascontiguousarray(rows).view(dtype).reshape(h, w, ch)
    native = img.astype(img.dtype.newbyteorder("="), copy=False)
    return stamp, mono_or_bgr(native, where, order)  # a copy: never a view of the (memory-mapped) message


def encode_image(stamp_ns: int, image: np.ndarray, seq: int = 0, frame_id: str = "cam", cdr: bool = False) -> bytes:
    """Serialise one (H, W) mono8 or (H, W, 3) bgr8 image as ``sensor_msgs/Image``."""
    img = np.ascontiguousarray(image, dtype=np.uint8)
    h, w = img.shape[:2]
    ch = 1 if img.ndim == 2 else img.shape[2]
    enc = b"mono8" if ch == 1 else b"bgr8"
    s, ns = divmod(int(stamp_ns), _NS)
    fid = frame_id.encode()
    data = img.tobytes()
    if not cdr:
        return (struct.pack("<4I", seq & 0xFFFFFFFF, s, ns, len(fid)) + fid + struct.pack("<3I", h, w, len(enc))
                + enc + struct.pack("<BII", 0, w * ch, len(data)) + data)
    b = bytearray(b"\x00\x01\x00\x00" + struct.pack("<iII", s, ns, len(fid) + 1) + fid + b"\x00")

    def pad4():
        b.extend(b"\x00" * ((-(len(b) - 4)) % 4))

    pad4()
    b += struct.pack("<III", h, w, len(enc) + 1) + enc + b"\x00" + b"\x00"  # + is_bigendian
    pad4()
    b += struct.pack("<II", w * ch, len(data)) + data
    return bytes(b)


def decode_compressed_image(raw, where: str, cdr: bool = False) -> tuple[int, np.ndarray]:
    """One ``sensor_msgs/CompressedImage`` (jpeg/png) -> (stamp ns, (H, W) or (H, W, 3) uint8 BGR image)."""
    import cv2

    c = _Cur(raw, where, cdr)
    stamp = c.header_stamp()
    fmt = c.string()
    data = c.blob()
    c.end(slack=3)
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED) if len(data) else None
    if img is None:
        raise DataFormatError(f"{where}: compressed image (format {fmt!r}) could not be decoded")
    return stamp, mono_or_bgr(img, f"{where} (compressed, format {fmt!r})")


def encode_compressed_image(stamp_ns: int, image: np.ndarray, seq: int = 0, frame_id: str = "cam",
                            fmt: str = "png") -> bytes:
    """Serialise one image as a ROS1 ``sensor_msgs/CompressedImage`` (lossless png by default)."""
    import cv2

    ok, enc = cv2.imencode("." + fmt, np.ascontiguousarray(image, dtype=np.uint8))
    if not ok:  # pragma: no cover
        raise DataFormatError(f"could not encode image as {fmt}")
    data = enc.tobytes()
    s, ns = divmod(int(stamp_ns), _NS)
    fid = frame_id.encode()
    f = fmt.encode()
    return (struct.pack("<4I", seq & 0xFFFFFFFF, s, ns, len(fid)) + fid + struct.pack("<I", len(f)) + f
            + struct.pack("<I", len(data)) + data)
