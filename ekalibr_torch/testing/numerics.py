"""Central-difference Jacobians (Euclidean and on SO(3)) and rotation samplers including singular points."""
from __future__ import annotations

from typing import Callable

import torch

from ekalibr_torch.lie import so3_exp, so3_log

Tensor = torch.Tensor


def central_difference(fn: Callable[[Tensor], Tensor], x: Tensor, eps: float = 1e-6) -> Tensor:
    """d fn / d x by central differences. x (n,), fn(x) any shape S; returns (*S, n)."""
    x = x.detach()
    cols = []
    for i in range(x.numel()):
        e = torch.zeros_like(x).reshape(-1)
        e[i] = eps
        e = e.reshape(x.shape)
        cols.append((fn(x + e) - fn(x - e)) / (2 * eps))
    return torch.stack(cols, dim=-1)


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
