"""Image folders named by time stamp, plus IMU text: the layout of DV's calibration captures and capture scripts.

Layout::

    root/
      cam0/1690000000123456789.png      one image per file, the stem is its time stamp
      cam1/...                          (png, jpg, jpeg, bmp, tif, tiff, pgm)
      imu.csv                           optional: "t, gx, gy, gz, ax, ay, az" (a header line names the order;
                                        also imu.txt / imu0.csv), or
      imu/1690000000123456789.txt       one file per sample holding the six values (same order rule)

Stamps: ``time_unit`` 'ns', 'us', 'ms' (integer stems) or 's' (decimal seconds); 'auto' picks by magnitude of
the first stamp (>= 1e17 ns, >= 1e14 us, >= 1e11 ms, else seconds) which holds for Unix-epoch stamps; pass
the unit for stamps relative to the start of a recording.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ekalibr_torch.data import RigData
from ekalibr_torch.errors import DataFormatError
from ekalibr_torch.io._assemble import finish_rig, make_imu_samples
from ekalibr_torch.io._common import GRAVITY_NORM, DropCounts, existing_file, imu_factors

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm")
IMU_FILES = ("imu.csv", "imu.txt", "imu0.csv", "imu0.txt", "imu_data.csv")
_SCALE = {"ns": 1, "us": 1000, "ms": 1_000_000}


def _is_stamp(stem: str) -> bool:
    s = stem.replace(".", "", 1)
    return s.isdigit()


def image_dirs(root: Path) -> list[Path]:
    """Sub-folders holding at least one image whose stem is a number."""
    out = []
    for d in sorted(p for p in root.iterdir() if p.is_dir()):
        for f in d.iterdir():
            if f.suffix.lower() in IMAGE_SUFFIXES and _is_stamp(f.stem):
                out.append(d)
                break
    return out


def stems_to_ns(stems: list[str], time_unit: str, where: str) -> np.ndarray:
    """File stems -> int64 ns (integer stems parsed exactly; decimal seconds rounded to the ns)."""
    if not stems:
        return np.zeros(0, np.int64)
    bad = [s for s in stems if not _is_stamp(s)]
    if bad:
        raise DataFormatError(f"{where}: file name {bad[0]!r} is not a time stamp (expected e.g. 1690000000123456789)")
    unit = time_unit
    if unit == "auto":
        if any("." in s for s in stems):
            unit = "s"
        else:
            v = int(stems[0])
            unit = "ns" if v >= 10**17 else "us" if v >= 10**14 else "ms" if v >= 10**11 else "s"
    if unit == "s":
        out = []
        for s in stems:  # exact decimal -> ns without float rounding
            whole, _, frac = s.partition(".")
            out.append(int(whole) * 1_000_000_000 + int((frac + "000000000")[:9]))
        return np.array(out, np.int64)
    if unit not in _SCALE:
        raise DataFormatError(f"{where}: time_unit {time_unit!r}; expected 'auto', 'ns', 'us', 'ms' or 's'")
    if any("." in s for s in stems):
        raise DataFormatError(f"{where}: decimal file names with time_unit={unit!r}; use time_unit='s'")
    return np.array([int(s) for s in stems], np.int64) * _SCALE[unit]


def _order_from_header(line: str) -> str | None:
    cols = [c.strip().lower() for c in line.replace(";", ",").replace("\t", ",").split(",") if c.strip()]
    if len(cols) < 2 or cols[0][:1].isdigit() or cols[0][:1] in "+-.":
        return None
    first = cols[1].lstrip("#").strip()
    if first.startswith(("a", "lin")):  # ax, acc_x, accel, linear_acceleration
        return "accel_first"
    if first.startswith(("g", "w", "ang", "omega")):
        return "gyro_first"
    return None


def _read_imu_table(path: Path, time_unit: str, order: str, imu_type: str, gravity_norm: float, max_drop: float):
    from ekalibr_torch.io.text import read_imu_csv

    where = str(path)
    with open(path, errors="replace") as f:
        head = f.readline()
    if order == "auto":
        order = _order_from_header(head.lstrip("#")) or "gyro_first"
    unit = time_unit
    if unit == "auto":
        tok = ""
        with open(path, errors="replace") as f:
            for ln in f:
                if ln.strip() and ln.strip()[0].isdigit():
                    tok = ln.replace(";", ",").split(",")[0].split()[0]
                    break
        unit = "s" if "." in tok or not tok.isdigit() else ("ns" if int(tok) >= 10**17 else
                                                             "us" if int(tok) >= 10**14 else "s")
    if unit == "ms":
        raise DataFormatError(f"{where}: IMU time in ms is not supported; use ns, us or s")
    delim = "," if "," in head or path.suffix == ".csv" else None
    return read_imu_csv(path, "imu", order=order, time_unit=unit, imu_type=imu_type, delimiter=delim,
                        gravity_norm=gravity_norm, max_drop_fraction=max_drop, dc=DropCounts()), where


def _read_imu_files(folder: Path, time_unit: str, order: str, imu_type: str, gravity_norm: float, max_drop):
    files = sorted((f for f in folder.iterdir() if f.is_file()), key=lambda f: f.name)
    where = str(folder)
    t = stems_to_ns([f.stem for f in files], time_unit, where)
    vals = np.empty((len(files), 6))
    for i, f in enumerate(files):
        try:
            v = np.array(f.read_text(errors="replace").replace(",", " ").split(), dtype=np.float64)
        except ValueError:
            raise DataFormatError(f"{f}: expected six numbers (gyro xyz, accel xyz)") from None
        if v.size != 6:
            raise DataFormatError(f"{f}: expected six numbers (gyro xyz, accel xyz), found {v.size}")
        vals[i] = v
    order_idx = np.argsort(t, kind="stable")
    t, vals = t[order_idx], vals[order_idx]
    gyro, acc = (vals[:, :3], vals[:, 3:]) if order != "accel_first" else (vals[:, 3:], vals[:, :3])
    gf, af = imu_factors(imu_type, gravity_norm)
    return make_imu_samples(t, gyro * gf, acc * af, "imu", where, DropCounts(), max_drop), where


def read_image_folder(folder, *, time_unit: str = "auto", imu_time_unit: str | None = None, imu_order: str = "auto",
                      imu_type: str = "SENSOR_IMU", gravity_norm: float = GRAVITY_NORM, load_images: bool = True,
                      max_drop_fraction: float = 0.05) -> RigData:
    """Read ``<cam>/<stamp>.png`` image folders and an optional IMU text file / folder into a RigData.

    Args:
        folder: the root folder (read-only).
        time_unit: unit of the image file names ('auto', 'ns', 'us', 'ms', 's').
        imu_time_unit: unit of the IMU stamps (default: time_unit).
        imu_order: 'auto' (a header naming accel first, e.g. "t,ax,ay,az,gx,gy,gz", else gyro first),
            'gyro_first' or 'accel_first'.
        imu_type: eKalibr unit convention of the IMU values (SENSOR_IMU = rad/s, m/s^2; *_DEG, *_G variants).
        load_images: False reads only the stamps (no pixel data: frames are not returned).

    Returns:
        RigData with ``frames[<cam folder name>]`` (Frames, 8-bit mono or BGR, sorted by stamp) and ``imus["imu"]``.

    Raises:
        DataFormatError: naming the folder / file: no image folders, names that are not stamps, unreadable or
            differently sized images, malformed IMU rows.
    """
    from ekalibr_torch.io.text import _frames_from_list

    root = existing_file(folder, "image folder", allow_dir=True)
    if not root.is_dir():
        raise DataFormatError(f"{root}: expected a folder of <camera>/<time stamp>.png images")
    cams = image_dirs(root)
    imus, frames, log = {}, {}, {}
    if load_images:
        for d in cams:
            files = sorted((f for f in d.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES), key=lambda f: f.name)
            t = stems_to_ns([f.stem for f in files], time_unit, str(d))
            order = np.argsort(t, kind="stable")
            frames[d.name] = _frames_from_list(t[order], [files[i] for i in order], d.name, str(d), log)
    iu = imu_time_unit or time_unit
    imu_file = next((root / n for n in IMU_FILES if (root / n).is_file()), None)
    if imu_file is not None:
        existing_file(imu_file, "IMU file")
        imus["imu"], _ = _read_imu_table(imu_file, iu, imu_order, imu_type, gravity_norm, max_drop_fraction)
    elif (root / "imu").is_dir():
        imus["imu"], _ = _read_imu_files(root / "imu", iu, imu_order, imu_type, gravity_norm, max_drop_fraction)
    if not cams and not imus:
        raise DataFormatError(f"{root}: no <camera>/<time stamp>.png folders and no imu.csv / imu/ samples")
    return finish_rig(root, log, imus=imus, frames=frames)


def looks_like_image_folder(root: Path) -> bool:
    """True when ``root`` holds a stamp-named image folder (used by read_any)."""
    return bool(image_dirs(root))

