"""The last step of every reader: raw decoded arrays -> checked containers (events inside the resolution and in
time order, IMU rows finite with strictly increasing stamps, images of one size) -> RigData with its load log.

Every drop is counted in the reader's :class:`DropCounts` and refused past ``max_drop`` (a fraction) with a
DataFormatError naming ``where``.
"""
from __future__ import annotations

import numpy as np

from ekalibr_torch.data import EventStream, Frames, ImuSamples, RigData
from ekalibr_torch.errors import DataFormatError
from ekalibr_torch.io._common import DropCounts, check_drop_fraction, keep_strictly_increasing


def make_event_stream(x, y, t, pol, width, height, name, where, dc: DropCounts, max_drop: float,
                      bounds: tuple[int, int, int, int] | None = None, is_sorted: bool | None = None
                      ) -> EventStream:
    """EventStream from raw arrays: drops events outside [0, width) x [0, height) and sorts by time if needed.

    ``bounds`` (x min, x max, y min, y max) and ``is_sorted`` may be passed when the decoder computed them.
    """
    x = np.asarray(x)
    y = np.asarray(y)
    dc.total = max(dc.total, int(len(x)))
    if bounds is None and len(x):
        bounds = (int(x.min()), int(x.max()), int(y.min()), int(y.max()))
    if len(x) and (bounds[0] < 0 or bounds[2] < 0 or bounds[1] >= width or bounds[3] >= height):
        inside = (x >= 0) & (x < width) & (y >= 0) & (y < height)
        n_out = int(len(x) - np.count_nonzero(inside))
        dc.out_of_bounds += n_out
        check_drop_fraction(n_out, len(x), max_drop, f"events outside the resolution {width}x{height}", where)
        x, y, t, pol = x[inside], y[inside], t[inside], pol[inside]
        is_sorted = None
    if is_sorted is None:
        is_sorted = len(t) < 2 or not bool(np.any(t[1:] < t[:-1]))
    if not is_sorted:
        dc.reordered += int(np.count_nonzero(t[1:] < t[:-1]))
        order = np.argsort(t, kind="stable")
        x, y, t, pol = x[order], y[order], t[order], pol[order]
    return EventStream(x.astype(np.int16, copy=False), y.astype(np.int16, copy=False), t, pol, width, height,
                       name)


def make_imu_samples(t, gyro, acc, name, where, dc: DropCounts, max_drop: float,
                     noise: tuple[float, float] | None = None) -> ImuSamples:
    """ImuSamples from raw arrays: drops NaN/Inf rows and non-increasing stamps (with counts)."""
    return _imu(np.asarray(t, np.int64), np.asarray(gyro, np.float64), np.asarray(acc, np.float64), name, where,
                dc, max_drop, noise)


def _imu(t, gyro, acc, name, where, dc: DropCounts, max_drop, noise) -> ImuSamples:
    dc.total = int(len(t))
    fin = np.isfinite(gyro).all(axis=1) & np.isfinite(acc).all(axis=1)
    if not fin.all():
        dc.non_finite = int((~fin).sum())
        check_drop_fraction(dc.non_finite, len(t), max_drop, "IMU samples with NaN/Inf", where)
        t, gyro, acc = t[fin], gyro[fin], acc[fin]
    keep = keep_strictly_increasing(t)
    dc.non_increasing = int((~keep).sum())
    check_drop_fraction(dc.non_increasing, len(t), max_drop, "IMU samples (non-increasing stamps)", where)
    kw = {}
    if noise is not None:
        kw = {"gyro_noise_density": float(noise[0]), "accel_noise_density": float(noise[1])}
    return ImuSamples(t[keep], gyro[keep], acc[keep], name, **kw)


def make_frames(stamps, images, name, where, dc: DropCounts, max_drop, exposure_ns=None) -> Frames:
    """Frames from per-image stamps and images: non-increasing stamps skipped (counted), one size checked."""
    t = np.asarray(stamps, dtype=np.int64)
    dc.total = len(t)
    shapes = {im.shape for im in images}
    if len(shapes) > 1:
        raise DataFormatError(f"{where}: images of different sizes / channel counts in one stream: {sorted(shapes)}")
    keep = keep_strictly_increasing(t)
    dc.non_increasing = int((~keep).sum())
    check_drop_fraction(dc.non_increasing, len(t), max_drop, "images (non-increasing stamps)", where)
    idx = np.nonzero(keep)[0]
    expo = None if exposure_ns is None else np.asarray(exposure_ns, np.int64)[idx]
    return Frames(t[keep], np.stack([images[i] for i in idx]), name, expo)


def finish_rig(where: str, log: dict, *, imus=None, events=None, frames=None, triggers=None,
               reference_imu=None) -> RigData:
    """RigData of a reader with ``source``, ``load_log`` and ``triggers`` set."""
    rig = RigData(imus=imus or {}, events=events or {}, frames=frames or {}, reference_imu=reference_imu)
    rig.load_log = log
    rig.source = str(where)
    rig.triggers = triggers or {}
    return rig
