"""Least-squares construction of splines from samples (value fits and a gyro-free rotation fit).

The normal equations of a spline fit are block-banded (bandwidth = order knots): they are assembled from
per-sample Jacobian blocks and solved with a banded Cholesky (scipy ``solveh_banded``; O(n k^2 p^2)).
These fits are initialisers, run without autograd; the differentiable batch solver lives in ``optim``.
"""
from __future__ import annotations

import math

import numpy as np
import torch
from scipy.linalg import solveh_banded

from ekalibr_torch.errors import ConvergenceError, InvalidValueError, ShapeError
from ekalibr_torch.lie import matrix_to_quat, quat_conjugate, quat_exp, quat_log, quat_multiply
from ekalibr_torch.spline.local import so3_local_evaluate
from ekalibr_torch.spline.rn import RnSpline, n_knots_for_range
from ekalibr_torch.spline.so3 import SO3Spline

Tensor = torch.Tensor


def _end_ns(t: Tensor) -> int:
    return int(t.max()) if t.dtype == torch.int64 else int(math.ceil(float(t.max()) * 1e9))


def solve_banded_normal_equations(jac: Tensor, res: Tensor, first_knot: Tensor, n_knots: int, p: int,
                                  weights: Tensor | None = None, damping: float = 0.0,
                                  prior: float = 0.0) -> Tensor:
    """Solve min sum_n w_n |r_n + J_n dx_local|^2 + prior |dx|^2 for a spline-knot update.

    Args:
        jac: (N, m, k*p) Jacobian of each residual w.r.t. its k local knots (p parameters per knot).
        res: (N, m) residuals. first_knot: (N,) first local knot of each residual.
        n_knots, p: number of knots, parameters per knot. weights: (N,) or None.
        damping: Levenberg-Marquardt lambda (added as lambda * diag(H)). prior: ridge on dx.
    Returns:
        dx (n_knots, p).
    """
    n_res, m, kp = jac.shape
    w = torch.ones(n_res, dtype=jac.dtype, device=jac.device) if weights is None else weights
    jw = jac * w[:, None, None]
    h_blocks = torch.einsum("nmi,nmj->nij", jw, jac)  # (N, kp, kp)
    g_blocks = torch.einsum("nmi,nm->ni", jw, res)  # (N, kp)
    dim = n_knots * p
    bw = kp  # lower band rows: offsets 0..kp-1
    base = first_knot * p
    ii = torch.arange(kp, device=jac.device)
    li, lj = torch.tril_indices(kp, kp, device=jac.device)  # local (row >= col) entries
    offs = (li - lj).expand(n_res, -1)
    cidx = base[:, None] + lj
    ab = torch.zeros(bw, dim, dtype=jac.dtype, device=jac.device)
    ab.index_put_((offs.reshape(-1), cidx.reshape(-1)), h_blocks[:, li, lj].reshape(-1), accumulate=True)
    g = torch.zeros(dim, dtype=jac.dtype, device=jac.device)
    g.index_add_(0, (base[:, None] + ii).reshape(-1), g_blocks.reshape(-1))
    diag = ab[0].clone()
    scale = float(diag.max()) if dim else 1.0
    ab[0] = diag * (1.0 + damping) + prior + 1e-12 * max(scale, 1.0)
    try:
        dx = solveh_banded(ab.cpu().numpy(), -g.cpu().numpy(), lower=True)
    except np.linalg.LinAlgError as exc:
        raise ConvergenceError(f"spline fit: normal equations are not positive definite ({exc}); "
                               "some knots are not constrained by any sample") from None
    return torch.as_tensor(dx, dtype=jac.dtype, device=jac.device).reshape(n_knots, p)


def fit_rn_spline(t, values: Tensor, t0_ns: int, dt_ns: int, n_knots: int | None = None, order: int = 4,
                  weights: Tensor | None = None, reg: float = 0.0, derivative: int = 0) -> RnSpline:
    """Least-squares RnSpline through samples: min sum_i w_i |p^(derivative)(t_i) - v_i|^2 + reg sum_j |P_j|^2.

    Args:
        t: (N,) int64 ns or float s. values: (N, d). weights: (N,) or None.
        n_knots: default covers [t0, max t]. derivative: fit the value (0) or a time derivative of it.
    A small ridge keeps knots that no sample touches at zero (they would otherwise be undetermined).
    """
    values = torch.as_tensor(values)
    if not values.is_floating_point():
        values = values.to(torch.float64)
    if values.ndim != 2:
        raise ShapeError(f"fit_rn_spline.values: expected (N, d), got {tuple(values.shape)}")
    t = torch.as_tensor(t, device=values.device)
    if t.ndim != 1 or t.shape[0] != values.shape[0]:
        raise ShapeError(f"fit_rn_spline: t must be (N,) with N = {values.shape[0]}, got {tuple(t.shape)}")
    if not bool(torch.isfinite(values).all()):
        raise InvalidValueError("fit_rn_spline.values: contains NaN/Inf")
    if n_knots is None:
        n_knots = n_knots_for_range(t0_ns, _end_ns(t), dt_ns, order)
    spl = RnSpline(torch.zeros(n_knots, values.shape[1], dtype=values.dtype, device=values.device), t0_ns, dt_ns,
                   order)
    with torch.no_grad():
        s, u = spl.segment(t)
        b = spl.basis(u, derivative)  # (N, k)
        d = values.shape[1]
        # one scalar residual per (sample, dim); knots have d parameters, dims decouple -> p = 1 per dim
        jac = b[:, None, :]
        res = -values.T.reshape(d, -1)  # residual at zero knots is -v
        w = None if weights is None else torch.as_tensor(weights, dtype=values.dtype, device=values.device)
        sol = torch.stack([solve_banded_normal_equations(jac, res[i][:, None], s, n_knots, 1, w, prior=reg)[:, 0]
                           for i in range(d)], dim=-1)
        spl.knots.copy_(sol)
    return spl


def batched_jacobian(fn, x0: Tensor, *args: Tensor) -> tuple[Tensor, Tensor]:
    """Value and Jacobian of a query-wise function fn(x (N, P), *args (N, ...)) -> (N, M).

    Row n of the output may depend on x[n] and args[n] only. Forward mode with all P tangents stacked
    into the batch (one jvp over P*N rows): much faster than vmapping jacfwd over N tiny problems.
    Returns (value (N, M), jac (N, M, P)).
    """
    from torch.func import jvp

    n, p = x0.shape
    xs = x0.repeat(p, 1)
    tangent = torch.eye(p, dtype=x0.dtype, device=x0.device).repeat_interleave(n, dim=0)
    rep = tuple(a.repeat((p,) + (1,) * (a.ndim - 1)) for a in args)
    val, dval = jvp(lambda x: fn(x, *rep), (xs,), (tangent,))
    m = val.shape[-1]
    return val[:n], dval.reshape(p, n, m).permute(1, 2, 0)


def _so3_residual_blocks(spline: SO3Spline, t: Tensor, r_meas: Tensor):
    """Residual Log(R_meas^T R(t)) and its Jacobian w.r.t. the local knot perturbations."""
    s, u = spline.segment(t)
    k = spline.order
    q = spline.knot_quaternions().detach()
    q_loc = q[s[:, None] + torch.arange(k, device=s.device)]  # (N, k, 4)
    q_meas_inv = quat_conjugate(matrix_to_quat(r_meas))
    dt_s = spline.dt_s

    def res_fn(delta, ql, uu, qmi):
        qp = quat_multiply(ql, quat_exp(delta.reshape(-1, k, 3)))
        rot, _, _ = so3_local_evaluate(qp, uu, dt_s, derivatives=0)
        return quat_log(quat_multiply(qmi, matrix_to_quat(rot)))

    zero = torch.zeros(t.shape[0], 3 * k, dtype=q.dtype, device=q.device)
    res, jac = batched_jacobian(res_fn, zero, q_loc, u, q_meas_inv)
    return res, jac, s


def fit_so3_spline(t, r_samples: Tensor, t0_ns: int, dt_ns: int, n_knots: int | None = None, order: int = 4,
                   iterations: int = 10, weights: Tensor | None = None, tol: float = 1e-12) -> SO3Spline:
    """Fit an SO3Spline to rotation samples R_w_b(t_i) by Gauss-Newton (banded normal equations).

    The knots start at the nearest samples' rotations (so no initial guess is needed); each iteration
    solves for right perturbations of every knot and retracts.
    Args:
        t: (N,) int64 ns or float s. r_samples: (N, 3, 3) rotations R_w_b. iterations: GN iterations.
    """
    r_samples = torch.as_tensor(r_samples)
    if r_samples.ndim != 3 or r_samples.shape[1:] != (3, 3):
        raise ShapeError(f"fit_so3_spline.r_samples: expected (N, 3, 3), got {tuple(r_samples.shape)}")
    if not r_samples.is_floating_point():
        r_samples = r_samples.to(torch.float64)
    t = torch.as_tensor(t, device=r_samples.device)
    if t.ndim != 1 or t.shape[0] != r_samples.shape[0]:
        raise ShapeError(f"fit_so3_spline: t must be (N,) with N = {r_samples.shape[0]}")
    if n_knots is None:
        n_knots = n_knots_for_range(t0_ns, _end_ns(t), dt_ns, order)
    q_init = torch.zeros(n_knots, 4, dtype=r_samples.dtype, device=r_samples.device)
    q_init[:, 0] = 1.0
    spline = SO3Spline(q_init, t0_ns, dt_ns, order)
    # initial knots: the sample nearest to each knot's peak time
    t_s = t.double() * 1e-9 if t.dtype == torch.int64 else t.double()
    kt = spline.knot_times_ns(t_s.device).double() * 1e-9
    nearest = torch.searchsorted(t_s.contiguous(), kt.contiguous()).clamp(0, t_s.shape[0] - 1)
    spline.set_knots(r_samples[nearest])
    with torch.no_grad():
        for _ in range(iterations):
            res, jac, s = _so3_residual_blocks(spline, t, r_samples)
            dx = solve_banded_normal_equations(jac, res, s, n_knots, 3, weights, prior=1e-9)
            spline.delta.copy_(dx)
            spline.retract_()
            if float(dx.abs().max()) < tol:
                break
    return spline
