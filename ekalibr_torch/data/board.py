"""Calibration boards: circle grids (asymmetric/symmetric), chessboards, Kalibr AprilGrids and ChArUco boards,
with their 3-D points."""
from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import numpy as np

from ekalibr_torch.errors import ConfigError


class BoardType(str, Enum):
    ASYMMETRIC_GRID = "asymmetric_grid"
    SYMMETRIC_GRID = "symmetric_grid"
    CHESSBOARD = "chessboard"
    APRILGRID = "aprilgrid"
    CHARUCO = "charuco"


#: OpenCV ArUco dictionaries accepted for ChArUco boards (cv2.aruco.DICT_<name>)
CHARUCO_DICTIONARIES = tuple(f"{b}X{b}_{n}" for b in (4, 5, 6, 7) for n in (50, 100, 250, 1000)) + (
    "ARUCO_ORIGINAL", "APRILTAG_16h5", "APRILTAG_25h9", "APRILTAG_36h10", "APRILTAG_36h11")


@dataclass(frozen=True)
class CalibrationBoard:
    """A planar target in its own frame ``w`` (z = 0 on the board plane, metres).

    Attributes:
        type: asymmetric/symmetric circle grid, chessboard, AprilGrid (Kalibr) or ChArUco (OpenCV).
        cols, rows: OpenCV pattern size (cols, rows): circles per row / number of rows, or inner corners;
            AprilGrid: tags per row / rows of tags (Kalibr's tagCols, tagRows); ChArUco: squares per row /
            rows of squares (OpenCV's CharucoBoard size).
        spacing: metres. For the asymmetric grid this is *half* the centre-to-centre distance along a row
            (eKalibr's and OpenCV's sample convention); for symmetric grids and chessboards it is the pitch;
            AprilGrid: the tag edge (Kalibr's tagSize, black border included); ChArUco: the square edge.
        radius_rate: circle radius = spacing / radius_rate (circle grids only; eKalibr's RadiusRate).
        tag_spacing: AprilGrid only: gap between tags / tag edge (Kalibr's tagSpacing, e.g. 0.3).
        marker_size: ChArUco only: the ArUco marker edge, metres (< spacing).
        dictionary: ChArUco only: OpenCV ArUco dictionary name without ``DICT_`` (e.g. "4X4_50", "6X6_250").

    Point order is OpenCV's ``findCirclesGrid`` / ``findChessboardCorners`` order, index = cols*r + c:
        asymmetric: (x, y) = ((2c + r mod 2) * s, r * s)   -- as eKalibr's CircleGrid3D
        symmetric:  (x, y) = (c * s, r * s)                -- OpenCV's convention; eKalibr transposes it
                                                             (harmless for intrinsics; symmetric grids are
                                                             refused for extrinsics anyway)
        chessboard: (x, y) = (c * s, r * s)
        AprilGrid:  point_id = 4 * tag_id + corner (Kalibr's numbering), tag_id = cols * r + c; corners 0..3
                    counter-clockwise from the tag's origin: (x0, y0), (x0 + s, y0), (x0 + s, y0 + s),
                    (x0, y0 + s) with x0 = c * s * (1 + tag_spacing), y0 = r * s * (1 + tag_spacing)
        ChArUco:    the (cols - 1) x (rows - 1) inner chessboard corners in OpenCV's id order,
                    id = (cols - 1) * r + c, (x, y) = ((c + 1) * s, (r + 1) * s)
    """

    type: BoardType = BoardType.ASYMMETRIC_GRID
    cols: int = 4
    rows: int = 11
    spacing: float = 0.05
    radius_rate: float = 2.5
    tag_spacing: float = 0.3
    marker_size: float = 0.0
    dictionary: str = "4X4_50"

    def __post_init__(self) -> None:
        try:
            object.__setattr__(self, "type", BoardType(self.type))
        except ValueError:
            raise ConfigError(
                f"board.type: unknown board type {self.type!r}; expected one of {[b.value for b in BoardType]}"
            ) from None
        for field in ("cols", "rows"):
            if int(getattr(self, field)) < 2:
                raise ConfigError(f"board.{field} must be >= 2, got {getattr(self, field)}")
        if not float(self.spacing) > 0:
            raise ConfigError(f"board.spacing must be > 0 metres, got {self.spacing}")
        if self.type == BoardType.APRILGRID and not float(self.tag_spacing) > 0:
            raise ConfigError(f"board.tag_spacing (gap / tag edge) must be > 0 for an AprilGrid, got {self.tag_spacing}")
        if self.type == BoardType.CHARUCO:
            if not 0 < float(self.marker_size) < float(self.spacing):
                raise ConfigError(f"board.marker_size must be in (0, spacing = {self.spacing}) metres for a ChArUco "
                                  f"board, got {self.marker_size}")
            if str(self.dictionary).upper().removeprefix("DICT_") not in {d.upper() for d in CHARUCO_DICTIONARIES}:
                raise ConfigError(f"board.dictionary: unknown ArUco dictionary {self.dictionary!r}; expected one of "
                                  f"{list(CHARUCO_DICTIONARIES)}")
        if self.is_circle_grid and not float(self.radius_rate) > 0:
            raise ConfigError(f"board.radius_rate must be > 0, got {self.radius_rate}")
        if self.type == BoardType.ASYMMETRIC_GRID and not float(self.radius_rate) > np.sqrt(2):
            # nearest neighbours of the asymmetric grid are s*sqrt(2) apart: circles would touch
            raise ConfigError(f"board.radius_rate must be > sqrt(2) for an asymmetric grid, got {self.radius_rate}")

    @property
    def num_points(self) -> int:
        if self.type == BoardType.APRILGRID:
            return 4 * int(self.cols) * int(self.rows)
        if self.type == BoardType.CHARUCO:
            return (int(self.cols) - 1) * (int(self.rows) - 1)
        return int(self.cols) * int(self.rows)

    @property
    def radius(self) -> float:
        """Circle radius in metres (0 for corner boards)."""
        return float(self.spacing) / float(self.radius_rate) if self.is_circle_grid else 0.0

    @property
    def is_circle_grid(self) -> bool:
        return self.type in (BoardType.ASYMMETRIC_GRID, BoardType.SYMMETRIC_GRID)

    @property
    def partial_views(self) -> bool:
        """True for boards whose points carry their identity (AprilGrid, ChArUco): partial views are usable and
        the board frame is unambiguous."""
        return self.type in (BoardType.APRILGRID, BoardType.CHARUCO)

    def points(self) -> np.ndarray:
        """(num_points, 3) float64 board points (circle centres or corners) in frame w, metres."""
        s = float(self.spacing)
        if self.type == BoardType.APRILGRID:
            pitch = s * (1.0 + float(self.tag_spacing))
            r, c = np.divmod(np.arange(int(self.cols) * int(self.rows)), int(self.cols))
            x0, y0 = c * pitch, r * pitch
            corner = np.array([[0.0, 0.0], [s, 0.0], [s, s], [0.0, s]])
            xy = np.stack([x0, y0], axis=1)[:, None, :] + corner[None]
            xy = xy.reshape(-1, 2)
            return np.concatenate([xy, np.zeros((xy.shape[0], 1))], axis=1)
        if self.type == BoardType.CHARUCO:
            r, c = np.divmod(np.arange(self.num_points), int(self.cols) - 1)
            return np.stack([(c + 1.0) * s, (r + 1.0) * s, np.zeros(r.shape)], axis=1)
        r, c = np.meshgrid(np.arange(self.rows), np.arange(self.cols), indexing="ij")
        r = r.ravel().astype(np.float64)
        c = c.ravel().astype(np.float64)
        if self.type == BoardType.ASYMMETRIC_GRID:
            x = (2.0 * c + np.mod(r, 2.0)) * s
        else:
            x = c * s
        y = r * s
        return np.stack([x, y, np.zeros_like(x)], axis=1)

    def extent(self) -> tuple[float, float]:
        """(width, height) of the point set's bounding box in metres (without circle radius)."""
        p = self.points()
        return float(p[:, 0].max() - p[:, 0].min()), float(p[:, 1].max() - p[:, 1].min())
