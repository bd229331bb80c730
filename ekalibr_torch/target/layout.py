"""Printable calibration targets as vector primitives at metric scale.

:func:`board_layout` turns a :class:`~ekalibr_torch.data.CalibrationBoard` into black shapes on a white page:
``Rect(x, y, w, h)`` and ``Circle(cx, cy, r)`` in metres, page frame with the origin at the top-left corner,
x right, y down (SVG's frame; the PDF writer flips y). The board's own points map to the page by
``page = margin + (x, y)`` for boards in OpenCV's frame (circle grids, chessboards, ChArUco: row 0 at the top) and
``page = margin + (x, H - y)`` for Kalibr's AprilGrid (tag 0 at the bottom-left, y up, corners counter-clockwise),
so every printed feature sits exactly where ``CalibrationBoard.points()`` says (``feature_points``).

* circle grids: circles of radius spacing / radius_rate (eKalibr's RadiusRate) at the board points;
* chessboard: (cols + 1) x (rows + 1) squares of edge spacing around the cols x rows inner corners;
* AprilGrid: 36h11 tags of edge tagSize with Kalibr's 2-bit black border (bits from OpenCV's
  DICT_APRILTAG_36h11, which holds the same codes, turned to Kalibr's orientation), id = cols * row + col from
  the bottom-left, and Kalibr's
  small corner squares (edge tagSpacing * tagSize) between tags;
* ChArUco: OpenCV's CharucoBoard layout (markers where OpenCV puts them, from ``getObjPoints``; black squares
  elsewhere), markers from the board's ArUco dictionary with a 1-bit border.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ekalibr_torch.data.board import BoardType, CalibrationBoard
from ekalibr_torch.errors import ConfigError


@dataclass(frozen=True)
class Rect:
    x: float
    y: float
    w: float
    h: float


@dataclass(frozen=True)
class Circle:
    cx: float
    cy: float
    r: float


@dataclass
class Layout:
    """width, height: page size, metres. shapes: black Rect / Circle primitives. board: the target drawn.
    origin: page position of the board frame's origin; y_up: True when board y points up the page (AprilGrid)."""

    width: float
    height: float
    shapes: list = field(default_factory=list)
    board: CalibrationBoard | None = None
    origin: tuple[float, float] = (0.0, 0.0)
    y_up: bool = False

    def to_page(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) board-frame points (metres) -> page points (metres, y down)."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        x = self.origin[0] + xy[:, 0]
        y = self.origin[1] - xy[:, 1] if self.y_up else self.origin[1] + xy[:, 1]
        return np.stack([x, y], axis=1)

    def feature_points(self) -> np.ndarray:
        """The board's points (circle centres / corners) on the page, metres, in CalibrationBoard order."""
        return self.to_page(self.board.points()[:, :2])


def _bits(dictionary, marker_id: int, cells: int, border: int) -> np.ndarray:
    import cv2

    img = cv2.aruco.generateImageMarker(dictionary, int(marker_id), cells, borderBits=border)
    return img < 128  # True = black cell; row 0 is the marker's top


def _marker_rects(bits: np.ndarray, x0: float, y0: float, size: float) -> list[Rect]:
    """Black cells of a marker whose top-left page corner is (x0, y0); horizontal runs merged into one rect."""
    n = bits.shape[0]
    c = size / n
    out = []
    for i in range(n):
        j = 0
        while j < n:
            if bits[i, j]:
                k = j
                while k + 1 < n and bits[i, k + 1]:
                    k += 1
                out.append(Rect(x0 + j * c, y0 + i * c, (k - j + 1) * c, c))
                j = k + 1
            else:
                j += 1
    return out


def _aruco_dict(name: str):
    import cv2

    key = "DICT_" + str(name).upper().removeprefix("DICT_").replace("APRILTAG_", "APRILTAG_")
    key = {k.upper(): k for k in dir(cv2.aruco) if k.startswith("DICT_")}.get(key)
    if key is None:
        raise ConfigError(f"target: OpenCV has no ArUco dictionary {name!r}")
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, key))


def board_layout(board: CalibrationBoard, margin: float = 0.01) -> Layout:
    """The page (board + white ``margin`` metres on every side) and its black shapes."""
    if not margin >= 0:
        raise ConfigError(f"target: margin must be >= 0 metres, got {margin}")
    s = float(board.spacing)
    cols, rows = int(board.cols), int(board.rows)
    shapes: list = []
    if board.is_circle_grid:
        r = board.radius
        pts = board.points()[:, :2]
        w, h = pts[:, 0].max() + 2 * r, pts[:, 1].max() + 2 * r
        lay = Layout(w + 2 * margin, h + 2 * margin, board=board, origin=(margin + r, margin + r))
        for cx, cy in lay.to_page(pts):
            shapes.append(Circle(float(cx), float(cy), r))
    elif board.type == BoardType.CHESSBOARD:
        # inner corners at (c s, r s): squares span [-s, cols s] x [-s, rows s]; the top-left square is black
        lay = Layout((cols + 1) * s + 2 * margin, (rows + 1) * s + 2 * margin, board=board,
                     origin=(margin + s, margin + s))
        for i in range(rows + 1):
            for j in range(cols + 1):
                if (i + j) % 2 == 0:
                    x, y = lay.to_page([[(j - 1) * s, (i - 1) * s]])[0]
                    shapes.append(Rect(float(x), float(y), s, s))
    elif board.type == BoardType.APRILGRID:
        g = float(board.tag_spacing) * s
        pitch = s + g
        width, height = cols * pitch + g, rows * pitch + g  # corner squares frame the outer tags
        lay = Layout(width + 2 * margin, height + 2 * margin, board=board, origin=(margin + g, margin + height - g),
                     y_up=True)
        d = _aruco_dict("APRILTAG_36h11")
        for tid in range(cols * rows):
            r_, c_ = divmod(tid, cols)
            # the tag's top-left page corner: board (x0, y0 + s) with y up
            x, y = lay.to_page([[c_ * pitch, r_ * pitch + s]])[0]
            # OpenCV draws the code upright in image rows; on Kalibr's y-up sheet the same code is turned by
            # 180 deg so that the detected corner 0 is the tag's bottom-left (checked with the aprilgrid package)
            shapes += _marker_rects(np.rot90(_bits(d, tid, 10, 2), 2), float(x), float(y), s)
        for i in range(rows + 1):
            for j in range(cols + 1):
                x, y = lay.to_page([[j * pitch - g, i * pitch]])[0]
                shapes.append(Rect(float(x), float(y), g, g))
    elif board.type == BoardType.CHARUCO:
        import cv2

        d = _aruco_dict(board.dictionary)
        ml = float(board.marker_size)
        cb = cv2.aruco.CharucoBoard((cols, rows), s, ml, d)
        lay = Layout(cols * s + 2 * margin, rows * s + 2 * margin, board=board, origin=(margin, margin))
        obj = np.asarray(cb.getObjPoints(), dtype=np.float64)  # (M, 4, 3), y down from the top-left corner
        ids = np.asarray(cb.getIds()).reshape(-1)
        with_marker = {(int(p[0, 1] // s), int(p[0, 0] // s)) for p in obj}
        for i in range(rows):
            for j in range(cols):
                if (i, j) not in with_marker:
                    shapes.append(Rect(margin + j * s, margin + i * s, s, s))
        cells = d.markerSize + 2
        for mid, p in zip(ids, obj):
            shapes += _marker_rects(_bits(d, mid, cells, 1), margin + float(p[0, 0]), margin + float(p[0, 1]), ml)
    else:  # pragma: no cover - BoardType is closed
        raise ConfigError(f"target: cannot draw board type {board.type}")
    lay.shapes = shapes
    return lay


def board_snippets(board: CalibrationBoard) -> dict[str, str]:
    """The matching config texts: ``data_board`` (the pipeline's data.board mapping) and ``target_yaml`` (Kalibr's
    target.yaml, readable by ``io.kalibr_target``); a board Kalibr cannot describe gets a comment instead."""
    b = board
    keys = {"type": b.type.value, "cols": int(b.cols), "rows": int(b.rows), "spacing": float(b.spacing)}
    if b.is_circle_grid:
        keys["radius_rate"] = float(b.radius_rate)
    if b.type == BoardType.APRILGRID:
        keys["tag_spacing"] = float(b.tag_spacing)
    if b.type == BoardType.CHARUCO:
        keys.update(marker_size=float(b.marker_size), dictionary=str(b.dictionary))
    data_board = "board: {" + ", ".join(f"{k}: {v}" for k, v in keys.items()) + "}\n"
    if b.type == BoardType.APRILGRID:
        tgt = (f"target_type: 'aprilgrid'\ntagCols: {b.cols}\ntagRows: {b.rows}\ntagSize: {b.spacing}\n"
               f"tagSpacing: {b.tag_spacing}\n")
    elif b.type == BoardType.CHESSBOARD:
        tgt = (f"target_type: 'checkerboard'\ntargetCols: {b.cols}\ntargetRows: {b.rows}\n"
               f"rowSpacingMeters: {b.spacing}\ncolSpacingMeters: {b.spacing}\n")
    elif b.is_circle_grid:
        tgt = (f"target_type: 'circlegrid'\ntargetCols: {b.cols}\ntargetRows: {b.rows}\nspacingMeters: {b.spacing}\n"
               f"asymmetricGrid: {'True' if b.type == BoardType.ASYMMETRIC_GRID else 'False'}\n"
               f"# circle radius {b.radius:.6g} m (radius_rate {b.radius_rate}): Kalibr has no radius key\n")
    else:
        tgt = "# Kalibr has no ChArUco target type: use the data.board snippet\n"
    return {"data_board": data_board, "target_yaml": tgt}
