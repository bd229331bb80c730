"""ROS1 / ROS2 bags without ROS (through ``rosbags``): read eKalibr's topics into a RigData, write one back.

Topics are given as eKalibr does, ``{topic: Type}`` with Type one of DVS_EVENT, PROPHESEE_EVENT, SENSOR_IMAGE,
SENSOR_IMAGE_COMP, SENSOR_IMU, SENSOR_IMU_G, SENSOR_IMU_G_NEG, SENSOR_IMU_DEG, SENSOR_IMU_DEG_G,
SENSOR_IMU_DEG_G_NEG, SBG_IMU (pipeline §1.2). Stamp rules (eKalibr):
    * event array stamp = header stamp, or the last event's stamp when the header stamp is zero; arrays are kept
      only if their stamp is greater than the last kept one; each event keeps its own stamp;
    * IMU and image stamps = header stamp; non-increasing ones are skipped (counted in ``rig.load_log``);
    * SBG: header stamp, or ``time_stamp`` (us) when the header stamp is zero.
The time window ``begin``/``duration`` (seconds) is relative to the first message on the queried topics
(ROS2: the bag start); values <= 0 mean "everything". It selects messages by their bag (record) time.
"""
from __future__ import annotations

import mmap
import struct
import warnings
from collections import defaultdict
from pathlib import Path

import numpy as np

from ekalibr_torch.data import EventStream, RigData
from ekalibr_torch.errors import ConfigError, DataFormatError
from ekalibr_torch.io import _ros_decode as rd
from ekalibr_torch.io._common import (
    EVENT_TYPES,
    GRAVITY_NORM,
    IMU_CONVENTIONS,
    ROS_MSGTYPES,
    DropCounts,
    check_drop_fraction,
    check_type,
    existing_file,
    imu_factors,
    keep_strictly_increasing,
)
from ekalibr_torch.io._assemble import make_event_stream, make_frames, make_imu_samples
from ekalibr_torch.io._msgdefs import bag_typestore, base_typestore

_NS = 1_000_000_000
EVENT_PACKET = "event_camera_msgs/msg/EventPacket"


def bag_kind(path) -> str:
    """'ros1' for a ``#ROSBAG V2.0`` file, 'ros2' for a rosbag2 folder / .db3 / .mcap; DataFormatError otherwise."""
    p = existing_file(path, "bag", allow_dir=True)
    if p.is_dir():
        if (p / "metadata.yaml").exists():
            return "ros2"
        raise DataFormatError(f"{p}: a folder without metadata.yaml is not a ROS2 bag")
    with open(p, "rb") as f:
        head = f.read(16)
    if head.startswith(b"#ROSBAG V2.0"):
        return "ros1"
    if head.startswith(b"#ROSBAG"):
        raise DataFormatError(f"{p}: unsupported ROS1 bag version {head[:13]!r}; expected #ROSBAG V2.0")
    if head.startswith(b"\x89MCAP") or head.startswith(b"SQLite format 3"):
        return "ros2"
    raise DataFormatError(f"{p}: not a ROS bag (no '#ROSBAG V2.0' magic, not MCAP or SQLite)")


def _open_reader(p: Path, kind: str):
    try:
        if kind == "ros1":
            from rosbags.rosbag1 import Reader
        else:
            from rosbags.rosbag2 import Reader
        try:
            reader = Reader(p)
            reader.open()
        except Exception:
            # a ROS2 folder whose metadata.yaml names no storage plugin (some recorders write ""): read its
            # single storage file directly
            inner = [f for f in p.iterdir() if f.suffix in (".mcap", ".db3")] if p.is_dir() else []
            if len(inner) != 1:
                raise
            reader = Reader(inner[0])
            reader.open()
    except DataFormatError:
        raise
    except Exception as err:  # noqa: BLE001 - rosbags raises ReaderError, struct.error, KeyError, ...
        raise DataFormatError(f"{p}: cannot open the {kind.upper()} bag ({type(err).__name__}: {err}); "
                              f"it may be truncated or corrupted") from None
    return reader


def _mmap(p: Path):
    """Read-only memory map of a file (the page cache is used in place; nothing is ever written)."""
    with open(p, "rb") as f:
        try:
            return memoryview(mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ))
        except (ValueError, OSError):  # empty or unmappable file: fall back to a plain read
            return memoryview(f.read())


def _ros1_messages(reader, mm: memoryview, conns, start, stop, where: str) -> dict[str, list]:
    """{topic: [memoryview of each message's data]} in bag-time order (connections of one topic merged), using
    the index that rosbags parsed. Replaces rosbags' ``messages()``, which copies every message twice.

    Uncompressed chunks are views into the memory map, and their record headers are parsed for all
    messages at once with numpy (the usual ``op=0x02`` message records); anything unusual (connection records
    at the indexed offset, compressed chunks) takes the per-message path, which also reports corruption.
    """
    topics = sorted({c.topic for c in conns})
    key = {c.id: topics.index(c.topic) for c in conns}
    ent = [(e.time, e.chunk_pos, e.offset, key[c.id]) for c in conns for e in reader.indexes.get(c.id, [])]
    if not ent:
        return {}
    arr = np.array(ent, dtype=np.int64).reshape(-1, 4)
    keep = np.ones(len(arr), bool)
    if start is not None:
        keep &= arr[:, 0] >= start
    if stop is not None:
        keep &= arr[:, 0] < stop
    arr = arr[keep]
    arr = arr[np.lexsort((arr[:, 2], arr[:, 1], arr[:, 0]))]  # bag-time order, then file order
    data_a, data_b = _fast_record_spans(reader, mm, arr)
    out: dict[int, list] = {}
    for c in np.unique(arr[:, 3]).tolist():
        rows = np.nonzero(arr[:, 3] == c)[0]
        a, b = data_a[rows], data_b[rows]
        lst = [mm[i:j] for i, j in zip(a.tolist(), b.tolist())]
        for k in np.nonzero(a < 0)[0].tolist():
            lst[k] = None
        out[topics[c]] = lst
    slow = np.nonzero(data_a < 0)[0]
    if slow.size:
        pos_in_list = {}
        for c in np.unique(arr[:, 3]).tolist():
            rows = np.nonzero(arr[:, 3] == c)[0]
            pos_in_list.update(zip(rows.tolist(), range(len(rows))))
        cache: dict[int, memoryview] = {}  # decompressed chunks (the returned views keep them alive anyway)
        for row in slow.tolist():
            _time, chunk_pos, offset, c = arr[row].tolist()
            out[topics[c]][pos_in_list[row]] = _slow_record(reader, mm, cache, chunk_pos, offset, where)
    return out


def _slow_record(reader, mm: memoryview, cache: dict, chunk_pos: int, offset: int, where: str) -> memoryview:
    """Message data of one index row, through the chunk's decompressor and rosbags' record rules."""
    buf = cache.get(chunk_pos)
    if buf is None:
        ch = reader.chunks.get(chunk_pos)
        if ch is None or ch.datapos + ch.datasize > len(mm):
            raise DataFormatError(f"{where}: chunk at byte {chunk_pos} runs past the end of the file; "
                                  f"the bag is truncated")
        buf = cache[chunk_pos] = memoryview(ch.decompressor(mm[ch.datapos:ch.datapos + ch.datasize]))
    o = offset
    n = len(buf)
    while True:  # skip connection records, as rosbags does
        if o + 4 > n:
            raise DataFormatError(f"{where}: message record outside its chunk (offset {o})")
        hl = _U32.unpack_from(buf, o)[0]
        hend = o + 4 + hl
        if hend + 4 > n:
            raise DataFormatError(f"{where}: corrupted record header at chunk offset {o}")
        op = _record_op(buf, o + 4, hend)
        dl = _U32.unpack_from(buf, hend)[0]
        if hend + 4 + dl > n:
            raise DataFormatError(f"{where}: message of {dl} bytes runs past its chunk")
        if op == 2:
            return buf[hend + 4:hend + 4 + dl]
        if op != 7:
            raise DataFormatError(f"{where}: expected a message record at chunk offset {o}, found op {op}")
        o = hend + 4 + dl


_OP_MSG = np.frombuffer(b"\x04\x00\x00\x00op=\x02", dtype=np.uint8)
_HDR_SCAN = 64  # record headers of message data are ~40 bytes (op, conn, time)


def _fast_record_spans(reader, mm: memoryview, arr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Absolute [a, b) file spans of the message data for index rows in uncompressed chunks whose record
    is a plain message record; -1 where the per-message path must handle the row."""
    n = len(arr)
    a = np.full(n, -1, np.int64)
    b = np.full(n, -1, np.int64)
    none = (a, b)
    try:
        from rosbags.rosbag1.reader import decompressors

        identity = decompressors.get("none")
    except Exception:  # noqa: BLE001 - internal API moved: use the per-message path
        return none
    info = {pos: (ch.datapos, ch.datapos + ch.datasize) for pos, ch in reader.chunks.items()
            if ch.decompressor is identity and ch.datapos + ch.datasize <= len(mm)}
    if not info:
        return none
    cpos = arr[:, 1]
    base = np.array([info.get(c, (-1, -1))[0] for c in np.unique(cpos).tolist()], np.int64)
    cend = np.array([info.get(c, (-1, -1))[1] for c in np.unique(cpos).tolist()], np.int64)
    inv = np.searchsorted(np.unique(cpos), cpos)
    ok = base[inv] >= 0
    rec = base[inv] + arr[:, 2]
    end = cend[inv]
    ok &= rec + 4 + _HDR_SCAN + 4 <= end
    if not ok.any():
        return none
    u8 = np.frombuffer(mm, dtype=np.uint8)
    idx = np.nonzero(ok)[0]
    r = rec[idx]
    hl = u8[r[:, None] + np.arange(4)].view("<u4").ravel().astype(np.int64)
    hdr = u8[(r + 4)[:, None] + np.arange(_HDR_SCAN)]
    w = _HDR_SCAN - len(_OP_MSG) + 1
    hit = np.ones((len(r), w), bool)
    for j, byte in enumerate(_OP_MSG.tolist()):  # the 8-byte field b"\x04\0\0\0op=\x02" at any position
        hit &= hdr[:, j:j + w] == byte
    hit &= np.arange(w)[None, :] + len(_OP_MSG) <= hl[:, None]
    good = hit.any(axis=1) & (hl <= _HDR_SCAN)
    hend = r + 4 + hl
    dl = u8[np.where(good, hend, r)[:, None] + np.arange(4)].view("<u4").ravel().astype(np.int64)
    good &= hend + 4 + dl <= end[idx]
    a[idx[good]] = (hend + 4)[good]
    b[idx[good]] = (hend + 4 + dl)[good]
    return a, b


_U32 = struct.Struct("<I")


def _record_op(buf: memoryview, a: int, b: int) -> int:
    """Value of the ``op`` field of a ROS1 record header spanning buf[a:b] (-1 if absent)."""
    hdr = bytes(buf[a:b])
    i = hdr.find(b"\x04\x00\x00\x00op=")
    if i >= 0 and i + 8 <= len(hdr):
        return hdr[i + 7]
    return -1


def list_topics(path) -> dict[str, str]:
    """{topic: message type} of a bag (ROS2-normalised type names, e.g. 'dvs_msgs/msg/EventArray')."""
    p = Path(path)
    reader = _open_reader(p, bag_kind(p))
    try:
        return {c.topic: c.msgtype for c in reader.connections}
    finally:
        reader.close()


def _topic_listing(conns) -> str:
    pairs = sorted({(c.topic, c.msgtype) for c in conns})
    return ", ".join(f"{t} [{m}]" for t, m in pairs) or "(none)"


def read_rosbag(path, topics: dict[str, str], begin: float = 0.0, duration: float = 0.0, *,
                resolution: dict[str, tuple[int, int]] | None = None, gravity_norm: float = GRAVITY_NORM,
                imu_noise: dict[str, tuple[float, float]] | None = None, reference_imu: str | None = None,
                max_drop_fraction: float = 0.05) -> RigData:
    """Read eKalibr's topics of a ROS1 or ROS2 bag into a RigData (sensor name = topic).

    Args:
        path: ROS1 ``.bag`` file, or ROS2 bag folder / ``.db3`` / ``.mcap`` file. Opened read-only.
        topics: {topic: eKalibr Type string}, e.g. {"/dvs/events": "DVS_EVENT", "/dvs/imu": "SENSOR_IMU"}.
        begin, duration: time window in seconds relative to the first message on the queried topics;
            values <= 0 mean "from the start" / "to the end".
        resolution: optional {event topic: (width, height)} overriding the width/height fields of the arrays
            (eKalibr's Width/Height); needed when a driver writes zeros there.
        gravity_norm: m/s^2 used by the *_G / *_G_NEG IMU types.
        imu_noise: optional {imu topic: (gyro noise density rad/s/sqrt(Hz), accel noise density m/s^2/sqrt(Hz))}.
        reference_imu: topic of the reference IMU (default: first IMU topic in alphabetical order, as eKalibr).
        max_drop_fraction: more than this fraction of arrays / samples / events dropped (non-increasing stamps,
            events outside the resolution, NaN IMU samples) raises DataFormatError instead of a count.

    Returns:
        RigData with EventStream / ImuSamples (rad/s, m/s^2) / Frames per topic, stamps int64 ns on the bag's
        clock (not re-based). ``rig.load_log`` = {topic: DropCounts} of what was skipped, ``rig.source`` = path.

    Raises:
        DataFormatError: missing / truncated / corrupted bag, unknown topic (the message lists the topics that
            exist with their types), a topic of the wrong message type, an empty topic, a corrupted message.
    """
    p = existing_file(path, "bag", allow_dir=True)
    kind = bag_kind(p)
    if not topics:
        raise DataFormatError(f"{p}: no topics requested; the bag has: {list_topics(p)}")
    types = {t: check_type(v, f"{p}, topic {t}") for t, v in topics.items()}
    reader = _open_reader(p, kind)
    try:
        return _read(reader, p, kind, types, begin, duration, resolution or {}, gravity_norm, imu_noise or {},
                     reference_imu, max_drop_fraction)
    except (DataFormatError, ConfigError):
        raise
    except Exception as err:  # noqa: BLE001 - anything rosbags / numpy raise on corrupt data
        raise DataFormatError(f"{p}: failed while reading topics {sorted(types)} "
                              f"({type(err).__name__}: {err}); the bag may be truncated or corrupted") from None
    finally:
        try:
            reader.close()
        except Exception:  # noqa: BLE001
            pass


def _read(reader, p, kind, types, begin, duration, resolution, gravity_norm, imu_noise, reference_imu,
          max_drop_fraction) -> RigData:
    ros2 = kind == "ros2"
    by_topic = defaultdict(list)
    for c in reader.connections:
        by_topic[c.topic].append(c)
    for topic, typ in types.items():
        if topic not in by_topic:
            raise DataFormatError(f"{p}: topic {topic!r} ({typ}) is not in the bag; topics in the bag: "
                                  f"{_topic_listing(reader.connections)}")
        found = {c.msgtype for c in by_topic[topic]}
        if not found <= set(ROS_MSGTYPES[typ]):
            raise DataFormatError(f"{p}, topic {topic}: is {sorted(found)} but was given as {typ}, which expects "
                                  f"{ROS_MSGTYPES[typ][0]}; topics in the bag: {_topic_listing(reader.connections)}")
    conns = [c for t in types for c in by_topic[t]]
    store = bag_typestore(conns, ros2, str(p))
    cdr = ros2 and all(getattr(c, "ext", None) is None or getattr(c.ext, "serialization_format", "cdr") == "cdr"
                       for c in conns)
    # time window (eKalibr: relative to the first message on the queried topics)
    t_first = None
    idx = getattr(reader, "indexes", None)
    if isinstance(idx, dict):
        firsts = [idx[c.id][0].time for c in conns if idx.get(c.id)]
        t_first = min(firsts) if firsts else None
    if t_first is None:
        t_first = reader.start_time
    start = t_first + int(round(begin * _NS)) if begin > 0 else None
    stop = (t_first + int(round(max(begin, 0.0) * _NS)) + int(round(duration * _NS))) if duration > 0 else None
    if start is not None and start > reader.end_time:  # the same window is refused for every other format
        raise ConfigError(f"{p}: time window begin={begin:g} s is past the end of the bag, which spans "
                          f"{(reader.end_time - t_first) / _NS:.3f} s from its first message (data.begin_s)")
    raws: dict[str, list] = {t: [] for t in types}
    topic_of = {c.id: c.topic for c in conns}
    if kind == "ros1" and hasattr(reader, "chunks") and isinstance(idx, dict):
        mm = _mmap(p)
        for topic, lst in _ros1_messages(reader, mm, conns, start, stop, str(p)).items():
            raws[topic] = lst
    else:
        for conn, _t, raw in reader.messages(connections=conns, start=start, stop=stop):
            raws[topic_of[conn.id]].append(raw)
    window = "" if start is None and stop is None else f" in the window begin={begin} s, duration={duration} s"
    rig_imus, rig_events, rig_frames, log, triggers = {}, {}, {}, {}, {}
    for topic, typ in types.items():
        where = f"{p}, topic {topic}"
        msgs = raws[topic]
        if not msgs:
            raise DataFormatError(f"{where}: no messages{window} (the topic is empty)")
        dc = DropCounts()
        if typ in EVENT_TYPES and {c.msgtype for c in by_topic[topic]} == {EVENT_PACKET}:
            rig_events[topic], trig = _event_packets(msgs, where, store, cdr, resolution.get(topic), dc,
                                                     max_drop_fraction, topic)
            if trig is not None:
                triggers[topic] = trig
        elif typ in EVENT_TYPES:
            rig_events[topic] = _events(msgs, where, cdr, resolution.get(topic), dc, max_drop_fraction, topic)
        elif typ in IMU_CONVENTIONS:
            if typ == "SBG_IMU":
                t, gyro, acc = _sbg(msgs, where, store, ros2)
            else:
                t, vals = rd.decode_imus(msgs, where, cdr)
                gyro, acc = vals[:, rd.IMU_GYRO], vals[:, rd.IMU_ACCEL]
            gf, af = imu_factors(typ, gravity_norm)
            rig_imus[topic] = make_imu_samples(t, gyro * gf, acc * af, topic, where, dc, max_drop_fraction,
                                   imu_noise.get(topic))
        else:
            dec = rd.decode_image if typ == "SENSOR_IMAGE" else rd.decode_compressed_image
            pairs = [dec(m, f"{where}, message {i}", cdr) for i, m in enumerate(msgs)]
            rig_frames[topic] = make_frames([s for s, _ in pairs], [im for _, im in pairs], topic, where, dc,
                                        max_drop_fraction)
        log[topic] = dc
    rig = RigData(imus=rig_imus, events=rig_events, frames=rig_frames,
                  reference_imu=reference_imu if reference_imu in rig_imus else None)
    rig.load_log = log
    rig.source = str(p)
    rig.triggers = triggers
    return rig


def _event_packets(msgs, where, store, cdr, res, dc: DropCounts, max_drop, name):
    """event_camera_msgs/EventPacket messages -> (EventStream, triggers dict or None)."""
    from ekalibr_torch.io.event_packet import decode_event_packets

    des = store.deserialize_cdr if cdr else store.deserialize_ros1
    objs = []
    for i, raw in enumerate(msgs):
        try:
            objs.append(des(bytes(raw), EVENT_PACKET))
        except Exception as err:  # noqa: BLE001 - rosbags raises struct / index / value errors on bad bytes
            raise DataFormatError(f"{where}, message {i}: cannot deserialise the EventPacket "
                                  f"({type(err).__name__}: {err}); the bag may be corrupted") from None
    dec = decode_event_packets(objs, where)
    width, height = (int(res[0]), int(res[1])) if res is not None else (dec.width, dec.height)
    ev = make_event_stream(dec.x, dec.y, dec.t_ns, dec.polarity, width, height, name, where, dc, max_drop)
    trig = None
    if len(dec.trigger_t_ns):
        trig = {"t_ns": dec.trigger_t_ns, "edge": dec.trigger_edge, "id": dec.trigger_id}
    return ev, trig


def _events(msgs, where, cdr, res, dc: DropCounts, max_drop, name) -> EventStream:
    arr = rd.decode_event_arrays(msgs, where, cdr)
    keep = keep_strictly_increasing(arr.stamp_ns)
    dc.total = int(arr.counts.sum())
    dc.non_increasing = int((~keep).sum())
    check_drop_fraction(dc.non_increasing, len(keep), max_drop, "event arrays (non-increasing stamps)", where)
    x, y, t, pol = arr.x, arr.y, arr.t_ns, arr.polarity
    bounds, is_sorted = arr.xy_bounds, arr.is_sorted
    if not keep.all():
        ev_keep = np.repeat(keep, arr.counts)
        x, y, t, pol = x[ev_keep], y[ev_keep], t[ev_keep], pol[ev_keep]
        bounds = is_sorted = None
    if res is not None:
        width, height = int(res[0]), int(res[1])
    else:
        width, height = int(arr.width[keep].max(initial=0)), int(arr.height[keep].max(initial=0))
        if width <= 0 or height <= 0:
            if len(x) == 0:
                raise DataFormatError(f"{where}: no events and no resolution in the arrays")
            width, height = int(x.max()) + 1, int(y.max()) + 1
            warnings.warn(f"{where}: the arrays carry no width/height; using {width}x{height} from the events "
                          f"(pass resolution= to set it)", stacklevel=4)
    if width > 32767 or height > 32767:
        raise DataFormatError(f"{where}: resolution {width}x{height} exceeds the int16 pixel range")
    return make_event_stream(x, y, t, pol, width, height, name, where, dc, max_drop, bounds, is_sorted)


def _sbg(msgs, where, store, ros2):
    """SbgImuData through the typestore (rare type; per-message deserialisation is fine here)."""
    des = store.deserialize_cdr if ros2 else store.deserialize_ros1
    n = len(msgs)
    t = np.empty(n, np.int64)
    g = np.empty((n, 3))
    a = np.empty((n, 3))
    for i, raw in enumerate(msgs):
        try:
            m = des(raw, "sbg_driver/msg/SbgImuData")
        except Exception as err:  # noqa: BLE001
            raise DataFormatError(f"{where}, message {i}: corrupted SbgImuData ({type(err).__name__}: {err})") \
                from None
        st = int(m.header.stamp.sec) * _NS + int(m.header.stamp.nanosec)
        t[i] = st if st != 0 else int(m.time_stamp) * 1000  # time_stamp is in microseconds
        g[i] = (m.gyro.x, m.gyro.y, m.gyro.z)
        a[i] = (m.accel.x, m.accel.y, m.accel.z)
    return t, g, a


# ------------------------------------------------------------------------------------------------------ writing
def _default_topics(rig: RigData, topics: dict[str, str] | None) -> dict[str, str]:
    names = list(rig.events) + list(rig.imus) + list(rig.frames)
    out = {n: (n if n.startswith("/") else "/" + n) for n in names}
    out.update(topics or {})
    if len(set(out.values())) != len(out):
        raise DataFormatError(f"write: two sensors map to the same topic: {out}")
    return out


def split_event_messages(t_ns: np.ndarray, events_per_message: int) -> np.ndarray:
    """Boundaries (K+1,) splitting sorted events into arrays of about ``events_per_message`` each.

    Every boundary falls where the stamp changes, so the array stamps (= last event stamp) strictly increase
    and a reader applying eKalibr's rule keeps every array.
    """
    n = len(t_ns)
    if n == 0:
        return np.zeros(1, dtype=np.int64)
    cand = np.arange(events_per_message, n, events_per_message)
    cand = np.searchsorted(t_ns, t_ns[cand], side="left") if cand.size else cand
    cand = np.unique(cand[cand > 0])
    return np.concatenate([[0], cand, [n]]).astype(np.int64)


def _iter_messages(rig: RigData, topic_map, cdr: bool, events_per_message: int, origin: int):
    """Yield (topic, kind, stamp_ns, raw) for every message of the rig, per sensor."""
    for name, ev in rig.events.items():
        t = ev.t_ns + origin
        bounds = split_event_messages(t, events_per_message)
        for k in range(len(bounds) - 1):
            a, b = int(bounds[k]), int(bounds[k + 1])
            stamp = int(t[b - 1])
            yield topic_map[name], "events", stamp, rd.encode_event_array(
                stamp, ev.x[a:b], ev.y[a:b], t[a:b], ev.polarity[a:b], ev.width, ev.height, seq=k,
                frame_id=name.strip("/"), cdr=cdr)
    for name, imu in rig.imus.items():
        t = imu.t_ns + origin
        for stamp, raw in zip(t.tolist(), rd.encode_imus(t, imu.gyro, imu.accel, frame_id=name.strip("/"),
                                                         cdr=cdr)):
            yield topic_map[name], "imu", stamp, raw
    for name, fr in rig.frames.items():
        t = fr.t_ns + origin
        for k in range(len(fr)):
            yield topic_map[name], "image", int(t[k]), rd.encode_image(int(t[k]), fr.images[k], seq=k,
                                                                       frame_id=name.strip("/"), cdr=cdr)


_KIND_TYPES = {"events": "dvs_msgs/msg/EventArray", "imu": "sensor_msgs/msg/Imu", "image": "sensor_msgs/msg/Image"}


def _check_times(rig: RigData, origin: int) -> None:
    for kind in ("events", "imus", "frames"):
        for name, s in getattr(rig, kind).items():
            if len(s) and int(s.t_ns[0]) + origin < 0:
                raise DataFormatError(f"write: sensor {name} has negative absolute stamps "
                                      f"({int(s.t_ns[0]) + origin} ns); ROS time cannot be negative")


def write_rosbag1(rig: RigData, path, topics: dict[str, str] | None = None, *, events_per_message: int = 30000,
                  compression: str | None = None) -> Path:
    """Write a RigData as a ROS1 bag: dvs_msgs/EventArray, sensor_msgs/Imu (rad/s, m/s^2), sensor_msgs/Image.

    Args:
        rig: the recording. Stamps written are ``t_ns + rig.time_origin_ns`` (absolute), both as header stamps
            and record times; event arrays carry the stamp of their last event.
        path: output ``.bag``; an existing file is never overwritten (FileExistsError).
        topics: optional {sensor name: topic}; default "/" + name (names starting with "/" are kept).
        events_per_message: about this many events per EventArray (split where the stamp changes).
        compression: None, "lz4" or "bz2" chunk compression.

    Detections are not written (no ROS message for them; use ``write_npz``).
    """
    from rosbags.rosbag1 import Writer

    path = Path(path)
    if path.exists():
        raise FileExistsError(f"{path}: output exists; refusing to overwrite")
    origin = int(rig.time_origin_ns)
    _check_times(rig, origin)
    topic_map = _default_topics(rig, topics)
    store = base_typestore(ros2=False)
    writer = Writer(path)
    if compression:
        writer.set_compression(Writer.CompressionFormat[compression.upper()])
    writer.chunk_threshold = 8 << 20
    with writer:
        conns = {}
        for topic, kind, stamp, raw in _iter_messages(rig, topic_map, False, events_per_message, origin):
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, _KIND_TYPES[kind], typestore=store)
            writer.write(conns[topic], stamp, raw)
    return path


def write_rosbag2(rig: RigData, path, topics: dict[str, str] | None = None, *, storage: str = "sqlite3",
                  events_per_message: int = 30000) -> Path:
    """Write a RigData as a ROS2 bag folder (storage "sqlite3" or "mcap"), CDR little endian, same topics/types
    as ``write_rosbag1``; dvs_msgs is registered in the bag so that any ROS2 tool can read it."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    path = Path(path)
    if path.exists():
        raise FileExistsError(f"{path}: output exists; refusing to overwrite")
    origin = int(rig.time_origin_ns)
    _check_times(rig, origin)
    topic_map = _default_topics(rig, topics)
    store = base_typestore(ros2=True)
    plugin = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}[storage]
    with Writer(path, version=9, storage_plugin=plugin) as writer:
        conns = {}
        for topic, kind, stamp, raw in _iter_messages(rig, topic_map, True, events_per_message, origin):
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, _KIND_TYPES[kind], typestore=store)
            writer.write(conns[topic], stamp, raw)
    return path
