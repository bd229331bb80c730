"""Batched robust space-time fits: time-varying circles (pipeline.md §2.7) and ellipses (§2.8).

Two implementations of one solver: Levenberg-Marquardt with iteratively reweighted Huber weights and analytic
Jacobians (per-problem damping, accept/reject, stopping rules). On the CPU (``device`` None or "cpu") the
circle and radial-ellipse fits run in the compiled per-problem kernels of ``_fit_kernels`` on grouped (ragged)
samples; on another torch device, and for the algebraic ellipse model, every candidate is fitted at once in torch
float64: events are padded into a (B, N) layout with a mask (``robust_lm``). The torch solver is the reference the
kernels are tested against.

Time is measured from a per-problem reference stamp (the window's trigger time) and scaled by
``TIME_SCALE_S`` (10 ms) inside the solver for conditioning; the returned slopes are per second.

Circle (per event, px^2):     (x - cx)^2 + (y - cy)^2 - r^2,   c(t) = a t + b,  r(t) = m(t)^2,  m = a_m t + b_m
                              (eKalibr's; Huber scale thd^2, thd = PointToCircleDistThd).
Ellipse, "radial" (default, per event, px):
                              |v| - s(t) |v| / sqrt(v^T Q v) - side * e,   v = p - c(t),  s(t) = 1 + k t,
                              Q = symmetric positive definite (the centred conic v^T Q v = 1 at t = 0),
                              side = +1 for the events of the pair's RUN cluster (the disc's leading edge), -1
                              for its CHASE cluster (trailing edge); e = the edge offset (px).
                              The residual is the signed distance from the ellipse along the ray from its centre
                              (exact for circles); Huber scale ``ellipse_huber_px``.
Ellipse, "algebraic" (eKalibr's, per event, px^4):
                              v_x^2 r_y^2 + v_y^2 r_x^2 - r_x^2 r_y^2,  v = R(theta) (p - c(t)),
                              r_x = m_x(t)^2, r_y = m_y(t)^2 (linear m_x, m_y), theta constant; Huber thd^4.

Why the edge offset: a DVS pixel fires when the log intensity has changed by a contrast threshold, i.e. when a
moving edge already covers part of the pixel, not when it reaches the pixel centre. The event surface of an edge
therefore runs ahead of the edge by (1/2 - f) px, f = the covered fraction at the first event, which differs
between darkening and brightening edges (log response). On a dark disc the leading (RUN, darkening) arc is seen
at radius R + a and the trailing (CHASE, brightening) arc at R - b: a single circle or ellipse fitted to both is
displaced along the motion by ~(a + b) / 2 (0.26 px on the project simulator, independent of speed). The radial
model with a per-side offset e = (a + b) / 2 (and radius R + (a - b) / 2) puts the centre back on the disc.
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from typing import Callable

import numpy as np
import torch

from ekalibr_torch.events import _fit_kernels as _k

TIME_SCALE_S = 0.01
# Levenberg-Marquardt damping: multiplied by 0.3 after an accepted step, by 4 after a rejected one, kept in
# [1e-9, 1e9]; a problem whose damping reaches 1e4 found no descent direction and stops (shared with the kernels)
_LM_DAMP_DOWN, _LM_DAMP_UP, _LM_DAMP_MIN, _LM_DAMP_MAX, _LM_DAMP_STOP = (_k.LM_DAMP_DOWN, _k.LM_DAMP_UP, _k.LM_DAMP_MIN,
                                                                        _k.LM_DAMP_MAX, _k.LM_DAMP_STOP)


def pad_groups(group: np.ndarray, num_groups: int, *arrays: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
    """Scatter grouped samples (``group`` sorted ascending) into (num_groups, Nmax) arrays plus a mask."""
    counts = np.bincount(group, minlength=num_groups)
    nmax = int(counts.max()) if counts.size else 0
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    pos = np.arange(group.shape[0]) - start[group]
    mask = np.zeros((num_groups, max(nmax, 1)), bool)
    mask[group, pos] = True
    out = []
    for a in arrays:
        m = np.zeros((num_groups, max(nmax, 1)), a.dtype)
        m[group, pos] = a
        out.append(m)
    return mask, out


def _huber_cost(r: torch.Tensor, mask: torch.Tensor, a: float) -> torch.Tensor:
    ar = r.abs()
    rho = torch.where(ar <= a, r * r, 2 * a * ar - a * a)
    return (rho * mask).sum(1)


def robust_lm(p0: torch.Tensor, fn: Callable[..., tuple[torch.Tensor, torch.Tensor]], data: tuple[torch.Tensor, ...],
              mask: torch.Tensor, huber: float, iterations: int, lam0: float = _k.LM_LAMBDA0,
              step_tol: float | torch.Tensor = 1e-4, rel_tol: float = _k.LM_REL_TOL) -> torch.Tensor:
    """Batched LM with Huber IRLS weights; converged problems drop out of the working set.

    Args:
        p0: (B, P) initial parameters.
        fn: (parameters (b, P), *data rows, jacobian: bool) -> (residuals (b, N), Jacobian (b, P, N) or None;
            parameter-major: each column a contiguous block, written in place by ``_columns``).
        data: tensors (B, N) passed to ``fn`` (rows sliced to the working set).
        mask: (B, N) float, 1 for real samples.
        huber: Huber threshold on the residual (Ceres ``HuberLoss(a)`` semantics).
        iterations: maximum LM iterations.
        step_tol: (P,) or scalar absolute step tolerance: a problem stops when every |step_i| <= step_tol_i
            after an accepted step.
        rel_tol: ... or when an accepted step lowers the cost by less than this fraction, or when the damping
            reaches 1e4 (no descent found).

    Returns:
        (B, P) parameters.
    """
    out = p0.clone()
    B, P = out.shape
    idx = torch.arange(B, device=out.device)
    d = data
    m = mask
    p = out
    r, J = fn(p, *d, jacobian=True)
    cost = _huber_cost(r, m, huber)
    lam = torch.full((B,), lam0, dtype=p.dtype, device=p.device)
    eye = torch.eye(P, dtype=p.dtype, device=p.device)
    tol = torch.as_tensor(step_tol, dtype=p.dtype, device=p.device)
    # converged problems are frozen in place (never accept a step) and the working set is compacted only when
    # less than half of it still iterates: every compaction copies all data, Jacobians and Hessians
    alive = torch.ones(B, dtype=torch.bool, device=p.device)
    n_alive = B
    need_h = True
    for _ in range(int(iterations)):
        if need_h:
            w = torch.where(r.abs() <= huber, torch.ones_like(r), huber / r.abs().clamp_min(1e-300)) * m
            Jw = J * w[:, None, :]
            H = Jw @ J.transpose(1, 2)
            g = (Jw @ r[..., None])[..., 0]
            diag = torch.diagonal(H, dim1=1, dim2=2)
            floor = 1e-12 * (diag.abs().amax(1, keepdim=True) + 1.0)
        Hd = H + (lam[:, None] * diag + floor)[..., None] * eye
        step = -torch.linalg.solve(Hd, g[..., None])[..., 0]
        step = torch.where(torch.isfinite(step), step, torch.zeros_like(step))
        p_new = p + step
        # residuals and Jacobian at the candidate at once: most steps are accepted, and then the Jacobian is the
        # next iteration's
        r_new, J_new = fn(p_new, *d, jacobian=True)
        cost_new = _huber_cost(r_new, m, huber)
        better = (cost_new < cost) & torch.isfinite(cost_new) & alive
        p = torch.where(better[:, None], p_new, p)
        rel = (cost - cost_new) / cost.clamp_min(1e-300)
        cost = torch.where(better, cost_new, cost)
        lam = torch.where(better, lam * _LM_DAMP_DOWN, lam * _LM_DAMP_UP).clamp(_LM_DAMP_MIN, _LM_DAMP_MAX)
        need_h = bool(better.any())
        if need_h:
            # keep the rejected rows' residuals and Jacobians (few: most steps are accepted; frozen rows' are
            # never used again)
            rej = alive & ~better
            if bool(rej.any()):
                r_new[rej] = r[rej]
                J_new[rej] = J[rej]
            r, J = r_new, J_new
        # converged: small step relative to the parameters, tiny relative improvement, or damping exhausted
        small = (step.abs() <= tol).all(1)
        done = alive & ((better & ((rel < rel_tol) | small)) | (lam >= _LM_DAMP_STOP))
        if not bool(done.any()):
            continue
        out[idx[done]] = p[done]
        alive &= ~done
        n_alive = int(alive.sum())
        if n_alive == 0:
            return out
        if 2 * n_alive < alive.shape[0]:
            # shrink the working set to the problems still iterating (H, g, diag are per problem: keep them)
            a = alive
            idx, p, cost, lam = idx[a], p[a], cost[a], lam[a]
            H, g, diag, floor = H[a], g[a], diag[a], floor[a]
            r, J = r[a], J[a]
            d = tuple(x[a] for x in d)
            m = m[a]
            alive = alive[a]
    out[idx[alive]] = p[alive]
    return out


def _columns(res: torch.Tensor, P: int) -> torch.Tensor:
    """An uninitialised (b, P, N) Jacobian shaped after the residuals (b, N)."""
    return torch.empty((res.shape[0], P, res.shape[1]), dtype=res.dtype, device=res.device)


def _circle_fn(p, x, y, t, jacobian=True):
    bx, by, bm, ax, ay, am = p.unbind(1)
    cx = bx[:, None] + ax[:, None] * t
    cy = by[:, None] + ay[:, None] * t
    m = bm[:, None] + am[:, None] * t
    dx, dy = x - cx, y - cy
    r = m * m
    res = dx * dx + dy * dy - r * r
    if not jacobian:
        return res, None
    J = _columns(res, 6)
    torch.mul(dx, -2.0, out=J[:, 0])
    torch.mul(dy, -2.0, out=J[:, 1])
    torch.mul(m * m * m, -4.0, out=J[:, 2])
    torch.mul(J[:, 0:3], t[:, None], out=J[:, 3:6])
    return res, J


def _fit_circles_torch(x: np.ndarray, y: np.ndarray, t_s: np.ndarray, mask: np.ndarray, center0: np.ndarray,
                       radius0: np.ndarray, huber_px: float = 2.0, iterations: int = 30, device=None) -> np.ndarray:
    """``fit_circles`` (same arguments and rows) with the batched torch solver, on ``device``."""
    dt = torch.float64
    X = torch.as_tensor(x, dtype=dt, device=device)
    Y = torch.as_tensor(y, dtype=dt, device=device)
    T = torch.as_tensor(t_s, dtype=dt, device=device) / TIME_SCALE_S
    M = torch.as_tensor(mask, dtype=dt, device=device)
    p0 = torch.zeros((x.shape[0], 6), dtype=dt, device=device)
    p0[:, 0:2] = torch.as_tensor(center0, dtype=dt, device=device)
    p0[:, 2] = torch.as_tensor(np.sqrt(np.maximum(radius0, 1e-3)), dtype=dt, device=device)
    # stop at 1e-3 px on the centre, 1e-3 px per 10 ms on its velocity, ~1e-3 px on the radius
    tol = torch.as_tensor(_k.CIRCLE_STEP_TOL)
    p = robust_lm(p0, _circle_fn, (X, Y, T), M, huber_px ** 2, iterations, step_tol=tol)
    p[:, 3:6] /= TIME_SCALE_S
    return p.cpu().numpy()


def _ellipse_fn(p, x, y, t, jacobian=True):
    """eKalibr's algebraic time-varying ellipse residual (px^4) and its Jacobian (9 parameters)."""
    bx, by, bmx, bmy, ax, ay, amx, amy, th = p.unbind(1)
    cx = bx[:, None] + ax[:, None] * t
    cy = by[:, None] + ay[:, None] * t
    mx = bmx[:, None] + amx[:, None] * t
    my = bmy[:, None] + amy[:, None] * t
    c, s = torch.cos(th)[:, None], torch.sin(th)[:, None]
    dx, dy = x - cx, y - cy
    vx = c * dx - s * dy
    vy = s * dx + c * dy
    rx, ry = mx * mx, my * my
    rx2, ry2 = rx * rx, ry * ry
    res = vx * vx * ry2 + vy * vy * rx2 - rx2 * ry2
    if not jacobian:
        return res, None
    gvx, gvy = 2 * vx * ry2, 2 * vy * rx2
    jbx = -(gvx * c + gvy * s)
    jby = -(-gvx * s + gvy * c)
    jmx = (2 * vy * vy * rx - 2 * rx * ry2) * 2 * mx
    jmy = (2 * vx * vx * ry - 2 * ry * rx2) * 2 * my
    jth = 2 * vx * vy * (rx2 - ry2)
    J = _columns(res, 9)
    for k, col in enumerate((jbx, jby, jmx, jmy)):
        J[:, k] = col
    torch.mul(J[:, 0:4], t[:, None], out=J[:, 4:8])
    J[:, 8] = jth
    return res, J


def _ellipse_radial_fn(p, x, y, t, side, e_fixed, qscale, jacobian=True):
    """Radial residual (px) of the time-varying ellipse with per-side edge offset, and its Jacobian.

    Parameters per row: (bx, by, ax, ay, qa, qb, qc, k) and, when p has 9 columns, the edge offset e (else
    ``e_fixed`` (b, 1)). c(t) = b + a t, Q = qscale [[qa, qb], [qb, qc]], s(t) = 1 + k t.
    Residual |v| - s |v| / sqrt(v^T Q v) - side e with v = (x, y) - c(t).
    """
    bx, by, ax, ay, qa, qb, qc, k = p[:, :8].unbind(1)
    e = p[:, 8:9] if p.shape[1] > 8 else e_fixed
    vx = x - (bx[:, None] + ax[:, None] * t)
    vy = y - (by[:, None] + ay[:, None] * t)
    qa_, qb_, qc_ = qa[:, None] * qscale, qb[:, None] * qscale, qc[:, None] * qscale
    Qvx = qa_ * vx + qb_ * vy
    Qvy = qb_ * vx + qc_ * vy
    w = (vx * Qvx + vy * Qvy).clamp_min(1e-12)
    n = torch.sqrt(vx * vx + vy * vy).clamp_min(1e-9)
    rho = torch.sqrt(w)
    s = 1.0 + k[:, None] * t
    sr = s / rho  # 1 / (radius along v)
    res = n - n * sr - side * e
    if not jacobian:
        return res, None
    a = (1.0 - sr) / n  # d res / d v = v (1 - s / rho) / n + s n Q v / rho^3
    g = n * sr / w  # = s n / rho^3
    gx = a * vx + g * Qvx
    gy = a * vy + g * Qvy
    hq = 0.5 * g * qscale
    J = _columns(res, p.shape[1])
    torch.neg(gx, out=J[:, 0])
    torch.neg(gy, out=J[:, 1])
    torch.mul(J[:, 0:2], t[:, None], out=J[:, 2:4])
    hvx = hq * vx
    torch.mul(hvx, vx, out=J[:, 4])
    torch.mul(hvx, 2.0 * vy, out=J[:, 5])
    torch.mul(hq * vy, vy, out=J[:, 6])
    torch.div(-n * t, rho, out=J[:, 7])
    if p.shape[1] > 8:
        torch.neg(side.expand_as(res), out=J[:, 8])
    return res, J


def _centred_conic(p0c: torch.Tensor, X, Y, T, M) -> tuple[torch.Tensor, torch.Tensor]:
    """Weighted centred-conic fit A u^2 + B u v + C v^2 = 1 of the events with the circle's motion removed.

    Returns (abc (B, 3), ok (B,)): ok where the conic is a plausible ellipse (positive definite, semi-axes
    within [0.5, 2] x the circle radius). Samples far off the circle get Huber-like weights.
    """
    cx = p0c[:, 0:1] + p0c[:, 3:4] * T
    cy = p0c[:, 1:2] + p0c[:, 4:5] * T
    u, v = X - cx, Y - cy
    r = (p0c[:, 2:3] + p0c[:, 5:6] * T) ** 2
    dr = (torch.sqrt(u * u + v * v) - r).abs()
    w = M * torch.where(dr < 1.0, torch.ones_like(dr), 1.0 / dr.clamp_min(1e-9))
    F = torch.stack([u * u, u * v, v * v], -1)  # (B, N, 3)
    Fw = F * w[..., None]
    H = Fw.transpose(1, 2) @ F + 1e-9 * torch.eye(3, dtype=F.dtype, device=F.device)
    g = Fw.sum(1)
    abc = torch.linalg.solve(H, g[..., None])[..., 0]
    Q = torch.stack([abc[:, 0], 0.5 * abc[:, 1], 0.5 * abc[:, 1], abc[:, 2]], -1).reshape(-1, 2, 2)
    lam = torch.linalg.eigvalsh(Q)  # ascending: lam[0] = 1 / r_major^2
    r0 = p0c[:, 2] ** 2
    ok = torch.isfinite(lam).all(1) & (lam[:, 0] > 0)
    lam = torch.where(ok[:, None], lam, torch.ones_like(lam))
    ok &= (lam[:, 0].rsqrt() / r0 < 2.0) & (lam[:, 1].rsqrt() / r0 > 0.5)
    return abc, ok


def _conic_init(p0: torch.Tensor, X, Y, T, M) -> None:
    """(Algebraic model) replace the circle's (m_x, m_y, theta) by the centred conic where it is an ellipse.

    eKalibr starts at theta = 0 and equal axes (where theta is unobservable); starting at the conic cuts the LM
    iterations several-fold and reaches the same minimum.
    """
    p0c = torch.stack([p0[:, 0], p0[:, 1], p0[:, 2], p0[:, 4], p0[:, 5], p0[:, 6]], 1)
    abc, ok = _centred_conic(p0c, X, Y, T, M)
    Q = torch.stack([abc[:, 0], 0.5 * abc[:, 1], 0.5 * abc[:, 1], abc[:, 2]], -1).reshape(-1, 2, 2)
    lam, V = torch.linalg.eigh(torch.where(ok[:, None, None], Q, torch.eye(2, dtype=Q.dtype, device=Q.device)))
    rx, ry = lam[:, 0].clamp_min(1e-12).rsqrt(), lam[:, 1].clamp_min(1e-12).rsqrt()  # v_x along eigenvector 0
    # v = R(theta) (p - c) with R(theta)^T = [e0 e1]: e0 = (cos theta, -sin theta)
    theta = torch.atan2(-V[:, 1, 0], V[:, 0, 0])
    p0[:, 2] = torch.where(ok, rx.sqrt(), p0[:, 2])
    p0[:, 3] = torch.where(ok, ry.sqrt(), p0[:, 3])
    p0[:, 8] = torch.where(ok, theta, p0[:, 8])


def _grazing(p0: torch.Tensor, X, Y, T, S, radius: torch.Tensor, margin_px: float) -> torch.Tensor:
    """Trailing-edge (side < 0) samples of pixels the disc only grazed: farther than radius - margin from the
    line of the centre's motion (such pixels never reached full coverage, so their brightening events do not
    follow the leading-edge / trailing-edge offsets of the model)."""
    ux = X - (p0[:, 0:1] + p0[:, 2:3] * T)
    uy = Y - (p0[:, 1:2] + p0[:, 3:4] * T)
    vn = torch.sqrt(p0[:, 2:3] ** 2 + p0[:, 3:4] ** 2).clamp_min(1e-12)
    lateral = (ux * p0[:, 3:4] - uy * p0[:, 2:3]).abs() / vn
    return (S < 0) & (lateral > radius[:, None] - margin_px)


def _radial_to_output(p: torch.Tensor, qscale: torch.Tensor, e: torch.Tensor) -> torch.Tensor:
    """(B, 10) rows (cx, cy, mx, my, vx, vy, mx_rate, my_rate, theta, e) from radial-model parameters (time
    still scaled): semi-axes r_x = m_x^2 along (cos theta, -sin theta), r_y = m_y^2 (as the algebraic model)."""
    q = p[:, 4:7] * qscale
    Q = torch.stack([q[:, 0], q[:, 1], q[:, 1], q[:, 2]], -1).reshape(-1, 2, 2)
    lam, V = torch.linalg.eigh(Q)
    lam = lam.clamp_min(1e-12)
    rx, ry = lam[:, 0].rsqrt(), lam[:, 1].rsqrt()
    theta = torch.atan2(-V[:, 1, 0], V[:, 0, 0])
    k = p[:, 7]
    out = torch.stack([p[:, 0], p[:, 1], rx.sqrt(), ry.sqrt(), p[:, 2], p[:, 3], 0.5 * rx.sqrt() * k,
                       0.5 * ry.sqrt() * k, theta, e], 1)
    return out


def _fit_ellipses_torch(x: np.ndarray, y: np.ndarray, t_s: np.ndarray, mask: np.ndarray, circles: np.ndarray,
                        huber_px: float = 2.0, iterations: int = 50, device=None, side: np.ndarray | None = None,
                        edge_offset: np.ndarray | float | None = 0.0, model: str = "radial",
                        grazing_px: float | None = None) -> np.ndarray:
    """``fit_ellipses`` (same arguments and rows) with the batched torch solver, on ``device``."""
    dt = torch.float64
    X = torch.as_tensor(x, dtype=dt, device=device)
    Y = torch.as_tensor(y, dtype=dt, device=device)
    T = torch.as_tensor(t_s, dtype=dt, device=device) / TIME_SCALE_S
    M = torch.as_tensor(mask, dtype=dt, device=device)
    C = torch.as_tensor(circles, dtype=dt, device=device)
    B = x.shape[0]
    if model == "algebraic":
        p0 = torch.zeros((B, 9), dtype=dt, device=device)
        p0[:, 0:2] = C[:, 0:2]
        p0[:, 2] = C[:, 2]
        p0[:, 3] = C[:, 2]
        p0[:, 4:6] = C[:, 3:5] * TIME_SCALE_S
        p0[:, 6] = C[:, 5] * TIME_SCALE_S
        p0[:, 7] = C[:, 5] * TIME_SCALE_S
        _conic_init(p0, X, Y, T, M)
        tol = torch.tensor([1e-3, 1e-3, 1e-4, 1e-4, 1e-3, 1e-3, 1e-4, 1e-4, 1e-3], dtype=dt, device=device)
        p = robust_lm(p0, _ellipse_fn, (X, Y, T), M, huber_px ** 4, iterations, step_tol=tol)
        out = torch.cat([p, torch.zeros((B, 1), dtype=dt, device=device)], 1)
        out[:, 4:8] /= TIME_SCALE_S
        return out.cpu().numpy()
    if model != "radial":
        raise ValueError(f"fit_ellipses: unknown model {model!r}")
    S = torch.zeros_like(X) if side is None else torch.as_tensor(side, dtype=dt, device=device)
    free_e = side is not None and edge_offset is None
    E = torch.as_tensor(np.broadcast_to(np.asarray(0.0 if edge_offset is None else edge_offset, dtype=np.float64),
                                        (B,)).copy()[:, None], dtype=dt, device=device)
    r0 = (C[:, 2] ** 2).clamp_min(1e-3)
    qscale = (1.0 / (r0 * r0))[:, None]  # Q parameters are ~1 for the circle
    p0c = C.clone()
    p0c[:, 3:6] *= TIME_SCALE_S
    abc, ok = _centred_conic(p0c, X, Y, T, M)
    p0 = torch.zeros((B, 9 if free_e else 8), dtype=dt, device=device)
    p0[:, 0:2] = C[:, 0:2]
    p0[:, 2:4] = C[:, 3:5] * TIME_SCALE_S
    q0 = abc / qscale
    q0[:, 1] *= 0.5
    circle_q = torch.tensor([1.0, 0.0, 1.0], dtype=dt, device=device)
    p0[:, 4:7] = torch.where(ok[:, None], q0, circle_q)
    p0[:, 7] = 2.0 * C[:, 5] * TIME_SCALE_S / C[:, 2]  # r = m^2: dr / r = 2 dm / m
    if side is not None and grazing_px is not None:
        M = M * ~_grazing(p0, X, Y, T, S, C[:, 2] ** 2, float(grazing_px))
    tol = torch.as_tensor(_k.RADIAL_STEP_TOL[:p0.shape[1]], device=device)

    def fn(q, xx, yy, tt, ss, ee, kk, jacobian=True):
        return _ellipse_radial_fn(q, xx, yy, tt, ss, ee, kk, jacobian)

    p = robust_lm(p0, fn, (X, Y, T, S, E, qscale.expand(B, 1).contiguous()), M, huber_px, iterations, step_tol=tol)
    e_out = p[:, 8] if free_e else E[:, 0]
    out = _radial_to_output(p, qscale, e_out)
    out[:, 4:8] /= TIME_SCALE_S
    return out.cpu().numpy()


def _on_cpu(device) -> bool:
    return device is None or torch.device(device).type == "cpu"


def _ragged_from_mask(mask: np.ndarray, *arrays: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
    """(start (B + 1,), [samples (E,) float64 ...]) of the masked entries of (B, N) arrays, row by row."""
    m = np.asarray(mask, bool)
    start = np.concatenate([[0], np.cumsum(m.sum(1))]).astype(np.int64)
    return start, [np.ascontiguousarray(np.asarray(a, np.float64)[m]) for a in arrays]


def _run_ranges(kernel, B: int, threads: int | None) -> None:
    """``kernel(b0, b1)`` over [0, B): one call, or contiguous ranges on ``threads`` threads (kernels release the
    GIL and write disjoint rows)."""
    n = max(1, min(int(threads or 1), B))
    if n == 1:
        kernel(0, B)
        return
    edges = np.linspace(0, B, n + 1).round().astype(np.int64)
    with ThreadPoolExecutor(n) as ex:
        list(ex.map(lambda i: kernel(int(edges[i]), int(edges[i + 1])), range(n)))


def _padded_chunks(start: np.ndarray, chunk: int, max_samples: int, *samples: np.ndarray):
    """Grouped samples as padded chunks for the torch solver: yields (problem indices (b,), mask (b, N), padded
    samples [(b, N) ...]) for chunks of at most ``chunk`` problems and ``max_samples`` padded samples, problems
    sorted by size (less padding)."""
    B = start.shape[0] - 1
    counts = np.diff(start)
    order = np.argsort(counts, kind="stable")
    i = 0
    while i < B:
        nmax = max(int(counts[order[min(i + chunk, B) - 1]]), 1)
        idx = order[i:i + max(1, min(chunk, max_samples // nmax))]
        lens = counts[idx]
        local = np.repeat(np.arange(idx.shape[0]), lens)
        ev = start[idx][local] + np.arange(local.shape[0]) - np.repeat(np.cumsum(lens) - lens, lens)
        mask, padded = pad_groups(local, idx.shape[0], *(s[ev] for s in samples))
        yield idx, mask, padded
        i += idx.shape[0]


# padded samples per torch fit call: bounds one LM call's (B, N, P) Jacobian to ~150 MB (P <= 9, float64)
_TORCH_CHUNK_SAMPLES = 2_000_000


def gather_groups(group_start: np.ndarray, sel: np.ndarray, cap: int | None, x: np.ndarray, y: np.ndarray,
                  t: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, ...]:
    """Grouped samples of the groups ``sel`` for the ``*_grouped`` fits: at most ``cap`` per group (None: all),
    evenly spaced in sample order.

    Args:
        group_start: (Q + 1,) int64 sample offsets of all groups; sel: (B,) groups wanted; x, y, t, s: (E,) samples.

    Returns:
        (start (B + 1,) int64, x, y, t, s (E',) float64).
    """
    sel = np.ascontiguousarray(sel, dtype=np.int64)
    gs = np.ascontiguousarray(group_start, dtype=np.int64)
    counts = gs[sel + 1] - gs[sel]
    E = int((counts if cap is None else np.minimum(counts, int(cap))).sum())
    start = np.empty(sel.shape[0] + 1, np.int64)
    out = [np.empty(E) for _ in range(4)]
    _k.gather_subsampled(gs, sel, -1 if cap is None else int(cap), x, y, t, s, start, *out)
    return (start, *out)


def _f64(a) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64)


def fit_circles_grouped(start: np.ndarray, x: np.ndarray, y: np.ndarray, t_s: np.ndarray, center0: np.ndarray,
                        radius0: np.ndarray, huber_px: float = 2.0, iterations: int = 30, device=None,
                        threads: int | None = 1, chunk: int = 1024) -> np.ndarray:
    """Time-varying circles of grouped event sets: problem b owns the samples ``start[b]:start[b + 1]``.

    Args:
        start: (B + 1,) int64 sample offsets, ascending; x, y, t_s: (E,) samples (t_s seconds from each
            problem's reference time); center0, radius0, huber_px, iterations: as ``fit_circles``.
        device: None / "cpu": the compiled kernels, on ``threads`` threads; another torch device: the batched
            torch solver in padded chunks of at most ``chunk`` problems.

    Returns:
        (B, 6) rows as ``fit_circles``.
    """
    start = np.ascontiguousarray(start, dtype=np.int64)
    B = start.shape[0] - 1
    if not _on_cpu(device):
        out = np.full((B, 6), np.nan)
        for idx, mask, (px, py, pt) in _padded_chunks(start, chunk, _TORCH_CHUNK_SAMPLES, x, y, t_s):
            out[idx] = _fit_circles_torch(px, py, pt, mask, center0[idx], radius0[idx], huber_px, iterations, device)
        return out
    out = np.empty((B, 6))
    xs, ys, ts, c0, r0 = _f64(x), _f64(y), _f64(t_s), _f64(center0).reshape(B, 2), _f64(radius0).reshape(B)
    _run_ranges(lambda b0, b1: _k.fit_circles_kernel(start, xs, ys, ts, c0, r0, float(huber_px), int(iterations),
                                                     TIME_SCALE_S, _k.CIRCLE_STEP_TOL, b0, b1, out), B, threads)
    return out


def fit_circles(x: np.ndarray, y: np.ndarray, t_s: np.ndarray, mask: np.ndarray, center0: np.ndarray,
                radius0: np.ndarray, huber_px: float = 2.0, iterations: int = 30, device=None) -> np.ndarray:
    """Time-varying circles of padded event sets.

    Args:
        x, y, t_s, mask: (B, N) padded samples (t_s seconds from each problem's reference time).
        center0: (B, 2) initial centres; radius0: (B,) initial radii (px).
        huber_px: PointToCircleDistThd; the residual is in px^2 so the Huber scale is huber_px^2.
        iterations: maximum LM iterations.
        device: None / "cpu" (compiled kernels) or a torch device (batched torch solver).

    Returns:
        (B, 6) rows (cx, cy, r_root, vx, vy, r_root_rate) at the reference time; velocities per second,
        radius r(t) = (r_root + r_root_rate t)^2.
    """
    if not _on_cpu(device):
        return _fit_circles_torch(x, y, t_s, mask, center0, radius0, huber_px, iterations, device)
    start, (xs, ys, ts) = _ragged_from_mask(mask, x, y, t_s)
    return fit_circles_grouped(start, xs, ys, ts, center0, radius0, huber_px, iterations)


def fit_ellipses_grouped(start: np.ndarray, x: np.ndarray, y: np.ndarray, t_s: np.ndarray, circles: np.ndarray,
                         huber_px: float = 2.0, iterations: int = 50, device=None, side: np.ndarray | None = None,
                         edge_offset: np.ndarray | float | None = 0.0, model: str = "radial",
                         grazing_px: float | None = None, threads: int | None = 1, chunk: int = 1024) -> np.ndarray:
    """Time-varying ellipses of grouped event sets (problem b: samples ``start[b]:start[b + 1]``).

    Args: as ``fit_ellipses`` with (E,) samples (``side`` too) and (B + 1,) ``start``; device, threads, chunk as
    ``fit_circles_grouped`` (the algebraic model always runs on the torch solver).

    Returns:
        (B, 10) rows as ``fit_ellipses``.
    """
    if model not in ("radial", "algebraic"):
        raise ValueError(f"fit_ellipses: unknown model {model!r}")
    start = np.ascontiguousarray(start, dtype=np.int64)
    B = start.shape[0] - 1
    e_all = np.broadcast_to(np.asarray(0.0 if edge_offset is None else edge_offset, dtype=np.float64), (B,))
    if model == "algebraic" or not _on_cpu(device):
        out = np.full((B, 10), np.nan)
        samples = (x, y, t_s) if side is None else (x, y, t_s, side)
        for idx, mask, padded in _padded_chunks(start, chunk, _TORCH_CHUNK_SAMPLES, *samples):
            e_idx = None if edge_offset is None else e_all[idx]
            out[idx] = _fit_ellipses_torch(*padded[:3], mask, circles[idx], huber_px, iterations, device,
                                           side=padded[3] if side is not None else None, edge_offset=e_idx,
                                           model=model, grazing_px=grazing_px)
        return out
    if B == 0:
        return np.zeros((0, 10))
    free_e = side is not None and edge_offset is None
    p = np.empty((B, 9 if free_e else 8))
    qscale = np.empty(B)
    xs, ys, ts = _f64(x), _f64(y), _f64(t_s)
    ss = np.zeros_like(xs) if side is None else _f64(side)
    C, E = _f64(circles).reshape(B, 6), np.array(e_all, dtype=np.float64)  # writable: one kernel signature
    graze = side is not None and grazing_px is not None
    gpx = float(grazing_px) if graze else 0.0
    _run_ranges(lambda b0, b1: _k.fit_radial_ellipses_kernel(
        start, xs, ys, ts, ss, C, E, graze, gpx, float(huber_px), int(iterations), TIME_SCALE_S,
        _k.RADIAL_STEP_TOL[:p.shape[1]].copy(), b0, b1, p, qscale), B, threads)
    pt = torch.from_numpy(p)
    out = _radial_to_output(pt, torch.from_numpy(qscale)[:, None], pt[:, 8] if free_e else torch.from_numpy(E))
    out[:, 4:8] /= TIME_SCALE_S
    return out.numpy()


def fit_ellipses(x: np.ndarray, y: np.ndarray, t_s: np.ndarray, mask: np.ndarray, circles: np.ndarray,
                 huber_px: float = 2.0, iterations: int = 50, device=None, side: np.ndarray | None = None,
                 edge_offset: np.ndarray | float | None = 0.0, model: str = "radial",
                 grazing_px: float | None = None) -> np.ndarray:
    """Time-varying ellipses initialised from fitted circles (rows of ``fit_circles``).

    Args:
        x, y, t_s, mask: (B, N) padded samples (t_s seconds from each problem's reference time).
        circles: (B, 6) rows of ``fit_circles``.
        huber_px: Huber scale: px for the radial model, PointToCircleDistThd (scale thd^4) for the algebraic one.
        iterations: maximum LM iterations.
        device: None / "cpu" (compiled kernels; the algebraic model: the torch solver) or a torch device.
        side: (B, N) +1 (RUN cluster: leading edge) / -1 (CHASE: trailing edge) per sample (radial model; None:
            all 0, no edge offset).
        edge_offset: e in px, fixed: scalar or (B,); None: estimated per ellipse (radial model).
        model: "radial" (default) or "algebraic" (eKalibr's residual, no edge offset).
        grazing_px: with ``side``, leave out the trailing-edge samples farther than radius - grazing_px from the
            line of the centre's motion (pixels the disc only grazed; see ``_grazing``). None: keep all.

    Returns:
        (B, 10) rows (cx, cy, mx, my, vx, vy, mx_rate, my_rate, theta, e) at the reference time (rates per
        second); semi-axes r_x = m_x(t)^2, r_y = m_y(t)^2 along the axes rotated by -theta (for the radial
        model: at t = 0, both scaled by s(t) = 1 + k t, i.e. m_rate = m k / 2); e = the edge offset (px).
    """
    if model == "algebraic" or not _on_cpu(device):
        return _fit_ellipses_torch(x, y, t_s, mask, circles, huber_px, iterations, device, side, edge_offset, model,
                                   grazing_px)
    samples = (x, y, t_s) if side is None else (x, y, t_s, side)
    start, ragged = _ragged_from_mask(mask, *samples)
    return fit_ellipses_grouped(start, *ragged[:3], circles, huber_px, iterations, side=ragged[3] if side is not None
                                else None, edge_offset=edge_offset, model=model, grazing_px=grazing_px)
