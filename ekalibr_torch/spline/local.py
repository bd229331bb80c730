"""Pure functions that evaluate a spline segment from its k local knots (for Jacobians of residuals).

These are the building blocks of residual blocks: a residual of one query depends on the k knots of its
segment only, so its Jacobian is a small dense (m, k*p) block obtained with ``torch.func.jacfwd`` over
these functions (vmapped over queries). They compute exactly what :class:`SO3Spline` / :class:`RnSpline`
compute (tested against them).
"""
from __future__ import annotations

import torch

from ekalibr_torch.lie import quat_conjugate, quat_log, quat_multiply, quat_to_matrix
from ekalibr_torch.spline._kernels import _qexp_parts, _rotate_inv
from ekalibr_torch.spline.basis import horner, poly_coeffs

Tensor = torch.Tensor


def so3_local_evaluate(q_local: Tensor, u: Tensor, dt_s: float, derivatives: int = 1):
    """Evaluate R_w_b, omega_b, alpha_b from k local knot quaternions.

    Args:
        q_local: (..., k, 4) unit (w, x, y, z) knot quaternions of the segment (knots s..s+k-1).
        u: (...) position in the segment, [0, 1).
        dt_s: knot spacing in seconds. derivatives: 0, 1 or 2.
    Returns:
        (R (..., 3, 3), omega_b (..., 3) or None, alpha_b (..., 3) or None)
    """
    order = q_local.shape[-2]
    coefs = [poly_coeffs(order, n, float(dt_s), True) for n in range(derivatives + 1)]
    d = quat_log(quat_multiply(quat_conjugate(q_local[..., :-1, :]), q_local[..., 1:, :]))  # (..., k-1, 3)
    q = q_local[..., 0, :]
    eps = float(torch.finfo(q_local.dtype).eps)
    w = a = None
    for j in range(1, order):
        dj = d[..., j - 1, :]
        lam = horner(coefs[0][j], u)[..., None]
        e = torch.stack(_qexp_parts(*(lam * dj).unbind(-1), eps), dim=-1)
        q = quat_multiply(q, e)
        if derivatives >= 1:
            v = horner(coefs[1][j], u)[..., None] * dj
            if w is None:
                w = v
                if derivatives >= 2:
                    a = horner(coefs[2][j], u)[..., None] * dj
            else:
                w = torch.stack(_rotate_inv(*e.unbind(-1), *w.unbind(-1)), dim=-1) + v
                if derivatives >= 2:
                    b = torch.stack(_rotate_inv(*e.unbind(-1), *a.unbind(-1)), dim=-1)
                    a = b + horner(coefs[2][j], u)[..., None] * dj + torch.linalg.cross(w, v, dim=-1)
    return quat_to_matrix(q), w, a


def rn_local_weights(u: Tensor, order: int, dt_s: float, derivative: int = 0) -> Tensor:
    """(..., k) weights of the k local knots for the given time derivative at positions u."""
    coefs = poly_coeffs(order, derivative, float(dt_s), False)
    return torch.stack([horner(coefs[j], u) for j in range(order)], dim=-1)
