"""Quadrature weights for integrating sampled IMU quantities over arbitrary intervals [a, b].

Both integrals the alignments need are linear in the samples f(t_n):

    single:  int_a^b f(t) dt                    = sum_n w0_n f(t_n)
    double:  int_a^b int_a^s f(t) dt ds          = int_a^b (b - t) f(t) dt = sum_n w1_n f(t_n)

so the weights are computed once from the sample times and the interval, and the integrals are a gather
and a weighted sum (differentiable w.r.t. the samples and everything the integrand depends on).

Methods (the interpolant of the samples that is integrated exactly, by 3-point Gauss-Legendre per
sample interval, including the partial intervals at both ends -- eKalibr uses only the samples strictly
inside (a, b) and drops the end pieces, quirk 10):
    "trapezoid": piecewise-linear interpolation (eKalibr's rule, O(h^2)).
    "cubic":     piecewise-cubic Lagrange interpolation through the 4 samples around each interval
                 (O(h^4)); the default (measured more accurate: docs/alignment.md).
"""
from __future__ import annotations

from typing import Literal

import numpy as np
import torch

from ekalibr_torch.errors import InvalidValueError, OutOfRangeError

Tensor = torch.Tensor
Quadrature = Literal["trapezoid", "cubic"]

_GL_X = np.array([-np.sqrt(3.0 / 5.0), 0.0, np.sqrt(3.0 / 5.0)])
_GL_W = np.array([5.0 / 9.0, 8.0 / 9.0, 5.0 / 9.0])


def quadrature_weights(t: Tensor, a: Tensor, b: Tensor, method: Quadrature = "cubic"):
    """Weights of the single and double integral over [a_k, b_k] of a function sampled at t.

    Args:
        t: (S,) sorted sample times [s] (float64). a, b: (K,) interval ends [s], t_0 <= a < b <= t_{S-1}.
        method: "trapezoid" or "cubic".
    Returns:
        (idx (K, L) int64 sample indices, w0 (K, L), w1 (K, L)): int f ~ sum_l w0[k, l] f[idx[k, l]] and
        int (b - t) f ~ sum_l w1[k, l] f[idx[k, l]] (padding entries have weight 0).
    """
    if method not in ("trapezoid", "cubic"):
        raise InvalidValueError(f"quadrature_weights: method must be 'trapezoid' or 'cubic', got {method!r}")
    t = t.detach().to(torch.float64)
    a = a.detach().to(torch.float64)
    b = b.detach().to(torch.float64)
    s_n = t.shape[0]
    npts = 2 if method == "trapezoid" else 4
    if s_n < npts:
        raise InvalidValueError(f"quadrature_weights: need at least {npts} samples, got {s_n}")
    if a.numel() and (float(a.min()) < float(t[0]) - 1e-12 or float(b.max()) > float(t[-1]) + 1e-12):
        raise OutOfRangeError(f"quadrature_weights: intervals [{float(a.min()):.6f}, {float(b.max()):.6f}] s exceed the "
                              f"samples' span [{float(t[0]):.6f}, {float(t[-1]):.6f}] s")
    j_lo = (torch.searchsorted(t, a, right=True) - 1).clamp(0, s_n - 2)
    j_hi = (torch.searchsorted(t, b, right=False) - 1).clamp(0, s_n - 2)
    n_int = int((j_hi - j_lo).max()) + 1 if a.numel() else 1
    big_l = min(n_int + 4, s_n)
    base = (j_lo - 2).clamp(0, s_n - big_l)
    j = j_lo[:, None] + torch.arange(n_int, device=t.device)[None, :]  # (K, n_int) interval index
    live = j <= j_hi[:, None]
    j = j.clamp(max=s_n - 2)
    lo = torch.maximum(a[:, None], t[j])
    hi = torch.minimum(b[:, None], t[j + 1])
    half = ((hi - lo) * 0.5).clamp_min(0) * live
    mid = (hi + lo) * 0.5
    if method == "trapezoid":
        n0 = j
    else:
        n0 = (j - 1).clamp(0, s_n - 4)
    nodes = n0[..., None] + torch.arange(npts, device=t.device)  # (K, n_int, npts)
    tn = t[nodes]
    w0 = torch.zeros(a.shape[0], big_l, dtype=torch.float64, device=t.device)
    w1 = torch.zeros_like(w0)
    for gx, gw in zip(_GL_X, _GL_W):
        x = mid + half * gx  # (K, n_int)
        # Lagrange basis of the npts nodes at x
        ell = []
        for m in range(npts):
            num = torch.ones_like(x)
            for q in range(npts):
                if q != m:
                    num = num * (x - tn[..., q]) / (tn[..., m] - tn[..., q])
            ell.append(num)
        ell = torch.stack(ell, dim=-1)  # (K, n_int, npts)
        c0 = (gw * half)[..., None] * ell
        c1 = c0 * (b[:, None, None] - x[..., None])
        local = nodes - base[:, None, None]
        w0.scatter_add_(1, local.reshape(a.shape[0], -1), c0.reshape(a.shape[0], -1))
        w1.scatter_add_(1, local.reshape(a.shape[0], -1), c1.reshape(a.shape[0], -1))
    idx = base[:, None] + torch.arange(big_l, device=t.device)[None, :]
    return idx, w0, w1
