"""Differentiable linear-algebra pieces of the alignments: block-tridiagonal Schur elimination and
conditioning/observability reports.

The per-pose (or per-block) velocities of the alignments are coupled only to their neighbours along a
chain (pairs (i, i + step) of one camera connect chain positions l and l + 1), so H_vv is block-diagonal
over chains and block-tridiagonal (3x3 blocks) along each chain. ``schur_reduce`` eliminates them with a
block LDL^T (Thomas) sweep vectorised over chains: O(L) small solves, plain torch ops (autograd works).
"""
from __future__ import annotations

import torch

Tensor = torch.Tensor


def block_tridiag_solve(d: Tensor, u: Tensor, rhs: Tensor) -> Tensor:
    """Solve H Z = rhs for SPD block-tridiagonal H, batched over chains.

    Args:
        d: (C, L, b, b) diagonal blocks H[l, l]. u: (C, L-1, b, b) upper blocks H[l, l+1] (H[l+1, l] = u^T).
        rhs: (C, L, b, r).
    Returns:
        Z (C, L, b, r).
    """
    n_l = d.shape[1]
    dp = [d[:, 0]]
    y = [rhs[:, 0]]
    for l in range(1, n_l):
        ut = u[:, l - 1].transpose(-1, -2)
        x = torch.linalg.solve(dp[-1], torch.cat([u[:, l - 1], y[-1]], dim=-1))
        b = d.shape[-1]
        dp.append(d[:, l] - ut @ x[..., :b])
        y.append(rhs[:, l] - ut @ x[..., b:])
    z = [None] * n_l
    z[-1] = torch.linalg.solve(dp[-1], y[-1])
    for l in range(n_l - 2, -1, -1):
        z[l] = torch.linalg.solve(dp[l], y[l] - u[:, l] @ z[l + 1])
    return torch.stack(z, dim=1)


def schur_reduce(d: Tensor, u: Tensor, h_vx: Tensor, g_v: Tensor, h_xx: Tensor, g_x: Tensor):
    """Eliminate chain velocities from min |J_v v + J_x x + k|^2 given its normal-equation blocks.

    Args:
        d, u: H_vv blocks as in :func:`block_tridiag_solve` ((C, L, 3, 3), (C, L-1, 3, 3)).
        h_vx: (C, L, 3, nx) = J_v^T J_x. g_v: (C, L, 3) = J_v^T k. h_xx: (nx, nx). g_x: (nx,).
    Returns:
        (S (nx, nx), rhs (nx,), z (C, L, 3, nx + 1)) with S x = rhs the reduced normal equations and
        v = -(z[..., nx] + z[..., :nx] x) the eliminated velocities.
    """
    nx = h_xx.shape[0]
    z = block_tridiag_solve(d, u, torch.cat([h_vx, g_v[..., None]], dim=-1))
    hv = h_vx.reshape(-1, nx)
    zf = z.reshape(-1, nx + 1)
    s = h_xx - hv.T @ zf[:, :nx]
    rhs = -(g_x - hv.T @ zf[:, nx])
    return 0.5 * (s + s.T), rhs, z


def tangent_basis(n: Tensor) -> Tensor:
    """(3, 2) orthonormal basis of the plane orthogonal to the unit vector n (differentiable)."""
    # the axis of n's smallest component, as a one-hot written without .item() (vmap-safe)
    ref = (torch.arange(3, device=n.device) == torch.argmin(n.detach().abs())).to(n.dtype)
    b1 = torch.linalg.cross(n, ref)
    b1 = b1 / b1.norm()
    b2 = torch.linalg.cross(n, b1)
    return torch.stack([b1, b2], dim=-1)


def solve_with_gravity_norm(s: Tensor, rhs: Tensor, g_norm: float, iterations: int = 5):
    """min x^T S x - 2 rhs^T x subject to |g| = g_norm, with g = x[-3:] (gravity on the sphere, 2 DoF).

    Starts from the unconstrained solution's direction and iterates g = g_norm * normalize(g0 + B delta)
    (B a tangent basis at g0), re-solving the reduced normal equations each time (plain torch ops).
    Returns (x (nx,), S_tangent (nx-1, nx-1): the normal matrix in the tangent parameterisation).
    """
    nx = s.shape[0]
    nr = nx - 3
    x = torch.linalg.solve(s, rhs)
    g0 = x[nr:]
    g0 = g_norm * g0 / g0.norm()
    s_t = s
    for _ in range(iterations):
        bmat = tangent_basis(g0 / g0.norm())
        s_rr, s_rg, s_gg = s[:nr, :nr], s[:nr, nr:], s[nr:, nr:]
        s_t = torch.cat([torch.cat([s_rr, s_rg @ bmat], 1), torch.cat([bmat.T @ s_rg.T, bmat.T @ s_gg @ bmat], 1)], 0)
        r_t = torch.cat([rhs[:nr] - s_rg @ g0, bmat.T @ (rhs[nr:] - s_gg @ g0)])
        y = torch.linalg.solve(s_t, r_t)
        g_new = g0 + bmat @ y[nr:]
        g0 = g_norm * g_new / g_new.norm()
        x = torch.cat([y[:nr], g0])
    return x, s_t


def conditioning(s: Tensor) -> dict:
    """Eigen-analysis of a (whitened) normal matrix: singular values of the whitened Jacobian, condition
    number, and the predicted standard deviation of every unknown (sqrt(diag(S^-1)))."""
    with torch.no_grad():
        lam, vec = torch.linalg.eigh(s.detach())
        lam_c = lam.clamp_min(0)
        sv = lam_c.sqrt().flip(0)
        cond = float(sv[0] / sv[-1]) if float(sv[-1]) > 0 else float("inf")
        inv_diag = (vec ** 2 / torch.where(lam > 0, lam, torch.full_like(lam, float("nan")))).sum(-1)
        std = torch.where(torch.isfinite(inv_diag), inv_diag.clamp_min(0).sqrt(), torch.full_like(inv_diag, float("inf")))
    return {"singular_values": sv.tolist(), "condition_number": cond, "std": std.tolist(),
            "weakest_direction": vec[:, 0].tolist(), "eigenvalues": lam.tolist()}
