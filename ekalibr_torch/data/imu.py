"""ImuSamples: gyroscope and accelerometer samples of one IMU, in SI units."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ekalibr_torch.data._checks import as_array, finite, same_length
from ekalibr_torch.errors import InvalidValueError


@dataclass(frozen=True, eq=False)
class ImuSamples:
    """Samples of one IMU in its own body frame ``bi``.

    Attributes:
        t_ns: (N,) int64 stamps in nanoseconds on the IMU's clock, strictly increasing.
        gyro: (N, 3) float64 angular velocity of frame bi w.r.t. the inertial frame, in bi, rad/s.
        accel: (N, 3) float64 specific force f = R_w_bi^T (a_w - g_w) in bi, m/s^2 (reads +g upwards at rest).
        name: sensor name (ROS topic or short id).
        gyro_noise_density: continuous white-noise density sigma_g, rad/s/sqrt(Hz) (Kalibr convention).
        accel_noise_density: continuous white-noise density sigma_a, m/s^2/sqrt(Hz).
        gyro_random_walk, accel_random_walk: bias random-walk densities (rad/s^2/sqrt(Hz), m/s^3/sqrt(Hz)).
    """

    t_ns: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    name: str = "imu"
    gyro_noise_density: float = 1.87e-4
    accel_noise_density: float = 1.86e-3
    gyro_random_walk: float = 2.66e-5
    accel_random_walk: float = 4.33e-4

    def __post_init__(self) -> None:
        owner = f"ImuSamples[{self.name}]"
        object.__setattr__(self, "t_ns", as_array("t_ns", owner, self.t_ns, np.int64))
        object.__setattr__(self, "gyro", as_array("gyro", owner, self.gyro, np.float64, (3,)))
        object.__setattr__(self, "accel", as_array("accel", owner, self.accel, np.float64, (3,)))
        same_length(owner, t_ns=self.t_ns, gyro=self.gyro, accel=self.accel)
        finite(owner, "gyro", self.gyro)
        finite(owner, "accel", self.accel)
        for field in ("gyro_noise_density", "accel_noise_density"):
            if not float(getattr(self, field)) > 0:
                raise InvalidValueError(f"{owner}.{field} must be > 0, got {getattr(self, field)}")
        if len(self.t_ns) > 1 and np.any(np.diff(self.t_ns) <= 0):
            raise InvalidValueError(f"{owner}: timestamps must be strictly increasing")

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])

    @property
    def rate_hz(self) -> float:
        """Mean sample rate, N / span as eKalibr computes it (0 for fewer than 2 samples)."""
        if len(self) < 2:
            return 0.0
        return float(len(self) / ((self.t_ns[-1] - self.t_ns[0]) * 1e-9))

    def slice_time(self, t_begin_ns: int, t_end_ns: int) -> "ImuSamples":
        """Samples with t_begin_ns <= t < t_end_ns."""
        i0, i1 = np.searchsorted(self.t_ns, [t_begin_ns, t_end_ns], side="left")
        return self._replace(self.t_ns[i0:i1], self.gyro[i0:i1], self.accel[i0:i1])

    def shifted(self, dt_ns: int) -> "ImuSamples":
        return self._replace(self.t_ns + np.int64(dt_ns), self.gyro, self.accel)

    def _replace(self, t_ns, gyro, accel) -> "ImuSamples":
        return ImuSamples(t_ns, gyro, accel, self.name, self.gyro_noise_density, self.accel_noise_density,
                          self.gyro_random_walk, self.accel_random_walk)

    def to_torch(self, dtype: torch.dtype = torch.float64, device=None):
        """(t_ns int64 (N,), gyro (N,3), accel (N,3)) as torch tensors."""
        return (torch.as_tensor(self.t_ns, device=device),
                torch.as_tensor(self.gyro, dtype=dtype, device=device),
                torch.as_tensor(self.accel, dtype=dtype, device=device))
