"""SO(3) on plain tensors: exp/log, hat/vee, Jacobians, quaternion <-> matrix.

Every function accepts any leading batch shape, float32 or float64, on any device. Singular points
(the identity, angles within 1e-6 of pi) are handled with the "sanitise the operand before
torch.where" pattern: the operand of every sqrt/division is replaced by a harmless value in the
branch that is not taken, so both values *and gradients* stay finite and exact there.

Conventions: quaternions are (w, x, y, z) and Hamilton (q1 * q2 composes rotations like matrices);
``so3_exp(phi)`` is the rotation by |phi| about phi/|phi|; the right Jacobian satisfies
``Exp(phi + d) ~= Exp(phi) Exp(J_r(phi) d)`` and the left one ``Exp(phi + d) ~= Exp(J_l(phi) d) Exp(phi)``.
"""
from __future__ import annotations

import torch

from ekalibr_torch.errors import ShapeError

Tensor = torch.Tensor


def _check_last(name: str, x: Tensor, dims: tuple[int, ...]) -> None:
    if not isinstance(x, torch.Tensor):
        raise ShapeError(f"{name}: expected a torch.Tensor of shape (..., {', '.join(map(str, dims))}), got {type(x).__name__}")
    if tuple(x.shape[x.ndim - len(dims):]) != dims or x.ndim < len(dims):
        raise ShapeError(f"{name}: expected shape (..., {', '.join(map(str, dims))}), got {tuple(x.shape)}")


def _small_threshold(dtype: torch.dtype) -> float:
    # Below this squared angle a two-term Taylor series is exact to machine precision.
    return float(torch.finfo(dtype).eps)


def hat(v: Tensor) -> Tensor:
    """Skew-symmetric matrix of v: hat(v) @ w == cross(v, w). (..., 3) -> (..., 3, 3)."""
    _check_last("hat.v", v, (3,))
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(v.shape[:-1] + (3, 3))


def vee(m: Tensor) -> Tensor:
    """Inverse of hat (antisymmetric part). (..., 3, 3) -> (..., 3)."""
    _check_last("vee.m", m, (3, 3))
    return 0.5 * torch.stack(
        [m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], dim=-1
    )


def _angle_terms(phi: Tensor):
    """theta^2, a boolean 'small' mask and a sanitised theta (1 where small)."""
    theta2 = (phi * phi).sum(-1)
    small = theta2 < _small_threshold(phi.dtype)
    theta = torch.sqrt(torch.where(small, torch.ones_like(theta2), theta2))
    return theta2, small, theta


def so3_exp(phi: Tensor) -> Tensor:
    """Rotation matrix Exp(phi). (..., 3) rad -> (..., 3, 3)."""
    _check_last("so3_exp.phi", phi, (3,))
    theta2, small, theta = _angle_terms(phi)
    # A = sin(t)/t, B = (1 - cos t)/t^2 = 0.5 * (sin(t/2)/(t/2))^2 (no cancellation)
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    half = 0.5 * theta
    b = torch.where(small, 0.5 - theta2 / 24.0, 0.5 * (torch.sin(half) / half) ** 2)
    k = hat(phi)
    eye = torch.eye(3, dtype=phi.dtype, device=phi.device).expand(k.shape)
    return eye + a[..., None, None] * k + b[..., None, None] * (k @ k)


def quat_exp(phi: Tensor) -> Tensor:
    """Unit quaternion (w, x, y, z) of Exp(phi). (..., 3) -> (..., 4)."""
    _check_last("quat_exp.phi", phi, (3,))
    theta2, small, theta = _angle_terms(phi)
    half = 0.5 * theta
    w = torch.where(small, 1.0 - theta2 / 8.0, torch.cos(half))
    s = torch.where(small, 0.5 - theta2 / 48.0, torch.sin(half) / theta)
    return torch.cat([w[..., None], s[..., None] * phi], dim=-1)


def quat_log(q: Tensor) -> Tensor:
    """Rotation vector of a unit quaternion (w, x, y, z), in [0, pi]. (..., 4) -> (..., 3).

    q and -q give the same result (the sign is chosen so that w >= 0).
    """
    _check_last("quat_log.q", q, (4,))
    sign = torch.where(q[..., :1] < 0, -torch.ones_like(q[..., :1]), torch.ones_like(q[..., :1]))
    q = q * sign
    w = q[..., 0]
    v = q[..., 1:]
    n2 = (v * v).sum(-1)
    small = n2 < _small_threshold(q.dtype)
    n = torch.sqrt(torch.where(small, torch.ones_like(n2), n2))
    # 2*atan2(n, w)/n, with its series 2/w * (1 - n^2/(3 w^2)) near the identity (w ~ 1 there)
    w_safe = torch.where(small, w, torch.ones_like(w))
    factor = torch.where(small, 2.0 / w_safe * (1.0 - n2 / (3.0 * w_safe * w_safe)), 2.0 * torch.atan2(n, w) / n)
    return factor[..., None] * v


def quat_to_matrix(q: Tensor) -> Tensor:
    """Rotation matrix of a quaternion (w, x, y, z) (normalised first). (..., 4) -> (..., 3, 3)."""
    _check_last("quat_to_matrix.q", q, (4,))
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    m = torch.stack(
        [1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy),
         2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx),
         2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy)], dim=-1)
    return m.reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat(r: Tensor) -> Tensor:
    """Unit quaternion (w, x, y, z), w >= 0, of a rotation matrix. (..., 3, 3) -> (..., 4).

    Shepperd's method: of the four algebraically equal candidates, the one built from the largest of
    (trace, R00, R11, R22) is used, so no candidate divides by a small number; the square-root
    operands of the unused candidates are clamped so their gradients stay finite.
    """
    _check_last("matrix_to_quat.r", r, (3, 3))
    r00, r01, r02 = r[..., 0, 0], r[..., 0, 1], r[..., 0, 2]
    r10, r11, r12 = r[..., 1, 0], r[..., 1, 1], r[..., 1, 2]
    r20, r21, r22 = r[..., 2, 0], r[..., 2, 1], r[..., 2, 2]
    tr = r00 + r11 + r22
    one = torch.ones_like(tr)
    cands = []
    # each candidate: (4 * the dominant component^2) = d, then q = [...] / (2 sqrt(d))
    d0 = 1 + tr
    d1 = 1 + r00 - r11 - r22
    d2 = 1 - r00 + r11 - r22
    d3 = 1 - r00 - r11 + r22
    ds = torch.stack([d0, d1, d2, d3], dim=-1)
    best = ds.argmax(dim=-1)
    for i, (d, comps) in enumerate([
        (d0, lambda s: (s * s, r21 - r12, r02 - r20, r10 - r01)),
        (d1, lambda s: (r21 - r12, s * s, r01 + r10, r02 + r20)),
        (d2, lambda s: (r02 - r20, r01 + r10, s * s, r12 + r21)),
        (d3, lambda s: (r10 - r01, r02 + r20, r12 + r21, s * s)),
    ]):
        s = torch.sqrt(torch.where(best == i, d, one).clamp_min(1e-30))
        c = comps(s)
        cands.append(torch.stack(c, dim=-1) / (2.0 * s[..., None]))
    q = torch.zeros(r.shape[:-2] + (4,), dtype=r.dtype, device=r.device)
    for i in range(4):
        q = torch.where((best == i)[..., None], cands[i], q)
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)


def so3_log(r: Tensor) -> Tensor:
    """Rotation vector phi with Exp(phi) = R, |phi| in [0, pi]. (..., 3, 3) -> (..., 3).

    Goes through the quaternion (Shepperd) so that it is accurate near the identity and near pi.
    """
    _check_last("so3_log.r", r, (3, 3))
    return quat_log(matrix_to_quat(r))


def quat_multiply(q1: Tensor, q2: Tensor) -> Tensor:
    """Hamilton product q1 * q2 of (w, x, y, z) quaternions (broadcasting)."""
    _check_last("quat_multiply.q1", q1, (4,))
    _check_last("quat_multiply.q2", q2, (4,))
    w1, x1, y1, z1 = q1.unbind(-1)
    w2, x2, y2, z2 = q2.unbind(-1)
    return torch.stack([
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    ], dim=-1)


def quat_conjugate(q: Tensor) -> Tensor:
    """Inverse of a unit quaternion."""
    _check_last("quat_conjugate.q", q, (4,))
    return q * torch.tensor([1.0, -1.0, -1.0, -1.0], dtype=q.dtype, device=q.device)


def quat_rotate(q: Tensor, v: Tensor) -> Tensor:
    """Rotate vectors v (..., 3) by unit quaternions q (..., 4): R(q) v."""
    _check_last("quat_rotate.q", q, (4,))
    _check_last("quat_rotate.v", v, (3,))
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * torch.linalg.cross(u.expand_as(v) if u.shape != v.shape else u, v, dim=-1)
    return v + w * t + torch.linalg.cross(u.expand_as(t) if u.shape != t.shape else u, t, dim=-1)


def quat_xyzw_to_wxyz(q: Tensor) -> Tensor:
    """Reorder (x, y, z, w) -> (w, x, y, z) (scipy/ROS/Eigen coeffs -> library order)."""
    _check_last("quat_xyzw_to_wxyz.q", q, (4,))
    return torch.cat([q[..., 3:], q[..., :3]], dim=-1)


def quat_wxyz_to_xyzw(q: Tensor) -> Tensor:
    """Reorder (w, x, y, z) -> (x, y, z, w)."""
    _check_last("quat_wxyz_to_xyzw.q", q, (4,))
    return torch.cat([q[..., 1:], q[..., :1]], dim=-1)


def so3_compose(r1: Tensor, r2: Tensor) -> Tensor:
    """R1 @ R2 (broadcasting)."""
    return r1 @ r2


def so3_inverse(r: Tensor) -> Tensor:
    """R^T."""
    _check_last("so3_inverse.r", r, (3, 3))
    return r.transpose(-1, -2)


def _jacobian_coeffs(phi: Tensor):
    """b = (1 - cos t)/t^2, c = (t - sin t)/t^3, d = 1/t^2 - cot(t/2)/(2 t), with series near 0."""
    theta2 = (phi * phi).sum(-1)
    # Series below t^2 = 1e-2: truncation error < 1e-17 there, while the closed forms of c and d cancel.
    series = theta2 < 1e-2
    t2s = torch.where(series, torch.ones_like(theta2), theta2)
    t = torch.sqrt(t2s)
    half = 0.5 * t
    b_closed = 0.5 * (torch.sin(half) / half) ** 2
    c_closed = (t - torch.sin(t)) / (t2s * t)
    d_closed = 1.0 / t2s - torch.cos(half) / (2.0 * t * torch.sin(half))
    x = theta2
    b_ser = 0.5 - x / 24.0 + x * x / 720.0 - x ** 3 / 40320.0
    c_ser = 1.0 / 6.0 - x / 120.0 + x * x / 5040.0 - x ** 3 / 362880.0
    d_ser = 1.0 / 12.0 + x / 720.0 + x * x / 30240.0 + x ** 3 / 1209600.0
    b = torch.where(series, b_ser, b_closed)
    c = torch.where(series, c_ser, c_closed)
    d = torch.where(series, d_ser, d_closed)
    return b, c, d


def so3_right_jacobian(phi: Tensor) -> Tensor:
    """J_r(phi) = I - b K + c K^2, K = hat(phi). (..., 3) -> (..., 3, 3)."""
    _check_last("so3_right_jacobian.phi", phi, (3,))
    b, c, _ = _jacobian_coeffs(phi)
    k = hat(phi)
    eye = torch.eye(3, dtype=phi.dtype, device=phi.device).expand(k.shape)
    return eye - b[..., None, None] * k + c[..., None, None] * (k @ k)


def so3_left_jacobian(phi: Tensor) -> Tensor:
    """J_l(phi) = J_r(-phi) = I + b K + c K^2."""
    _check_last("so3_left_jacobian.phi", phi, (3,))
    return so3_right_jacobian(-phi)


def so3_right_jacobian_inv(phi: Tensor) -> Tensor:
    """J_r(phi)^-1 = I + K/2 + d K^2 (finite for |phi| < 2 pi)."""
    _check_last("so3_right_jacobian_inv.phi", phi, (3,))
    _, _, d = _jacobian_coeffs(phi)
    k = hat(phi)
    eye = torch.eye(3, dtype=phi.dtype, device=phi.device).expand(k.shape)
    return eye + 0.5 * k + d[..., None, None] * (k @ k)


def so3_left_jacobian_inv(phi: Tensor) -> Tensor:
    """J_l(phi)^-1 = J_r(-phi)^-1."""
    _check_last("so3_left_jacobian_inv.phi", phi, (3,))
    return so3_right_jacobian_inv(-phi)
