"""Uniform-spline time mapping (shared with ``ekalibr_torch.spline``) and the polynomial basis in the
tuple form the solver's SoA kernels use (CTraj/Basalt layout, pipeline.md §4)."""
from __future__ import annotations

from functools import lru_cache
from math import factorial

import numpy as np
import torch

from ekalibr_torch.spline import blending_matrix, cumulative_blending_matrix


@lru_cache(maxsize=None)
def poly_coeffs(order: int, n: int, dt_s: float, cumulative: bool) -> tuple:
    """coef[j][i]: the weight of local knot j for the n-th time derivative is sum_i coef[j][i] u^i."""
    m = cumulative_blending_matrix(order) if cumulative else blending_matrix(order)
    d = np.zeros((order, order))
    for i in range(n, order):
        d[i - n, i] = factorial(i) / factorial(i - n)
    mm = d @ m / dt_s ** n
    return tuple(tuple(float(mm[i, j]) for i in range(order)) for j in range(order))


def horner(c, u: torch.Tensor) -> torch.Tensor:
    last = len(c) - 1
    while last > 0 and c[last] == 0.0:
        last -= 1
    acc = torch.full_like(u, c[last])
    for i in range(last - 1, -1, -1):
        acc = acc * u + c[i]
    return acc


def map_time(t: torch.Tensor, t0_ns: int, offset, dt_ns: int, dtype):
    """(s int64, u float) with t + offset = t0 + (s + u) dt; t int64 ns or float seconds (the spline's mapping)."""
    from ekalibr_torch.spline._kernels import _map_time

    return _map_time(t, torch.tensor(int(t0_ns), dtype=torch.int64, device=t.device), offset, int(dt_ns), dtype)
