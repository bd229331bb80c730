"""Rotation spline from the reference gyroscope (seed eq. 1, 5; pipeline §5.1) and IMU rotation extrinsics.

``fit_gyro_spline`` fits the SO3Spline R_b0_br(t) of the reference IMU to its gyroscope readings by
Gauss-Newton on the residual omega_b(t) - omega_meas, with banded normal equations (one 3x12 Jacobian
block per sample, w.r.t. the right perturbations of the 4 active knots). The gyro residuals are invariant
to a global left rotation of the spline: the gauge is fixed by a strong prior that keeps the first knot
where it is. The starting knots come from integrating the gyro (no guess is asked of the caller).

``align_imu_rotation`` (seed eq. 2-5; pipeline §5.1 step 3) recovers R_br_bi and dt_bi_to_br of a further
IMU with the spline fixed: FFT cross-correlation of the angular-speed norms for dt, Kabsch on the matched
angular velocities for R, then Gauss-Newton on omega_i = R_br_bi^T omega_br(t + dt).
"""
from __future__ import annotations

import math

import torch

from ekalibr_torch._functorch import is_batched
from ekalibr_torch.align._xcorr import xcorr_time_offset
from ekalibr_torch.errors import InvalidValueError, UnobservableError
from ekalibr_torch.lie import hat, quat_exp, quat_multiply, so3_exp
from ekalibr_torch.spline import SO3Spline, solve_banded_normal_equations

Tensor = torch.Tensor


def _prefix_quat_product(q: Tensor) -> Tensor:
    """Inclusive prefix products q_0 q_1 ... q_k (Hillis-Steele scan, log2(N) batched products)."""
    out = q.clone()
    shift = 1
    n = q.shape[0]
    while shift < n:
        out = torch.cat([out[:shift], quat_multiply(out[:-shift], out[shift:])], dim=0)
        shift *= 2
    return out / out.norm(dim=-1, keepdim=True)


def integrate_gyro(t_s: Tensor, gyro: Tensor) -> Tensor:
    """Unit quaternions R_b0_b(t_k) (w, x, y, z) from midpoint integration of body rates; q(t_0) = identity."""
    dt = (t_s[1:] - t_s[:-1])[:, None]
    w_mid = 0.5 * (gyro[1:] + gyro[:-1])
    inc = quat_exp(w_mid * dt)
    one = torch.zeros(1, 4, dtype=gyro.dtype, device=gyro.device)
    one[0, 0] = 1.0
    return _prefix_quat_product(torch.cat([one, inc], dim=0))


def fd_knot_jacobian(spline: SO3Spline, fn, h: float = 1e-7):
    """Residuals fn(spline) (N, m) and their (N, m, 3k) Jacobian w.r.t. the right perturbations of each row's
    k active knots, by forward differences with k*3 "coloured" perturbations of the whole spline.

    Row n depends on knots s_n..s_n+k-1 only, which have distinct indices mod k, so perturbing every knot
    of one residue class at once gives k*3 spline evaluations in total (the fused evaluation kernel is
    ~20x faster than forward-mode AD through the generic local evaluation). With h = 1e-7 the Jacobian is
    accurate to ~1e-7 relative, so Gauss-Newton still converges to the exact least-squares solution.
    Returns (res (N, m), jac (N, m, 3k), first_knot (N,)).
    """
    k = spline.order
    with torch.no_grad():
        base_delta = spline.delta.detach().clone()
        res, s = fn(spline)
        n, m = res.shape
        jac = torch.zeros(n, m, 3 * k, dtype=res.dtype, device=res.device)
        rows = torch.arange(n, device=res.device)
        for c in range(k):
            local = torch.remainder(c - s, k)
            for a in range(3):
                spline.delta.copy_(base_delta)
                spline.delta[c::k, a] += h
                rp, _ = fn(spline)
                jac[rows, :, 3 * local + a] = (rp - res) / h
        spline.delta.copy_(base_delta)
    return res, jac, s


def _gyro_blocks(spline: SO3Spline, t, meas: Tensor, offset=None, R_bi_br: Tensor | None = None):
    """Residuals R_bi_br omega_b(t) - meas and their (N, 3, 3k) Jacobians w.r.t. local knot perturbations."""

    def fn(spl):
        ev = spl.evaluate(t, offset, derivatives=1)
        w = ev.omega_b if R_bi_br is None else ev.omega_b @ R_bi_br.T
        return w - meas, ev.first_index

    return fd_knot_jacobian(spline, fn)


def _gyro_residuals(spline: SO3Spline, t, meas: Tensor) -> Tensor:
    return spline.evaluate(t, derivatives=1).omega_b - meas


def _gauge_block(k: int, dtype, device, weight: float):
    jac = torch.zeros(1, 3, 3 * k, dtype=dtype, device=device)
    jac[0, :, :3] = torch.eye(3, dtype=dtype, device=device) * weight
    return jac, torch.zeros(1, 3, dtype=dtype, device=device), torch.zeros(1, dtype=torch.int64, device=device)


def fit_gyro_spline(t_ns: Tensor, gyro: Tensor, dt_ns: int = 50_000_000, t_start_ns: int | None = None,
                    t_end_ns: int | None = None, iterations: int = 8, tol: float = 1e-9,
                    order: int = 4, init: SO3Spline | None = None,
                    cache: dict | None = None) -> tuple[SO3Spline, dict]:
    """Fit an SO3Spline R_b0_br(t) to the reference IMU's gyroscope (seed eq. 1: omega = R^T omega_w).

    Args:
        t_ns: (N,) int64 stamps of the reference IMU (its clock is the spline clock).
        gyro: (N, 3) rad/s body angular velocities.
        dt_ns: knot spacing (eKalibr: 2.5 * decay = 0.05 s).
        t_start_ns, t_end_ns: spline range (default: the samples' span).
        init: start from this spline's knots (same time layout) instead of the integrated gyro.
        cache: a dict that receives (and, when it already holds them, reuses) the Gauss-Newton Jacobian
            blocks; valid for a refit of the same stamps from a nearby solution (e.g. after subtracting a
            gyro bias: the Jacobian depends only on consecutive-knot rotations, which barely change).
    Returns:
        (spline, diagnostics {"iterations", "rms_rad_s", "max_step"}). Frame b0 = the reference IMU at the
        first knot (gauge); no autograd graph (an initialiser).
    """
    t_ns = torch.as_tensor(t_ns)
    gyro = torch.as_tensor(gyro, dtype=torch.float64)
    if t_ns.ndim != 1 or gyro.shape != (t_ns.shape[0], 3):
        raise InvalidValueError(f"fit_gyro_spline: expected t (N,) and gyro (N, 3), got {tuple(t_ns.shape)}, "
                                f"{tuple(gyro.shape)}")
    t0 = int(t_ns[0]) if t_start_ns is None else int(t_start_ns)
    t1 = int(t_ns[-1]) if t_end_ns is None else int(t_end_ns)
    if t1 - t0 < 2 * dt_ns:
        raise UnobservableError(f"fit_gyro_spline: {(t1 - t0) * 1e-9:.3f} s of gyro data is too short for knots "
                                f"every {dt_ns * 1e-9} s", {"span_s": (t1 - t0) * 1e-9})
    spline = SO3Spline.from_range(t0, t1, dt_ns, order=order, dtype=gyro.dtype, device=gyro.device)
    keep = (t_ns >= spline.t_min_ns) & (t_ns < spline.t_max_ns)
    t_ns, gyro = t_ns[keep], gyro[keep]
    with torch.no_grad():
        # starting knots: the integrated gyro at each knot's peak time (within O(dt^2) of the fit)
        t_s = (t_ns - t0).double() * 1e-9
        q_int = integrate_gyro(t_s, gyro)
        kt = (spline.knot_times_ns(t_s.device) - t0).double() * 1e-9
        idx = torch.searchsorted(t_s.contiguous(), kt.contiguous()).clamp(0, t_s.shape[0] - 1)
        if init is not None and init.num_knots == spline.num_knots and init.t0_ns == spline.t0_ns:
            spline.set_knots(init.knot_quaternions().detach())
        else:
            spline.set_knots(q_int[idx])
        k = spline.order
        gj, gr, gs = _gauge_block(k, gyro.dtype, gyro.device, weight=1e3)
        n_done, step = 0, math.inf
        jac = s = None
        if cache is not None and "jac" in cache and cache["jac"].shape[0] == t_ns.shape[0]:
            jac, s, step = cache["jac"], cache["first"], 0.0
        for n_done in range(1, iterations + 1):
            # chord Gauss-Newton: the Jacobian is recomputed only while the steps are large (it hardly
            # changes near the solution; the fixed point is the exact least-squares optimum either way)
            if jac is None or step > 1e-3:
                res, jac, s = _gyro_blocks(spline, t_ns, gyro)
                if cache is not None:
                    cache.update(jac=jac, first=s)
            else:
                res = _gyro_residuals(spline, t_ns, gyro)
            dx = solve_banded_normal_equations(torch.cat([jac, gj]), torch.cat([res, gr]), torch.cat([s, gs]),
                                               spline.num_knots, 3, prior=1e-9)
            spline.delta.copy_(dx)
            spline.retract_()
            step = float(dx.abs().max())
            if step < tol:
                break
        res = _gyro_residuals(spline, t_ns, gyro)
    return spline, {"iterations": n_done, "rms_rad_s": float(res.pow(2).mean().sqrt()), "max_step": step,
                    "num_knots": spline.num_knots, "num_samples": int(t_ns.shape[0])}


def kabsch(x: Tensor, y: Tensor, weights: Tensor | None = None) -> Tensor:
    """Rotation R minimising sum_n w_n |y_n - R x_n|^2 (Kabsch/Umeyama, no centring). x, y (N, 3) -> (3, 3).

    Plain differentiable torch (SVD); the gradient is unstable only when two singular values of the
    correlation matrix coincide, i.e. when the rotation is not determined.
    """
    w = torch.ones(x.shape[0], dtype=x.dtype, device=x.device) if weights is None else weights
    m = torch.einsum("n,ni,nj->ij", w, y, x)
    u, _, vh = torch.linalg.svd(m)
    d = torch.sign(torch.linalg.det(u @ vh))
    diag = torch.stack([torch.ones_like(d), torch.ones_like(d), d])
    return u @ torch.diag(diag) @ vh


def _valid_window(spline: SO3Spline, t_ns: Tensor, dt, pad_s: float) -> Tensor:
    tq = t_ns.double() * 1e-9 + dt
    return (tq >= spline.t_min_ns * 1e-9 + pad_s) & (tq < spline.t_max_ns * 1e-9 - pad_s)


def angular_speed_on_grid(spline: SO3Spline, step_s: float = 0.002, pad_s: float = 0.0):
    """(t_s (G,), |omega_b| (G,)) of the spline on a uniform grid over its valid range."""
    t0 = spline.t_min_ns * 1e-9 + pad_s
    t1 = spline.t_max_ns * 1e-9 - pad_s - 1e-9
    t = torch.arange(t0, t1, step_s, dtype=torch.float64, device=spline.q_ref.device)
    with torch.no_grad():
        w = spline.evaluate(t, derivatives=1).omega_b
    return t, w.norm(dim=-1)


def align_imu_rotation(spline: SO3Spline, t_ns: Tensor, gyro: Tensor, dt_init: float | None = None,
                       estimate_time_offset: bool = True, max_lag_s: float = 0.5, pad_s: float = 0.1,
                       iterations: int = 8, ref_t_ns: Tensor | None = None,
                       ref_gyro: Tensor | None = None, estimate_gyro_bias: bool = False) -> tuple[Tensor, Tensor, dict]:
    """Rotation extrinsic R_br_bi and time offset dt_bi_to_br of a further IMU, spline fixed (seed eq. 5).

    Args:
        spline: SO3Spline of the reference IMU (any world frame: only omega_b is used).
        t_ns, gyro: (N,) stamps on IMU i's clock and (N, 3) its gyro readings.
        dt_init: initial time offset; default from the FFT cross-correlation of the angular-speed norms
            (against ``ref_gyro`` at ``ref_t_ns`` if given, as eKalibr does, else against the spline).
        estimate_time_offset: refine dt in the Gauss-Newton (else keep dt_init or 0).
        estimate_gyro_bias: also estimate a constant bias b_i of IMU i's gyro (omega_i = R^T omega_br + b_i),
            returned in diagnostics["gyro_bias"] (rad/s, frame bi).
    Returns:
        (R_br_bi (3, 3), dt_bi_to_br 0-d tensor, diagnostics). Differentiable w.r.t. ``gyro`` through the
        Kabsch and the unrolled Gauss-Newton steps.

    Under ``torch.func.vmap`` (batched ``gyro``, spline knots or ``dt_init``) give ``dt_init`` (a float or a
    batched 0-d tensor: the cross-correlation is a discrete argmax); all ``iterations`` steps run (no early
    stop), a per-problem sample window becomes 0/1 weights, and the excitation check and the number-valued
    diagnostics are skipped (``diagnostics["batched"] = True``); the estimate equals the unbatched one.
    """
    t_ns = torch.as_tensor(t_ns)
    gyro = torch.as_tensor(gyro, dtype=torch.float64)
    diag: dict = {}
    batched = is_batched(gyro, spline.delta, spline.q_ref, dt_init)
    if batched:
        diag["batched"] = True
    if dt_init is None:
        if batched and estimate_time_offset:
            raise InvalidValueError("align_imu_rotation: under torch.func.vmap pass dt_init (the cross-correlation "
                                    "start of the time offset is a discrete argmax and cannot be batched)")
        if estimate_time_offset:
            t_b = t_ns.double() * 1e-9
            if ref_t_ns is not None:
                t_a, s_a = torch.as_tensor(ref_t_ns).double() * 1e-9, torch.as_tensor(ref_gyro).norm(dim=-1)
            else:
                t_a, s_a = angular_speed_on_grid(spline)
            dt0, xc = xcorr_time_offset(t_a, s_a, t_b, gyro.detach().norm(dim=-1), max_lag_s=max_lag_s)
            diag["xcorr"] = xc
        else:
            dt0 = 0.0
    elif is_batched(dt_init):
        dt0 = torch.as_tensor(dt_init).detach().to(gyro.dtype)  # one start per vmapped problem
    else:
        dt0 = float(dt_init)
    diag["dt_xcorr"] = None if is_batched(dt0) else dt0
    keep = _valid_window(spline, t_ns.to(gyro.device), dt0, pad_s)
    if is_batched(keep):
        # the window differs per problem: keep every sample and weight it 0/1 instead of selecting (the
        # zero-weight rows add nothing to Kabsch or the normal equations, so the estimate is the selected one)
        t_k, g_k, wk = t_ns, gyro, keep.to(gyro.dtype)
    else:
        t_k, g_k, wk = t_ns[keep.to(t_ns.device)], gyro[keep], None
        if t_k.shape[0] < 10:
            raise UnobservableError("align_imu_rotation: fewer than 10 gyro samples overlap the spline",
                                    {"n": int(t_k.shape[0])})
    dt = torch.as_tensor(dt0, dtype=gyro.dtype, device=gyro.device).clone()
    with torch.no_grad():
        w_br = spline.evaluate(t_k, offset_s=dt0, derivatives=1).omega_b
    R = kabsch(g_k, w_br, wk)
    # Kabsch excitation: the rotation needs angular velocity about >= 2 independent axes
    w_w = w_br if wk is None else w_br * wk[:, None]
    sv = torch.linalg.svdvals(w_w.T @ w_w / (w_br.shape[0] if wk is None else wk.sum())).sqrt()
    if not is_batched(sv):
        _check_excitation(sv, diag)
    bias = torch.zeros(3, dtype=gyro.dtype, device=gyro.device)
    ib = 3 + int(estimate_time_offset)
    eye = torch.eye(3, dtype=gyro.dtype, device=gyro.device).expand(t_k.shape[0], 3, 3)
    for it in range(iterations):
        ev = spline.evaluate(t_k, offset_s=dt, derivatives=2)
        w, a = ev.omega_b, ev.alpha_b
        pred = w @ R  # R^T w per row
        r = pred + bias - g_k
        r = (r if wk is None else r * wk[:, None]).reshape(-1)
        j_phi = hat(pred)  # d(Exp(-phi) R^T w)/dphi = hat(R^T w)
        cols = [j_phi]
        if estimate_time_offset:
            cols.append((a @ R)[..., None])
        if estimate_gyro_bias:
            cols.append(eye)
        jac = torch.cat(cols, dim=-1)
        if wk is not None:
            jac = jac * wk[:, None, None]
        jac = jac.reshape(-1, jac.shape[-1])
        h = jac.T @ jac
        dx = -torch.linalg.solve(h, jac.T @ r)
        R = R @ so3_exp(dx[:3])
        if estimate_time_offset:
            dt = dt + dx[3]
        if estimate_gyro_bias:
            bias = bias + dx[ib:ib + 3]
        # while a graph is recorded keep iterating: every step contracts the error of the unrolled derivative,
        # so it reaches the implicit-function derivative; stopping at the first tiny step (e.g. Kabsch at a
        # converged dt_init is already the optimum) left an O(residual) gradient error (0.1-3 % per entry)
        if not batched and not dx.requires_grad and float(dx.detach().abs().max()) < 1e-12:
            break
    if estimate_gyro_bias:
        diag["gyro_bias"] = bias
    diag.update({"iterations": it + 1, "num_samples": None if wk is not None else int(t_k.shape[0])})
    if not is_batched(R, dt, bias):
        with torch.no_grad():
            w = spline.evaluate(t_k, offset_s=dt.detach(), derivatives=1).omega_b
            diag["rms_rad_s"] = float((w @ R + bias - g_k).pow(2).mean().sqrt())
    return R, dt, diag


def _check_excitation(sv: Tensor, diag: dict) -> None:
    """Raise UnobservableError unless the angular velocity spans >= 2 axes (singular values sv (3,) rad/s)."""
    diag["omega_singular_values"] = sv.tolist()
    if float(sv[1]) < 1e-3 * max(float(sv[0]), 1e-12) or float(sv[0]) < 1e-6:
        raise UnobservableError(
            "align_imu_rotation: the angular velocity spans fewer than 2 axes (singular values "
            f"{[round(v, 6) for v in sv.tolist()]} rad/s): R_br_bi is unobservable; rotate about more axes",
            {"omega_singular_values": sv.tolist()})
