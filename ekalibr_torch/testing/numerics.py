"""Central-difference Jacobians (Euclidean and on SO(3)) and rotation samplers including singular points."""
from __future__ import annotations

from typing import Callable, Sequence

import torch

from ekalibr_torch.lie import so3_exp, so3_log

Tensor = torch.Tensor


def central_difference(fn: Callable[[Tensor], Tensor | float], x: Tensor, eps: float | Tensor = 1e-6, *,
                       indices: Sequence[int] | None = None, rowwise: bool = False) -> Tensor:
    """d fn / d x by central differences, (fn(x + h e_i) - fn(x - h e_i)) / 2h: truncation error O(h^2).

    The one finite-difference helper of the project's tests (and users' tests): it calls only ``fn``, so it is
    an independent reference for analytic, autograd or implicit gradients.

    Args:
        fn: any function of x returning a tensor of shape S (or a Python float: S = ()). It is called as it
            is; wrap the call in ``torch.no_grad()`` where the graph is not wanted.
        x: the point, any shape; its entries are perturbed one at a time in flat (row-major) order.
        eps: the step h, a float or a tensor of x's shape (one step per entry, e.g. relative steps).
        indices: flat entries of x to differentiate along (default: all), e.g. a random subset when every
            evaluation of fn is a whole solve.
        rowwise: x is (..., n) and fn treats its rows independently (fn(x)[b] depends on x[b] only): entry i
            of every row is perturbed at once (n pairs of calls instead of x.numel()).

    Returns:
        (*S, k) with k = len(indices) or x.numel(); with rowwise, (*S, n), S starting with x's batch dims.
    """
    x = x.detach()
    steps = torch.as_tensor(eps, dtype=x.dtype, device=x.device)
    if rowwise:
        n = x.shape[-1]
        steps = steps.expand(x.shape)
        picks = range(n) if indices is None else indices
        unit = torch.eye(n, dtype=x.dtype, device=x.device)
    else:
        n = x.numel()
        steps = steps.expand(x.shape).reshape(-1)
        picks = range(n) if indices is None else indices
        unit = None
    cols = []
    for i in picks:
        if rowwise:
            e = unit[i] * steps
            h = steps[..., i]
        else:
            e = torch.zeros(n, dtype=x.dtype, device=x.device)
            e[i] = steps[i]
            e = e.reshape(x.shape)
            h = steps[i]
        diff = _as_tensor(fn(x + e), x) - _as_tensor(fn(x - e), x)
        if rowwise:  # one step per row: broadcast it over the output's trailing dims
            h = h.reshape(h.shape + (1,) * (diff.dim() - h.dim()))
        cols.append(diff / (2 * h))
    return torch.stack(cols, dim=-1)


def _as_tensor(v: Tensor | float, like: Tensor) -> Tensor:
    return v if isinstance(v, Tensor) else torch.tensor(float(v), dtype=like.dtype, device=like.device)


def central_difference_so3(fn: Callable[[Tensor], Tensor], r: Tensor, eps: float = 1e-6,
                           side: str = "right") -> Tensor:
    """Jacobian of fn at rotation r w.r.t. a tangent perturbation: r Exp(d) (right) or Exp(d) r (left).

    r (3, 3); fn(rotation) -> any shape S; returns (*S, 3).
    """
    r = r.detach()

    def perturbed(d: Tensor) -> Tensor:
        dr = so3_exp(d)
        return fn(r @ dr if side == "right" else dr @ r)

    return central_difference(perturbed, torch.zeros(3, dtype=r.dtype, device=r.device), eps)


def sample_rotvecs(n: int, dtype=torch.float64, generator: torch.Generator | None = None,
                   include_singular: bool = True) -> Tensor:
    """(n, 3) rotation vectors: uniform directions, angles in [0, pi], plus the hard cases when asked:
    exactly zero, 1e-8 rad, 1e-4 rad, pi - 1e-6, pi - 1e-9 and exactly pi (only if n is large enough)."""
    d = torch.randn(n, 3, dtype=dtype, generator=generator)
    d = d / d.norm(dim=-1, keepdim=True)
    ang = torch.rand(n, dtype=dtype, generator=generator) * torch.pi
    if include_singular:
        special = torch.tensor([0.0, 1e-8, 1e-4, torch.pi - 1e-6, torch.pi - 1e-9, torch.pi], dtype=dtype)
        m = min(n, special.numel())
        ang[:m] = special[:m]
    return d * ang[:, None]


def random_rotations(n: int, dtype=torch.float64, generator: torch.Generator | None = None) -> Tensor:
    """(n, 3, 3) uniformly distributed rotations (normalised Gaussian quaternions)."""
    from ekalibr_torch.lie import quat_to_matrix

    q = torch.randn(n, 4, dtype=dtype, generator=generator)
    return quat_to_matrix(q / q.norm(dim=-1, keepdim=True))


def rotation_angle_error(r_a: Tensor, r_b: Tensor) -> Tensor:
    """Angle of R_a^T R_b in radians, (...)."""
    return so3_log(r_a.transpose(-1, -2) @ r_b).norm(dim=-1)
