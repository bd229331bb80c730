"""GridDetections: board observations of one camera, from any detector (events, frames, CSV)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ekalibr_torch.errors import InvalidValueError, ShapeError


@dataclass(frozen=True, eq=False)
class GridDetections:
    """All board observations of one camera.

    G observations, P = number of board points (every observation indexes the same board).

    Attributes:
        t_ns: (G,) int64 observation times on the camera's clock, strictly increasing.
        pixels: (G, P, 2) float64 observed point pixels (OpenCV convention); invalid entries are -1.
        valid: (G, P) bool, True where the point was observed.
        board_points: (P, 3) float64 board points in the board frame w, metres.
        width, height: image size in pixels.
        name: camera name.
        complete: (G,) bool, True where the whole board was recognised (not a tracked partial grid).
        center_velocity: optional (G, P, 2) px/s, for event cameras: the fitted time-varying ellipse centre is
            c(t) = pixels + center_velocity * (t - t_ns) * 1e-9 for t in [span_ns[g, 0], span_ns[g, 1]].
        span_ns: optional (G, 2) int64 time span of the events behind each observation.
    """

    t_ns: np.ndarray
    pixels: np.ndarray
    valid: np.ndarray
    board_points: np.ndarray
    width: int
    height: int
    name: str = "cam"
    complete: np.ndarray | None = None
    center_velocity: np.ndarray | None = None
    span_ns: np.ndarray | None = None

    def __post_init__(self) -> None:
        owner = f"GridDetections[{self.name}]"
        t = np.ascontiguousarray(self.t_ns, dtype=np.int64)
        px = np.ascontiguousarray(self.pixels, dtype=np.float64)
        valid = np.ascontiguousarray(self.valid, dtype=bool)
        pts = np.ascontiguousarray(self.board_points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ShapeError(f"{owner}.board_points: expected (P, 3), got {pts.shape}")
        g, p = t.shape[0], pts.shape[0]
        if t.ndim != 1:
            raise ShapeError(f"{owner}.t_ns: expected (G,), got {t.shape}")
        if px.shape != (g, p, 2):
            raise ShapeError(f"{owner}.pixels: expected ({g}, {p}, 2), got {px.shape}")
        if valid.shape != (g, p):
            raise ShapeError(f"{owner}.valid: expected ({g}, {p}), got {valid.shape}")
        if g > 1 and np.any(np.diff(t) <= 0):
            raise InvalidValueError(f"{owner}.t_ns: observation times must be strictly increasing")
        if not np.all(np.isfinite(px[valid])):
            raise InvalidValueError(f"{owner}.pixels: non-finite pixel in a valid entry")
        complete = valid.all(axis=1) if self.complete is None else np.ascontiguousarray(self.complete, dtype=bool)
        if complete.shape != (g,):
            raise ShapeError(f"{owner}.complete: expected ({g},), got {complete.shape}")
        object.__setattr__(self, "t_ns", t)
        object.__setattr__(self, "pixels", px)
        object.__setattr__(self, "valid", valid)
        object.__setattr__(self, "board_points", pts)
        object.__setattr__(self, "complete", complete)
        if self.center_velocity is not None:
            cv = np.ascontiguousarray(self.center_velocity, dtype=np.float64)
            if cv.shape != (g, p, 2):
                raise ShapeError(f"{owner}.center_velocity: expected ({g}, {p}, 2), got {cv.shape}")
            object.__setattr__(self, "center_velocity", cv)
        if self.span_ns is not None:
            sp = np.ascontiguousarray(self.span_ns, dtype=np.int64)
            if sp.shape != (g, 2):
                raise ShapeError(f"{owner}.span_ns: expected ({g}, 2), got {sp.shape}")
            object.__setattr__(self, "span_ns", sp)

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])

    @property
    def num_points(self) -> int:
        return int(self.board_points.shape[0])

    def select(self, mask_or_index) -> "GridDetections":
        """A subset of the observations (boolean mask or index array over G)."""
        idx = np.asarray(mask_or_index)
        opt = lambda a: None if a is None else a[idx]  # noqa: E731
        return GridDetections(self.t_ns[idx], self.pixels[idx], self.valid[idx], self.board_points, self.width,
                              self.height, self.name, self.complete[idx], opt(self.center_velocity),
                              opt(self.span_ns))

    def shifted(self, dt_ns: int) -> "GridDetections":
        sp = None if self.span_ns is None else self.span_ns + np.int64(dt_ns)
        return GridDetections(self.t_ns + np.int64(dt_ns), self.pixels, self.valid, self.board_points, self.width,
                              self.height, self.name, self.complete, self.center_velocity, sp)

    def flat(self, dtype: torch.dtype = torch.float64, device=None):
        """Valid observations as flat torch tensors.

        Returns (obs_index (M,) int64 into G, t_ns (M,) int64, point_id (M,) int64, pixels (M, 2), points_w (M, 3)).
        """
        g_idx, p_idx = np.nonzero(self.valid)
        as_t = lambda a, dt=None: torch.as_tensor(a, dtype=dt, device=device)  # noqa: E731
        return (as_t(g_idx.astype(np.int64)), as_t(self.t_ns[g_idx]), as_t(p_idx.astype(np.int64)),
                as_t(self.pixels[g_idx, p_idx], dtype), as_t(self.board_points[p_idx], dtype))
