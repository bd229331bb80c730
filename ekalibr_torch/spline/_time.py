"""Mapping of query times to (segment index, fractional position) for uniform splines.

Queries are int64 nanoseconds (exact) or floating seconds on the spline clock. The integer part of the
knot index is computed in int64 so that float32 evaluation of long recordings keeps its precision.
"""
from __future__ import annotations

import torch

from ekalibr_torch._functorch import is_batched
from ekalibr_torch.errors import InvalidValueError, OutOfRangeError, ShapeError


def prepare_query(t, offset_s, dtype: torch.dtype, device, what: str):
    """Validate and convert (t, offset_s): returns (t (N,) int64 or dtype, offset tensor or None)."""
    if not isinstance(t, torch.Tensor):
        t = torch.as_tensor(t, device=device)
    if t.ndim == 0:
        t = t.reshape(1)
    elif t.ndim != 1:
        raise ShapeError(f"{what}: query times must have shape (N,), got {tuple(t.shape)}")
    if t.dtype in (torch.int32, torch.int16):
        t = t.to(torch.int64)
    elif t.is_floating_point():
        t = t.to(dtype)
        # NaN would wrap around in the int64 index arithmetic and look like a valid time
        if not is_batched(t) and not bool(torch.isfinite(t.detach()).all()):
            raise InvalidValueError(f"{what}: query times contain NaN/Inf")
    elif t.dtype != torch.int64:
        raise ShapeError(f"{what}: query times must be int64 ns or floating seconds, got {t.dtype}")
    if t.device != torch.device(device) if device is not None else False:
        t = t.to(device)
    off = None
    if offset_s is not None:
        off = torch.as_tensor(offset_s, dtype=dtype, device=t.device)
        if off.ndim > 1 or (off.ndim == 1 and off.shape[0] not in (1, t.shape[0])):
            raise ShapeError(f"{what}: offset_s must be a scalar or have shape ({t.shape[0]},), got {tuple(off.shape)}")
        if not is_batched(off) and not bool(torch.isfinite(off.detach()).all()):
            raise InvalidValueError(f"{what}: offset_s is NaN/Inf")
    return t, off


def check_segments(s: torch.Tensor, t: torch.Tensor, offset, t0_ns: int, dt_ns: int, n_segments: int,
                   what: str, n_knots: int) -> None:
    """Raise OutOfRangeError (or InvalidValueError for NaN times) if any s is outside [0, n_segments).

    Under torch.func.vmap (batched times/offsets) nothing is checked: the kernels clamp the segment index,
    so a query outside the range evaluates the first/last segment's polynomial (the caller keeps its
    queries inside, e.g. with a time padding)."""
    if s.numel() == 0 or is_batched(s):
        return
    if int(s.min()) >= 0 and int(s.max()) < n_segments:
        return
    if t.is_floating_point() and not bool(torch.isfinite(t).all()):
        raise InvalidValueError(f"{what}: query times contain NaN/Inf")
    bad = (s < 0) | (s >= n_segments)
    i = int(torch.nonzero(bad)[0, 0])
    tq = float(t[i]) * (1e-9 if t.dtype == torch.int64 else 1.0)
    if offset is not None:
        tq += float(offset.reshape(-1)[i if offset.numel() > 1 else 0])
    raise OutOfRangeError(
        f"{what}: query time {tq:.9f} s (index {i}) is outside the valid range "
        f"[{t0_ns * 1e-9:.9f}, {(t0_ns + n_segments * dt_ns) * 1e-9:.9f}) s of a spline with "
        f"{n_knots} knots (dt = {dt_ns * 1e-9} s); {int(bad.sum())} of {s.numel()} queries are outside"
    )


def map_time(t: torch.Tensor, t0_ns: int, offset, dt_ns: int, dtype: torch.dtype):
    """(s int64, u float) with t + offset = t0 + (s + u) dt, unchecked; t int64 ns or float seconds (the
    mapping every spline evaluation uses; the solver's costs call it on their already-prepared queries)."""
    from ekalibr_torch.spline._kernels import _map_time

    return _map_time(t, torch.tensor(int(t0_ns), dtype=torch.int64, device=t.device), offset, int(dt_ns), dtype)


def segment_and_u(t, offset_s, t0_ns: int, dt_ns: int, n_segments: int, dtype: torch.dtype, what: str,
                  n_knots: int, check: bool = True, device=None):
    """(s (N,) int64, u (N,) dtype) with t + offset = t0 + (s + u) dt and 0 <= u < 1."""
    t, off = prepare_query(t, offset_s, dtype, device, what)
    s, u = map_time(t, t0_ns, off, dt_ns, dtype)
    if check:
        check_segments(s, t, off, t0_ns, dt_ns, n_segments, what, n_knots)
    return s, u


class UniformGrid:
    """Time layout shared by the uniform splines: knots on t0_ns + i dt_ns, order k, ``num_knots`` knots.

    Subclasses set ``t0_ns``, ``dt_ns``, ``order`` and provide ``num_knots``.
    """

    t0_ns: int
    dt_ns: int
    order: int

    @property
    def num_segments(self) -> int:
        return self.num_knots - self.order + 1

    @property
    def t_min_ns(self) -> int:
        return self.t0_ns

    @property
    def t_max_ns(self) -> int:
        """Exclusive end of the valid range."""
        return self.t0_ns + self.num_segments * self.dt_ns

    @property
    def dt_s(self) -> float:
        return self.dt_ns * 1e-9

    def knot_times_ns(self, device=None) -> torch.Tensor:
        """(n,) int64 time at which each knot's (non-cumulative) basis function peaks: t0 + (i - (k-2)/2) dt
        (on ``device``, None: the CPU)."""
        i = torch.arange(self.num_knots, dtype=torch.int64, device=device)
        return self.t0_ns + ((2 * i - (self.order - 2)) * self.dt_ns) // 2
