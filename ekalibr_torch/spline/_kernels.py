"""Fused evaluation kernels for the uniform splines, written as straight-line elementwise code.

The kernels take per-query gathered data as separate (N,) component tensors (a structure-of-arrays
layout: no tiny trailing dimensions, so every op is one long vectorised loop) and the blending
coefficients as Python floats (constants for the compiler). They run eagerly, or through
``torch.compile`` (one fused C++ loop) when :func:`set_backend` selects it; both give the same numbers.
Autograd flows through either.
"""
from __future__ import annotations

import os
import threading
from functools import lru_cache

import torch

from ekalibr_torch.spline.basis import horner, poly_coeffs

# Eager by default: the first torch.compile of a kernel costs tens of seconds (minutes on a busy 2-core
# machine), which only pays off for long benchmark-style runs; opt in with set_backend("compiled"/"auto").
_BACKEND = os.environ.get("EKALIBR_SPLINE_BACKEND", "eager")  # "eager" | "compiled" | "auto"
_COMPILE_MIN_QUERIES = 50_000
_lock = threading.Lock()
_compile_failed: set = set()


def set_backend(name: str) -> None:
    """Select the spline kernel backend: "eager", "compiled" (torch.compile) or "auto".

    "auto" uses the compiled kernel for large query batches (>= 50k) once it compiled successfully and
    falls back to eager otherwise (e.g. no C++ compiler) -- the numbers are the same either way.
    """
    global _BACKEND
    if name not in ("eager", "compiled", "auto"):
        raise ValueError(f"set_backend: expected 'eager', 'compiled' or 'auto', got {name!r}")
    _BACKEND = name


def get_backend() -> str:
    return _BACKEND


def _map_time(t, t0, offset, dt_ns: int, dtype):
    """(s int64, u float) with t + offset = t0 + (s + u) dt; t int64 ns or float s, t0 a 0-d int64 ns tensor."""
    if t.dtype == torch.int64:
        rel = t - t0
        s0 = torch.div(rel, dt_ns, rounding_mode="floor")
        x = (rel - s0 * dt_ns).to(dtype) * (1.0 / dt_ns)
    else:
        xf = (t.to(dtype) - t0.to(dtype) * 1e-9) * (1e9 / dt_ns)
        s0f = torch.floor(xf)
        s0 = s0f.to(torch.int64)
        x = xf - s0f
    if offset is not None:
        x = x + offset * (1e9 / dt_ns)
    fl = torch.floor(x)
    return s0 + fl.to(torch.int64), x - fl

# ------------------------------------------------------------------------------------------------- R^n
@lru_cache(maxsize=None)
def _rn_kernel(order: int, orders: tuple, dt_ns: int):
    coefs = {n: poly_coeffs(order, n, dt_ns * 1e-9, False) for n in orders if n < order}

    def kernel(knots: torch.Tensor, t: torch.Tensor, t0: torch.Tensor, offset):
        """Returns (s (N,) unclamped first knot index, tuple of the requested derivatives, each (N, d))."""
        s, u = _map_time(t, t0, offset, dt_ns, knots.dtype)
        sc = s.clamp(0, knots.shape[0] - order)  # out-of-range queries are reported by the caller
        outs = {n: None for n in orders}
        for j in range(order):
            pj = knots[sc + j]  # (N, d)
            for n in coefs:
                w = horner(coefs[n][j], u)[:, None]
                outs[n] = w * pj if outs[n] is None else outs[n] + w * pj
        return s, tuple(outs[n] if outs[n] is not None else torch.zeros_like(knots[sc]) for n in orders)

    return kernel


# ------------------------------------------------------------------------------------------------ SO(3)
def _qexp_parts(vx, vy, vz, eps: float):
    """Half-angle quaternion of Exp(v) with a sanitised small-angle branch: returns (w, sx, sy, sz)."""
    th2 = vx * vx + vy * vy + vz * vz
    small = th2 < eps
    th = torch.sqrt(torch.where(small, torch.ones_like(th2), th2))
    half = 0.5 * th
    w = torch.where(small, 1.0 - th2 * 0.125, torch.cos(half))
    s = torch.where(small, 0.5 - th2 / 48.0, torch.sin(half) / th)
    return w, s * vx, s * vy, s * vz


def _rotate_inv(w, x, y, z, vx, vy, vz):
    """R(q)^T v for unit q = (w, x, y, z): v + w t + r x t with r = -(x, y, z), t = 2 r x v."""
    rx, ry, rz = -x, -y, -z
    tx = 2.0 * (ry * vz - rz * vy)
    ty = 2.0 * (rz * vx - rx * vz)
    tz = 2.0 * (rx * vy - ry * vx)
    return (vx + w * tx + (ry * tz - rz * ty),
            vy + w * ty + (rz * tx - rx * tz),
            vz + w * tz + (rx * ty - ry * tx))


@lru_cache(maxsize=None)
def _so3_kernel(order: int, max_deriv: int, dt_ns: int, eps: float):
    coefs = [poly_coeffs(order, n, dt_ns * 1e-9, True) for n in range(max_deriv + 1)]

    def kernel(q_table, d_table, t, t0, offset):
        """q_table (n, 4) knot quaternions, d_table (n-1, 3) Log(R_{i-1}^-1 R_i), t (N,), t0 0-d ns.

        Returns (s (N,) unclamped, R (N, 3, 3), q (N, 4), omega_b (N, 3) | None, alpha_b (N, 3) | None).
        """
        s, u = _map_time(t, t0, offset, dt_ns, q_table.dtype)
        sc = s.clamp(0, q_table.shape[0] - order)
        q0 = q_table[sc]
        qw, qx, qy, qz = q0[:, 0], q0[:, 1], q0[:, 2], q0[:, 3]
        wx = wy = wz = None
        ax = ay = az = None
        for j in range(1, order):
            dj = d_table[sc + (j - 1)]
            dx, dy, dz = dj[:, 0], dj[:, 1], dj[:, 2]
            lam = horner(coefs[0][j], u)
            ew, ex, ey, ez = _qexp_parts(lam * dx, lam * dy, lam * dz, eps)
            # q <- q * e
            qw, qx, qy, qz = (qw * ew - qx * ex - qy * ey - qz * ez,
                              qw * ex + qx * ew + qy * ez - qz * ey,
                              qw * ey - qx * ez + qy * ew + qz * ex,
                              qw * ez + qx * ey - qy * ex + qz * ew)
            if max_deriv >= 1:
                dl = horner(coefs[1][j], u)
                vx, vy, vz = dl * dx, dl * dy, dl * dz
                if wx is None:
                    wx, wy, wz = vx, vy, vz
                    if max_deriv >= 2:
                        ddl = horner(coefs[2][j], u)
                        ax, ay, az = ddl * dx, ddl * dy, ddl * dz
                else:
                    rx, ry, rz = _rotate_inv(ew, ex, ey, ez, wx, wy, wz)
                    wx, wy, wz = rx + vx, ry + vy, rz + vz
                    if max_deriv >= 2:
                        ddl = horner(coefs[2][j], u)
                        bx, by, bz = _rotate_inv(ew, ex, ey, ez, ax, ay, az)
                        # alpha <- A^T alpha + ddl*delta + omega_new x (dl*delta)
                        ax = bx + ddl * dx + (wy * vz - wz * vy)
                        ay = by + ddl * dy + (wz * vx - wx * vz)
                        az = bz + ddl * dz + (wx * vy - wy * vx)
        # the product of unit quaternions drifts from unit norm only at round-off level
        inv = torch.rsqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        qw, qx, qy, qz = qw * inv, qx * inv, qy * inv, qz * inv
        xx, yy, zz = qx * qx, qy * qy, qz * qz
        xy, xz, yz = qx * qy, qx * qz, qy * qz
        wx_, wy_, wz_ = qw * qx, qw * qy, qw * qz
        rot = torch.stack([1 - 2 * (yy + zz), 2 * (xy - wz_), 2 * (xz + wy_),
                           2 * (xy + wz_), 1 - 2 * (xx + zz), 2 * (yz - wx_),
                           2 * (xz - wy_), 2 * (yz + wx_), 1 - 2 * (xx + yy)], dim=-1).reshape(-1, 3, 3)
        quat = torch.stack([qw, qx, qy, qz], dim=-1)
        omega = torch.stack([wx, wy, wz], dim=-1) if max_deriv >= 1 else None
        alpha = torch.stack([ax, ay, az], dim=-1) if max_deriv >= 2 else None
        return s, rot, quat, omega, alpha

    return kernel


def _maybe_compiled(kind: str, key: tuple, fn, n_queries: int, requires_grad: bool):
    backend = _BACKEND
    if backend == "eager" or (backend == "auto" and n_queries < _COMPILE_MIN_QUERIES):
        return fn
    if (kind, key) in _compile_failed:
        return fn
    return _compiled(kind, key, fn)


@lru_cache(maxsize=None)
def _compiled(kind: str, key: tuple, fn):
    try:
        return torch.compile(fn, dynamic=True, fullgraph=False)
    except Exception:  # pragma: no cover - no compiler available
        _compile_failed.add((kind, key))
        return fn


def run_rn(knots, t, t0, offset, order: int, orders: tuple, dt_ns: int):
    key = (order, tuple(orders), dt_ns)
    fn = _rn_kernel(*key)
    kfn = _maybe_compiled("rn", key, fn, t.shape[0], knots.requires_grad)
    try:
        return kfn(knots, t, t0, offset)
    except Exception:
        if kfn is fn:
            raise
        _compile_failed.add(("rn", key))
        return fn(knots, t, t0, offset)


def run_so3(q_table, d_table, t, t0, offset, order: int, max_deriv: int, dt_ns: int):
    eps = float(torch.finfo(q_table.dtype).eps)
    key = (order, max_deriv, dt_ns, eps)
    fn = _so3_kernel(*key)
    kfn = _maybe_compiled("so3", key, fn, t.shape[0], q_table.requires_grad)
    try:
        return kfn(q_table, d_table, t, t0, offset)
    except Exception:
        if kfn is fn:
            raise
        _compile_failed.add(("so3", key))
        return fn(q_table, d_table, t, t0, offset)
