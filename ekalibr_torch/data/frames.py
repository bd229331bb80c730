"""Frames: the images of one frame camera."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ekalibr_torch.data._checks import as_array
from ekalibr_torch.errors import InvalidValueError, ShapeError


@dataclass(frozen=True, eq=False)
class Frames:
    """Images of one camera.

    Attributes:
        t_ns: (N,) int64 stamps (mid-exposure where known) on the camera's clock, strictly increasing.
        images: (N, H, W) or (N, H, W, 3) uint8 (mono8 or bgr8, the two encodings eKalibr accepts).
        name: sensor name.
        exposure_ns: (N,) int64 exposure times, or None when unknown.
    """

    t_ns: np.ndarray
    images: np.ndarray
    name: str = "frames"
    exposure_ns: np.ndarray | None = None

    def __post_init__(self) -> None:
        owner = f"Frames[{self.name}]"
        object.__setattr__(self, "t_ns", as_array("t_ns", owner, self.t_ns, np.int64))
        images = np.asarray(self.images)
        if images.dtype != np.uint8:
            raise InvalidValueError(f"{owner}.images: expected uint8 (mono8/bgr8), got {images.dtype}")
        if images.ndim not in (3, 4) or (images.ndim == 4 and images.shape[3] != 3):
            raise ShapeError(f"{owner}.images: expected (N, H, W) or (N, H, W, 3), got {images.shape}")
        if images.shape[0] != self.t_ns.shape[0]:
            raise ShapeError(f"{owner}: {images.shape[0]} images but {self.t_ns.shape[0]} stamps")
        object.__setattr__(self, "images", images)
        if self.exposure_ns is not None:
            object.__setattr__(self, "exposure_ns", as_array("exposure_ns", owner, self.exposure_ns, np.int64))
        if len(self.t_ns) > 1 and np.any(np.diff(self.t_ns) <= 0):
            raise InvalidValueError(f"{owner}: timestamps must be strictly increasing")

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])

    @property
    def width(self) -> int:
        return int(self.images.shape[2])

    @property
    def height(self) -> int:
        return int(self.images.shape[1])
