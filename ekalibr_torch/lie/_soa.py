"""Structure-of-arrays SO(3) helpers: batch dimensions *trailing* (vectors (3, *B), matrices (3, 3, *B),
quaternions (4, *B), w first), so every op is one long contiguous elementwise loop -- on CPU 5x faster
than torch.matmul on (N, 3, 3) stacks of tiny matrices.

Singular points use the sanitised-operand pattern (series below a threshold, harmless operand in the
branch not taken), like ekalibr_torch.lie.
"""
from __future__ import annotations

import torch

Tensor = torch.Tensor


def mm(a: Tensor, b: Tensor) -> Tensor:
    """(3, 3, *B) @ (3, 3, *B) with broadcasting over B."""
    c = a[:, 0, None] * b[None, 0]
    if torch.is_grad_enabled() and (a.requires_grad or b.requires_grad):
        return c + a[:, 1, None] * b[None, 1] + a[:, 2, None] * b[None, 2]
    c.addcmul_(a[:, 1, None], b[None, 1])
    return c.addcmul_(a[:, 2, None], b[None, 2])


def mv(a: Tensor, v: Tensor) -> Tensor:
    """(3, 3, *B) @ (3, *B)."""
    return a[:, 0] * v[0] + a[:, 1] * v[1] + a[:, 2] * v[2]


def tr(a: Tensor) -> Tensor:
    return a.transpose(0, 1)


def const_mm(c: Tensor, b: Tensor) -> Tensor:
    """Constant (3, 3) matrix times (3, ..., *B): one GEMM over the flattened batch."""
    return torch.tensordot(c, b, dims=([1], [0]))


def eye_like(v: Tensor) -> Tensor:
    """(3, 3, *B) identity matching a (3, *B) tensor."""
    e = torch.eye(3, dtype=v.dtype, device=v.device)
    return e.reshape((3, 3) + (1,) * (v.ndim - 1)).expand((3, 3) + v.shape[1:])


def _mat(entries: list, like: Tensor) -> Tensor:
    """Stack 9 row-major entries (each *B) into a (3, 3, *B) matrix with one copy."""
    return torch.stack(entries).reshape((3, 3) + like.shape)


def hat(v: Tensor) -> Tensor:
    x, y, z = v[0], v[1], v[2]
    o = torch.zeros_like(x)
    return _mat([o, -z, y, z, o, -x, -y, x, o], x)


def cross(a: Tensor, b: Tensor) -> Tensor:
    return torch.stack([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _sym_plus_skew(diag: Tensor, skew: Tensor, sym: Tensor, v: Tensor) -> Tensor:
    """diag I + skew hat(v) + sym v v^T, built entry by entry (one stack; no 3x3 temporaries)."""
    x, y, z = v[0], v[1], v[2]
    sx, sy, sz = sym * x, sym * y, sym * z
    kx, ky, kz = skew * x, skew * y, skew * z
    xy, xz, yz = sx * y, sx * z, sy * z
    return _mat([diag + sx * x, xy - kz, xz + ky, xy + kz, diag + sy * y, yz - kx, xz - ky, yz + kx,
                 diag + sz * z], x)


def exp_and_jacobians(v: Tensor, want_jr: bool = True):
    """Exp(v) and Jr(v) (or None) for rotation vectors v (3, *B).

    Exp = I + a K + b K^2, Jr = I - b K + c K^2 with K^2 = v v^T - |v|^2 I, a = sin t / t,
    b = (1 - cos t) / t^2, c = (t - sin t) / t^3 (series below t^2 = 1e-2).
    """
    th2 = (v * v).sum(0)
    series = th2 < 1e-2
    t2s = torch.where(series, torch.ones_like(th2), th2)
    t = torch.sqrt(t2s)
    half = 0.5 * t
    sh = torch.sin(half)
    s = torch.sin(t)
    x = th2
    a = torch.where(series, 1.0 - x / 6.0 + x * x / 120.0 - x ** 3 / 5040.0, s / t)
    b = torch.where(series, 0.5 - x / 24.0 + x * x / 720.0 - x ** 3 / 40320.0, 0.5 * (sh / half) ** 2)
    rot = _sym_plus_skew(1.0 - b * th2, a, b, v)
    jr = None
    if want_jr:
        c = torch.where(series, 1.0 / 6.0 - x / 120.0 + x * x / 5040.0 - x ** 3 / 362880.0, (t - s) / (t2s * t))
        jr = _sym_plus_skew(1.0 - c * th2, -b, c, v)
    return rot, jr


def right_jacobian_inv(v: Tensor) -> Tensor:
    """Jr(v)^-1 = I + hat(v)/2 + d hat(v)^2, (3, 3, *B)."""
    th2 = (v * v).sum(0)
    series = th2 < 1e-2
    t2s = torch.where(series, torch.ones_like(th2), th2)
    t = torch.sqrt(t2s)
    half = 0.5 * t
    x = th2
    d = torch.where(series, 1.0 / 12.0 + x / 720.0 + x * x / 30240.0 + x ** 3 / 1209600.0,
                    1.0 / t2s - torch.cos(half) / (2.0 * t * torch.sin(half)))
    return _sym_plus_skew(1.0 - d * th2, torch.full_like(th2, 0.5), d, v)


def qmul(p: Tensor, q: Tensor) -> Tensor:
    w1, x1, y1, z1 = p[0], p[1], p[2], p[3]
    w2, x2, y2, z2 = q[0], q[1], q[2], q[3]
    return torch.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
                        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def qconj(q: Tensor) -> Tensor:
    return torch.stack([q[0], -q[1], -q[2], -q[3]])


def qlog(q: Tensor) -> Tensor:
    """Rotation vector (3, *B) of unit quaternions (4, *B) (sign-invariant)."""
    sign = torch.where(q[0] < 0, -torch.ones_like(q[0]), torch.ones_like(q[0]))
    w = q[0] * sign
    v = q[1:] * sign
    n2 = (v * v).sum(0)
    small = n2 < float(torch.finfo(q.dtype).eps)
    n = torch.sqrt(torch.where(small, torch.ones_like(n2), n2))
    w_safe = torch.where(small, w, torch.ones_like(w))
    f = torch.where(small, 2.0 / w_safe * (1.0 - n2 / (3.0 * w_safe * w_safe)), 2.0 * torch.atan2(n, w) / n)
    return f * v


def qmat(q: Tensor) -> Tensor:
    """Rotation matrix (3, 3, *B) of (normalised) quaternions (4, *B)."""
    q = q * torch.rsqrt((q * q).sum(0))
    w, x, y, z = q[0], q[1], q[2], q[3]
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    return _mat([1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy), 2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx),
                 2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy)], w)
