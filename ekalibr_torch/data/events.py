"""EventStream: the raw output of one event camera."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ekalibr_torch.data._checks import as_array, same_length
from ekalibr_torch.errors import InvalidValueError


@dataclass(frozen=True, eq=False)
class EventStream:
    """Events of one camera, sorted by time.

    Attributes:
        x, y: (N,) int16 pixel coordinates, origin at the centre of the top-left pixel, x right, y down.
        t_ns: (N,) int64 timestamps in nanoseconds on the camera's clock, non-decreasing.
        polarity: (N,) bool, True for a brightness increase.
        width, height: sensor resolution in pixels; every event satisfies 0 <= x < width, 0 <= y < height.
        name: sensor name (a ROS topic or a short id), used in error messages and outputs.
    """

    x: np.ndarray
    y: np.ndarray
    t_ns: np.ndarray
    polarity: np.ndarray
    width: int
    height: int
    name: str = "events"

    def __post_init__(self) -> None:
        owner = f"EventStream[{self.name}]"
        object.__setattr__(self, "x", as_array("x", owner, self.x, np.int16))
        object.__setattr__(self, "y", as_array("y", owner, self.y, np.int16))
        object.__setattr__(self, "t_ns", as_array("t_ns", owner, self.t_ns, np.int64))
        object.__setattr__(self, "polarity", as_array("polarity", owner, self.polarity, np.bool_))
        same_length(owner, x=self.x, y=self.y, t_ns=self.t_ns, polarity=self.polarity)
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise InvalidValueError(f"{owner}: width/height must be > 0, got {self.width}x{self.height}")
        if len(self.x):
            if self.x.min() < 0 or self.x.max() >= self.width or self.y.min() < 0 or self.y.max() >= self.height:
                raise InvalidValueError(
                    f"{owner}: event coordinates outside the declared resolution {self.width}x{self.height} "
                    f"(x in [{self.x.min()}, {self.x.max()}], y in [{self.y.min()}, {self.y.max()}])"
                )
            if np.any(self.t_ns[1:] < self.t_ns[:-1]):  # no int64 diff temporary (events are many)
                raise InvalidValueError(f"{owner}: timestamps must be non-decreasing (sort the events first)")

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])

    def slice_time(self, t_begin_ns: int, t_end_ns: int) -> "EventStream":
        """Events with t_begin_ns <= t < t_end_ns (binary search; no copy of unrelated data)."""
        i0, i1 = np.searchsorted(self.t_ns, [t_begin_ns, t_end_ns], side="left")
        return EventStream(self.x[i0:i1], self.y[i0:i1], self.t_ns[i0:i1], self.polarity[i0:i1],
                           self.width, self.height, self.name)

    def shifted(self, dt_ns: int) -> "EventStream":
        """The same events with ``dt_ns`` added to every stamp (re-basing a clock)."""
        return EventStream(self.x, self.y, self.t_ns + np.int64(dt_ns), self.polarity, self.width, self.height, self.name)
