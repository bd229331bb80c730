"""Analytic Jacobians of local cumulative-spline evaluations w.r.t. right perturbations of the knots.

For a query in segment s with knots R_s..R_{s+k-1}, each perturbed on the right, R_i <- R_i Exp(delta_i),
the spline value is perturbed on the right, R(t) <- R(t) Exp(J_R delta), and the body angular velocity
and acceleration change by J_omega delta and J_alpha delta. Derivation (Sommer et al. 2020, "Efficient
derivative computation for cumulative B-splines on Lie groups", CVPR, written as forward sensitivities):

    R(t) = R_s A_1 ... A_{k-1},  A_j = Exp(lam_j d_j),  d_j = Log(D_j),  D_j = R_{s+j-1}^T R_{s+j}
    d_j  <- d_j + Jr^-1(d_j) (delta_j - D_j^T delta_{j-1})                      (first order)
    A_j  <- A_j Exp(lam_j Jr(lam_j d_j) dd_j)
    P_j  = A_{j+1} ... A_{k-1} (P_{k-1} = I):  dR = R Exp(P_0^T delta_0 + sum_j P_j^T lam_j Jr(lam_j d_j) dd_j)
    omega_j = A_j^T omega_{j-1} + dlam_j d_j,                 alpha_j = A_j^T alpha_{j-1} + ddlam_j d_j
                                                                        + omega_j x (dlam_j d_j)
The sensitivities of omega/alpha to d_m start at step m and are propagated through the later steps
(S_omega <- A^T S_omega, S_alpha <- A^T S_alpha - hat(dlam d) S_omega). Everything is batched over
queries in structure-of-arrays layout (no Python loop over queries); the values equal
:func:`ekalibr_torch.spline.so3_local_evaluate` (tested against it and against ``torch.func.jacfwd``).

The solver's analytic costs (``ekalibr_torch.optim``) are built on these; the R^n counterpart is
:func:`ekalibr_torch.spline.rn_local_weights`.
"""
from __future__ import annotations

from typing import NamedTuple

import torch

from ekalibr_torch.lie import _soa as soa
from ekalibr_torch.spline.basis import horner, poly_coeffs

Tensor = torch.Tensor


class SO3LocalJacobians(NamedTuple):
    """Local SO(3) spline evaluation with Jacobians (N queries, k knots).

    R: (N, 3, 3) R_w_b. omega: (N, 3) body angular velocity or None. alpha: (N, 3) body angular
    acceleration or None. J_R: (N, k, 3, 3) d eps / d delta_i where R <- R Exp(eps). J_omega, J_alpha:
    (N, k, 3, 3) or None.
    """

    R: Tensor
    omega: Tensor | None
    alpha: Tensor | None
    J_R: Tensor
    J_omega: Tensor | None
    J_alpha: Tensor | None


def so3_pair_table(q_knots: Tensor):
    """Per consecutive-knot-pair quantities (computed once per linearisation, gathered per residual).

    Args: q_knots (n, 4) unit quaternions. Returns (d (3, n-1) = Log(R_i^T R_{i+1}), Jr^-1(d) (3, 3, n-1),
    D^T (3, 3, n-1)).
    """
    q = q_knots.T
    dq = soa.qmul(soa.qconj(q[:, :-1]), q[:, 1:])
    d = soa.qlog(dq)
    return d, soa.right_jacobian_inv(d), soa.tr(soa.qmat(dq))


def gather_pairs(table, s: Tensor, k: int):
    """Gather the k-1 pair quantities of segments s (N,): each (..., k-1, N)."""
    idx = s[None, :] + torch.arange(k - 1, device=s.device)[:, None]
    return tuple(x[..., idx] for x in table)


def so3_alpha_rate_soa(q: Tensor, u: Tensor, dt_s: float) -> Tensor:
    """d alpha_b / d t (3, N) [rad/s^3] of the local SO(3) spline (q (4, k, N) knots, u (N,)), analytic.

    With A_j = Exp(lam_j d_j) (d A_j / dt = A_j hat(v_j), v_j = lam_j^(1) d_j), the recursions of
    :func:`so3_local_soa`, w_j = A_j^T w_{j-1} + v_j and a_j = A_j^T a_{j-1} + lam_j^(2) d_j + w_j x v_j,
    differentiate to g_j = A_j^T g_{j-1} - v_j x (A_j^T a_{j-1}) + lam_j^(3) d_j + a_j x v_j + w_j x lam_j^(2) d_j
    (replaces a forward-mode jvp through the whole evaluation; checked against it in the tests).
    """
    k = q.shape[1]
    dq = soa.qmul(soa.qconj(q[:, :-1]), q[:, 1:])
    d = soa.qlog(dq)  # (3, k-1, N)
    lam = [torch.stack([horner(poly_coeffs(k, o, float(dt_s), True)[j], u) for j in range(1, k)]) for o in range(4)]
    a_mat, _ = soa.exp_and_jacobians(lam[0] * d, want_jr=False)
    w = al = g = None
    for j in range(k - 1):
        v, dd, ddd = lam[1][j] * d[:, j], lam[2][j] * d[:, j], lam[3][j] * d[:, j]
        if w is None:
            w, al, g = v, dd, ddd
            continue
        at = soa.tr(a_mat[:, :, j])
        at_al = soa.mv(at, al)
        w = soa.mv(at, w) + v
        al_new = at_al + dd + soa.cross(w, v)
        g = soa.mv(at, g) - soa.cross(v, at_al) + ddd + soa.cross(al_new, v) + soa.cross(w, dd)
        al = al_new
    return g


def so3_local_soa(q: Tensor, u: Tensor, dt_s: float, derivatives: int = 1, jacobians: bool = True,
                  pairs=None, need_rotation: bool = True):
    """Structure-of-arrays core of :func:`so3_local_jacobians`.

    Args: q (4, k, N) unit quaternions (w first) of the k active knots; u (N,). pairs: optional
    (d, Jr^-1(d), D^T) of the k-1 knot pairs, each (..., k-1, N) (see :func:`so3_pair_table`).
    need_rotation: False skips R and J_R (returned as None), e.g. for gyro residuals.
    Returns: (R (3, 3, N), omega (3, N) | None, alpha (3, N) | None, J_R, J_omega, J_alpha), each J
    (3, 3, k, N) (row: output component, column: knot tangent component) or None.
    """
    k = q.shape[1]
    coefs = [poly_coeffs(k, d, float(dt_s), True) for d in range(max(derivatives, 0) + 1)]
    if pairs is None:
        dq = soa.qmul(soa.qconj(q[:, :-1]), q[:, 1:])  # (4, k-1, N)
        d = soa.qlog(dq)  # (3, k-1, N)
        jinv = dmt = None
    else:
        d, jinv, dmt = pairs
    lam = torch.stack([horner(coefs[0][j], u) for j in range(1, k)])  # (k-1, N)
    ld = lam * d
    a_mat, jr = soa.exp_and_jacobians(ld, want_jr=jacobians)  # (3, 3, k-1, N)
    p_list = [None] * k
    rot = None
    if need_rotation:
        for j in range(k - 1, 0, -1):
            p_list[j - 1] = a_mat[:, :, j - 1] if p_list[j] is None else soa.mm(a_mat[:, :, j - 1], p_list[j])
        rot = soa.mm(soa.qmat(q[:, 0]), p_list[0])
    omega = alpha = None
    w_pre, a_pre, w_post = [], [], []
    if derivatives >= 1:
        dlam = torch.stack([horner(coefs[1][j], u) for j in range(1, k)])
        v = dlam * d  # (3, k-1, N)
        ddlam = torch.stack([horner(coefs[2][j], u) for j in range(1, k)]) if derivatives >= 2 else None
        w = al = None
        for j in range(k - 1):
            at = soa.tr(a_mat[:, :, j])
            w_pre.append(w)
            a_pre.append(al)
            if w is None:
                w = v[:, j]
                al = ddlam[j] * d[:, j] if derivatives >= 2 else None
            else:
                w = soa.mv(at, w) + v[:, j]
                if derivatives >= 2:
                    al = soa.mv(at, al) + ddlam[j] * d[:, j] + soa.cross(w, v[:, j])
            w_post.append(w)
        omega = w
        alpha = al if derivatives >= 2 else None
    if not jacobians:
        return rot, omega, alpha, None, None, None
    if jinv is None:
        jinv = soa.right_jacobian_inv(d)  # (3, 3, k-1, N)
        dmt = soa.tr(soa.qmat(dq))  # D_j^T
    eye = soa.eye_like(d[:, 0])
    jrd = []
    if need_rotation:
        # d eps / d d_m = lam_m P_m^T Jr_m (m = 1..k-1; P_{k-1} = I)
        for m in range(1, k):
            lj = lam[m - 1] * jr[:, :, m - 1]
            jrd.append(lj if p_list[m] is None else soa.mm(soa.tr(p_list[m]), lj))
    jw_d, ja_d = [], []
    if derivatives >= 1:
        for m in range(k - 1):
            at = soa.tr(a_mat[:, :, m])
            lj = lam[m] * jr[:, :, m]
            s_w = dlam[m] * eye
            if w_pre[m] is not None:
                s_w = s_w + soa.mm(soa.hat(soa.mv(at, w_pre[m])), lj)
            s_a = None
            if derivatives >= 2:
                s_a = ddlam[m] * eye - soa.mm(soa.hat(v[:, m]), s_w) + dlam[m] * soa.hat(w_post[m])
                if a_pre[m] is not None:
                    s_a = s_a + soa.mm(soa.hat(soa.mv(at, a_pre[m])), lj)
            for qq in range(m + 1, k - 1):
                aqt = soa.tr(a_mat[:, :, qq])
                s_w = soa.mm(aqt, s_w)
                if derivatives >= 2:
                    s_a = soa.mm(aqt, s_a) - soa.mm(soa.hat(v[:, qq]), s_w)
            jw_d.append(s_w)
            ja_d.append(s_a)

    def chain(jd: list, extra0: Tensor | None) -> Tensor:
        # d(.)/d delta_i = jd_i Jinv_i - jd_{i+1} Jinv_{i+1} D_{i+1}^T  (+ extra for i = 0)
        a = [soa.mm(jd[m], jinv[:, :, m]) for m in range(k - 1)]
        out = []
        for i in range(k):
            t = a[i - 1] if i >= 1 else None
            if i <= k - 2:
                b = soa.mm(a[i], dmt[:, :, i])
                t = -b if t is None else t - b
            if i == 0 and extra0 is not None:
                t = t + extra0
            out.append(t)
        return torch.stack(out, dim=2)

    j_r = chain(jrd, soa.tr(p_list[0])) if need_rotation else None
    j_w = chain(jw_d, None) if derivatives >= 1 else None
    j_a = chain(ja_d, None) if derivatives >= 2 else None
    return rot, omega, alpha, j_r, j_w, j_a


def so3_local_jacobians(q_local: Tensor, u: Tensor, dt_s: float, derivatives: int = 1,
                        jacobians: bool = True) -> SO3LocalJacobians:
    """Evaluate a cumulative SO(3) B-spline segment and its knot Jacobians (right perturbations).

    Args:
        q_local: (N, k, 4) unit (w, x, y, z) quaternions of the k active knots (s..s+k-1).
        u: (N,) position inside the segment, [0, 1).
        dt_s: knot spacing in seconds.
        derivatives: 0 (rotation only), 1 (+ omega) or 2 (+ alpha).
        jacobians: False skips the Jacobians (the J_* fields are None).
    Returns:
        :class:`SO3LocalJacobians` (N-major layout; the solver uses the SoA core directly).
    """
    rot, w, a, jr, jw, ja = so3_local_soa(q_local.permute(2, 1, 0), u, dt_s, derivatives, jacobians)

    def jm(j):
        return None if j is None else j.permute(3, 2, 0, 1)

    return SO3LocalJacobians(rot.permute(2, 0, 1), None if w is None else w.T, None if a is None else a.T,
                             jm(jr), jm(jw), jm(ja))
