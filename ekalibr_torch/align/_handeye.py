"""Quaternion hand-eye rotation solve (pipeline §5.3) as a differentiable layer.

For pose pairs with relative rotations q_b (reference IMU, from the spline) and q_c (camera, from the
board poses), R_br_c R_c_rel = R_b_rel R_br_c, i.e. q_b (x) x = x (x) q_c with x = q_br_c. Each pair gives
the 4x4 block w (L(q_b) - R(q_c)); x is the right singular vector of the stacked blocks with the smallest
singular value, computed as the eigenvector of the smallest eigenvalue of M = sum_p w_p^2 B_p^T B_p.

The eigenvector is differentiated with a custom autograd.Function (``smallest_eigenvector``): plain
``torch.linalg.eigh`` backward divides by *every* eigenvalue gap, and the three large eigenvalues of M are
nearly equal for well-excited (isotropic) motion, which makes its gradient NaN/huge even though the
smallest eigenvector only depends on the gaps to the smallest eigenvalue.
"""
from __future__ import annotations

import torch

from ekalibr_torch.errors import ShapeError, UnobservableError
from ekalibr_torch.lie import matrix_to_quat, quat_log, quat_multiply, quat_conjugate, quat_to_matrix

Tensor = torch.Tensor


def quat_left_matrix(q: Tensor) -> Tensor:
    """L(q) with q (x) p = L(q) p, (w, x, y, z). (..., 4) -> (..., 4, 4)."""
    w, x, y, z = q.unbind(-1)
    return torch.stack([w, -x, -y, -z, x, w, -z, y, y, z, w, -x, z, -y, x, w], dim=-1).reshape(q.shape[:-1] + (4, 4))


def quat_right_matrix(q: Tensor) -> Tensor:
    """R(q) with p (x) q = R(q) p. (..., 4) -> (..., 4, 4)."""
    w, x, y, z = q.unbind(-1)
    return torch.stack([w, -x, -y, -z, x, w, z, -y, y, -z, w, x, z, y, -x, w], dim=-1).reshape(q.shape[:-1] + (4, 4))


class _SmallestEigenvector(torch.autograd.Function):
    """(eigenvalues (n,), v_min (n,)) of a symmetric matrix; backward uses only the gaps to lambda_min."""

    @staticmethod
    def forward(a: Tensor, gradient_eps: float):
        lam, vec = torch.linalg.eigh(a)
        return lam, vec[:, 0], vec

    @staticmethod
    def setup_context(ctx, inputs, output):
        lam, _, vec = output
        ctx.gradient_eps = inputs[1]
        ctx.save_for_backward(lam, vec)
        ctx.mark_non_differentiable(vec)

    @staticmethod
    def backward(ctx, g_lam, g_v, _g_vec):
        lam, vec = ctx.saved_tensors
        v0 = vec[:, 0]
        ga = torch.zeros_like(vec)
        if g_lam is not None:
            ga = ga + (vec * g_lam[None, :]) @ vec.T
        if g_v is not None:
            gaps = lam[1:] - lam[0]
            gaps = torch.where(gaps.abs() < ctx.gradient_eps, torch.full_like(gaps, ctx.gradient_eps), gaps)
            coef = -(vec[:, 1:].T @ g_v) / gaps  # dv0 = sum_i v_i (v_i^T dA v0) / (lam0 - lam_i)
            g = (vec[:, 1:] * coef[None, :]).sum(-1)[:, None] * v0[None, :]
            ga = ga + 0.5 * (g + g.T)
        return ga, None


def smallest_eigenvector(a: Tensor, gradient_eps: float = 1e-12) -> tuple[Tensor, Tensor]:
    """(eigenvalues ascending (n,), unit eigenvector of the smallest one (n,)) of a symmetric (n, n) matrix.

    One matrix only (no leading batch dimension; loop or stack the problems yourself)."""
    if a.ndim != 2 or a.shape[0] != a.shape[1]:
        raise ShapeError(f"smallest_eigenvector: expected one square (n, n) matrix, got {tuple(a.shape)}")
    lam, v, _ = _SmallestEigenvector.apply(a, gradient_eps)
    return lam, v


def _smallest_eigenvector_naive(a: Tensor) -> tuple[Tensor, Tensor]:
    """Reference twin through torch.linalg.eigh's own backward (for tests)."""
    lam, vec = torch.linalg.eigh(a)
    return lam, vec[:, 0]


def solve_handeye_rotation(q_b: Tensor, q_c: Tensor, weights: Tensor | None = None, min_pairs: int = 15,
                           min_sv3: float = 0.25, min_sv_ratio: float = 0.01) -> tuple[Tensor, dict]:
    """Closed-form R_br_c from relative rotations (quaternion hand-eye, pipeline §5.3).

    Args:
        q_b: (P, 4) relative rotations R_b(t_s)^T R_b(t_e) of the reference IMU (w, x, y, z).
        q_c: (P, 4) relative rotations R_c(t_s)^T R_c(t_e) of the camera.
        weights: (P,) per-pair weights (default: eKalibr's 1 / angle difference in degrees if > 1 deg).
        min_pairs, min_sv3: eKalibr's excitation test (>= 15 pairs, third singular value > 0.25).
        min_sv_ratio: additionally sv3 / sv1 must exceed this (a scale-free version of the same test).
    Returns:
        (R_br_c (3, 3), diagnostics {"singular_values" (4, descending), "num_pairs"}). Differentiable.
    Raises:
        UnobservableError: too few pairs or the rotation axes do not span 3-D (e.g. one-axis rotation).
    """
    q_b = q_b * torch.where(q_b[:, :1] < 0, -1.0, 1.0)
    q_c = q_c * torch.where(q_c[:, :1] < 0, -1.0, 1.0)
    n = q_b.shape[0]
    if weights is None:
        with torch.no_grad():
            ang_b = quat_log(q_b).norm(dim=-1)
            ang_c = quat_log(q_c).norm(dim=-1)
            diff = (ang_b - ang_c).abs() * (180.0 / torch.pi)
            weights = torch.where(diff > 1.0, 1.0 / diff, torch.ones_like(diff))
    blocks = weights[:, None, None] * (quat_left_matrix(q_b) - quat_right_matrix(q_c))
    m = torch.einsum("pki,pkj->ij", blocks, blocks)
    lam, x = smallest_eigenvector(m)
    sv = lam.clamp_min(0).sqrt().flip(0)  # singular values of the stacked blocks, descending
    diag = {"singular_values": sv.detach().tolist(), "num_pairs": n}
    if n < min_pairs:
        raise UnobservableError(f"hand-eye rotation: only {n} pose pairs (need >= {min_pairs}): record longer",
                                diag)
    sv3, sv1 = float(sv[2].detach()), float(sv[0].detach())
    if sv3 <= min_sv3 or sv3 <= min_sv_ratio * sv1:
        raise UnobservableError(
            "hand-eye rotation: insufficiently excited motion (the rotation axes of the pose pairs do not span "
            f"3-D, e.g. rotation about one axis only): singular values {[round(v, 4) for v in diag['singular_values']]}, "
            f"need the third > {min_sv3} and > {min_sv_ratio} x the first; rotate about all three axes", diag)
    x = x * torch.where(x[:1] < 0, -1.0, 1.0)
    return quat_to_matrix(x), diag


def relative_quaternions(R_s: Tensor, R_e: Tensor) -> Tensor:
    """(P, 4) quaternions of R_s^T R_e."""
    return matrix_to_quat(R_s.transpose(-1, -2) @ R_e)


def handeye_residuals(R_b_s: Tensor, R_b_e: Tensor, R_c_rel: Tensor, R_br_c: Tensor) -> Tensor:
    """eKalibr's continuous hand-eye residual (factor H): Log([R_b_rel R_br_c]^T R_br_c R_c_rel), (P, 3)."""
    R_b_rel = R_b_s.transpose(-1, -2) @ R_b_e
    lhs = R_b_rel @ R_br_c
    rhs = R_br_c @ R_c_rel
    return quat_log(quat_multiply(quat_conjugate(matrix_to_quat(lhs)), matrix_to_quat(rhs)))
