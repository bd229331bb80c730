"""Calibration boards: circle grids (asymmetric/symmetric) and chessboards, with their 3-D points."""
from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import numpy as np

from ekalibr_torch.errors import ConfigError


class BoardType(str, Enum):
    ASYMMETRIC_GRID = "asymmetric_grid"
    SYMMETRIC_GRID = "symmetric_grid"
    CHESSBOARD = "chessboard"


@dataclass(frozen=True)
class CalibrationBoard:
    """A planar target in its own frame ``w`` (z = 0 on the board plane, metres).

    Attributes:
        type: asymmetric/symmetric circle grid or chessboard.
        cols, rows: OpenCV pattern size (cols, rows): circles per row / number of rows, or inner corners.
        spacing: metres. For the asymmetric grid this is *half* the centre-to-centre distance along a row
            (eKalibr's and OpenCV's sample convention); for symmetric grids and chessboards it is the pitch.
        radius_rate: circle radius = spacing / radius_rate (circle grids only; eKalibr's RadiusRate).

    Point order is OpenCV's ``findCirclesGrid`` / ``findChessboardCorners`` order, index = cols*r + c:
        asymmetric: (x, y) = ((2c + r mod 2) * s, r * s)   -- as eKalibr's CircleGrid3D
        symmetric:  (x, y) = (c * s, r * s)                -- OpenCV's convention; eKalibr transposes it
                                                             (harmless for intrinsics; symmetric grids are
                                                             refused for extrinsics anyway)
        chessboard: (x, y) = (c * s, r * s)
    """

    type: BoardType = BoardType.ASYMMETRIC_GRID
    cols: int = 4
    rows: int = 11
    spacing: float = 0.05
    radius_rate: float = 2.5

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
        if self.type != BoardType.CHESSBOARD and not float(self.radius_rate) > 0:
            raise ConfigError(f"board.radius_rate must be > 0, got {self.radius_rate}")
        if self.type == BoardType.ASYMMETRIC_GRID and not float(self.radius_rate) > np.sqrt(2):
            # nearest neighbours of the asymmetric grid are s*sqrt(2) apart: circles would touch
            raise ConfigError(f"board.radius_rate must be > sqrt(2) for an asymmetric grid, got {self.radius_rate}")

    @property
    def num_points(self) -> int:
        return int(self.cols) * int(self.rows)

    @property
    def radius(self) -> float:
        """Circle radius in metres (0 for a chessboard)."""
        return 0.0 if self.type == BoardType.CHESSBOARD else float(self.spacing) / float(self.radius_rate)

    @property
    def is_circle_grid(self) -> bool:
        return self.type != BoardType.CHESSBOARD

    def points(self) -> np.ndarray:
        """(cols*rows, 3) float64 board points (circle centres or inner corners) in frame w, metres."""
        r, c = np.meshgrid(np.arange(self.rows), np.arange(self.cols), indexing="ij")
        r = r.ravel().astype(np.float64)
        c = c.ravel().astype(np.float64)
        s = float(self.spacing)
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
