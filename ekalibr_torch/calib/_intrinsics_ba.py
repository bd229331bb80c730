"""Bundle adjustment of one camera's intrinsics: per-view board poses T_c_w + shared intrinsics/distortion.

Private helper of :mod:`ekalibr_torch.calib.intrinsics`. The problem has the classic "arrow" structure: every
residual touches one 6-DoF pose block and the shared intrinsic block theta = [fx, fy, cx, cy, dist...]
(8 or 9 numbers). The normal equations are solved by eliminating each view's 6x6 pose block (Schur complement),
which leaves an (n_theta x n_theta) reduced system; this is what Ceres' DENSE_SCHUR does for eKalibr.

Residuals go through the library's functional camera cores (``project_radtan`` / ``project_kb4``, kornia
inside); their Jacobians are written out analytically here (checked against autograd in the tests), because
per-point forward-mode AD costs ~100x a projection on CPU.

Pose parametrisation: ``p_c = R_c_w p_w + p_c_w``, perturbed as ``R_c_w <- Exp(dphi) R_c_w``,
``p_c_w <- p_c_w + dp`` (a left, camera-frame perturbation; the tangent is internal to the solver).
Robust loss: Huber on the squared norm s of each 2-vector residual, rho(s) = s (s <= d^2), 2 d sqrt(s) - d^2
otherwise, handled by IRLS (weights rho'(s)); cost = 0.5 sum rho(s), as Ceres.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from ekalibr_torch.lie import hat, so3_exp, so3_log
from ekalibr_torch.optim._sandwich import bartlett_meat as bartlett_meat  # noqa: F401 (shared HAC kernel)
from ekalibr_torch.sensors.camera import _radtan_with_jacobian, project_kb4, project_radtan

Tensor = torch.Tensor

# --------------------------------------------------------------------------------------- projection + jacobians
_KB_SMALL_R = 1e-3  # below this normalised radius the KB4 Jacobian uses its Taylor expansion


def _radtan_jacobians(xy: Tensor, intr: Tensor, dist: Tensor) -> tuple[Tensor, Tensor]:
    """d uv / d xy (M,2,2) and d uv / d [fx, fy, cx, cy, k1, k2, p1, p2, k3] (M,2,9) of the radtan model."""
    x, y = xy.unbind(-1)
    fx, fy = intr[0], intr[1]
    r2 = x * x + y * y
    r4, r6 = r2 * r2, r2 * r2 * r2
    xy_d, j_d = _radtan_with_jacobian(xy, dist)  # distorted point and d xy_d / d xy, shared with the camera model
    xd, yd = xy_d.unbind(-1)
    j_xy = j_d * torch.stack([fx, fy]).reshape(2, 1)
    one, zero = torch.ones_like(x), torch.zeros_like(x)
    row_u = [xd, zero, one, zero, fx * x * r2, fx * x * r4, fx * 2.0 * x * y, fx * (r2 + 2.0 * x * x), fx * x * r6]
    row_v = [zero, yd, zero, one, fy * y * r2, fy * y * r4, fy * (r2 + 2.0 * y * y), fy * 2.0 * x * y, fy * y * r6]
    j_th = torch.stack([torch.stack(row_u, -1), torch.stack(row_v, -1)], -2)
    return j_xy, j_th


def _kb4_jacobians(xy: Tensor, intr: Tensor, dist: Tensor) -> tuple[Tensor, Tensor]:
    """d uv / d xy (M,2,2) and d uv / d [fx, fy, cx, cy, k1, k2, k3, k4] (M,2,8) of the KB4 model."""
    x, y = xy.unbind(-1)
    k1, k2, k3, k4 = dist.unbind(-1)
    fx, fy = intr[0], intr[1]
    r2 = x * x + y * y
    small = r2 < _KB_SMALL_R**2
    r = torch.where(small, torch.ones_like(r2), r2).sqrt()  # safe operand for the divisions by r
    th = torch.atan(r2.sqrt())  # no gradient is taken through this helper, so sqrt(0) is harmless
    t2 = th * th
    poly = 1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))
    th_d = th * poly
    slope = 1.0 + t2 * (3.0 * k1 + t2 * (5.0 * k2 + t2 * (7.0 * k3 + t2 * 9.0 * k4)))
    s = torch.where(small, 1.0 + (k1 - 1.0 / 3.0) * r2, th_d / r)  # x_d = s x
    ds_over_r = torch.where(small, 2.0 * (k1 - 1.0 / 3.0) * torch.ones_like(r2),
                            (slope / (1.0 + r * r) - th_d / r) / (r * r))  # (ds/dr) / r
    xd, yd = s * x, s * y
    j00 = s + ds_over_r * x * x
    j11 = s + ds_over_r * y * y
    j01 = ds_over_r * x * y
    j_xy = torch.stack([fx * j00, fx * j01, fy * j01, fy * j11], -1).reshape(x.shape + (2, 2))
    # d s / d k_i = theta^(2i+1) / r  (-> r^(2i) near the axis)
    base = torch.where(small, 1.0 - r2 / 3.0, th / r)
    dk = [base * t2, base * t2 * t2, base * t2 * t2 * t2, base * t2 * t2 * t2 * t2]
    one, zero = torch.ones_like(x), torch.zeros_like(x)
    row_u = [xd, zero, one, zero] + [fx * d * x for d in dk]
    row_v = [zero, yd, zero, one] + [fy * d * y for d in dk]
    j_th = torch.stack([torch.stack(row_u, -1), torch.stack(row_v, -1)], -2)
    return j_xy, j_th


def project_with_jacobians(kind: str, p_c: Tensor, intr: Tensor, dist: Tensor):
    """Pixels through the library core, plus analytic Jacobians.

    Args:
        kind: "pinhole-radtan" or "pinhole-equi".
        p_c: (M, 3) camera-frame points [m]. intr: (4,) [fx, fy, cx, cy]. dist: (5,) or (4,).

    Returns:
        uv (M, 2), valid (M,) bool, J_pc (M, 2, 3) = d uv / d p_c, J_theta (M, 2, 4 + n_dist).
    """
    core, jac = (project_radtan, _radtan_jacobians) if kind == "pinhole-radtan" else (project_kb4, _kb4_jacobians)
    uv, valid = core(p_c, intr, dist)
    z = torch.where(valid, p_c[:, 2], torch.ones_like(p_c[:, 2]))
    xy = torch.where(valid[:, None], p_c[:, :2] / z[:, None], torch.zeros_like(p_c[:, :2]))
    j_xy, j_th = jac(xy, intr, dist)
    inv_z = 1.0 / z
    zero = torch.zeros_like(z)
    d_xy_d_pc = torch.stack([inv_z, zero, -xy[:, 0] * inv_z, zero, inv_z, -xy[:, 1] * inv_z], -1).reshape(-1, 2, 3)
    return uv, valid, j_xy @ d_xy_d_pc, j_th


# ------------------------------------------------------------------------------------------------- solver
@dataclass
class BAProblem:
    """Observations of the BA in a dense (V views, P board points) layout; ``mask`` marks observed points."""

    kind: str
    points_w: Tensor  # (P, 3) board points [m]
    pixels: Tensor  # (V, P, 2); anything where not observed
    mask: Tensor  # (V, P) bool



@dataclass
class BAState:
    R_c_w: Tensor  # (V, 3, 3)
    p_c_w: Tensor  # (V, 3)
    theta: Tensor  # (4 + n_dist,) [fx, fy, cx, cy, dist...]


@dataclass
class BASummary:
    """Iterations (trial steps, as Ceres counts them), termination reason and the cost after each accepted step."""

    iterations: int = 0
    termination: str = ""
    cost_history: list = field(default_factory=list)
    initial_cost: float = math.nan
    final_cost: float = math.nan


def _huber_weights(s: Tensor, delta: float | None) -> Tensor:
    if delta is None:
        return torch.ones_like(s)
    d2 = delta * delta
    return torch.where(s <= d2, torch.ones_like(s), delta / s.clamp_min(d2).sqrt())


def _huber_rho(s: Tensor, delta: float | None) -> Tensor:
    if delta is None:
        return s
    d2 = delta * delta
    return torch.where(s <= d2, s, 2.0 * delta * s.clamp_min(0).sqrt() - d2)


def residuals(prob: BAProblem, st: BAState, with_jacobians: bool):
    """r = uv - pixels (V,P,2), valid (V,P) (observed and a valid projection); optionally
    J_pose (V,P,2,6) w.r.t. [dphi, dp] and J_theta (V,P,2,n)."""
    intr, dist = st.theta[:4], st.theta[4:]
    Rp = torch.einsum("vij,pj->vpi", st.R_c_w, prob.points_w)
    p_c = Rp + st.p_c_w[:, None, :]
    V, P = prob.mask.shape
    if not with_jacobians:
        core = project_radtan if prob.kind == "pinhole-radtan" else project_kb4
        uv, valid = core(p_c, intr, dist)
        return uv - prob.pixels, valid & prob.mask
    uv, valid, j_pc, j_th = project_with_jacobians(prob.kind, p_c.reshape(-1, 3), intr, dist)
    j_rot = -(j_pc @ hat(Rp.reshape(-1, 3)))
    j_pose = torch.cat([j_rot, j_pc], dim=-1).reshape(V, P, 2, 6)
    return (uv.reshape(V, P, 2) - prob.pixels, valid.reshape(V, P) & prob.mask, j_pose,
            j_th.reshape(V, P, 2, -1))


def evaluate_cost(prob: BAProblem, st: BAState, huber: float | None) -> float:
    """0.5 sum rho(|r|^2) over observed points; an invalid projection of an observed point costs like a
    residual of 10x the Huber threshold (30 px by default), so steps that push points out are rejected."""
    r, valid = residuals(prob, st, with_jacobians=False)
    s = (r * r).sum(-1)
    pen = torch.full_like(s, (10.0 * (huber if huber is not None else 3.0)) ** 2)
    s = torch.where(valid, s, torch.where(prob.mask, pen, torch.zeros_like(s)))
    return float(0.5 * (_huber_rho(s, huber) * prob.mask).sum())


def normal_equations(prob: BAProblem, st: BAState, huber: float | None, free_theta: bool):
    """Blocks of J^T W J and J^T W r: H_pp (V,6,6), H_pt (V,6,n), H_tt (n,n), b_p (V,6), b_t (n,), info."""
    r, valid, j_pose, j_th = residuals(prob, st, with_jacobians=True)
    s = (r * r).sum(-1)
    w = _huber_weights(s, huber) * valid.to(r.dtype)  # (V,P)
    r = torch.where(valid[..., None], r, torch.zeros_like(r))
    wj = w[..., None, None] * j_pose  # (V,P,2,6)
    H_pp = torch.einsum("vpki,vpkj->vij", wj, j_pose)
    b_p = torch.einsum("vpki,vpk->vi", wj, r)
    if free_theta:
        H_pt = torch.einsum("vpki,vpkj->vij", wj, j_th)
        wt = w[..., None, None] * j_th
        n = j_th.shape[-1]
        H_tt = torch.einsum("mki,mkj->ij", wt.reshape(-1, 2, n), j_th.reshape(-1, 2, n))
        b_t = torch.einsum("mki,mk->i", wt.reshape(-1, 2, n), r.reshape(-1, 2))
    else:
        H_pt = H_tt = b_t = None
    info = {"weighted_sq": float((w * s).sum()), "num_valid": int(valid.sum())}
    return H_pp, H_pt, H_tt, b_p, b_t, info


def _spd_solve(A: Tensor, b: Tensor) -> Tensor:
    """Solve A x = b for SPD (batched) A with Jacobi equilibration; least squares if Cholesky fails."""
    d = torch.diagonal(A, dim1=-2, dim2=-1).clamp_min(1e-300).rsqrt()
    As = A * d[..., :, None] * d[..., None, :]
    bs = b * d[..., :, None] if b.ndim == A.ndim else b * d
    L, info = torch.linalg.cholesky_ex(As)
    if bool((info == 0).all()):
        x = torch.cholesky_solve(bs if bs.ndim == A.ndim else bs[..., None], L)
    else:
        x = torch.linalg.lstsq(As, bs if bs.ndim == A.ndim else bs[..., None]).solution
    x = x if b.ndim == A.ndim else x[..., 0]
    return x * d[..., :, None] if b.ndim == A.ndim else x * d


def schur_step(H_pp, H_pt, H_tt, b_p, b_t, lam: float):
    """LM step (delta_pose (V,6), delta_theta (n,) or None) for (H + lam diag(H)) delta = -b."""
    def damp(H):
        dg = torch.diagonal(H, dim1=-2, dim2=-1)
        return H + torch.diag_embed(lam * dg.clamp(min=1e-6, max=1e32))  # Ceres clamps D^T D to [1e-6, 1e32]

    A = damp(H_pp)
    if H_pt is None:
        return -_spd_solve(A, b_p), None
    Ainv_Hpt = _spd_solve(A, H_pt)  # (V,6,n)
    Ainv_bp = _spd_solve(A, b_p)  # (V,6)
    S = damp(H_tt) - (H_pt.transpose(-1, -2) @ Ainv_Hpt).sum(0)
    rhs = b_t - (H_pt.transpose(-1, -2) @ Ainv_bp[:, :, None])[..., 0].sum(0)
    S = 0.5 * (S + S.T)
    d_theta = -_spd_solve(S, rhs)
    d_pose = -(Ainv_bp + (Ainv_Hpt @ d_theta[:, None])[..., 0])
    return d_pose, d_theta


def reduced_information(H_pp, H_pt, H_tt) -> Tensor:
    """Schur complement S = H_tt - sum_v H_pt^T H_pp^-1 H_pt (the information on theta, poses marginalised)."""
    S = H_tt - (H_pt.transpose(-1, -2) @ _spd_solve(H_pp, H_pt)).sum(0)
    return 0.5 * (S + S.T)


def view_scores(prob: BAProblem, st: BAState, huber: float | None) -> Tensor:
    """(V, n) per-view scores of theta with the view's pose eliminated: g_v = b_t,v - H_tp,v H_pp,v^-1 b_p,v,
    where b_.,v = J_.,v^T W r_v is view v's share of the gradient (W: the IRLS weights at ``st``).

    The linearised estimate error is S^-1 sum_v g_v(noise) (S: :func:`reduced_information`), so the covariance
    of the sum of the scores is the "meat" of a sandwich covariance S^-1 Omega S^-1. At the optimum
    b_p,v = 0 and g_v is just view v's gradient of theta; the pose term keeps it exact elsewhere.
    """
    r, valid, j_pose, j_th = residuals(prob, st, with_jacobians=True)
    s = (r * r).sum(-1)
    w = _huber_weights(s, huber) * valid.to(r.dtype)
    r = torch.where(valid[..., None], r, torch.zeros_like(r))
    wj = w[..., None, None] * j_pose
    H_pp = torch.einsum("vpki,vpkj->vij", wj, j_pose)
    H_pt = torch.einsum("vpki,vpkj->vij", wj, j_th)
    b_p = torch.einsum("vpki,vpk->vi", wj, r)
    b_t = torch.einsum("vpki,vpk->vi", w[..., None, None] * j_th, r)
    return b_t - (H_pt.transpose(-1, -2) @ _spd_solve(H_pp, b_p)[..., None])[..., 0]


def _retract(st: BAState, d_pose: Tensor, d_theta: Tensor | None) -> BAState:
    R = so3_exp(d_pose[:, :3]) @ st.R_c_w
    p = st.p_c_w + d_pose[:, 3:]
    th = st.theta if d_theta is None else st.theta + d_theta
    return BAState(R, p, th)


def _param_norm(st: BAState, free_theta: bool) -> float:
    parts = [so3_log(st.R_c_w).reshape(-1), st.p_c_w.reshape(-1)]
    if free_theta:
        parts.append(st.theta)
    return float(torch.linalg.vector_norm(torch.cat(parts)))


def solve_ba(prob: BAProblem, st: BAState, *, huber: float | None, free_theta: bool, max_iterations: int,
             function_tolerance: float, parameter_tolerance: float, gradient_tolerance: float,
             initial_lambda: float = 1e-4) -> tuple[BAState, BASummary]:
    """Levenberg-Marquardt with Ceres' trust-region bookkeeping (Nielsen's lambda update, min rel. decrease 1e-3).

    Every trial step counts as an iteration (accepted or not), as in Ceres. Termination as Ceres:
    ``|cost change| <= function_tolerance * cost`` after an accepted step,
    ``|step| <= parameter_tolerance (|x| + parameter_tolerance)``, ``max|gradient| <= gradient_tolerance``,
    or ``max_iterations``.
    """
    summ = BASummary()
    cost = evaluate_cost(prob, st, huber)
    summ.initial_cost = cost
    summ.cost_history.append(cost)
    lam, nu = initial_lambda, 2.0
    summ.termination = "max_iterations"
    lin = None
    for it in range(1, max_iterations + 1):
        summ.iterations = it
        if lin is None:
            lin = normal_equations(prob, st, huber, free_theta)
            b_p, b_t = lin[3], lin[4]
            g_max = float(b_p.abs().max()) if b_t is None else max(float(b_p.abs().max()), float(b_t.abs().max()))
            if g_max <= gradient_tolerance:
                summ.termination = "gradient_tolerance"
                break
        H_pp, H_pt, H_tt, b_p, b_t, _ = lin
        d_pose, d_theta = schur_step(H_pp, H_pt, H_tt, b_p, b_t, lam)
        step = torch.cat([d_pose.reshape(-1)] + ([] if d_theta is None else [d_theta]))
        if not bool(torch.isfinite(step).all()):
            lam, nu = lam * nu, nu * 2.0
            if lam > 1e32:
                summ.termination = "numerical_failure"
                break
            continue
        if float(torch.linalg.vector_norm(step)) <= parameter_tolerance * (_param_norm(st, free_theta)
                                                                             + parameter_tolerance):
            summ.termination = "parameter_tolerance"
            break
        # predicted decrease of the (IRLS-weighted) quadratic model: -g^T d - 0.5 d^T H d
        Hd_p = (H_pp @ d_pose[:, :, None])[..., 0]
        pred = -(b_p * d_pose).sum() - 0.5 * (Hd_p * d_pose).sum()
        if d_theta is not None:
            pred = pred - (b_t * d_theta).sum() - (d_pose[:, :, None] * (H_pt @ d_theta[:, None])).sum() \
                - 0.5 * d_theta @ H_tt @ d_theta
        pred = float(pred)
        new = _retract(st, d_pose, d_theta)
        new_cost = evaluate_cost(prob, new, huber)
        rho = (cost - new_cost) / pred if pred > 0 else -1.0
        if math.isfinite(new_cost) and rho > 1e-3:
            change = cost - new_cost
            old_cost = cost
            st, cost, lin = new, new_cost, None
            summ.cost_history.append(cost)
            lam = lam * max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
            nu = 2.0
            if abs(change) <= function_tolerance * old_cost:
                summ.termination = "function_tolerance"
                break
        else:
            lam, nu = lam * nu, nu * 2.0
            if lam > 1e32:
                summ.termination = "trust_region_collapsed"
                break
    summ.final_cost = cost
    return st, summ
