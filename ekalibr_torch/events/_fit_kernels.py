"""Compiled per-problem robust fits: the CPU path of ``ekalibr_torch.events._fit``.

The same Levenberg-Marquardt with Huber IRLS weights as ``_fit.robust_lm`` (same residuals, analytic
Jacobians, damping schedule, stopping rules and iteration caps; see that module for the models), written for one
problem at a time and looped over the problems by numba. Samples come grouped (ragged, no padding): problem b owns
samples ``start[b]:start[b + 1]``. The normal equations (P x P, P <= 9) are accumulated point by point, so no
(B, P, N) Jacobian is ever stored, and nothing is dispatched per iteration.

Why a second implementation of the maths: the batched torch solver runs on any torch device (the front end's
``device``) and is the reference these kernels are tested against; on the CPU the kernels are several times
faster, with the same results to ~1e-12 px (measured on 10 s of the default simulated stream, one thread, CPU
time: circle fits of 19k pairs 0.60 -> 0.11 s, ellipse refinement of 17k grid circles 1.09 -> 0.20 s; torch
spent most of its time dispatching small ops on (1024, 64) tensors).

Models: ``CIRCLE`` (6 parameters, residual px^2) and ``RADIAL`` ellipse (8 parameters with the edge offset
fixed, 9 with it free; residual px). Kernels release the GIL: disjoint problem ranges may run on threads.
"""
from __future__ import annotations

import math

import numpy as np

from ekalibr_torch._jit import njit

CIRCLE, RADIAL = 0, 1
# the damping schedule and the solver's constants: identical to ``_fit`` (imported there from here)
LM_DAMP_DOWN, LM_DAMP_UP, LM_DAMP_MIN, LM_DAMP_MAX, LM_DAMP_STOP = 0.3, 4.0, 1e-9, 1e9, 1e4
LM_LAMBDA0, LM_REL_TOL = 1e-3, 1e-6
# absolute step tolerances (a problem stops when every |step_i| <= tol_i after an accepted step), time scaled:
# circle (cx, cy, r_root, vx, vy, r_root_rate): 1e-3 px on the centre, 1e-3 px per 10 ms on its velocity, ~1e-3 px
# on the radius; radial ellipse (cx, cy, vx, vy, qa, qb, qc, k, e)
CIRCLE_STEP_TOL = np.array([1e-3, 1e-3, 1e-4, 1e-3, 1e-3, 1e-4])
RADIAL_STEP_TOL = np.array([1e-3, 1e-3, 1e-3, 1e-3, 1e-4, 1e-4, 1e-4, 1e-4, 1e-3])


# the sums over samples (cost, normal equations) are vectorised: that needs reassociation (results change at the
# rounding level only); no other fast-math flag (non-finite values are tested)
_FM = {"reassoc"}


@njit(fastmath=_FM)
def _residuals_jacobian(model, p, x, y, t, side, e_fixed, qscale, n, r, J):
    """Residuals r[:n] of one problem's samples at ``p`` and their Jacobian rows J[:, :n] (parameter-major), as
    ``_fit._circle_fn`` / ``_fit._ellipse_radial_fn``."""
    if model == CIRCLE:
        bx, by, bm, ax, ay, am = p[0], p[1], p[2], p[3], p[4], p[5]
        for i in range(n):
            dx = x[i] - (bx + ax * t[i])
            dy = y[i] - (by + ay * t[i])
            m = bm + am * t[i]
            rr = m * m
            r[i] = dx * dx + dy * dy - rr * rr
            j0 = dx * -2.0
            j1 = dy * -2.0
            j2 = m * m * m * -4.0
            J[0, i] = j0
            J[1, i] = j1
            J[2, i] = j2
            J[3, i] = j0 * t[i]
            J[4, i] = j1 * t[i]
            J[5, i] = j2 * t[i]
        return
    free_e = p.shape[0] > 8
    e = p[8] if free_e else e_fixed
    bx, by, ax, ay, k = p[0], p[1], p[2], p[3], p[7]
    qa, qb, qc = p[4] * qscale, p[5] * qscale, p[6] * qscale
    for i in range(n):
        vx = x[i] - (bx + ax * t[i])
        vy = y[i] - (by + ay * t[i])
        qvx = qa * vx + qb * vy
        qvy = qb * vx + qc * vy
        w = max(vx * qvx + vy * qvy, 1e-12)
        nn = max(math.sqrt(vx * vx + vy * vy), 1e-9)
        rho = math.sqrt(w)
        sr = (1.0 + k * t[i]) / rho  # s / rho: 1 / (radius along v)
        r[i] = nn - nn * sr - side[i] * e
        a = (1.0 - sr) / nn  # d res / d v = v (1 - s / rho) / n + s n Q v / rho^3
        g = nn * sr / w
        gx = a * vx + g * qvx
        gy = a * vy + g * qvy
        hq = 0.5 * g * qscale
        J[0, i] = -gx
        J[1, i] = -gy
        J[2, i] = -gx * t[i]
        J[3, i] = -gy * t[i]
        hvx = hq * vx
        J[4, i] = hvx * vx
        J[5, i] = hvx * (2.0 * vy)
        J[6, i] = (hq * vy) * vy
        J[7, i] = (-nn * t[i]) / rho
        if free_e:
            J[8, i] = -side[i]


@njit(fastmath=_FM)
def _huber_cost(r, m, n, huber):
    """sum_i m_i rho(r_i) with Ceres' Huber rho (r^2 inside, 2 a |r| - a^2 outside)."""
    cost = 0.0
    for i in range(n):
        ar = abs(r[i])
        cost += m[i] * (r[i] * r[i] if ar <= huber else 2.0 * huber * ar - huber * huber)
    return cost


@njit(fastmath=_FM)
def _normal_equations(r, m, J, n, huber, wJ, H, g):
    """H = J W J^T, g = J W r with the Huber IRLS weights W of the residuals ``r`` (masked by ``m``)."""
    P = H.shape[0]
    for i in range(n):
        ar = abs(r[i])
        wJ[0, i] = m[i] * (1.0 if ar <= huber else huber / max(ar, 1e-300))
    for a in range(P - 1, -1, -1):  # row 0 of wJ holds the weights until the last row is done
        for i in range(n):
            wJ[a, i] = wJ[0, i] * J[a, i]
    for a in range(P):
        acc = 0.0
        for i in range(n):
            acc += wJ[a, i] * r[i]
        g[a] = acc
        for b in range(a, P):
            acc = 0.0
            for i in range(n):
                acc += wJ[a, i] * J[b, i]
            H[a, b] = acc
            H[b, a] = acc


@njit
def _solve(A, b, out):
    """out = A^-1 b by Gaussian elimination with partial pivoting (A, b overwritten); non-finite where A is
    singular."""
    n = b.shape[0]
    for k in range(n):
        piv = k
        best = abs(A[k, k])
        for i in range(k + 1, n):
            if abs(A[i, k]) > best:
                best = abs(A[i, k])
                piv = i
        if piv != k:
            for j in range(n):
                tmp = A[k, j]
                A[k, j] = A[piv, j]
                A[piv, j] = tmp
            tmp = b[k]
            b[k] = b[piv]
            b[piv] = tmp
        for i in range(k + 1, n):
            f = A[i, k] / A[k, k]
            if f != 0.0:
                for j in range(k + 1, n):
                    A[i, j] -= f * A[k, j]
                b[i] -= f * b[k]
    for k in range(n - 1, -1, -1):
        acc = b[k]
        for j in range(k + 1, n):
            acc -= A[k, j] * out[j]
        out[k] = acc / A[k, k]


@njit
def _robust_lm(model, p, x, y, t, side, m, n, e_fixed, qscale, huber, iterations, step_tol, r, r_new, J, J_new, wJ):
    """One problem's LM (``_fit.robust_lm`` per row) on its n samples: ``p`` is updated in place.

    r, r_new: (>= n,) and J, J_new, wJ: (P, >= n) work arrays."""
    P = p.shape[0]
    H = np.empty((P, P))
    g = np.empty(P)
    A = np.empty((P, P))
    rhs = np.empty(P)
    step = np.empty(P)
    p_new = np.empty(P)
    # residuals and Jacobian at the candidate at once (as the torch solver): most steps are accepted, and then the
    # Jacobian is the next iteration's
    _residuals_jacobian(model, p, x, y, t, side, e_fixed, qscale, n, r, J)
    cost = _huber_cost(r, m, n, huber)
    lam = LM_LAMBDA0
    floor = 0.0
    need_h = True
    for _ in range(iterations):
        if need_h:
            _normal_equations(r, m, J, n, huber, wJ, H, g)
            dmax = 0.0
            for a in range(P):
                dmax = max(dmax, abs(H[a, a]))
            floor = 1e-12 * (dmax + 1.0)
        for a in range(P):
            for b in range(P):
                A[a, b] = H[a, b]
            A[a, a] = H[a, a] + (lam * H[a, a] + floor)
            rhs[a] = g[a]
        _solve(A, rhs, step)
        for a in range(P):
            s = -step[a]
            step[a] = s if math.isfinite(s) else 0.0
            p_new[a] = p[a] + step[a]
        _residuals_jacobian(model, p_new, x, y, t, side, e_fixed, qscale, n, r_new, J_new)
        cost_new = _huber_cost(r_new, m, n, huber)
        better = cost_new < cost and math.isfinite(cost_new)
        rel = (cost - cost_new) / max(cost, 1e-300)
        if better:
            p[:] = p_new
            cost = cost_new
            r, r_new = r_new, r
            J, J_new = J_new, J
            lam = lam * LM_DAMP_DOWN
        else:
            lam = lam * LM_DAMP_UP
        lam = min(max(lam, LM_DAMP_MIN), LM_DAMP_MAX)
        need_h = better
        small = True
        for a in range(P):
            if not abs(step[a]) <= step_tol[a]:
                small = False
        if (better and (rel < LM_REL_TOL or small)) or lam >= LM_DAMP_STOP:
            return


@njit
def _max_count(start, b0, b1):
    nmax = 1
    for b in range(b0, b1):
        nmax = max(nmax, start[b + 1] - start[b])
    return nmax


@njit
def fit_circles_kernel(start, x, y, t_s, center0, radius0, huber_px, iterations, time_scale, tol, b0, b1, out):
    """Rows ``b0:b1`` of ``out`` (B, 6): ``_fit.fit_circles`` of problem b on samples ``start[b]:start[b + 1]``.

    Args:
        start: (B + 1,) int64 sample offsets; x, y, t_s: (E,) float64 samples (t_s seconds from the problem's
            reference time); center0 (B, 2), radius0 (B,); time_scale: ``TIME_SCALE_S``; tol: ``CIRCLE_STEP_TOL``.
    """
    nmax = _max_count(start, b0, b1)
    t = np.empty(nmax)
    side = np.zeros(nmax)
    m = np.ones(nmax)
    r, r_new = np.empty(nmax), np.empty(nmax)
    J, J_new, wJ = np.empty((6, nmax)), np.empty((6, nmax)), np.empty((6, nmax))
    p = np.empty(6)
    huber = huber_px * huber_px
    for b in range(b0, b1):
        i0, i1 = start[b], start[b + 1]
        n = i1 - i0
        for i in range(n):
            t[i] = t_s[i0 + i] / time_scale
        p[0] = center0[b, 0]
        p[1] = center0[b, 1]
        p[2] = math.sqrt(max(radius0[b], 1e-3))
        p[3] = 0.0
        p[4] = 0.0
        p[5] = 0.0
        _robust_lm(CIRCLE, p, x[i0:i1], y[i0:i1], t, side, m, n, 0.0, 1.0, huber, iterations, tol, r, r_new, J, J_new, wJ)
        for a in range(3):
            out[b, a] = p[a]
            out[b, 3 + a] = p[3 + a] / time_scale
    return out


@njit
def _eigvals_sym2(a, b, c):
    """Eigenvalues (ascending) of [[a, b], [b, c]]."""
    m = 0.5 * (a + c)
    d = math.sqrt((0.5 * (a - c)) ** 2 + b * b)
    return m - d, m + d


@njit
def _centred_conic(C, x, y, t, n, qabc):
    """``_fit._centred_conic`` of one problem: the conic (A, B, C) into ``qabc``; returns ok."""
    F = np.empty(3)
    H = np.zeros((3, 3))
    g = np.zeros(3)
    for i in range(n):
        u = x[i] - (C[0] + C[3] * t[i])
        v = y[i] - (C[1] + C[4] * t[i])
        rr = C[2] + C[5] * t[i]
        dr = abs(math.sqrt(u * u + v * v) - rr * rr)
        w = 1.0 if dr < 1.0 else 1.0 / max(dr, 1e-9)
        F[0] = u * u
        F[1] = u * v
        F[2] = v * v
        for a in range(3):
            g[a] += w * F[a]
            for b in range(3):
                H[a, b] += w * F[a] * F[b]
    for a in range(3):
        H[a, a] += 1e-9
    _solve(H, g, qabc)
    lo, hi = _eigvals_sym2(qabc[0], 0.5 * qabc[1], qabc[2])
    r0 = C[2] * C[2]
    if not (math.isfinite(lo) and math.isfinite(hi) and lo > 0):
        return False
    return (1.0 / math.sqrt(lo)) / r0 < 2.0 and (1.0 / math.sqrt(hi)) / r0 > 0.5


@njit
def fit_radial_ellipses_kernel(start, x, y, t_s, side, circles, e_fixed, grazing, grazing_px, huber_px, iterations,
                               time_scale, tol, b0, b1, out, qscale_out):
    """Rows ``b0:b1`` of ``out`` (B, 8 or 9): the radial-model LM parameters of ``_fit.fit_ellipses`` (time still
    scaled), ``qscale_out`` (B,) their Q scale.

    Args:
        start: (B + 1,) int64 sample offsets; x, y, t_s, side: (E,) float64 samples; circles: (B, 6) rows of
            ``fit_circles``; e_fixed: (B,) edge offsets (used with 8 columns: with 9 the offset is fitted);
            grazing: apply the grazing rule of ``_fit._grazing`` with margin ``grazing_px`` (else keep every
            sample); tol: (P,) ``RADIAL_STEP_TOL``.
    """
    P = out.shape[1]
    nmax = _max_count(start, b0, b1)
    t = np.empty(nmax)
    m = np.ones(nmax)
    r, r_new = np.empty(nmax), np.empty(nmax)
    J, J_new, wJ = np.empty((P, nmax)), np.empty((P, nmax)), np.empty((P, nmax))
    p = np.empty(P)
    C = np.empty(6)
    qabc = np.empty(3)
    for b in range(b0, b1):
        i0, i1 = start[b], start[b + 1]
        n = i1 - i0
        xb, yb, sb = x[i0:i1], y[i0:i1], side[i0:i1]
        for i in range(n):
            t[i] = t_s[i0 + i] / time_scale
        for a in range(6):
            C[a] = circles[b, a]
        r0 = max(C[2] ** 2, 1e-3)
        qscale = 1.0 / (r0 * r0)
        # the circle's rates in scaled time, as _fit's p0c
        for a in range(3, 6):
            C[a] = C[a] * time_scale
        ok = _centred_conic(C, xb, yb, t, n, qabc)
        p[0] = circles[b, 0]
        p[1] = circles[b, 1]
        p[2] = circles[b, 3] * time_scale
        p[3] = circles[b, 4] * time_scale
        if ok:
            p[4] = qabc[0] / qscale
            p[5] = qabc[1] / qscale * 0.5
            p[6] = qabc[2] / qscale
        else:
            p[4] = 1.0
            p[5] = 0.0
            p[6] = 1.0
        p[7] = 2.0 * circles[b, 5] * time_scale / circles[b, 2]
        if P > 8:
            p[8] = 0.0
        if grazing:
            radius = circles[b, 2] ** 2
            vn = max(math.sqrt(p[2] ** 2 + p[3] ** 2), 1e-12)
            for i in range(n):
                ux = xb[i] - (p[0] + p[2] * t[i])
                uy = yb[i] - (p[1] + p[3] * t[i])
                lateral = abs(ux * p[3] - uy * p[2]) / vn
                m[i] = 0.0 if (sb[i] < 0 and lateral > radius - grazing_px) else 1.0
        else:
            m[:n] = 1.0
        _robust_lm(RADIAL, p, xb, yb, t, sb, m, n, e_fixed[b], qscale, huber_px, iterations, tol, r, r_new, J, J_new, wJ)
        out[b, :] = p
        qscale_out[b] = qscale
    return out


@njit
def gather_subsampled(group_start, sel, cap, x, y, t, s, start, xo, yo, to, so):
    """Samples of the groups ``sel`` (group g: ``group_start[g]:group_start[g + 1]``) into float64 arrays, problem
    b = group sel[b] in ``start[b]:start[b + 1]`` (``start`` (B + 1,) filled here): at most ``cap`` samples per
    group (cap < 0: all), evenly spaced: sample pos of n -> group sample (pos * count) // n."""
    B = sel.shape[0]
    start[0] = 0
    for b in range(B):
        g = sel[b]
        cnt = group_start[g + 1] - group_start[g]
        n = cnt if cap < 0 else min(cnt, cap)
        start[b + 1] = start[b] + n
    for b in range(B):
        g0 = group_start[sel[b]]
        cnt = group_start[sel[b] + 1] - g0
        n = start[b + 1] - start[b]
        for pos in range(n):
            i = g0 + (pos * cnt) // max(n, 1)
            o = start[b] + pos
            xo[o] = x[i]
            yo[o] = y[i]
            to[o] = t[i]
            so[o] = s[i]
