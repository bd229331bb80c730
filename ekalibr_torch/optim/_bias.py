"""Time-varying IMU biases: piecewise-linear bias knots and their random-walk factor.

eKalibr holds each IMU bias constant over the recording. A real bias drifts as a random walk (density
sigma_rw, rad/s^2/sqrt(Hz) or m/s^3/sqrt(Hz)); over a long recording the drift (sigma_rw sqrt(T)) is
comparable to what the lever arms and gravity direction are solved from, so a constant bias biases them.
Here a bias is K knots b_k at times t_k = t0 + k dt_b, linearly interpolated between knots, with the
random-walk prior (b_{k+1} - b_k) ~ N(0, sigma_rw^2 dt_b I) between neighbours (the discrete form of the
continuous random walk Kalibr uses with its bias splines).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ekalibr_torch.errors import InvalidValueError, ShapeError
from ekalibr_torch.optim._costs import Cost, Linearization
from ekalibr_torch.optim._variables import Values, VectorVar

Tensor = torch.Tensor


def bias_knot_count(t_first_ns: int, t_last_ns: int, knot_dt_s: float) -> int:
    """Number of bias knots (>= 2) covering [t_first, t_last] with a spacing of at most ``knot_dt_s``."""
    if not knot_dt_s > 0:
        raise InvalidValueError(f"bias knot spacing must be > 0 s, got {knot_dt_s}")
    span = max(0.0, (int(t_last_ns) - int(t_first_ns)) * 1e-9)
    return max(2, math.ceil(span / knot_dt_s - 1e-9) + 1)


def bias_interpolation(t_ns: Tensor, t_first_ns: int, t_last_ns: int, num_knots: int) -> Tensor:
    """(N, K) piecewise-linear interpolation weights of K bias knots spread evenly over [t_first, t_last].

    Args:
        t_ns: (N,) int64 sample stamps (the sensor's own clock; the bias belongs to the sensor).
        t_first_ns, t_last_ns: time of the first and last knot. num_knots: K >= 2.
    Returns:
        (N, K) float64 rows summing to 1 (samples outside the span use the end knots, clamped).
    """
    if num_knots < 2:
        raise InvalidValueError(f"bias_interpolation: need >= 2 knots, got {num_knots}")
    if t_last_ns <= t_first_ns:
        raise InvalidValueError("bias_interpolation: empty time span")
    t = torch.as_tensor(t_ns)
    if t.ndim != 1:
        raise ShapeError(f"bias_interpolation: t_ns must be (N,), got {tuple(t.shape)}")
    x = (t - int(t_first_ns)).double() / float(int(t_last_ns) - int(t_first_ns)) * (num_knots - 1)
    x = x.clamp(0.0, num_knots - 1.0)
    i0 = x.floor().long().clamp(max=num_knots - 2)
    u = x - i0.double()
    w = torch.zeros(t.shape[0], num_knots, dtype=torch.float64, device=t.device)
    rows = torch.arange(t.shape[0], device=t.device)
    w[rows, i0] = 1.0 - u
    w[rows, i0 + 1] += u
    return w


@dataclass(eq=False)
class BiasRandomWalk(Cost):
    """r_k = (b_{k+1} - b_k) / (sigma_rw sqrt(dt_b)), (K-1, 3): the random-walk prior between bias knots.

    bias: VectorVar(3K) (row-major (K, 3) knots). sigma_rw: random-walk density (> 0). knot_dt_s: knot spacing.
    """

    bias: VectorVar
    sigma_rw: float
    knot_dt_s: float
    loss: object = None
    name: str = "bias random walk"
    dim: int = 3

    def __post_init__(self):
        if self.bias.dof % 3 or self.bias.dof < 6:
            raise ShapeError(f"{self.name}: bias must be a VectorVar(3K) with K >= 2, got dof {self.bias.dof}")
        if not (self.sigma_rw > 0 and self.knot_dt_s > 0):
            raise InvalidValueError(f"{self.name}: sigma_rw and knot_dt_s must be > 0, got {self.sigma_rw}, "
                                    f"{self.knot_dt_s}")
        self._w = 1.0 / (float(self.sigma_rw) * float(self.knot_dt_s) ** 0.5)

    @property
    def num_residuals(self) -> int:
        return self.bias.dof // 3 - 1

    def border_vars(self):
        return [self.bias]

    def linearize(self, values: Values, jacobians: bool = True, cache: dict | None = None) -> Linearization:
        b = values[self.bias].reshape(-1, 3)
        lin = Linearization(self._w * (b[1:] - b[:-1]))
        if jacobians and not self.bias.fixed:
            k = b.shape[0]
            j = torch.zeros(k - 1, 3, k, 3, dtype=b.dtype, device=b.device)
            eye = torch.eye(3, dtype=b.dtype, device=b.device)
            idx = torch.arange(k - 1, device=b.device)
            j[idx, :, idx + 1, :] = self._w * eye
            j[idx, :, idx, :] = -self._w * eye
            lin.border_jac[self.bias] = j.reshape(k - 1, 3, 3 * k)
        return lin
