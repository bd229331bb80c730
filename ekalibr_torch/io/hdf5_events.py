"""HDF5 event files with plain ``x, y, t, p`` datasets: DSEC, M3ED, e2calib, Prophesee ``.hdf5``.

Layouts found by looking for groups that hold ``x``, ``y``, ``t``, ``p`` datasets of one length:
    DSEC      ``/events/{x,y,t,p}``, ``t`` in us relative to the scalar ``/t_offset`` (us); Blosc/ZSTD
              compressed (needs ``hdf5plugin``, imported when installed).
    M3ED      ``/prophesee/left/{x,y,t,p}`` and ``/prophesee/right/...`` (t in us); each group is one camera.
    e2calib   top-level ``x, y, t, p`` (t in us).
    Prophesee ``/CD/events``, a compound dataset with fields x, y, p, t (us), compressed with Prophesee's ECF
              codec (HDF5 filter 0x8ECF): readable only where that plugin is installed (HDF5_PLUGIN_PATH).
A compression filter that the local HDF5 cannot decode is refused with an error naming it, before any read.
Resolution: ``width``/``height`` arguments, else the file's attributes (width/height, sensor_width/
sensor_height, geometry "WxH"), else an error (these files often carry none).
"""
from __future__ import annotations

import numpy as np

from ekalibr_torch.data import RigData
from ekalibr_torch.errors import DataFormatError
from ekalibr_torch.io._assemble import finish_rig, make_event_stream
from ekalibr_torch.io._common import DropCounts, existing_file

MAGIC = b"\x89HDF\r\n\x1a\n"
#: HDF5 filter ids we can name in errors
_FILTER_NAMES = {1: "deflate (gzip)", 2: "shuffle", 3: "fletcher32", 4: "szip", 32000: "LZF", 32001: "Blosc",
                 32004: "LZ4", 32008: "bitshuffle", 32015: "Zstandard", 32026: "Blosc2", 0x8ECF: "Prophesee ECF"}
_UNITS = {"us": 1000, "ns": 1, "ms": 1_000_000, "s": 1_000_000_000}


def _h5py(where: str):
    try:
        import h5py
    except ImportError:
        raise DataFormatError(f"{where}: reading HDF5 event files needs h5py (pip install 'ekalibr-torch[hdf5]' "
                              f"or pip install h5py hdf5plugin)") from None
    try:  # registers Blosc, Zstd, LZ4, bitshuffle, ... with HDF5 (DSEC files are Blosc-compressed)
        import hdf5plugin  # noqa: F401
    except ImportError:
        pass
    return h5py


def _check_filters(h5py, dset, where: str) -> None:
    plist = dset.id.get_create_plist()
    for i in range(plist.get_nfilters()):
        fid = int(plist.get_filter(i)[0])
        if not h5py.h5z.filter_avail(fid):
            name = _FILTER_NAMES.get(fid, "unknown")
            hint = (" (install Prophesee's hdf5_ecf plugin and set HDF5_PLUGIN_PATH)" if fid == 0x8ECF else
                    " (pip install hdf5plugin)")
            raise DataFormatError(f"{where}: dataset {dset.name} is compressed with HDF5 filter {fid} ({name}), "
                                  f"which this HDF5 cannot decode{hint}")


def _event_groups(f) -> list[tuple[str, dict]]:
    """[(group path, {x, y, t, p: dataset or compound field})] of every group holding events."""
    out = []

    def visit(name, obj):
        if hasattr(obj, "keys"):
            keys = set(obj.keys())
            if {"x", "y", "t", "p"} <= keys:
                out.append((obj.name, {k: obj[k] for k in "xytp"}))
        elif getattr(obj.dtype, "names", None) and {"x", "y", "t", "p"} <= set(obj.dtype.names):
            out.append((obj.name, {"compound": obj}))

    visit("/", f)
    f.visititems(visit)
    return out


def _attr_size(objs) -> tuple[int, int] | None:
    for o in objs:
        a = o.attrs
        for kw, kh in (("width", "height"), ("sensor_width", "sensor_height")):
            if kw in a and kh in a:
                return int(np.asarray(a[kw]).ravel()[0]), int(np.asarray(a[kh]).ravel()[0])
        if "geometry" in a:
            g = a["geometry"]
            g = g.decode() if isinstance(g, bytes) else str(g)
            if "x" in g:
                w, h = g.lower().split("x")[:2]
                return int(w), int(h)
    return None


def read_hdf5_events(path, *, width: int | None = None, height: int | None = None, group: str | None = None,
                     time_unit: str = "us", max_drop_fraction: float = 0.05) -> RigData:
    """Read the event groups of an HDF5 file into a RigData (one EventStream per group).

    Args:
        path: ``.h5`` / ``.hdf5`` file (opened read-only).
        width, height: sensor resolution (required when the file carries no size attributes).
        group: read only this group (e.g. "/prophesee/left"); default every group with x, y, t, p.
        time_unit: unit of ``t`` (and of ``t_offset``): 'us' (DSEC, M3ED, e2calib, Prophesee), 'ns', 'ms', 's'.
        max_drop_fraction: largest fraction of out-of-resolution events tolerated.

    Returns:
        RigData; sensor names: "events" for a top-level or /events group, else the group path without the
        leading slash ("prophesee/left"). Stamps int64 ns = (t + t_offset) * unit.

    Raises:
        DataFormatError: not HDF5, truncated, no event datasets, datasets of different lengths, a compression
            filter that is not available (named), unknown resolution.
    """
    p = existing_file(path, "HDF5 file")
    where = str(p)
    with open(p, "rb") as fh:
        head = fh.read(8)
    if head != MAGIC:
        raise DataFormatError(f"{where}: not an HDF5 file (signature {head!r} at byte 0)")
    if time_unit not in _UNITS:
        raise DataFormatError(f"{where}: time_unit {time_unit!r}; expected one of {list(_UNITS)}")
    h5py = _h5py(where)
    try:
        f = h5py.File(p, "r")
    except OSError as err:
        raise DataFormatError(f"{where}: cannot open the HDF5 file ({err}); it is truncated or corrupted") from None
    try:
        events, log = _read_groups(h5py, f, where, width, height, group, time_unit, max_drop_fraction)
    except DataFormatError:
        raise
    except Exception as err:  # noqa: BLE001 - h5py raises OSError, RuntimeError, KeyError, ... on corrupt files
        raise DataFormatError(f"{where}: cannot read the HDF5 file ({type(err).__name__}: {err}); it is truncated "
                              f"or corrupted") from None
    finally:
        f.close()
    return finish_rig(where, log, events=events)


def _read_groups(h5py, f, where, width, height, group, time_unit, max_drop_fraction):
    events, log = {}, {}
    groups = _event_groups(f)
    if group is not None:
        groups = [g for g in groups if g[0].rstrip("/") == "/" + group.strip("/") or g[0] == group]
    if not groups:
        raise DataFormatError(f"{where}: no group with x, y, t, p datasets"
                              + (f" at {group!r}" if group else "") + f"; top-level keys: {sorted(f.keys())}")
    for gpath, ds in groups:
        gw = f"{where}, group {gpath}"
        parent = f[gpath] if "compound" not in ds else ds["compound"].parent
        size = (int(width), int(height)) if width and height else _attr_size([f[gpath], parent, f])
        if size is None:
            raise DataFormatError(f"{gw}: the file gives no sensor size; pass width= and height=")
        try:
            if "compound" in ds:
                _check_filters(h5py, ds["compound"], gw)
                arr = ds["compound"][()]
                cols = {k: arr[k] for k in "xytp"}
            else:
                for d in ds.values():
                    _check_filters(h5py, d, gw)
                lens = {k: d.shape for k, d in ds.items()}
                if len({s for s in lens.values()}) != 1 or len(next(iter(lens.values()))) != 1:
                    raise DataFormatError(f"{gw}: x, y, t, p are not 1-D datasets of one length: {lens}")
                cols = {k: d[()] for k, d in ds.items()}
            off = 0
            for cand in (f"{gpath.rstrip('/')}/t_offset", "/t_offset"):
                if cand in f:
                    off = int(np.asarray(f[cand][()]).ravel()[0])
                    break
        except DataFormatError:
            raise
        except (OSError, KeyError, ValueError, TypeError) as err:
            raise DataFormatError(f"{gw}: cannot read the event datasets ({type(err).__name__}: {err}); the "
                                  f"file is truncated or corrupted") from None
        t = (cols["t"].astype(np.int64) + off) * _UNITS[time_unit]
        name = "events" if gpath in ("/", "/events", "/CD/events", "/CD") else gpath.strip("/")
        dc = DropCounts()
        events[name] = make_event_stream(cols["x"].astype(np.int64), cols["y"].astype(np.int64), t,
                                         cols["p"] > 0, size[0], size[1], name, gw, dc, max_drop_fraction)
        log[name] = dc
    return events, log
