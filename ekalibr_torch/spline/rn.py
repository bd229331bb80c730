"""RnSpline: uniform B-spline in R^d (positions by default), knots as an nn.Parameter."""
from __future__ import annotations

import torch
from torch import nn

from ekalibr_torch.errors import InvalidValueError, ShapeError
from ekalibr_torch.spline._kernels import run_rn
from ekalibr_torch.spline._time import UniformGrid, check_segments, prepare_query, segment_and_u
from ekalibr_torch.spline.local import rn_local_weights


def _check_time_base(owner: str, t0_ns, dt_ns, order: int) -> tuple[int, int, int]:
    if int(order) != order or int(order) < 2:
        raise InvalidValueError(f"{owner}: order must be an integer >= 2, got {order}")
    if int(dt_ns) != dt_ns or int(dt_ns) <= 0:
        raise InvalidValueError(f"{owner}: dt_ns must be a positive integer number of nanoseconds, got {dt_ns}")
    return int(t0_ns), int(dt_ns), int(order)


def n_knots_for_range(t_start_ns: int, t_end_ns: int, dt_ns: int, order: int) -> int:
    """Smallest knot count whose valid range [t_start, t_min + (n-k+1) dt) contains t_end."""
    if t_end_ns < t_start_ns:
        raise InvalidValueError(f"t_end_ns ({t_end_ns}) must be >= t_start_ns ({t_start_ns})")
    return (int(t_end_ns) - int(t_start_ns)) // int(dt_ns) + int(order)


class RnSpline(UniformGrid, nn.Module):
    """Uniform B-spline p(t) = sum_j B_j(u) P_{s+j} in R^d.

    For t in [t0 + s dt, t0 + (s+1) dt) the knots s..s+k-1 are active and u = (t - t0)/dt - s; the valid
    query range is [t0, t0 + (n - k + 1) dt). Knot i's basis function peaks at t0 + (i - (k-2)/2) dt. This is
    the CTraj/Basalt layout (for k = 4, knot i is centred at t0 + (i-1) dt).

    Args:
        knots: (n, d) control points (becomes the Parameter ``knots``), n >= order.
        t0_ns: start of the valid range, int ns.
        dt_ns: knot spacing, int ns > 0.
        order: k >= 2 (4 = cubic).
    """

    def __init__(self, knots: torch.Tensor, t0_ns: int, dt_ns: int, order: int = 4):
        super().__init__()
        t0_ns, dt_ns, order = _check_time_base("RnSpline", t0_ns, dt_ns, order)
        knots = torch.as_tensor(knots)
        if not knots.is_floating_point():
            knots = knots.to(torch.float64)
        if knots.ndim != 2 or knots.shape[0] < order:
            raise ShapeError(f"RnSpline.knots: expected shape (n >= {order}, d), got {tuple(knots.shape)}")
        if not bool(torch.isfinite(knots).all()):
            raise InvalidValueError("RnSpline.knots: contains NaN/Inf")
        self.t0_ns, self.dt_ns, self.order = t0_ns, dt_ns, order
        self.knots = nn.Parameter(knots.clone())

    # ----------------------------------------------------------------------------------------------- #
    @classmethod
    def from_range(cls, t_start_ns: int, t_end_ns: int, dt_ns: int, dim: int = 3, order: int = 4,
                   dtype: torch.dtype = torch.float64, device=None) -> "RnSpline":
        """Zero knots covering [t_start_ns, t_end_ns] (t_end inclusive)."""
        _check_time_base("RnSpline.from_range", t_start_ns, dt_ns, order)
        n = n_knots_for_range(t_start_ns, t_end_ns, dt_ns, order)
        return cls(torch.zeros(n, dim, dtype=dtype, device=device), t_start_ns, dt_ns, order)

    @property
    def num_knots(self) -> int:
        return int(self.knots.shape[0])

    @property
    def dim(self) -> int:
        return int(self.knots.shape[1])

    # ----------------------------------------------------------------------------------------------- #
    def _t0(self, device) -> torch.Tensor:
        return torch.tensor(self.t0_ns, dtype=torch.int64, device=device)

    def segment(self, t, offset_s=None, check: bool = True):
        """(s, u): first active knot index and fractional position of each query."""
        return segment_and_u(t, offset_s, self.t0_ns, self.dt_ns, self.num_segments, self.knots.dtype,
                             "RnSpline", self.num_knots, check, self.knots.device)

    def basis(self, u: torch.Tensor, derivative: int = 0) -> torch.Tensor:
        """(N, k) weights of the active knots for the given derivative order w.r.t. time."""
        return rn_local_weights(u, self.order, self.dt_s, derivative)

    def evaluate(self, t, offset_s=None, derivative: int = 0) -> torch.Tensor:
        """Value (derivative=0) or the derivative of that order w.r.t. time (units per s^n). (N,) -> (N, d)."""
        return self.evaluate_orders(t, offset_s, (int(derivative),))[0]

    def evaluate_all(self, t, offset_s=None, max_derivative: int = 2, return_index: bool = False):
        """[value, d/dt, ..., d^max/dt^max], each (N, d); optionally also the first active knot index (N,)."""
        if max_derivative < 0:
            raise InvalidValueError(f"RnSpline.evaluate: derivative must be >= 0, got {max_derivative}")
        t, off = prepare_query(t, offset_s, self.knots.dtype, self.knots.device, "RnSpline")
        out, s = self.evaluate_orders(t, offset_s, tuple(range(max_derivative + 1)), return_index=True)
        return (list(out), s) if return_index else list(out)

    def evaluate_orders(self, t, offset_s=None, orders: tuple = (0, 2), return_index: bool = False):
        """Only the requested time derivatives, e.g. orders=(0, 2) for position and acceleration.

        Returns a tuple of (N, d) tensors in the order asked (and the first active knot index if asked).
        """
        if not orders or min(orders) < 0:
            raise InvalidValueError(f"RnSpline.evaluate_orders: orders must be non-negative, got {orders}")
        t, off = prepare_query(t, offset_s, self.knots.dtype, self.knots.device, "RnSpline")
        s, out = run_rn(self.knots, t, self._t0(t.device), off, self.order, tuple(orders), self.dt_ns)
        check_segments(s, t, off, self.t0_ns, self.dt_ns, self.num_segments, "RnSpline", self.num_knots)
        return (out, s) if return_index else out

    def forward(self, t, offset_s=None) -> torch.Tensor:
        return self.evaluate(t, offset_s)

    def extra_repr(self) -> str:
        return (f"order={self.order}, knots={self.num_knots}, dim={self.dim}, t0={self.t0_ns * 1e-9:.6f}s, "
                f"dt={self.dt_s}s, range=[{self.t_min_ns * 1e-9:.6f}, {self.t_max_ns * 1e-9:.6f})s")

    def to_scipy(self):
        """The equivalent ``scipy.interpolate.BSpline`` (for cross-checks; times in seconds)."""
        from scipy.interpolate import BSpline

        k = self.order
        tk = (self.t0_ns * 1e-9) + (torch.arange(self.num_knots + k, dtype=torch.float64) - (k - 1)) * self.dt_s
        return BSpline(tk.numpy(), self.knots.detach().cpu().double().numpy(), k - 1, extrapolate=False)
