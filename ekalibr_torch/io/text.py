"""Text-based inputs: Event Camera Dataset folders, EuRoC/ASL folders, IMU CSV files, detection CSV files.

Conventions:
    ECD (Mueggler et al.): events.txt "t x y p" (t float seconds, p 0/1), imu.txt "t ax ay az gx gy gz"
        (accelerometer FIRST, m/s^2 and rad/s), images.txt "t images/frame_XXXXXXXX.png", calib.txt
        "fx fy cx cy k1 k2 p1 p2 k3". Stamps -> int64 ns by rounding (float64 seconds: sub-ns error below 1e5 s).
    EuRoC / ASL: <root>/[mav0/]imuN/data.csv "#timestamp [ns], w_x, w_y, w_z [rad/s], a_x, a_y, a_z [m/s^2]"
        (gyroscope FIRST, integer ns parsed exactly); camN/data.csv "#timestamp [ns], filename" + camN/data/*.png;
        optional sensor.yaml noise densities.
    Detections CSV: "t_ns,point_id,u,v" (one row per observed board point, ``.csv`` or ``.csv.gz``) and a board
        file "point_id,x,y,z" (metres); pixels in the OpenCV convention.
"""
from __future__ import annotations

import gzip
import io
import warnings
from pathlib import Path

import numpy as np

from ekalibr_torch.data import Frames, GridDetections, RigData
from ekalibr_torch.errors import DataFormatError
from ekalibr_torch.io._images import mono_or_bgr
from ekalibr_torch.io._common import (
    GRAVITY_NORM,
    DropCounts,
    existing_file,
    imu_factors,
    keep_strictly_increasing,
    seconds_to_ns,
)
from ekalibr_torch.io._assemble import make_event_stream, make_imu_samples

_IMU_ROW = [("t", "<i8"), ("a", "<f8", (3,)), ("b", "<f8", (3,))]


def _open_text(path: Path):
    """Text stream of a file, transparently gunzipping ``.gz`` (read-only)."""
    if path.suffix == ".gz":
        return io.TextIOWrapper(gzip.open(path, "rb"), encoding="utf-8", errors="strict")
    return open(path, encoding="utf-8", errors="strict")


def _loadtxt(path: Path, where: str, **kw) -> np.ndarray:
    try:
        with _open_text(path) as f, warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "input contained no data" -> checked below
            arr = np.loadtxt(f, ndmin=1, **kw)
    except (ValueError, UnicodeDecodeError, OSError, EOFError, gzip.BadGzipFile, IndexError) as err:
        raise DataFormatError(f"{where}: cannot parse ({type(err).__name__}: {str(err)[:200]})") from None
    if arr.shape[0] == 0:
        raise DataFormatError(f"{where}: no data rows")
    return arr


def read_imu_csv(path, name: str = "imu", *, order: str = "gyro_first", time_unit: str = "ns",
                 imu_type: str = "SENSOR_IMU", delimiter: str | None = ",", gravity_norm: float = GRAVITY_NORM,
                 noise: tuple[float, float] | None = None, max_drop_fraction: float = 0.05,
                 dc: DropCounts | None = None):
    """IMU samples from a 7-column text file "t, 3 x first, 3 x second" ('#' comments / header skipped).

    Args:
        order: "gyro_first" (EuRoC, Kalibr imu0.csv) or "accel_first" (ECD imu.txt).
        time_unit: "ns" (integer, parsed exactly), "us" (integer) or "s" (float seconds).
        imu_type: eKalibr unit convention of the values (SENSOR_IMU = rad/s and m/s^2).

    Returns:
        ImuSamples (rad/s, m/s^2, int64 ns).
    """
    p = existing_file(path, "IMU file")
    where = str(p)
    if order not in ("gyro_first", "accel_first"):
        raise DataFormatError(f"{where}: order must be 'gyro_first' or 'accel_first', got {order!r}")
    if time_unit not in ("ns", "us", "s"):
        raise DataFormatError(f"{where}: time_unit must be 'ns', 'us' or 's', got {time_unit!r}")
    row = _IMU_ROW if time_unit != "s" else [("t", "<f8")] + _IMU_ROW[1:]
    arr = _loadtxt(p, where, delimiter=delimiter, comments="#", dtype=row, skiprows=_header_rows(p))
    t = arr["t"]
    t = seconds_to_ns(t) if time_unit == "s" else t.astype(np.int64) * (1000 if time_unit == "us" else 1)
    first, second = arr["a"], arr["b"]
    gyro, acc = (first, second) if order == "gyro_first" else (second, first)
    gf, af = imu_factors(imu_type, gravity_norm)
    return make_imu_samples(t, gyro * gf, acc * af, name, where, dc if dc is not None else DropCounts(),
                            max_drop_fraction, noise)


def _header_rows(p: Path) -> int:
    """1 if the first line is a non-numeric header without '#' (e.g. 't_ns,point_id,u,v'), else 0."""
    with _open_text(p) as f:
        try:
            first = f.readline()
        except (UnicodeDecodeError, OSError, EOFError, gzip.BadGzipFile) as err:
            raise DataFormatError(f"{p}: cannot read ({type(err).__name__}: {err})") from None
    s = first.strip()
    if not s or s.startswith("#"):
        return 0
    return 0 if (s[0].isdigit() or s[0] in "+-.") else 1


def read_detections_csv(detections_path, board_path, name: str, width: int, height: int) -> GridDetections:
    """Board detections of one camera from "t_ns,point_id,u,v" rows plus a "point_id,x,y,z" board file.

    Args:
        detections_path: CSV (or .csv.gz), one row per observed point; rows of one image share ``t_ns``.
        board_path: CSV with every board point, ids 0..P-1 (any order), metres in the board frame.
        name, width, height: camera name and image size in pixels.

    Returns:
        GridDetections with G = number of distinct stamps (sorted), P = number of board points; unobserved
        points have valid False and pixels -1; ``complete`` is True where every point was observed.

    Raises:
        DataFormatError: unparsable rows, point ids not on the board, a point observed twice in one image,
            pixels outside the image, board ids not 0..P-1.
    """
    dp = existing_file(detections_path, "detections file")
    bp = existing_file(board_path, "board file")
    board = _loadtxt(bp, str(bp), delimiter=",", comments="#", skiprows=_header_rows(bp),
                     dtype=[("id", "<i8"), ("p", "<f8", (3,))])
    ids = board["id"]
    order = np.argsort(ids)
    if not np.array_equal(ids[order], np.arange(len(ids))):
        raise DataFormatError(f"{bp}: board point ids must be 0..{len(ids) - 1}, each once")
    pts = board["p"][order]
    if not np.isfinite(pts).all():
        raise DataFormatError(f"{bp}: non-finite board coordinates")
    det = _loadtxt(dp, str(dp), delimiter=",", comments="#", skiprows=_header_rows(dp),
                   dtype=[("t", "<i8"), ("id", "<i8"), ("uv", "<f8", (2,))])
    pid = det["id"]
    bad = (pid < 0) | (pid >= len(pts))
    if bad.any():
        raise DataFormatError(f"{dp}: point_id {int(pid[bad][0])} is not on the board ({len(pts)} points in {bp})")
    uv = det["uv"]
    if not np.isfinite(uv).all():
        raise DataFormatError(f"{dp}: non-finite pixel coordinates (row {int(np.argmax(~np.isfinite(uv).all(1)))})")
    outside = (uv[:, 0] < -0.5) | (uv[:, 1] < -0.5) | (uv[:, 0] > width - 0.5) | (uv[:, 1] > height - 0.5)
    if outside.any():
        r = int(np.argmax(outside))
        raise DataFormatError(f"{dp}: row {r}: pixel ({uv[r, 0]}, {uv[r, 1]}) outside the {width}x{height} image")
    stamps, g_idx = np.unique(det["t"], return_inverse=True)
    key = g_idx * len(pts) + pid
    if np.unique(key).size != key.size:
        raise DataFormatError(f"{dp}: a point is observed twice in one image (duplicate t_ns, point_id)")
    pixels = -np.ones((len(stamps), len(pts), 2))
    valid = np.zeros((len(stamps), len(pts)), bool)
    pixels[g_idx, pid] = uv
    valid[g_idx, pid] = True
    return GridDetections(stamps, pixels, valid, pts, int(width), int(height), name)


def read_board_csv(path) -> np.ndarray:
    """(P, 3) board points (metres) from "point_id,x,y,z", sorted by id."""
    bp = existing_file(path, "board file")
    board = _loadtxt(bp, str(bp), delimiter=",", comments="#", skiprows=_header_rows(bp),
                     dtype=[("id", "<i8"), ("p", "<f8", (3,))])
    return board["p"][np.argsort(board["id"])]


# -------------------------------------------------------------------------------------------------------- ECD
def read_ecd_folder(folder, *, resolution: tuple[int, int] | None = None, max_drop_fraction: float = 0.05,
                    load_images: bool = True) -> RigData:
    """Event Camera Dataset text folder -> RigData with sensors "events", "imu", "frames".

    Args:
        folder: contains events.txt and optionally imu.txt, images.txt (+ images/), calib.txt.
        resolution: (width, height); default from the first image, else DAVIS240C's 240x180.

    Returns:
        RigData; ``rig.calib`` = {"fx","fy","cx","cy","dist"} from calib.txt when present.
    """
    root = Path(folder)
    if not root.is_dir():
        raise DataFormatError(f"{root}: not a folder (expected an Event Camera Dataset folder with events.txt)")
    ev_path = existing_file(root / "events.txt", "events.txt")
    log, frames, imus = {}, {}, {}
    if load_images and (root / "images.txt").exists():
        fr = _ecd_images(root, log)
        if fr is not None:
            frames["frames"] = fr
    if resolution is None:
        resolution = (frames["frames"].width, frames["frames"].height) if frames else (240, 180)
    arr = _loadtxt(ev_path, str(ev_path), comments="#", dtype=[("t", "<f8"), ("x", "<i8"), ("y", "<i8"),
                                                               ("p", "<i8")])
    dc = DropCounts()
    log["events"] = dc
    events = {"events": make_event_stream(arr["x"], arr["y"], seconds_to_ns(arr["t"]), arr["p"] > 0,
                                          int(resolution[0]), int(resolution[1]), "events", str(ev_path), dc,
                                          max_drop_fraction)}
    if (root / "imu.txt").exists():
        dci = DropCounts()
        imus["imu"] = read_imu_csv(root / "imu.txt", "imu", order="accel_first", time_unit="s", delimiter=None,
                                   max_drop_fraction=max_drop_fraction, dc=dci)
        log["imu"] = dci
    rig = RigData(imus=imus, events=events, frames=frames)
    if (root / "calib.txt").exists():
        c = _loadtxt(root / "calib.txt", str(root / "calib.txt"), dtype=np.float64).ravel()
        if c.size < 4:
            raise DataFormatError(f"{root / 'calib.txt'}: expected 'fx fy cx cy [k1 k2 p1 p2 k3]'")
        rig.calib = {"fx": c[0], "fy": c[1], "cx": c[2], "cy": c[3], "dist": tuple(c[4:9])}
    rig.load_log = log
    rig.source = str(root)
    return rig


def _read_image(path: Path, where: str) -> np.ndarray:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED) if path.is_file() else None
    if img is None:
        raise DataFormatError(f"{where}: cannot read image {path}")
    return mono_or_bgr(img, f"{where}: image {path}")


def _frames_from_list(t: np.ndarray, files: list[Path], name: str, where: str, log: dict) -> Frames:
    dc = DropCounts(total=len(t))
    keep = keep_strictly_increasing(t)
    dc.non_increasing = int((~keep).sum())
    idx = np.nonzero(keep)[0]
    imgs = [_read_image(files[i], where) for i in idx]
    if len({im.shape for im in imgs}) > 1:
        raise DataFormatError(f"{where}: images of different sizes")
    log[name] = dc
    return Frames(t[idx], np.stack(imgs), name)


def _ecd_images(root: Path, log: dict) -> Frames | None:
    where = str(root / "images.txt")
    t_s, files = [], []
    with _open_text(root / "images.txt") as f:
        for k, line in enumerate(f):
            s = line.split()
            if not s or s[0].startswith("#"):
                continue
            if len(s) < 2:
                raise DataFormatError(f"{where}: line {k + 1}: expected 't filename'")
            try:
                t_s.append(float(s[0]))
            except ValueError:
                raise DataFormatError(f"{where}: line {k + 1}: bad time {s[0]!r}") from None
            files.append(root / s[1])
    if not files:
        return None
    return _frames_from_list(seconds_to_ns(np.array(t_s)), files, "frames", where, log)


# ------------------------------------------------------------------------------------------------------ EuRoC
def _sensor_yaml(path: Path) -> dict:
    if not path.exists():
        return {}
    import yaml

    try:
        text = "".join(ln for ln in path.read_text(encoding="utf-8").splitlines(True) if not ln.startswith("%"))
        out = yaml.safe_load(text)
    except Exception as err:  # noqa: BLE001 - yaml errors, decoding errors
        raise DataFormatError(f"{path}: cannot parse ({type(err).__name__}: {err})") from None
    return out if isinstance(out, dict) else {}


def read_euroc_folder(folder, *, load_images: bool = True, max_drop_fraction: float = 0.05) -> RigData:
    """EuRoC / ASL folder (``mav0`` or its parent) -> RigData with "imu0".., "cam0".. (frames).

    IMU noise densities come from ``imuN/sensor.yaml`` when present (gyroscope_noise_density,
    accelerometer_noise_density, *_random_walk).
    """
    root = Path(folder)
    if (root / "mav0").is_dir():
        root = root / "mav0"
    if not root.is_dir():
        raise DataFormatError(f"{root}: not a folder (expected a EuRoC/ASL folder with imu0/ and cam0/)")
    imus, frames, log = {}, {}, {}
    for d in sorted(root.iterdir()):
        csv = d / "data.csv"
        if not (d.is_dir() and csv.exists()):
            continue
        if d.name.startswith("imu"):
            y = _sensor_yaml(d / "sensor.yaml")
            noise = None
            if "gyroscope_noise_density" in y and "accelerometer_noise_density" in y:
                noise = (float(y["gyroscope_noise_density"]), float(y["accelerometer_noise_density"]))
            dc = DropCounts()
            imu = read_imu_csv(csv, d.name, order="gyro_first", time_unit="ns", noise=noise,
                               max_drop_fraction=max_drop_fraction, dc=dc)
            if "gyroscope_random_walk" in y and "accelerometer_random_walk" in y:
                imu = type(imu)(imu.t_ns, imu.gyro, imu.accel, imu.name, imu.gyro_noise_density,
                                imu.accel_noise_density, float(y["gyroscope_random_walk"]),
                                float(y["accelerometer_random_walk"]))
            imus[d.name] = imu
            log[d.name] = dc
        elif d.name.startswith("cam") and load_images:
            rows = _loadtxt(csv, str(csv), delimiter=",", comments="#", dtype=[("t", "<i8"), ("f", "U256")])
            files = [d / "data" / str(f).strip() for f in rows["f"]]
            frames[d.name] = _frames_from_list(rows["t"].astype(np.int64), files, d.name, str(csv), log)
    if not (imus or frames):
        raise DataFormatError(f"{root}: no imuN/data.csv or camN/data.csv found")
    rig = RigData(imus=imus, frames=frames)
    rig.load_log = log
    rig.source = str(root)
    return rig
