"""Prophesee RAW files (Metavision / OpenEB, EVK3/EVK4, IMX636, Gen3/Gen4.1): EVT 3.0 and EVT 2.0 encodings.

File layout: text header lines starting with ``%`` (``% evt 3.0`` or ``% format EVT3;height=720;width=1280``,
``% geometry 1280x720``, ``% plugin_name hal_plugin_gen41_evk3``, optional ``% end``), then the little-endian
event words.

EVT 3.0 (16-bit words, stateful, vectorised): decoded by the ``evt3`` package (Rust, MIT); its time stamps follow
    the TIME_HIGH / TIME_LOW words (checked in the tests against the raw words). External triggers (word type 0xA)
    are decoded here with numpy from the same time state (``evt3_time_state``).
EVT 2.0 (32-bit words), decoded here with numpy:
    type = bits 28-31: 0 CD_OFF, 1 CD_ON (t_low = bits 22-27, x = bits 11-21, y = bits 0-10),
    8 EVT_TIME_HIGH (bits 0-27 = time bits 6-33), 0xA EXT_TRIGGER (t_low = bits 22-27, id = bits 8-12,
    edge = bit 0), 0xE OTHERS / 0xF CONTINUED (skipped). Events before the first TIME_HIGH have no time and are
    dropped (as Metavision does).
Output: stamps int64 ns on the sensor clock (us * 1000), image coordinates as the sensor sends them (origin
top-left), polarity True for CD_ON.
"""
from __future__ import annotations

import re

import numpy as np

from ekalibr_torch.data import RigData
from ekalibr_torch.errors import DataFormatError
from ekalibr_torch.io._assemble import finish_rig, make_event_stream
from ekalibr_torch.io._common import DropCounts, existing_file, read_header_lines

#: plugin-name fragment -> sensor geometry, for files whose header carries no geometry
_PLUGIN_GEOMETRY = (("gen41", (1280, 720)), ("imx636", (1280, 720)), ("gen4", (1280, 720)),
                    ("gen31", (640, 480)), ("gen3", (640, 480)), ("genx320", (320, 320)),
                    ("imx8", (640, 512)))


def parse_raw_header(lines: list[str], where: str) -> tuple[str, int | None, int | None]:
    """(encoding 'evt2' / 'evt3' / other lower-case name, width, height) from the ``%`` header lines."""
    enc, w, h, plugin = None, None, None, ""
    for line in lines:
        body = line.lstrip("%").strip()
        low = body.lower()
        if low.startswith("evt "):
            enc = "evt" + low[4:].strip().replace(".0", "").replace(".", "")
        elif low.startswith("format "):
            parts = body[7:].split(";")
            enc = parts[0].strip().lower().replace(" ", "").replace(".0", "")
            for kv in parts[1:]:
                k, _, v = kv.partition("=")
                if k.strip() == "width" and v.strip().isdigit():
                    w = int(v)
                elif k.strip() == "height" and v.strip().isdigit():
                    h = int(v)
        elif low.startswith("geometry "):
            m = re.match(r"(\d+)\s*x\s*(\d+)", body[9:].strip())
            if m:
                w, h = int(m.group(1)), int(m.group(2))
        elif low.startswith("plugin_name "):
            plugin = low[12:].strip()
    if enc is None:
        raise DataFormatError(f"{where}: the header has no '% evt' or '% format' line; cannot tell the encoding")
    if w is None or h is None:
        for frag, (gw, gh) in _PLUGIN_GEOMETRY:
            if frag in plugin:
                w, h = gw, gh
                break
    return enc, w, h


def evt3_time_state(words: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Time (us, int64) in force at every EVT 3.0 word, and a mask of the words after the first valid time.

    TIME_HIGH (type 8) sets time bits 12-23, TIME_LOW (type 6) bits 0-11; a TIME_HIGH more than 10 below the
    previous one is a 24-bit rollover (the rule of event_camera_codecs; small steps back are not). Time is valid
    from the first TIME_LOW that follows a TIME_HIGH.
    """
    n = len(words)
    typ = words >> 12
    val = (words & 0xFFF).astype(np.int64)
    ar = np.arange(n)
    is_h = typ == 8
    is_l = typ == 6
    hv = val[is_h]
    if len(hv) == 0:
        return np.zeros(n, np.int64), np.zeros(n, bool)
    roll = np.zeros(len(hv), np.int64)
    roll[1:] = np.cumsum(np.diff(hv) < -10)
    high_full = (roll << 24) | (hv << 12)
    last_h = np.maximum.accumulate(np.where(is_h, ar, -1))
    h_rank = np.cumsum(is_h) - 1
    last_l = np.maximum.accumulate(np.where(is_l, ar, -1))
    t = (np.where(last_h >= 0, high_full[np.maximum(h_rank, 0)], 0)
         | np.where(last_l >= 0, val[np.maximum(last_l, 0)], 0))
    first_h = int(np.argmax(is_h))
    after = is_l & (ar > first_h)
    valid = np.zeros(n, bool)
    if after.any():
        valid[int(np.argmax(after)):] = True
    return t, valid


def decode_evt3(body, width: int, height: int, where: str, offset: int = 0):
    """EVT 3.0 words -> (x, y, t_us, polarity, triggers dict); CD events by the ``evt3`` package."""
    try:
        import evt3
    except ImportError:  # pragma: no cover - a core dependency
        raise DataFormatError(f"{where}: EVT 3.0 needs the 'evt3' package (pip install evt3)") from None
    nb = len(body) - (len(body) % 2)
    if len(body) % 2:
        raise DataFormatError(f"{where}: truncated: EVT 3.0 data ends in half a 16-bit word at byte "
                              f"{offset + nb}")
    words = np.frombuffer(body, dtype="<u2", count=nb // 2)
    # one gather over a 64 Ki table flags undefined word types (1) and triggers (2); one OR-reduce tells both
    flags = _EVT3_FLAGS[words]
    seen = int(np.bitwise_or.reduce(flags)) if len(flags) else 0
    if seen & 1:
        bad = (flags & 1) != 0
        i = int(np.argmax(bad))
        raise DataFormatError(f"{where}: corrupted EVT 3.0 data: {int(bad.sum())} words of undefined type "
                              f"(first {int(words[i] >> 12):#x} at byte {offset + 2 * i})")
    try:
        ev = evt3.decode_bytes(bytes(body[:nb]), sensor_width=int(width), sensor_height=int(height))
    except BaseException as err:  # noqa: BLE001 - a Rust panic arrives as pyo3's PanicException
        if isinstance(err, (KeyboardInterrupt, SystemExit)):
            raise
        raise DataFormatError(f"{where}: the evt3 decoder refused the data after byte {offset} "
                              f"({type(err).__name__}: {err})") from None
    trig = _evt3_triggers(words, (flags & 2) != 0) if seen & 2 else _no_triggers()
    ts = np.asarray(ev.timestamp)
    t_us = ts.view(np.int64) if ts.dtype == np.uint64 else ts.astype(np.int64)  # stamps < 2^63: a view, no copy
    return np.asarray(ev.x), np.asarray(ev.y), t_us, np.asarray(ev.polarity).view(np.bool_), trig


_EVT3_FLAGS = np.zeros(1 << 16, np.uint8)  # by word: 1 = undefined type (1, 9, 0xB-0xD), 2 = EXT_TRIGGER (0xA)
for _typ in (1, 9, 0xB, 0xC, 0xD):
    _EVT3_FLAGS[_typ << 12:(_typ + 1) << 12] = 1
_EVT3_FLAGS[0xA << 12:0xB << 12] = 2


def _no_triggers() -> dict:
    return {"t_us": np.zeros(0, np.int64), "edge": np.zeros(0, bool), "id": np.zeros(0, np.int16)}


def _evt3_triggers(words: np.ndarray, is_t: np.ndarray) -> dict:
    t, valid = evt3_time_state(words)
    sel = is_t & valid
    w = words[sel]
    return {"t_us": t[sel], "edge": (w & 1) != 0, "id": ((w >> 8) & 0xF).astype(np.int16)}


def decode_evt2(body, where: str, offset: int = 0):
    """EVT 2.0 words -> (x, y, t_us, polarity, triggers dict, dropped before the first TIME_HIGH, invalid words).

    Fully vectorised: the TIME_HIGH in force at each word is found with a running maximum of indices.
    """
    if len(body) % 4:
        nb = len(body) - len(body) % 4
        raise DataFormatError(f"{where}: truncated: EVT 2.0 data ends in a partial 32-bit word at byte "
                              f"{offset + nb}")
    w = np.frombuffer(body, dtype="<u4")
    typ = (w >> 28).astype(np.uint8)
    bad = _EVT2_UNDEFINED[typ]
    n_invalid = int(np.count_nonzero(bad))
    first_invalid = offset + 4 * int(np.argmax(bad)) if n_invalid else None
    is_h = typ == 8
    # rank of the TIME_HIGH in force at every word (-1 before the first one)
    h_rank = np.cumsum(is_h, dtype=np.int32)
    high = (w[is_h] & 0x0FFFFFFF).astype(np.int64)
    if len(high) > 1:  # a 28-bit TIME_HIGH rollover every 2^34 us (~4.8 h)
        wraps = np.diff(high) < -(1 << 27)
        if wraps.any():
            high[1:] += np.cumsum(wraps) << 28
    high_ext = np.concatenate([np.array([-1], np.int64), high << 6])

    def select(mask):
        idx = np.flatnonzero(mask)
        base = high_ext[h_rank[idx]]
        ws = w[idx]
        if len(idx) and base[0] < 0:  # before the first TIME_HIGH: no time, dropped
            ok = base >= 0
            return ws[ok], base[ok], int((~ok).sum())
        return ws, base, 0

    wc, base, n_early = select(typ <= 1)
    t_cd = base | ((wc >> 22) & 0x3F)
    x = ((wc >> 11) & 0x7FF).astype(np.int16)
    y = (wc & 0x7FF).astype(np.int16)
    pol = (wc >> 28) == 1
    wt, bt, _ = select(typ == 0xA)
    trig = {"t_us": bt | ((wt >> 22) & 0x3F), "edge": (wt & 1) != 0, "id": ((wt >> 8) & 0x1F).astype(np.int16)}
    return x, y, t_cd, pol, trig, n_early, (n_invalid, first_invalid)


_EVT2_UNDEFINED = np.ones(16, bool)
_EVT2_UNDEFINED[[0, 1, 8, 0xA, 0xE, 0xF]] = False


def read_prophesee_raw(path, *, width: int | None = None, height: int | None = None, name: str = "events",
                       max_drop_fraction: float = 0.05) -> RigData:
    """Read a Prophesee ``.raw`` file (EVT 3.0 or EVT 2.0) into a RigData.

    Args:
        path: the file (opened read-only, read once).
        width, height: sensor geometry; default from the header (``format`` / ``geometry`` lines, else the
            plugin name: gen3 640x480, gen4.1 / IMX636 1280x720, GenX320 320x320).
        name: sensor name of the event stream.
        max_drop_fraction: largest fraction of invalid words / out-of-resolution events tolerated.

    Returns:
        RigData with ``events[name]`` (int64 ns sensor-clock stamps) and ``rig.triggers[name]`` = dict
        ``t_ns`` (int64), ``edge`` (bool, True rising), ``id`` (trigger channel) when the file has triggers.

    Raises:
        DataFormatError: naming the file and byte offset: no header, unsupported encoding (EVT 2.1, ...),
            unknown geometry, truncated or corrupted data.
    """
    p = existing_file(path, "Prophesee RAW file")
    where = str(p)
    data = p.read_bytes()
    if not data.startswith(b"%"):
        raise DataFormatError(f"{where}: not a Prophesee RAW file (no '%' header line at byte 0; found "
                              f"{data[:8]!r})")
    lines, off = read_header_lines(data, b"%", where, end_marker=b"% end")
    enc, hw, hh = parse_raw_header(lines, where)
    width = int(width or hw or 0)
    height = int(height or hh or 0)
    if width <= 0 or height <= 0:
        raise DataFormatError(f"{where}: the header gives no sensor geometry (no format/geometry line, unknown "
                              f"plugin); pass width= and height=")
    body = memoryview(data)[off:]
    dc = DropCounts()
    if enc == "evt3":
        x, y, t_us, pol, trig = decode_evt3(body, width, height, where, off)
    elif enc == "evt2":
        x, y, t_us, pol, trig, n_early, (n_bad, first_bad) = decode_evt2(body, where, off)
        dc.non_increasing += n_early
        total = len(body) // 4
        if n_bad and n_bad > max_drop_fraction * max(total, 1):
            raise DataFormatError(f"{where}: corrupted EVT 2.0 data: {n_bad} of {total} words of undefined type "
                                  f"(first at byte {first_bad})")
    else:
        raise DataFormatError(f"{where}: encoding {enc!r} is not supported (EVT 2.0 and EVT 3.0 are)")
    if len(x) == 0:
        raise DataFormatError(f"{where}: no CD events after the header (byte {off})")
    is_sorted = len(t_us) < 2 or not bool(np.any(t_us[1:] < t_us[:-1]))
    if not is_sorted and np.any(np.diff(t_us) < -1_000_000):
        i = int(np.argmax(np.diff(t_us) < -1_000_000)) + 1
        raise DataFormatError(f"{where}: time jumps back by {(t_us[i - 1] - t_us[i]) / 1e6:.3f} s at event {i}; "
                              f"the data is corrupted")
    ev = make_event_stream(x, y, t_us * 1000, pol, width, height, name, where, dc, max_drop_fraction,
                           is_sorted=is_sorted)
    triggers = {}
    if len(trig["t_us"]):
        triggers[name] = {"t_ns": trig["t_us"] * 1000, "edge": trig["edge"], "id": trig["id"]}
    rig = finish_rig(where, {name: dc}, events={name: ev}, triggers=triggers)
    rig.encoding = enc
    return rig
