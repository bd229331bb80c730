"""RigData <-> one ``.npz`` file (numpy, no pickle), and plain event ``.npz`` files.

Layout written by ``write_npz``: a ``__manifest__`` entry (JSON text: format version, time_origin_ns,
reference_imu, and per sensor its kind, name, scalar attributes and array prefix ``sK``), then arrays
``sK_<field>`` with the container fields unchanged (int64 ns stamps, rad/s, m/s^2, uint8 images, ...).
"""
from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np

from ekalibr_torch.data import EventStream, Frames, GridDetections, ImuSamples, RigData
from ekalibr_torch.errors import DataFormatError
from ekalibr_torch.io._assemble import make_event_stream
from ekalibr_torch.io._common import DropCounts, existing_file

FORMAT = "ekalibr_torch.rig/1"
_FIELDS = {
    "events": ("x", "y", "t_ns", "polarity"),
    "imus": ("t_ns", "gyro", "accel"),
    "frames": ("t_ns", "images", "exposure_ns"),
    "detections": ("t_ns", "pixels", "valid", "board_points", "complete", "center_velocity", "span_ns"),
}
_SCALARS = {
    "events": ("width", "height"),
    "imus": ("gyro_noise_density", "accel_noise_density", "gyro_random_walk", "accel_random_walk"),
    "frames": (),
    "detections": ("width", "height"),
}


def write_npz(rig: RigData, path, *, compress: bool = False) -> Path:
    """Write every stream of ``rig`` (including detections) to one ``.npz``; never overwrites (FileExistsError)."""
    path = Path(path)
    if path.exists():
        raise FileExistsError(f"{path}: output exists; refusing to overwrite")
    arrays: dict[str, np.ndarray] = {}
    sensors = []
    k = 0
    for kind in ("imus", "events", "frames", "detections"):
        for name, s in getattr(rig, kind).items():
            pre = f"s{k}"
            k += 1
            for f in _FIELDS[kind]:
                v = getattr(s, f)
                if v is not None:
                    arrays[f"{pre}_{f}"] = np.asarray(v)
            sensors.append({"kind": kind, "name": name, "prefix": pre,
                            **{a: getattr(s, a) for a in _SCALARS[kind]}})
    manifest = {"format": FORMAT, "time_origin_ns": int(rig.time_origin_ns), "reference_imu": rig.reference_imu,
                "sensors": sensors}
    arrays["__manifest__"] = np.array(json.dumps(manifest))
    with open(path, "xb") as f:
        (np.savez_compressed if compress else np.savez)(f, **arrays)
    return path


def read_npz(path, *, resolution: tuple[int, int] | None = None, time_unit: str | None = None) -> RigData:
    """Read a ``write_npz`` file, or a plain events file with keys x, y, p and t (+ ``time_unit``) or t_ns.

    Args:
        path: ``.npz`` (opened read-only, no pickle).
        resolution: (width, height) for a plain events file (default: max coordinate + 1).
        time_unit: "s", "us" or "ns" for a plain file's ``t`` key (required unless the key is ``t_ns``).
    """
    p = existing_file(path, "npz file")
    where = str(p)
    try:
        z = np.load(p, allow_pickle=False)
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as err:
        raise DataFormatError(f"{where}: not a readable .npz ({type(err).__name__}: {err})") from None
    try:
        with z:
            if not isinstance(z, np.lib.npyio.NpzFile):
                raise DataFormatError(f"{where}: a single .npy array, expected an .npz archive")
            files = set(z.files)
            if "__manifest__" in files:
                return _read_rig(z, files, where)
            return _read_plain(z, files, where, resolution, time_unit)
    except DataFormatError:
        raise
    except Exception as err:  # noqa: BLE001 - corrupted zip members raise zlib.error, ValueError, KeyError...
        raise DataFormatError(f"{where}: corrupted .npz ({type(err).__name__}: {err})") from None


def _read_rig(z, files, where) -> RigData:
    try:
        man = json.loads(str(z["__manifest__"]))
        assert man.get("format") == FORMAT
        sensors = list(man["sensors"])
    except Exception:  # noqa: BLE001
        raise DataFormatError(f"{where}: bad __manifest__ (expected format {FORMAT})") from None
    out = {"imus": {}, "events": {}, "frames": {}, "detections": {}}
    for s in sensors:
        kind, name, pre = s.get("kind"), s.get("name"), s.get("prefix")
        if kind not in out or not isinstance(name, str):
            raise DataFormatError(f"{where}: bad sensor entry {s}")
        a = {f: z[f"{pre}_{f}"] for f in _FIELDS[kind] if f"{pre}_{f}" in files}
        sc = {k: s[k] for k in _SCALARS[kind] if k in s}
        try:
            if kind == "events":
                obj = EventStream(a["x"], a["y"], a["t_ns"], a["polarity"], sc["width"], sc["height"], name)
            elif kind == "imus":
                obj = ImuSamples(a["t_ns"], a["gyro"], a["accel"], name, **sc)
            elif kind == "frames":
                obj = Frames(a["t_ns"], a["images"], name, a.get("exposure_ns"))
            else:
                obj = GridDetections(a["t_ns"], a["pixels"], a["valid"], a["board_points"], sc["width"],
                                     sc["height"], name, a.get("complete"), a.get("center_velocity"),
                                     a.get("span_ns"))
        except KeyError as err:
            raise DataFormatError(f"{where}, sensor {name}: missing array {err}") from None
        except ValueError as err:  # typed ShapeError / InvalidValueError from the containers
            raise DataFormatError(f"{where}, sensor {name}: {err}") from None
        out[kind][name] = obj
    rig = RigData(**out, reference_imu=man.get("reference_imu"), time_origin_ns=int(man.get("time_origin_ns", 0)))
    rig.source = where
    rig.load_log = {}
    return rig


def _read_plain(z, files, where, resolution, time_unit) -> RigData:
    if not {"x", "y", "p"} <= files or not ({"t"} <= files or {"t_ns"} <= files):
        raise DataFormatError(f"{where}: not an ekalibr_torch rig (.npz without __manifest__) nor a plain events "
                              f"file with keys x, y, p, t/t_ns; found keys {sorted(files)}")
    if "t_ns" in files:
        t = z["t_ns"].astype(np.int64)
    else:
        scale = {"s": 1e9, "us": 1000, "ns": 1}.get(time_unit or "")
        if scale is None:
            raise DataFormatError(f"{where}: plain events file with key 't': pass time_unit='s', 'us' or 'ns'")
        t = np.rint(z["t"] * 1e9).astype(np.int64) if scale == 1e9 else z["t"].astype(np.int64) * int(scale)
    x, y, pol = z["x"], z["y"], z["p"]
    if resolution is None:
        resolution = (int(x.max()) + 1, int(y.max()) + 1) if len(x) else (1, 1)
    dc = DropCounts()
    ev = make_event_stream(x.astype(np.int64), y.astype(np.int64), t, pol > 0, int(resolution[0]),
                           int(resolution[1]), "events", where, dc, 0.05)
    rig = RigData(events={"events": ev})
    rig.load_log = {"events": dc}
    rig.source = where
    return rig
