"""Shared builders of synthetic recordings for the io tests (imported by the test modules)."""
from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
from ekalibr_torch.data import EventStream, Frames, ImuSamples, RigData

T0 = 1_600_000_000_123_456_789  # an absolute ROS-like stamp (ns)
SHARED_DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"


def make_rig(n_events: int = 20000, seconds: float = 1.0, seed: int = 0, with_frames: bool = True,
             bgr: bool = True) -> RigData:
    """Synthetic rig: one 346x260 event camera, one 200 Hz IMU, mono (and bgr) 20 Hz frames."""
    rng = np.random.default_rng(seed)
    span = int(seconds * 1e9)
    t = np.sort(rng.integers(T0, T0 + span, n_events))
    t[5:9] = t[5]  # equal stamps inside and possibly across arrays
    ev = EventStream(rng.integers(0, 346, n_events), rng.integers(0, 260, n_events), t,
                     rng.random(n_events) < 0.5, 346, 260, "/dvs/events")
    ti = T0 + np.arange(0, span, 5_000_000) + rng.integers(0, 1000)
    imu = ImuSamples(ti, rng.normal(size=(len(ti), 3)), 0.05 * rng.normal(size=(len(ti), 3)) + [0.0, 0.0, 9.81],
                     "/dvs/imu")
    frames = {}
    if with_frames:
        tf = T0 + np.arange(0, span, 50_000_000) + 17
        frames["/dvs/image_raw"] = Frames(tf, rng.integers(0, 256, (len(tf), 26, 34), dtype=np.uint8),
                                          "/dvs/image_raw")
        if bgr:
            tc = T0 + np.arange(0, span, 100_000_000) + 3
            frames["/cam1/image"] = Frames(tc, rng.integers(0, 256, (len(tc), 12, 16, 3), dtype=np.uint8),
                                           "/cam1/image")
    return RigData(imus={imu.name: imu}, events={ev.name: ev}, frames=frames)


TOPICS = {"/dvs/events": "DVS_EVENT", "/dvs/imu": "SENSOR_IMU", "/dvs/image_raw": "SENSOR_IMAGE",
          "/cam1/image": "SENSOR_IMAGE"}


def assert_rig_equal(a: RigData, b: RigData) -> None:
    """Bit-exact equality of events, IMU samples and frames."""
    assert sorted(a.events) == sorted(b.events)
    assert sorted(a.imus) == sorted(b.imus)
    assert sorted(a.frames) == sorted(b.frames)
    for k, e in a.events.items():
        f = b.events[k]
        assert (e.width, e.height) == (f.width, f.height)
        for fld in ("x", "y", "t_ns", "polarity"):
            x, y = getattr(e, fld), getattr(f, fld)
            assert x.dtype == y.dtype and np.array_equal(x, y), (k, fld)
    for k, i in a.imus.items():
        j = b.imus[k]
        for fld in ("t_ns", "gyro", "accel"):
            assert np.array_equal(getattr(i, fld), getattr(j, fld)), (k, fld)
    for k, fr in a.frames.items():
        g = b.frames[k]
        assert np.array_equal(fr.t_ns, g.t_ns) and fr.images.dtype == g.images.dtype
        assert np.array_equal(fr.images, g.images), k


def file_fingerprint(path: Path) -> list[tuple[str, int, str]]:
    """(relative path, mtime_ns, sha256) of a file or of every file under a folder."""
    path = Path(path)
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    return [(str(f.relative_to(path.parent)), f.stat().st_mtime_ns, hashlib.sha256(f.read_bytes()).hexdigest())
            for f in files]


# ------------------------------------------------------------------------------------ a minimal AEDAT4 writer
def _fb_events(t_us, x, y, on) -> bytes:
    """Size-prefixed EVTS flatbuffer: root -> table {elements: [Event 16 B]} (layout as DV writes it)."""
    import struct

    n = len(t_us)
    body = bytearray()
    body += struct.pack("<I", 16) + b"EVTS"            # root table at 16
    body += struct.pack("<HHH", 6, 8, 4) + b"\x00\x00"  # vtable at 8: field 0 at table+4
    body += struct.pack("<iI", 16 - 8, 28 - 20)         # table at 16 (vtable 8), field 0 -> vector at 28
    body += b"\x00" * 4 + struct.pack("<I", n)          # pad, vector length at 28, elements at 32
    ev = np.zeros(n, dtype=[("t", "<i8"), ("x", "<i2"), ("y", "<i2"), ("on", "u1"), ("pad", "V3")])
    ev["t"], ev["x"], ev["y"], ev["on"] = t_us, x, y, on
    body += ev.tobytes()
    return struct.pack("<I", len(body)) + bytes(body)


def _fb_imus(rows: np.ndarray) -> bytes:
    """Size-prefixed IMUS flatbuffer; rows (n, 11): t_us, temperature, accel xyz g, gyro xyz deg/s, mag xyz."""
    import struct

    n = len(rows)
    b = bytearray()
    b += struct.pack("<I", 16) + b"IMUS"
    b += struct.pack("<HHH", 6, 8, 4) + b"\x00\x00"                 # root vtable at 8
    b += struct.pack("<iI", 8, 24 - 20)                              # root table at 16, vector at 24
    vec = 24
    vt = vec + 4 + 4 * n
    vt += (-vt) % 4
    tab0 = vt + 28
    tab0 += (-tab0) % 8
    b += struct.pack("<I", n)
    for i in range(n):
        pos = vec + 4 + 4 * i
        b += struct.pack("<I", tab0 + 56 * i - pos)
    b += b"\x00" * (vt - len(b))
    b += struct.pack("<13H", 26, 56, 8, *[16 + 4 * k for k in range(10)]) + b"\x00\x00"  # Imu vtable
    b += b"\x00" * (tab0 - len(b))
    for i in range(n):
        tpos = tab0 + 56 * i
        b += struct.pack("<i", tpos - vt) + b"\x00" * 4 + struct.pack("<q", int(rows[i, 0]))
        b += struct.pack("<10f", *rows[i, 1:])
    return struct.pack("<I", len(b)) + bytes(b)


def _zstd_compress(data: bytes) -> bytes:
    """zstd frame of ``data`` (the encoder the AEDAT4 reader's decoder is tested against)."""
    try:
        from compression import zstd  # Python >= 3.14
    except ImportError:
        from backports import zstd  # installed with rosbags
    return zstd.compress(data)


def build_aedat4(t_us, x, y, on, imu_rows, width=64, height=48, compression=0, packets=3) -> bytes:
    """A small AEDAT4 file with an event stream (id 0) and an IMU stream (id 1)."""
    import struct

    def comp(data: bytes) -> bytes:
        if compression in (1, 2):
            import lz4.frame

            return lz4.frame.compress(data)
        if compression in (3, 4):
            return _zstd_compress(data)
        return data

    xml = ('<dv version="2.0"><node name="outInfo" path="/mainloop/Recorder/outInfo/">'
           '<node name="0" path="/0/"><attr key="originalOutputName" type="string">events</attr>'
           '<attr key="typeIdentifier" type="string">EVTS</attr><node name="info" path="/0/info/">'
           f'<attr key="sizeX" type="int">{width}</attr><attr key="sizeY" type="int">{height}</attr></node></node>'
           '<node name="1" path="/1/"><attr key="originalOutputName" type="string">imu</attr>'
           '<attr key="typeIdentifier" type="string">IMUS</attr></node></node></dv>').encode()
    hdr = bytearray(struct.pack("<I", 24) + b"IOHE" + struct.pack("<5H", 10, 20, 4, 8, 16) + b"\x00" * 6)
    hdr += struct.pack("<iiqI", 16, compression, -1, 44 - 40) + struct.pack("<I", len(xml)) + xml + b"\x00"
    out = bytearray(b"#!AER-DAT4.0\r\n" + struct.pack("<I", len(hdr)) + hdr)
    ev_parts = np.array_split(np.arange(len(t_us)), packets)
    imu_parts = np.array_split(np.arange(len(imu_rows)), packets)
    for e, i in zip(ev_parts, imu_parts):
        for sid, data in ((0, _fb_events(t_us[e], x[e], y[e], on[e])), (1, _fb_imus(imu_rows[i]))):
            c = comp(data)
            out += struct.pack("<iI", sid, len(c)) + c
    return bytes(out)


# --------------------------------------------------------------------------------- a minimal jAER AEDAT 2.0 writer
def build_aedat2(x, y, t_us, on, sensor: str = "dvs128", extra_words=(), header_chip: str | None = None) -> bytes:
    """AEDAT 2.0 bytes from image-convention events, with jAER's address layouts (x mirrored, y up).

    ``extra_words``: (address, t_us) records appended unchanged (APS / IMU / trigger words), then all records are
    ordered by time (stable).
    """
    sizes = {"dvs128": (128, 128), "davis240": (240, 180), "davis346": (346, 260)}
    w, h = sizes[sensor]
    x = np.asarray(x, np.uint32)
    y = np.asarray(y, np.uint32)
    xj, yj = (w - 1) - x, (h - 1) - y  # jAER x_raw is mirrored; jAER y points up
    on = np.asarray(on, np.uint32) & 1
    if sensor == "dvs128":
        addr = on | (xj << 1) | (yj << 8)
    else:
        addr = (on << 11) | (xj << 12) | (yj << 22)
    t = np.asarray(t_us, np.int64)
    if len(extra_words):
        ea, et = zip(*extra_words)
        addr = np.concatenate([addr, np.asarray(ea, np.uint32)])
        t = np.concatenate([t, np.asarray(et, np.int64)])
        order = np.argsort(t, kind="stable")
        addr, t = addr[order], t[order]
    rec = np.empty(len(addr), dtype=[("a", ">u4"), ("t", ">i4")])
    rec["a"] = addr
    rec["t"] = (t & 0xFFFFFFFF).astype(np.uint32).view(np.int32)  # int32 stamps wrap like jAER's
    head = "#!AER-DAT2.0\r\n# This is a raw AE data file\r\n"
    if header_chip:
        head += f"# AEChip: {header_chip}\r\n"
    return head.encode() + rec.tobytes()


# ------------------------------------------------------------------------------------ a minimal AEDAT 3.1 writer
def aedat3_packet(typ: int, events: bytes, size: int, number: int, overflow: int = 0, source: int = 1,
                  ts_offset: int = 4) -> bytes:
    """One AEDAT 3.1 packet: the 28-byte header, then the events (capacity = number)."""
    import struct

    return struct.pack("<hhiiiiii", typ, source, size, ts_offset, overflow, number, number, number) + events


def aedat3_polarity(x, y, t_us, on, valid=None) -> bytes:
    x = np.asarray(x, np.uint32)
    rec = np.empty(len(x), dtype=[("d", "<u4"), ("t", "<i4")])
    v = np.ones(len(x), np.uint32) if valid is None else np.asarray(valid, np.uint32)
    rec["d"] = v | (np.asarray(on, np.uint32) << 1) | (np.asarray(y, np.uint32) << 2) | (x << 17)
    rec["t"] = np.asarray(t_us, np.int64) & 0x7FFFFFFF
    return rec.tobytes()


def aedat3_imu6(t_us, accel_g, gyro_dps) -> bytes:
    n = len(t_us)
    rec = np.zeros(n, dtype=[("d", "<u4"), ("t", "<i4"), ("a", "<f4", 3), ("g", "<f4", 3), ("temp", "<f4")])
    rec["d"] = 1
    rec["t"] = np.asarray(t_us, np.int64) & 0x7FFFFFFF
    rec["a"], rec["g"], rec["temp"] = accel_g, gyro_dps, 30.0
    return rec.tobytes()


def aedat3_frame(t_exp_begin_us, t_exp_end_us, img_u16) -> bytes:
    import struct

    h, w = img_u16.shape[:2]
    ch = 1 if img_u16.ndim == 2 else img_u16.shape[2]
    head = struct.pack("<Iiiiiiiii", 1 | (ch << 1), t_exp_begin_us - 10, t_exp_end_us + 10, t_exp_begin_us,
                       t_exp_end_us, w, h, 0, 0)
    return head + np.ascontiguousarray(img_u16, "<u2").tobytes()


def build_aedat3(packets: list[bytes], device: str = "DAVIS346B") -> bytes:
    head = (f"#!AER-DAT3.1\r\n#Format: RAW\r\n#Source 1: {device}\r\n#Start-Time: 2024-01-01 00:00:00\r\n"
            f"#!END-HEADER\r\n")
    return head.encode() + b"".join(packets)
