"""Kalibr AprilGrid detection with the ``aprilgrid`` package (pure Python; Kalibr's 36h11 with a 2-bit border).

The package thresholds the image, fits quads, refines their corners with ``cv2.cornerSubPix`` and decodes the
36h11 code; its corner order per tag is Kalibr's (0 at the tag's origin, counter-clockwise on the board), so the
board point of corner k of tag i is ``4 * i + k`` (CalibrationBoard.points()). Measured on the real EuRoC
cam0 image: all 36 tags, a PnP with the published intrinsics leaves 0.18 px RMS (scripts/bench_aprilgrid.py);
OpenCV's aruco 36h11 with ``markerBorderBits = 2`` found 29-35 of the 36 tags there.

What is kept: tags with an id on the board (ids >= cols * rows belong to something else in the scene), each
tag once (the package keeps the largest quad of a repeated id), and a view with at least ``min_tags`` tags.
"""
from __future__ import annotations

import numpy as np

from ekalibr_torch.data import BoardType, CalibrationBoard
from ekalibr_torch.errors import ConfigError

_DETECTORS: dict = {}


def _detector():
    try:
        import aprilgrid
    except ImportError:  # optional extra
        raise ConfigError("board.type=aprilgrid needs the 'aprilgrid' package: pip install 'ekalibr-torch[aprilgrid]' "
                          "(or pip install --no-deps aprilgrid, which keeps opencv-contrib-python-headless)") from None
    if "t36h11" not in _DETECTORS:
        _DETECTORS["t36h11"] = aprilgrid.Detector("t36h11")
    return _DETECTORS["t36h11"]


def detect_aprilgrid(gray: np.ndarray, board: CalibrationBoard, min_tags: int = 4):
    """AprilGrid corners in one uint8 grey image.

    Args:
        gray: (H, W) uint8.
        board: an AprilGrid board (``board.type == "aprilgrid"``).
        min_tags: fewer detected board tags give None.

    Returns:
        (pixels (4 * cols * rows, 2) float64, valid (4 * cols * rows,) bool) in Kalibr's point order (invalid
        pixels are -1), or None when fewer than ``min_tags`` tags were found.
    """
    if board.type != BoardType.APRILGRID:
        raise ConfigError(f"detect_aprilgrid: board.type must be 'aprilgrid', got {board.type.value!r}")
    n_tags = int(board.cols) * int(board.rows)
    pixels = np.full((4 * n_tags, 2), -1.0)
    valid = np.zeros(4 * n_tags, bool)
    found = 0
    for det in _detector().detect(np.ascontiguousarray(gray)):
        tid = int(det.tag_id)
        corners = np.asarray(det.corners, dtype=np.float64).reshape(-1, 2)
        if tid >= n_tags or corners.shape != (4, 2) or not np.all(np.isfinite(corners)):
            continue
        pixels[4 * tid:4 * tid + 4] = corners
        valid[4 * tid:4 * tid + 4] = True
        found += 1
    if found < int(min_tags):
        return None
    return pixels, valid
