"""Batched robust space-time fits: time-varying circles (pipeline.md §2.7) and ellipses (§2.8).

Every candidate is fitted at once: events are padded into a (B, N) layout with a mask, and a
Levenberg-Marquardt loop with iteratively reweighted Huber weights runs on all B problems in torch float64
(per-problem damping, accept/reject per problem). Jacobians are analytic.

Time is measured from a per-problem reference stamp (the window's trigger time) and scaled by
``TIME_SCALE_S`` (10 ms) inside the solver for conditioning; the returned slopes are per second.

Circle (per event, px^2):     (x - cx)^2 + (y - cy)^2 - r^2,   c(t) = a t + b,  r(t) = m(t)^2,  m = a_m t + b_m
Ellipse (per event, px^4):    v_x^2 r_y^2 + v_y^2 r_x^2 - r_x^2 r_y^2,  v = R(theta) (p - c(t)),
                              r_x = m_x(t)^2, r_y = m_y(t)^2 (linear m_x, m_y), theta constant.
Huber scales: thd^2 for the circle, thd^4 for the ellipse (eKalibr's choices, thd = PointToCircleDistThd).
"""
from __future__ import annotations

from typing import Callable

import numpy as np
import torch

from ekalibr_torch._threads import torch_threads  # noqa: F401  (re-exported for the front end)

TIME_SCALE_S = 0.01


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
              mask: torch.Tensor, huber: float, iterations: int, lam0: float = 1e-3,
              step_tol: float | torch.Tensor = 1e-4, rel_tol: float = 1e-6) -> torch.Tensor:
    """Batched LM with Huber IRLS weights; converged problems drop out of the working set.

    Args:
        p0: (B, P) initial parameters.
        fn: (parameters (b, P), *data rows, jacobian: bool) -> (residuals (b, N), Jacobian (b, N, P) or None).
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
    r, _ = fn(p, *d, jacobian=False)
    cost = _huber_cost(r, m, huber)
    lam = torch.full((B,), lam0, dtype=p.dtype, device=p.device)
    eye = torch.eye(P, dtype=p.dtype, device=p.device)
    tol = torch.as_tensor(step_tol, dtype=p.dtype, device=p.device)
    need_j = True
    for _ in range(int(iterations)):
        if need_j:
            r, J = fn(p, *d, jacobian=True)
            w = torch.where(r.abs() <= huber, torch.ones_like(r), huber / r.abs().clamp_min(1e-300)) * m
            Jw = J * w[..., None]
            H = Jw.transpose(1, 2) @ J
            g = (Jw * r[..., None]).sum(1)
            diag = torch.diagonal(H, dim1=1, dim2=2)
            floor = 1e-12 * (diag.abs().amax(1, keepdim=True) + 1.0)
        Hd = H + (lam[:, None] * diag + floor)[..., None] * eye
        step = -torch.linalg.solve(Hd, g[..., None])[..., 0]
        step = torch.where(torch.isfinite(step), step, torch.zeros_like(step))
        p_new = p + step
        r_new, _ = fn(p_new, *d, jacobian=False)
        cost_new = _huber_cost(r_new, m, huber)
        better = (cost_new < cost) & torch.isfinite(cost_new)
        p = torch.where(better[:, None], p_new, p)
        rel = (cost - cost_new) / cost.clamp_min(1e-300)
        cost = torch.where(better, cost_new, cost)
        lam = torch.where(better, lam * 0.3, lam * 4.0).clamp(1e-9, 1e9)
        need_j = bool(better.any())
        # converged: small step relative to the parameters, tiny relative improvement, or damping exhausted
        small = (step.abs() <= tol).all(1)
        active = ~((better & ((rel < rel_tol) | small)) | (lam >= 1e4))
        if bool(active.all()):
            continue
        out[idx] = p
        if not bool(active.any()):
            return out
        # shrink the working set to the problems still iterating (H, g, diag are per problem: keep them)
        idx, p, cost, lam = idx[active], p[active], cost[active], lam[active]
        H, g, diag, floor = H[active], g[active], diag[active], floor[active]
        d = tuple(x[active] for x in d)
        m = m[active]
    out[idx] = p
    return out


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
    jb_m = -4.0 * m * m * m
    J = torch.stack([-2 * dx, -2 * dy, jb_m, -2 * dx * t, -2 * dy * t, jb_m * t], -1)
    return res, J


def fit_circles(x: np.ndarray, y: np.ndarray, t_s: np.ndarray, mask: np.ndarray, center0: np.ndarray,
                radius0: np.ndarray, huber_px: float = 2.0, iterations: int = 30, device=None) -> np.ndarray:
    """Time-varying circles of padded event sets.

    Args:
        x, y, t_s, mask: (B, N) padded samples (t_s seconds from each problem's reference time).
        center0: (B, 2) initial centres; radius0: (B,) initial radii (px).
        huber_px: PointToCircleDistThd; the residual is in px^2 so the Huber scale is huber_px^2.

    Returns:
        (B, 6) rows (cx, cy, r_root, vx, vy, r_root_rate) at the reference time; velocities per second,
        radius r(t) = (r_root + r_root_rate t)^2.
    """
    dt = torch.float64
    X = torch.as_tensor(x, dtype=dt, device=device)
    Y = torch.as_tensor(y, dtype=dt, device=device)
    T = torch.as_tensor(t_s, dtype=dt, device=device) / TIME_SCALE_S
    M = torch.as_tensor(mask, dtype=dt, device=device)
    p0 = torch.zeros((x.shape[0], 6), dtype=dt, device=device)
    p0[:, 0:2] = torch.as_tensor(center0, dtype=dt, device=device)
    p0[:, 2] = torch.as_tensor(np.sqrt(np.maximum(radius0, 1e-3)), dtype=dt, device=device)
    # stop at 1e-3 px on the centre, 1e-3 px per 10 ms on its velocity, ~1e-3 px on the radius
    tol = torch.tensor([1e-3, 1e-3, 1e-4, 1e-3, 1e-3, 1e-4], dtype=dt)
    p = robust_lm(p0, _circle_fn, (X, Y, T), M, huber_px ** 2, iterations, step_tol=tol)
    p[:, 3:6] /= TIME_SCALE_S
    return p.cpu().numpy()


def _ellipse_fn(p, x, y, t, jacobian=True):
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
    J = torch.stack([jbx, jby, jmx, jmy, jbx * t, jby * t, jmx * t, jmy * t, jth], -1)
    return res, J


def _conic_init(p0: torch.Tensor, X, Y, T, M) -> None:
    """Replace the circle's (m_x, m_y, theta) by a centred-conic fit where it is an ellipse (in place).

    With the centre motion of the circle removed, A u^2 + B u v + C v^2 = 1 is linear in (A, B, C); its
    eigen-decomposition gives the semi-axes and orientation. Starting there instead of at theta = 0 and equal
    axes (eKalibr's start, where theta is unobservable) cuts the LM iterations several-fold; the LM result is
    the same minimum. Samples far off the circle get Huber-like weights; non-elliptic fits keep the circle.
    """
    cx = p0[:, 0:1] + p0[:, 4:5] * T
    cy = p0[:, 1:2] + p0[:, 5:6] * T
    u, v = X - cx, Y - cy
    r = (p0[:, 2:3] + p0[:, 6:7] * T) ** 2
    dr = (torch.sqrt(u * u + v * v) - r).abs()
    w = M * torch.where(dr < 1.0, torch.ones_like(dr), 1.0 / dr.clamp_min(1e-9))
    F = torch.stack([u * u, u * v, v * v], -1)  # (B, N, 3)
    Fw = F * w[..., None]
    H = Fw.transpose(1, 2) @ F + 1e-9 * torch.eye(3, dtype=F.dtype, device=F.device)
    g = Fw.sum(1)
    abc = torch.linalg.solve(H, g[..., None])[..., 0]
    Q = torch.stack([abc[:, 0], 0.5 * abc[:, 1], 0.5 * abc[:, 1], abc[:, 2]], -1).reshape(-1, 2, 2)
    lam, V = torch.linalg.eigh(Q)  # ascending: lam[0] = 1 / r_major^2
    ok = torch.isfinite(lam).all(1) & (lam[:, 0] > 0)
    lam = torch.where(ok[:, None], lam, torch.ones_like(lam))
    rx, ry = lam[:, 0].rsqrt(), lam[:, 1].rsqrt()  # v_x along eigenvector 0
    # v = R(theta) (p - c) with R(theta)^T = [e0 e1]: e0 = (cos theta, -sin theta)
    theta = torch.atan2(-V[:, 1, 0], V[:, 0, 0])
    r0 = p0[:, 2] ** 2
    ok &= (rx / r0 < 2.0) & (ry / r0 > 0.5)  # keep the circle when the conic is implausible
    p0[:, 2] = torch.where(ok, rx.sqrt(), p0[:, 2])
    p0[:, 3] = torch.where(ok, ry.sqrt(), p0[:, 3])
    p0[:, 8] = torch.where(ok, theta, p0[:, 8])


def fit_ellipses(x: np.ndarray, y: np.ndarray, t_s: np.ndarray, mask: np.ndarray, circles: np.ndarray,
                 huber_px: float = 2.0, iterations: int = 50, device=None) -> np.ndarray:
    """Time-varying ellipses initialised from fitted circles (rows of ``fit_circles``).

    Returns:
        (B, 9) rows (cx, cy, mx, my, vx, vy, mx_rate, my_rate, theta) at the reference time (rates per second);
        semi-axes r_x = m_x(t)^2, r_y = m_y(t)^2 along the axes rotated by -theta.
    """
    dt = torch.float64
    X = torch.as_tensor(x, dtype=dt, device=device)
    Y = torch.as_tensor(y, dtype=dt, device=device)
    T = torch.as_tensor(t_s, dtype=dt, device=device) / TIME_SCALE_S
    M = torch.as_tensor(mask, dtype=dt, device=device)
    C = torch.as_tensor(circles, dtype=dt, device=device)
    p0 = torch.zeros((x.shape[0], 9), dtype=dt, device=device)
    p0[:, 0:2] = C[:, 0:2]
    p0[:, 2] = C[:, 2]
    p0[:, 3] = C[:, 2]
    p0[:, 4:6] = C[:, 3:5] * TIME_SCALE_S
    p0[:, 6] = C[:, 5] * TIME_SCALE_S
    p0[:, 7] = C[:, 5] * TIME_SCALE_S
    _conic_init(p0, X, Y, T, M)
    tol = torch.tensor([1e-3, 1e-3, 1e-4, 1e-4, 1e-3, 1e-3, 1e-4, 1e-4, 1e-3], dtype=dt)
    p = robust_lm(p0, _ellipse_fn, (X, Y, T), M, huber_px ** 4, iterations, step_tol=tol)
    p[:, 4:8] /= TIME_SCALE_S
    return p.cpu().numpy()
