"""RigData: every stream of one recording, keyed by sensor name."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ekalibr_torch.data.detections import GridDetections
from ekalibr_torch.data.events import EventStream
from ekalibr_torch.data.frames import Frames
from ekalibr_torch.data.imu import ImuSamples
from ekalibr_torch.errors import ConfigError, InvalidValueError


@dataclass(eq=False)
class RigData:
    """All streams of one recording. Sensor names are unique across all kinds.

    Attributes:
        imus, events, frames, detections: dicts from sensor name to container.
        reference_imu: name of the reference IMU (frame ``br``), or None when there is no IMU.
        time_origin_ns: the absolute stamp that was subtracted from every stream by ``rebased`` (0 if never).
    """

    imus: dict[str, ImuSamples] = field(default_factory=dict)
    events: dict[str, EventStream] = field(default_factory=dict)
    frames: dict[str, Frames] = field(default_factory=dict)
    detections: dict[str, GridDetections] = field(default_factory=dict)
    reference_imu: str | None = None
    time_origin_ns: int = 0

    def __post_init__(self) -> None:
        names: dict[str, str] = {}
        for kind in ("imus", "events", "frames"):
            for name in getattr(self, kind):
                if name in names:
                    raise ConfigError(f"sensor name {name!r} is used by both {names[name]} and {kind}")
                names[name] = kind
        for name in self.detections:
            if name in names and names[name] == "imus":
                raise ConfigError(f"detections {name!r} share the name of an IMU")
        if self.imus:
            if self.reference_imu is None:
                self.reference_imu = sorted(self.imus)[0]  # eKalibr: first IMU in map order
            elif self.reference_imu not in self.imus:
                raise ConfigError(
                    f"reference_imu {self.reference_imu!r} is not one of the IMUs {sorted(self.imus)}"
                )

    def _spans(self) -> dict[str, tuple[int, int]]:
        spans = {}
        for kind in ("imus", "events", "frames", "detections"):
            for name, s in getattr(self, kind).items():
                if len(s):
                    spans[name] = (int(s.t_ns[0]), int(s.t_ns[-1]))
        return spans

    def common_interval(self) -> tuple[int, int]:
        """[max of first stamps, min of last stamps] over all non-empty streams (eKalibr §1.3)."""
        spans = self._spans()
        if not spans:
            raise InvalidValueError("RigData: every stream is empty")
        start = max(s[0] for s in spans.values())
        end = min(s[1] for s in spans.values())
        if end <= start:
            raise InvalidValueError(
                "RigData: the sensors' time spans do not overlap (different clock domains?): "
                + ", ".join(f"{k}: [{a * 1e-9:.3f}, {b * 1e-9:.3f}] s" for k, (a, b) in spans.items())
            )
        return start, end

    def rebased(self) -> "RigData":
        """Trim every stream to the common interval and subtract its start from every stamp."""
        start, end = self.common_interval()
        return self._cut(start, end + 1, shift=True)

    def window(self, begin_s: float = 0.0, duration_s: float = 0.0) -> "RigData":
        """The streams inside [t_first + begin_s, t_first + begin_s + duration_s), with t_first the earliest
        stamp of any stream (eKalibr's BagBeginTime / BagDuration for any source); duration_s <= 0 keeps
        everything after the begin. Stamps are kept as they are.

        Raises:
            ConfigError: a negative begin, or a window that leaves a sensor without data (both spans named).
        """
        spans = self._spans()
        if not spans:
            raise InvalidValueError("RigData: every stream is empty")
        if not (np.isfinite(begin_s) and begin_s >= 0 and np.isfinite(duration_s)):
            raise ConfigError(f"time window: begin_s must be >= 0 and both finite, got begin_s={begin_s}, "
                              f"duration_s={duration_s}")
        t_first = min(a for a, _ in spans.values())
        t_last = max(b for _, b in spans.values())
        start = t_first + int(round(begin_s * 1e9))
        end1 = t_last + 1 if duration_s <= 0 else start + int(round(duration_s * 1e9))
        out = self._cut(start, end1, shift=False)
        empty = sorted(set(spans) - set(out._spans()))
        if empty:
            raise ConfigError(f"time window [{begin_s:g}, {begin_s + duration_s if duration_s > 0 else float('inf'):g}) s "
                              f"of the recording (which spans {(t_last - t_first) * 1e-9:.3f} s) leaves no data for "
                              f"{empty}")
        return out

    def _cut(self, start: int, end1: int, shift: bool) -> "RigData":
        off = -start if shift else 0

        def cut(s):
            if isinstance(s, GridDetections):
                keep = (s.t_ns >= start) & (s.t_ns < end1)
                return s.select(np.nonzero(keep)[0]).shifted(off)
            if isinstance(s, Frames):
                keep = (s.t_ns >= start) & (s.t_ns < end1)
                exp = None if s.exposure_ns is None else s.exposure_ns[keep]
                return Frames(s.t_ns[keep] + off, s.images[keep], s.name, exp)
            return s.slice_time(start, end1).shifted(off)

        return RigData(
            imus={k: cut(v) for k, v in self.imus.items()},
            events={k: cut(v) for k, v in self.events.items()},
            frames={k: cut(v) for k, v in self.frames.items()},
            detections={k: cut(v) for k, v in self.detections.items()},
            reference_imu=self.reference_imu,
            time_origin_ns=self.time_origin_ns + (start if shift else 0),
        )

    def validate(self, **kwargs):
        """Load-time validation report of every stream (``ekalibr_torch.data.validate.validate_rig``)."""
        from ekalibr_torch.data.validate import validate_rig

        return validate_rig(self, **kwargs)
