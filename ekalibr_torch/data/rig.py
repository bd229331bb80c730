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
        end1 = end + 1

        def cut(s):
            if isinstance(s, GridDetections):
                keep = (s.t_ns >= start) & (s.t_ns < end1)
                return s.select(np.nonzero(keep)[0]).shifted(-start)
            if isinstance(s, Frames):
                keep = (s.t_ns >= start) & (s.t_ns < end1)
                exp = None if s.exposure_ns is None else s.exposure_ns[keep]
                return Frames(s.t_ns[keep] - start, s.images[keep], s.name, exp)
            return s.slice_time(start, end1).shifted(-start)

        return RigData(
            imus={k: cut(v) for k, v in self.imus.items()},
            events={k: cut(v) for k, v in self.events.items()},
            frames={k: cut(v) for k, v in self.frames.items()},
            detections={k: cut(v) for k, v in self.detections.items()},
            reference_imu=self.reference_imu,
            time_origin_ns=self.time_origin_ns + start,
        )

    def validate(self, **kwargs):
        """Load-time validation report of every stream (``ekalibr_torch.data.validate.validate_rig``)."""
        from ekalibr_torch.data.validate import validate_rig

        return validate_rig(self, **kwargs)
