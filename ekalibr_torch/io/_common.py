"""Shared helpers of the readers: eKalibr type strings, IMU unit conventions, error wording, stamp rules."""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ekalibr_torch.errors import DataFormatError
from ekalibr_torch.lie import matrix_to_quat, quat_to_matrix, quat_wxyz_to_xyzw, quat_xyzw_to_wxyz

#: eKalibr's default ``Prior.GravityNorm`` (m/s^2), used to scale accelerometers given in g.
GRAVITY_NORM = 9.81

EVENT_TYPES = ("DVS_EVENT", "PROPHESEE_EVENT")
IMAGE_TYPES = ("SENSOR_IMAGE", "SENSOR_IMAGE_COMP")

#: eKalibr IMU ``Type`` -> (gyro factor, accel factor in units of GravityNorm or 1). pipeline §1.2.
#: The accel factor is applied as ``accel * factor`` where factor is 1, +g or -g.
IMU_CONVENTIONS: dict[str, tuple[float, float | str]] = {
    "SENSOR_IMU": (1.0, 1.0),
    "SENSOR_IMU_G": (1.0, "+g"),
    "SENSOR_IMU_G_NEG": (1.0, "-g"),
    "SENSOR_IMU_DEG": (math.pi / 180.0, 1.0),
    "SENSOR_IMU_DEG_G": (math.pi / 180.0, "+g"),
    "SENSOR_IMU_DEG_G_NEG": (math.pi / 180.0, "-g"),
    "SBG_IMU": (1.0, 1.0),
}

ALL_TYPES = EVENT_TYPES + IMAGE_TYPES + tuple(IMU_CONVENTIONS)

#: ROS message type (normalised ROS2 spelling, as rosbags reports it) expected for each eKalibr Type.
ROS_MSGTYPES: dict[str, tuple[str, ...]] = {
    "DVS_EVENT": ("dvs_msgs/msg/EventArray", "event_camera_msgs/msg/EventPacket"),
    "PROPHESEE_EVENT": ("prophesee_event_msgs/msg/EventArray", "event_camera_msgs/msg/EventPacket"),
    "SENSOR_IMAGE": ("sensor_msgs/msg/Image",),
    "SENSOR_IMAGE_COMP": ("sensor_msgs/msg/CompressedImage",),
    "SBG_IMU": ("sbg_driver/msg/SbgImuData",),
    **{k: ("sensor_msgs/msg/Imu",) for k in IMU_CONVENTIONS if k != "SBG_IMU"},
}


def imu_factors(imu_type: str, gravity_norm: float = GRAVITY_NORM) -> tuple[float, float]:
    """(gyro factor, accel factor) that convert raw IMU values of eKalibr ``imu_type`` to rad/s and m/s^2.

    Raises:
        DataFormatError: unknown type string (the message lists the known ones).
    """
    if imu_type not in IMU_CONVENTIONS:
        raise DataFormatError(f"unknown IMU type {imu_type!r}; expected one of {list(IMU_CONVENTIONS)}")
    g, a = IMU_CONVENTIONS[imu_type]
    if a == "+g":
        a = float(gravity_norm)
    elif a == "-g":
        a = -float(gravity_norm)
    return float(g), float(a)


def check_type(type_str: str, where: str) -> str:
    """Validate an eKalibr ``Type`` string (case-insensitive); return its canonical spelling."""
    t = str(type_str).upper()
    if t not in ALL_TYPES:
        raise DataFormatError(f"{where}: unknown sensor type {type_str!r}; expected one of {list(ALL_TYPES)}")
    return t


@dataclass
class DropCounts:
    """What a reader dropped or repaired for one sensor (reported by ``validate_rig``)."""

    non_increasing: int = 0  # arrays / samples / frames skipped because their stamp did not increase
    out_of_bounds: int = 0  # events outside the declared resolution
    non_finite: int = 0  # IMU samples with NaN/Inf
    reordered: int = 0  # events that had to be sorted (arrays overlapping in time)
    total: int = 0  # items seen before dropping

    def as_dict(self) -> dict[str, int]:
        return {k: int(v) for k, v in self.__dict__.items()}


def keep_strictly_increasing(stamps: np.ndarray) -> np.ndarray:
    """Mask of the stamps kept by eKalibr's rule "keep only if greater than the last kept stamp".

    Equivalent to ``t[i] > max(t[:i])`` because a skipped stamp never exceeds the running maximum.
    """
    stamps = np.asarray(stamps, dtype=np.int64)
    if stamps.size == 0:
        return np.zeros(0, dtype=bool)
    prev = np.empty_like(stamps)
    prev[0] = np.iinfo(np.int64).min
    if stamps.size > 1:
        prev[1:] = np.maximum.accumulate(stamps)[:-1]
    return stamps > prev


def check_drop_fraction(dropped: int, total: int, max_fraction: float, what: str, where: str) -> None:
    """Raise DataFormatError if more than ``max_fraction`` of ``total`` items were dropped."""
    if total > 0 and dropped / total > max_fraction:
        raise DataFormatError(
            f"{where}: {dropped} of {total} {what} dropped ({100.0 * dropped / total:.1f}% > "
            f"{100.0 * max_fraction:.1f}% allowed); the stream looks corrupted or mis-configured"
        )


def existing_file(path, what: str = "file", allow_dir: bool = False) -> Path:
    """Path of an existing, non-empty regular file (or a folder when ``allow_dir``; DataFormatError otherwise)."""
    p = Path(path)
    if not p.exists():
        raise DataFormatError(f"{p}: {what} does not exist")
    if p.is_dir() and not allow_dir:
        raise DataFormatError(f"{p}: expected a {what}, found a directory")
    if p.is_file() and p.stat().st_size == 0:
        raise DataFormatError(f"{p}: {what} is empty (0 bytes)")
    return p


def seconds_to_ns(t_s: np.ndarray) -> np.ndarray:
    """Float seconds -> int64 ns, rounded to the nearest ns (float64 seconds carry ~0.2 us at 1e9 s epochs)."""
    return np.rint(np.asarray(t_s, dtype=np.float64) * 1e9).astype(np.int64)



def read_header_lines(data, prefix: bytes, where: str, end_marker: bytes | None = None,
                      max_line: int = 4096, max_lines: int = 100_000) -> tuple[list[str], int]:
    """Text header lines at the start of a binary file (jAER ``#`` lines, Prophesee ``%`` lines).

    Lines start with ``prefix`` and end with ``\\n``; the header stops at the first line that does not start with
    ``prefix``, or right after a line that starts with ``end_marker``. A header line without a newline within
    ``max_line`` bytes is reported as corruption (binary data beginning with the prefix byte).

    Returns:
        (decoded lines without the line ending, byte offset of the first binary byte).
    """
    lines: list[str] = []
    pos = 0
    n = len(data)
    while pos < n and data[pos:pos + len(prefix)] == prefix and len(lines) < max_lines:
        end = data.find(b"\n", pos, pos + max_line)
        if end < 0:
            raise DataFormatError(f"{where}: header line at byte {pos} has no line end within {max_line} bytes; "
                                  f"the header is truncated or corrupted")
        line = bytes(data[pos:end]).rstrip(b"\r")
        lines.append(line.decode("latin-1"))
        pos = end + 1
        if end_marker is not None and line.startswith(end_marker):
            break
    return lines, pos


# ---------------------------------------------------------------------------------- quaternions in files
def quat_dict(R) -> dict:
    """A rotation matrix (3, 3) as the {qx, qy, qz, qw} map of eKalibr/cereal and Basalt files (w >= 0)."""
    qx, qy, qz, qw = quat_wxyz_to_xyzw(matrix_to_quat(torch.as_tensor(R, dtype=torch.float64))).tolist()
    return {"qx": qx, "qy": qy, "qz": qz, "qw": qw}


def rotation_from_quat_dict(d: dict) -> np.ndarray:
    """(3, 3) rotation of a {qx, qy, qz, qw} map (normalised)."""
    q = quat_xyzw_to_wxyz(torch.tensor([float(d[k]) for k in ("qx", "qy", "qz", "qw")], dtype=torch.float64))
    return quat_to_matrix(q).numpy()
