"""Small private copies of the uniform-spline time mapping and polynomial basis helpers.

Kept here (instead of importing the private kernels of ``ekalibr_torch.spline``) so the solver only depends
on the public spline API; the formulas are the same (CTraj/Basalt layout, pipeline.md §4).
"""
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
    """(s int64, u float) with t + offset = t0 + (s + u) dt; t int64 ns or float seconds."""
    if t.dtype == torch.int64:
        rel = t - int(t0_ns)
        s0 = torch.div(rel, dt_ns, rounding_mode="floor")
        x = (rel - s0 * dt_ns).to(dtype) * (1.0 / dt_ns)
    else:
        xf = (t.to(dtype) - t0_ns * 1e-9) * (1e9 / dt_ns)
        s0f = torch.floor(xf)
        s0 = s0f.to(torch.int64)
        x = xf - s0f
    if offset is not None:
        x = x + offset * (1e9 / dt_ns)
    fl = torch.floor(x)
    return s0 + fl.to(torch.int64), x - fl
