"""Camera projection models: pinhole + radial-tangential and Kannala-Brandt 4 (equidistant fisheye).

Frames and units: points ``p_c`` are in the camera frame c (x right, y down, z forward), in metres.
Normalised image coordinates are ``(X/Z, Y/Z)`` before distortion ("undistorted") or after it
("distorted"). Pixels follow OpenCV: the centre of the top-left pixel is (0, 0), u to the right, v down.
Intrinsics are the flat vector ``[fx, fy, cx, cy]`` in pixels (no skew).

Models (both identical to OpenCV, so ``to_opencv`` / ``from_opencv`` round-trip exactly):

* ``PinholeRadtan`` - OpenCV's 5-coefficient model, order ``(k1, k2, p1, p2, k3)`` (eKalibr/veta
  ``pinhole_brown_t2``, pipeline.md section 3.1): with r^2 = x^2 + y^2,
  ``x_d = x (1 + k1 r^2 + k2 r^4 + k3 r^6) + 2 p1 x y + p2 (r^2 + 2 x^2)`` and
  ``y_d = y (1 + k1 r^2 + k2 r^4 + k3 r^6) + p1 (r^2 + 2 y^2) + 2 p2 x y``; ``u = fx x_d + cx``.
* ``KannalaBrandt4`` - OpenCV's fisheye model, ``dist = (k1, k2, k3, k4)``: with theta = atan2(r, 1),
  ``theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)`` and
  ``(x_d, y_d) = (theta_d / r) (x, y)``.

Validity (``valid`` returned by ``project``): a point is valid iff it is finite, in front of the camera
(``z > sqrt(eps)`` of the dtype, 1.5e-8 m in float64) and the distortion is monotonic between the optical
axis and the point, so that each valid pixel has exactly one valid preimage:

* radtan: the radial map ``r -> r (1 + k1 r^2 + k2 r^4 + k3 r^6)`` must have a positive derivative
  ``1 + 3 k1 s + 5 k2 s^2 + 7 k3 s^3`` (s = r^2) on all of [0, r^2] (checked exactly: at s and at the real
  roots of its derivative inside (0, s)), and the full 2x2 distortion Jacobian (tangential terms included)
  must have a positive determinant at the point. OpenCV models fold over beyond that radius.
* KB4: ``d theta_d / d theta = 1 + 3 k1 t + 5 k2 t^2 + 7 k3 t^3 + 9 k4 t^4`` (t = theta^2) must be positive
  at 16 evenly spaced t in (0, theta^2] (a sampled check: a fold narrower than theta^2 / 16 could be missed).

Invalid points never produce NaN/Inf: their operand is replaced by the optical axis before any division
("sanitise the operand before torch.where"), so they return the principal point (cx, cy) and exactly zero,
finite gradients. ``in_image`` tests the image rectangle separately.

The functional cores (``project_radtan``, ``project_kb4``, ``distort_radtan``, ``undistort_radtan``,
``undistort_kb4``) are pure tensor functions: any broadcastable leading batch dims, no data-dependent
Python control flow, so they work under ``torch.func.vmap`` / ``jacrev``. They check shapes, not values.

kornia is used where it is exact: ``kornia.geometry.calibration.distort_points`` (Brown-Conrady, matches
cv2.projectPoints to 1e-13 px in float64) and ``kornia.geometry.camera.distort_points_kannala_brandt``
(matches cv2.fisheye.projectPoints; NaN-free gradient at the principal point in kornia 0.9.2). Undistortion is
our own: kornia's ``undistort_points`` is a fixed number of fixed-point steps with no convergence test that
silently cycles far from the centre (kornia #4285, #3273) and converges only linearly;
``undistort_points_kannala_brandt`` is 10 unchecked Gauss-Newton steps from theta = sqrt(r_d). Here both
inverses are Newton iterations with a convergence/validity mask and an implicit-function gradient.
"""
from __future__ import annotations

import copy as _copy
import math
from typing import ClassVar

import numpy as np
import torch
from kornia.geometry.calibration import distort_points as _kornia_distort_points
from kornia.geometry.camera import distort_points_affine as _kornia_affine
from kornia.geometry.camera import distort_points_kannala_brandt as _kornia_kb
from torch import nn

from ekalibr_torch.errors import ConvergenceError, InvalidValueError, ShapeError

Tensor = torch.Tensor

__all__ = [
    "CameraModel",
    "KannalaBrandt4",
    "PinholeRadtan",
    "distort_radtan",
    "in_image",
    "project_kb4",
    "project_radtan",
    "undistort_kb4",
    "undistort_radtan",
]

_KB_SAMPLES = 16  # theta^2 samples of the KB4 monotonicity check


# ----------------------------------------------------------------------------------------------- helpers
def _check_last(name: str, x: Tensor, n: int) -> None:
    if not isinstance(x, torch.Tensor):
        raise ShapeError(f"{name}: expected a torch.Tensor of shape (..., {n}), got {type(x).__name__}")
    if x.ndim < 1 or x.shape[-1] != n:
        raise ShapeError(f"{name}: expected shape (..., {n}), got {tuple(x.shape)}")
    if not x.is_floating_point():
        raise InvalidValueError(f"{name}: expected a floating-point tensor, got dtype {x.dtype}")


def _z_eps(dtype: torch.dtype) -> float:
    return math.sqrt(float(torch.finfo(dtype).eps))


def _max_r2(dtype: torch.dtype) -> float:
    # r^6 must not overflow inside the polynomial (0 * inf would be NaN even with zero distortion).
    return float(torch.finfo(dtype).max) ** (1.0 / 3.0) / 8.0


def _default_tol(dtype: torch.dtype) -> float:
    """Default undistortion tolerance on the reprojected pixel [px]."""
    return 1e-9 if dtype == torch.float64 else 1e-3


def _front_and_normalise(p_c: Tensor) -> tuple[Tensor, Tensor]:
    """(in_front mask (...), normalised xy (...,2)) with behind-camera points replaced by the axis."""
    z = p_c[..., 2]
    in_front = (z > _z_eps(p_c.dtype)) & torch.isfinite(p_c).all(-1)
    axis = torch.cat([torch.zeros_like(p_c[..., :2]), torch.ones_like(p_c[..., 2:])], dim=-1)
    p_safe = torch.where(in_front[..., None], p_c, axis)
    xy = p_safe[..., :2] / p_safe[..., 2:3]
    return in_front, xy


def _radtan_parts(xy: Tensor, dist: Tensor):
    """(x, y, r2, radial, (j00, j01, j11)) of the radtan map at xy (...,2): its symmetric 2x2 Jacobian entries."""
    x, y = xy.unbind(-1)
    k1, k2, p1, p2, k3 = dist.unbind(-1)
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    d_radial = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)  # d radial / d r^2
    j00 = radial + 2.0 * x * x * d_radial + 2.0 * p1 * y + 6.0 * p2 * x
    j11 = radial + 2.0 * y * y * d_radial + 6.0 * p1 * y + 2.0 * p2 * x
    j01 = 2.0 * x * y * d_radial + 2.0 * p1 * x + 2.0 * p2 * y
    return x, y, r2, radial, (j00, j01, j11)


def _radtan_with_jacobian(xy: Tensor, dist: Tensor) -> tuple[Tensor, Tensor]:
    """Distorted normalised point (...,2) and its 2x2 Jacobian w.r.t. xy (...,2,2), hand-written for Newton."""
    x, y, r2, radial, (j00, j01, j11) = _radtan_parts(xy, dist)
    _, _, p1, p2, _ = dist.unbind(-1)
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    jac = torch.stack([j00, j01, j01, j11], dim=-1).reshape(j00.shape + (2, 2))
    return torch.stack([xd, yd], dim=-1), jac


def _radtan_monotonic(xy: Tensor, dist: Tensor) -> Tensor:
    """Validity rule of the radtan model (module docstring); no gradient flows through it."""
    return _radtan_monotonic_jacobian(xy, dist)[0]


def _radtan_monotonic_jacobian(xy: Tensor, dist: Tensor):
    """(validity of :func:`_radtan_monotonic`, the Jacobian entries (j00, j01, j11) at xy where valid, at 0
    elsewhere) -- the projection's Jacobian reuses the entries the validity rule needs."""
    xy, dist = xy.detach(), dist.detach()
    k1, k2, _, _, k3 = dist.unbind(-1)
    s = (xy * xy).sum(-1)

    def g(t: Tensor) -> Tensor:  # d r_d / d r as a polynomial in t = r^2
        return 1.0 + t * (3.0 * k1 + t * (5.0 * k2 + t * 7.0 * k3))

    ok = (g(s) > 0) & (s < _max_r2(s.dtype))
    # Critical points of g: 21 k3 t^2 + 10 k2 t + 3 k1 = 0, with the cancellation-free quadratic formula.
    a, b, c = 21.0 * k3, 10.0 * k2, 3.0 * k1
    disc = b * b - 4.0 * a * c
    q = -0.5 * (b + torch.copysign(disc.clamp(min=0.0).sqrt(), b))
    real = disc >= 0
    for num, den in ((q, a), (c, q)):
        has = real & (den != 0)
        root = torch.where(has, num / torch.where(has, den, torch.ones_like(den)), -torch.ones_like(den))
        inside = has & (root > 0) & (root < s)
        ok = ok & (~inside | (g(torch.where(inside, root, torch.zeros_like(root))) > 0))
    _, _, _, _, (j00, j01, j11) = _radtan_parts(torch.where(ok[..., None], xy, torch.zeros_like(xy)), dist)
    det = j00 * j11 - j01 * j01
    return ok & (det > 0), (j00, j01, j11)


def _kb4_poly(theta: Tensor, dist: Tensor) -> tuple[Tensor, Tensor]:
    """theta_d(theta) and d theta_d / d theta."""
    k1, k2, k3, k4 = dist.unbind(-1)
    t = theta * theta
    theta_d = theta * (1.0 + t * (k1 + t * (k2 + t * (k3 + t * k4))))
    slope = 1.0 + t * (3.0 * k1 + t * (5.0 * k2 + t * (7.0 * k3 + t * 9.0 * k4)))
    return theta_d, slope


def _kb4_monotonic(theta: Tensor, dist: Tensor) -> Tensor:
    """Sampled monotonicity check of the KB4 model on [0, theta] (module docstring)."""
    theta, dist = theta.detach(), dist.detach()
    frac = torch.arange(1, _KB_SAMPLES + 1, dtype=theta.dtype, device=theta.device) / _KB_SAMPLES
    t = (theta * theta)[..., None] * frac  # (..., S)
    k1, k2, k3, k4 = (k[..., None] for k in dist.unbind(-1))
    slope = 1.0 + t * (3.0 * k1 + t * (5.0 * k2 + t * (7.0 * k3 + t * 9.0 * k4)))
    return (slope > 0).all(-1)


def _broadcast_leading(*xs: Tensor) -> list[Tensor]:
    shape = torch.broadcast_shapes(*(x.shape[:-1] for x in xs))
    return [x.expand(shape + x.shape[-1:]) for x in xs]


# ------------------------------------------------------------------------------------- functional cores
def distort_radtan(xy: Tensor, dist: Tensor) -> Tensor:
    """Apply OpenCV radial-tangential distortion to normalised coordinates (no validity check).

    Args:
        xy: (..., 2) undistorted normalised image coordinates (X/Z, Y/Z), unitless.
        dist: (..., 5) OpenCV coefficients (k1, k2, p1, p2, k3); leading dims broadcast with ``xy``.

    Returns:
        (..., 2) distorted normalised coordinates.

    Raises:
        ShapeError: if a trailing dimension is wrong.
    """
    _check_last("distort_radtan.xy", xy, 2)
    _check_last("distort_radtan.dist", dist, 5)
    # kornia's pixel->pixel function with K = new_K = I is exactly the normalised-plane map (the divide and
    # multiply by 1 are exact); it needs an N axis, which we add and remove.
    eye = torch.eye(3, dtype=xy.dtype, device=xy.device)
    return _kornia_distort_points(xy[..., None, :], eye, dist, new_K=eye)[..., 0, :]


def project_radtan(p_c: Tensor, intrinsics: Tensor, dist: Tensor) -> tuple[Tensor, Tensor]:
    """Project camera-frame points with the pinhole + radial-tangential (OpenCV 5) model.

    Args:
        p_c: (..., 3) points in the camera frame c [m].
        intrinsics: (..., 4) [fx, fy, cx, cy] [px]; leading dims broadcast.
        dist: (..., 5) (k1, k2, p1, p2, k3); leading dims broadcast.

    Returns:
        uv: (..., 2) pixels (OpenCV convention); the principal point for invalid points (always finite).
        valid: (...) bool, in front of the camera and inside the monotonic region (module docstring).

    Raises:
        ShapeError: if a trailing dimension is wrong.
    """
    uv, valid, _ = _project_radtan(p_c, intrinsics, dist)
    return uv, valid


def _project_radtan(p_c: Tensor, intrinsics: Tensor, dist: Tensor):
    """(uv, valid, (xy, in_front, radtan Jacobian entries)) of :func:`project_radtan`."""
    _check_last("project_radtan.p_c", p_c, 3)
    _check_last("project_radtan.intrinsics", intrinsics, 4)
    _check_last("project_radtan.dist", dist, 5)
    in_front, xy = _front_and_normalise(p_c)
    ok, entries = _radtan_monotonic_jacobian(xy, dist)
    valid = in_front & ok
    xy = torch.where(valid[..., None], xy, torch.zeros_like(xy))
    uv = _kornia_affine(distort_radtan(xy, dist), intrinsics)
    return uv, valid.expand(uv.shape[:-1]), (xy, in_front, entries)


def project_radtan_with_jacobian(p_c: Tensor, intrinsics: Tensor, dist: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """:func:`project_radtan` and its analytic Jacobian d uv / d p_c (..., 2, 3) (zero for invalid points).

    uv and valid are those of :func:`project_radtan` (the same ops); the Jacobian is
    diag(fx, fy) d distort / d xy d xy / d p_c, hand-written: the batch solver needs it for every observation
    in every iteration, and forward-mode AD through the kornia distortion cost ~40 % of the camera-IMU batch.
    """
    uv, valid, (xy, in_front, (j00, j01, j11)) = _project_radtan(p_c, intrinsics, dist)
    if torch.is_grad_enabled() and (p_c.requires_grad or dist.requires_grad):
        _, _, _, _, (j00, j01, j11) = _radtan_parts(xy, dist)  # the validity rule's entries are detached
    # d distort / d xy: the entries of the validity rule (equal to those at the masked xy where valid; the
    # Jacobian is zeroed elsewhere) times d xy / d p_c = [[1/z, 0, -x/z], [0, 1/z, -y/z]], entry by entry
    iz = 1.0 / torch.where(in_front, p_c[..., 2], torch.ones_like(p_c[..., 2]))
    ax, ay = -xy[..., 0] * iz, -xy[..., 1] * iz
    f = intrinsics[..., :2]
    fx, fy = f[..., 0], f[..., 1]
    jac = torch.stack([fx * (j00 * iz), fx * (j01 * iz), fx * (j00 * ax + j01 * ay),
                       fy * (j01 * iz), fy * (j11 * iz), fy * (j01 * ax + j11 * ay)], dim=-1)
    return uv, valid, jac.reshape(iz.shape + (2, 3)) * valid[..., None, None].to(jac.dtype)


def project_kb4(p_c: Tensor, intrinsics: Tensor, dist: Tensor) -> tuple[Tensor, Tensor]:
    """Project camera-frame points with the Kannala-Brandt 4 / OpenCV fisheye model.

    Args:
        p_c: (..., 3) points in the camera frame c [m].
        intrinsics: (..., 4) [fx, fy, cx, cy] [px]; leading dims broadcast.
        dist: (..., 4) (k1, k2, k3, k4); leading dims broadcast.

    Returns:
        uv: (..., 2) pixels (OpenCV convention); the principal point for invalid points (always finite).
        valid: (...) bool, in front of the camera (theta < pi/2) and theta_d monotonic on [0, theta].

    Raises:
        ShapeError: if a trailing dimension is wrong.
    """
    _check_last("project_kb4.p_c", p_c, 3)
    _check_last("project_kb4.intrinsics", intrinsics, 4)
    _check_last("project_kb4.dist", dist, 4)
    in_front, xy = _front_and_normalise(p_c)
    r2 = (xy.detach() * xy.detach()).sum(-1)
    valid = in_front & (r2 < _max_r2(r2.dtype)) & _kb4_monotonic(torch.atan(r2.sqrt()), dist)
    xy = torch.where(valid[..., None], xy, torch.zeros_like(xy))
    intrinsics, dist = _broadcast_leading(intrinsics, dist)
    # kornia switches to the affine map for r^2 <= 1e-8: off by at most fx r^3 / 3 (1.3e-10 px at fx = 400),
    # with a zero derivative w.r.t. k1..k4 there (the true one is O(r^3)); accepted for its NaN-free gradient.
    uv = _kornia_kb(xy, torch.cat([intrinsics, dist], dim=-1))
    return uv, valid.expand(uv.shape[:-1])


def _pixels_to_normalised(uv: Tensor, intrinsics: Tensor) -> Tensor:
    fx, fy, cx, cy = intrinsics.unbind(-1)
    return torch.stack([(uv[..., 0] - cx) / fx, (uv[..., 1] - cy) / fy], dim=-1)


def _solve2(jac: Tensor, r: Tensor) -> Tensor:
    """jac^-1 r for (...,2,2) and (...,2); a singular jac gives a finite (garbage) step."""
    a, b, c, d = jac[..., 0, 0], jac[..., 0, 1], jac[..., 1, 0], jac[..., 1, 1]
    det = a * d - b * c
    det = torch.where(det.abs() > 1e-300, det, torch.ones_like(det))
    return torch.stack([(d * r[..., 0] - b * r[..., 1]) / det, (a * r[..., 1] - c * r[..., 0]) / det], dim=-1)


def undistort_radtan(
    uv: Tensor, intrinsics: Tensor, dist: Tensor, max_iter: int = 20, tol: float | None = None
) -> tuple[Tensor, Tensor]:
    """Invert the pinhole + radtan projection: pixels -> undistorted normalised coordinates.

    Newton's method on ``distort_radtan(x) = x_d`` started at x_d (``max_iter`` steps, no early exit, so it
    is vmap-safe). The iterations run without gradient; one final Newton step is taken with gradient, which
    gives the exact implicit-function derivative w.r.t. ``uv``, ``intrinsics`` and ``dist`` at convergence.

    Args:
        uv: (..., 2) distorted pixels (OpenCV convention).
        intrinsics: (..., 4) [fx, fy, cx, cy] [px]; leading dims broadcast.
        dist: (..., 5) (k1, k2, p1, p2, k3); leading dims broadcast.
        max_iter: number of Newton steps.
        tol: convergence threshold on the reprojected pixel error [px]; default 1e-9 (float64), 1e-3 otherwise.

    Returns:
        xy: (..., 2) undistorted normalised coordinates (X/Z, Y/Z); finite, meaningless where not converged.
        converged: (...) bool: reprojection error <= tol and the solution lies in the valid region of
        ``project_radtan`` (so a pixel on the far side of a fold counts as not converged).

    Raises:
        ShapeError: if a trailing dimension is wrong.
    """
    _check_last("undistort_radtan.uv", uv, 2)
    _check_last("undistort_radtan.intrinsics", intrinsics, 4)
    _check_last("undistort_radtan.dist", dist, 5)
    tol = _default_tol(uv.dtype) if tol is None else float(tol)
    target = _pixels_to_normalised(uv, intrinsics)
    t0, d0 = target.detach(), dist.detach()
    x = t0
    for _ in range(int(max_iter)):
        f, jac = _radtan_with_jacobian(x, d0)
        x = x - _solve2(jac, f - t0)
        x = torch.where(torch.isfinite(x), x, t0)
    x = torch.where(_radtan_monotonic(x, d0)[..., None], x, torch.zeros_like(x))  # keep the last step finite
    _, jac = _radtan_with_jacobian(x, d0)
    xy = x - _solve2(jac, distort_radtan(x, dist) - target)  # implicit-gradient step
    converged = _radtan_converged(xy, target, intrinsics, dist, tol)
    return xy, converged


def _radtan_converged(xy: Tensor, target: Tensor, intrinsics: Tensor, dist: Tensor, tol: float) -> Tensor:
    res = _reprojection_px(distort_radtan(xy.detach(), dist.detach()), target.detach(), intrinsics.detach())
    return (res <= tol) & _radtan_monotonic(xy, dist) & torch.isfinite(xy).all(-1)


def _reprojection_px(xd: Tensor, target: Tensor, intrinsics: Tensor) -> Tensor:
    """Max-norm pixel residual between two normalised distorted points; NaN counts as inf."""
    err = ((xd - target) * intrinsics[..., :2]).abs().amax(-1)
    return torch.where(torch.isnan(err), torch.full_like(err, math.inf), err)


def _small_rd2(dtype: torch.dtype) -> float:
    # Below this squared distorted radius tan(theta)/theta_d = 1 + (1/3 - k1) theta_d^2 + O(theta_d^4) is exact.
    return math.sqrt(float(torch.finfo(dtype).eps))


def undistort_kb4(
    uv: Tensor, intrinsics: Tensor, dist: Tensor, max_iter: int = 20, tol: float | None = None
) -> tuple[Tensor, Tensor]:
    """Invert the KB4 projection: pixels -> undistorted normalised coordinates (tan(theta) along the ray).

    Scalar Newton on ``theta_d(theta) = |x_d|`` from theta = |x_d|, clamped to [0, pi/2); gradients as in
    :func:`undistort_radtan` (one final implicit step). Near the principal point a Taylor series replaces
    tan(theta)/theta_d so values and gradients stay finite there.

    Args:
        uv: (..., 2) distorted pixels (OpenCV convention).
        intrinsics: (..., 4) [fx, fy, cx, cy] [px]; leading dims broadcast.
        dist: (..., 4) (k1, k2, k3, k4); leading dims broadcast.
        max_iter: number of Newton steps.
        tol: convergence threshold on the reprojected pixel error [px]; default 1e-9 (float64), 1e-3 otherwise.

    Returns:
        xy: (..., 2) undistorted normalised coordinates; finite, meaningless where not converged.
        converged: (...) bool: reprojection error <= tol, theta < pi/2 and theta_d monotonic on [0, theta].

    Raises:
        ShapeError: if a trailing dimension is wrong.
    """
    _check_last("undistort_kb4.uv", uv, 2)
    _check_last("undistort_kb4.intrinsics", intrinsics, 4)
    _check_last("undistort_kb4.dist", dist, 4)
    tol = _default_tol(uv.dtype) if tol is None else float(tol)
    target = _pixels_to_normalised(uv, intrinsics)
    rd2 = (target * target).sum(-1)
    small = rd2 < _small_rd2(uv.dtype)
    rd = torch.where(small, torch.ones_like(rd2), rd2).sqrt()  # safe operand: 1 in the Taylor branch
    r0, d0 = rd.detach(), dist.detach()
    theta_hi = math.pi / 2 - 1e-7
    theta = r0.clamp(max=theta_hi)
    for _ in range(int(max_iter)):
        f, slope = _kb4_poly(theta, d0)
        slope = torch.where(slope.abs() > 1e-300, slope, torch.ones_like(slope))
        theta = (theta - (f - r0) / slope).clamp(0.0, theta_hi)
        theta = torch.where(torch.isfinite(theta), theta, torch.zeros_like(theta))
    _, slope = _kb4_poly(theta, d0)
    slope = torch.where(slope > 0, slope, torch.ones_like(slope))
    theta_g = theta - (_kb4_poly(theta, dist)[0] - rd) / slope  # implicit-gradient step
    k1 = dist[..., 0]
    scale = torch.where(small, 1.0 + (1.0 / 3.0 - k1) * rd2, torch.tan(theta_g) / rd)
    xy = scale[..., None] * target
    # convergence: radial residual, worst case over the two focal lengths
    res = (_kb4_poly(theta, d0)[0] - r0).abs() * intrinsics.detach()[..., :2].amax(-1)
    res = torch.where(torch.isnan(res), torch.full_like(res, math.inf), res)
    res = torch.where(small, torch.zeros_like(res), res)  # Taylor branch: exact to rounding
    ok = (res <= tol) & (theta < theta_hi) & _kb4_monotonic(theta, d0) & torch.isfinite(xy).all(-1)
    return xy, ok.expand(xy.shape[:-1])


def in_image(uv: Tensor, width: int, height: int, margin: float = 0.0) -> Tensor:
    """Whether pixels lie on the sensor: ``-0.5 + margin <= u < width - 0.5 - margin`` (same for v, height).

    Args:
        uv: (..., 2) pixels, OpenCV convention (pixel centres at integers, so the sensor spans
            [-0.5, width - 0.5) x [-0.5, height - 0.5)).
        width, height: image size [px].
        margin: border to exclude [px].

    Returns:
        (...) bool; False for non-finite pixels.
    """
    _check_last("in_image.uv", uv, 2)
    u, v = uv[..., 0], uv[..., 1]
    lo = -0.5 + margin
    return (u >= lo) & (u < width - 0.5 - margin) & (v >= lo) & (v < height - 0.5 - margin)


# ----------------------------------------------------------------------------------------------- modules
def _positive_int(owner: str, name: str, value) -> int:
    try:
        ivalue = int(value)
        ok = ivalue == value and not isinstance(value, bool)
    except (TypeError, ValueError, OverflowError):
        ok = False
    if not ok or ivalue <= 0:
        raise InvalidValueError(f"{owner}: {name} must be a positive integer number of pixels, got {value!r}")
    return ivalue


def _finite_float(owner: str, name: str, value, positive: bool = False) -> float:
    try:
        f = float(value)
    except (TypeError, ValueError):
        raise InvalidValueError(f"{owner}: {name} must be a real number, got {value!r}") from None
    if not math.isfinite(f) or (positive and f <= 0):
        kind = "finite and > 0" if positive else "finite"
        raise InvalidValueError(f"{owner}: {name} must be {kind} [px], got {f}")
    return f


def _dist_vector(owner: str, dist, n: int, names: str) -> list[float]:
    if isinstance(dist, torch.Tensor):
        dist = dist.detach().cpu().numpy()
    arr = np.asarray(dist, dtype=np.float64)
    if arr.shape != (n,):
        raise ShapeError(f"{owner}: dist must have shape ({n},) = {names}, got {arr.shape}")
    if not np.isfinite(arr).all():
        raise InvalidValueError(f"{owner}: dist must be finite, got {arr.tolist()}")
    return arr.tolist()


class CameraModel(nn.Module):
    """Base class of the camera models: intrinsics [fx, fy, cx, cy] and distortion as ``nn.Parameter``s.

    Subclasses set ``NAME``, ``DIST_NAMES``, ``NUM_DIST`` and implement ``_project_fn`` / ``_undistort_fn``.

    Attributes:
        width, height: image size [px] (ints).
        intrinsic_params: nn.Parameter (4,) [fx, fy, cx, cy] [px].
        distortion_params: nn.Parameter (NUM_DIST,) in the model's documented order.
    """

    NAME: ClassVar[str] = "camera"
    DIST_NAMES: ClassVar[tuple[str, ...]] = ()
    NUM_DIST: ClassVar[int] = 0

    def __init__(self, width, height, fx, fy, cx, cy, dist=None, *, dtype=torch.float64, device=None):
        super().__init__()
        owner = type(self).__name__
        if not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
            raise InvalidValueError(f"{owner}: dtype must be a floating torch.dtype, got {dtype!r}")
        self.width = _positive_int(owner, "width", width)
        self.height = _positive_int(owner, "height", height)
        intr = [
            _finite_float(owner, "fx", fx, positive=True),
            _finite_float(owner, "fy", fy, positive=True),
            _finite_float(owner, "cx", cx),
            _finite_float(owner, "cy", cy),
        ]
        n = len(self.DIST_NAMES)
        dist_list = [0.0] * n if dist is None else _dist_vector(owner, dist, n, "(" + ", ".join(self.DIST_NAMES) + ")")
        self.intrinsic_params = nn.Parameter(torch.tensor(intr, dtype=dtype, device=device))
        self.distortion_params = nn.Parameter(torch.tensor(dist_list, dtype=dtype, device=device))

    # ------------------------------------------------------------------ accessors
    @property
    def intrinsics(self) -> Tensor:
        """(4,) [fx, fy, cx, cy] [px] (the parameter itself, differentiable)."""
        return self.intrinsic_params

    @property
    def distortion(self) -> Tensor:
        """(NUM_DIST,) distortion coefficients in ``DIST_NAMES`` order (the parameter itself)."""
        return self.distortion_params

    @property
    def K(self) -> Tensor:  # noqa: N802 - the usual name
        """(3, 3) camera matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (differentiable)."""
        fx, fy, cx, cy = self.intrinsic_params.unbind(-1)
        o, i = torch.zeros_like(fx), torch.ones_like(fx)
        return torch.stack([fx, o, cx, o, fy, cy, o, o, i]).reshape(3, 3)

    def extra_repr(self) -> str:
        fx, fy, cx, cy = self.intrinsic_params.detach().tolist()
        d = ", ".join(f"{k}={v:.6g}" for k, v in zip(self.DIST_NAMES, self.distortion_params.detach().tolist()))
        return f"{self.width}x{self.height}, fx={fx:.6g}, fy={fy:.6g}, cx={cx:.6g}, cy={cy:.6g}, {d}"

    # ------------------------------------------------------------------ model hooks
    @staticmethod
    def _project_fn(p_c: Tensor, intrinsics: Tensor, dist: Tensor) -> tuple[Tensor, Tensor]:
        raise NotImplementedError

    @staticmethod
    def _undistort_fn(uv, intrinsics, dist, max_iter, tol) -> tuple[Tensor, Tensor]:
        raise NotImplementedError

    # ------------------------------------------------------------------ operations
    def project(self, p_c: Tensor) -> tuple[Tensor, Tensor]:
        """Project camera-frame points (..., 3) [m] to pixels: returns (uv (..., 2), valid (...) bool).

        Invalid points (behind the camera, outside the monotonic region) give the principal point and zero
        gradients; see the module docstring for the rule, and ``in_image`` for the image rectangle.
        """
        return self._project_fn(p_c, self.intrinsic_params, self.distortion_params)

    def forward(self, p_c: Tensor) -> tuple[Tensor, Tensor]:
        """Same as :meth:`project`."""
        return self.project(p_c)

    def undistort(self, uv: Tensor, max_iter: int = 20, tol: float | None = None) -> Tensor:
        """Pixels (..., 2) -> undistorted normalised coordinates (..., 2) (X/Z, Y/Z), differentiable.

        Raises:
            ShapeError: if ``uv`` is not (..., 2).
            ConvergenceError: if any pixel did not converge to ``tol`` [px] within ``max_iter`` Newton steps
                or has no preimage in the valid region; the message gives the count and worst residual.
        """
        xy, ok = self._undistort_fn(uv, self.intrinsic_params, self.distortion_params, max_iter, tol)
        if not bool(ok.all()):
            self._raise_not_converged(uv, xy, ok, max_iter, tol)
        return xy

    def unproject(self, uv: Tensor, max_iter: int = 20, tol: float | None = None) -> Tensor:
        """Pixels (..., 2) -> unit bearing vectors (..., 3) in the camera frame c (z > 0).

        Raises:
            ConvergenceError: as :meth:`undistort`.
        """
        xy = self.undistort(uv, max_iter=max_iter, tol=tol)
        ray = torch.cat([xy, torch.ones_like(xy[..., :1])], dim=-1)
        return ray / torch.linalg.vector_norm(ray, dim=-1, keepdim=True)

    def in_image(self, uv: Tensor, margin: float = 0.0) -> Tensor:
        """(...) bool: pixels on this camera's sensor (see :func:`in_image`)."""
        return in_image(uv, self.width, self.height, margin)

    def _raise_not_converged(self, uv: Tensor, xy: Tensor, ok: Tensor, max_iter: int, tol: float | None) -> None:
        tol_v = _default_tol(uv.dtype) if tol is None else float(tol)
        with torch.no_grad():
            p = torch.cat([xy, torch.ones_like(xy[..., :1])], dim=-1)
            uv_hat, valid = self.project(p)
            res = (uv_hat - uv).abs().amax(-1)
            res = torch.where(valid & torch.isfinite(res), res, torch.full_like(res, math.inf))
            bad = ~ok
            n_bad, n_all = int(bad.sum()), bad.numel()
            worst = float(res[bad].max())
            first = uv.expand(bad.shape + (2,))[bad][0].tolist()
        raise ConvergenceError(
            f"{type(self).__name__}.undistort: {n_bad} of {n_all} pixels did not converge within {max_iter} "
            f"Newton steps (max reprojection residual {worst:.3g} px, tol {tol_v:.3g} px; inf = no preimage in "
            f"the valid, monotonic region); first bad pixel uv=({first[0]:.6g}, {first[1]:.6g})"
        )

    # ------------------------------------------------------------------ conversion
    def to_opencv(self) -> tuple[np.ndarray, np.ndarray]:
        """(K (3, 3) float64 numpy, dist (NUM_DIST,) float64 numpy) in OpenCV's layout and order."""
        return (
            self.K.detach().cpu().numpy().astype(np.float64),
            self.distortion_params.detach().cpu().numpy().astype(np.float64),
        )

    @classmethod
    def _opencv_dist(cls, dist) -> np.ndarray:
        return np.asarray(dist, dtype=np.float64).reshape(-1)

    @classmethod
    def from_opencv(cls, K, dist, width, height, *, dtype=torch.float64, device=None):
        """Build the model from an OpenCV camera matrix ``K`` (3, 3) and distortion vector.

        Raises:
            ShapeError: K not 3x3, or dist of the wrong length.
            InvalidValueError: nonzero skew, last row not (0, 0, 1), bad focal lengths or image size.
        """
        owner = f"{cls.__name__}.from_opencv"
        if isinstance(K, torch.Tensor):
            K = K.detach().cpu().numpy()
        k = np.asarray(K, dtype=np.float64)
        if k.shape != (3, 3):
            raise ShapeError(f"{owner}: K must have shape (3, 3), got {k.shape}")
        if k[0, 1] != 0 or k[1, 0] != 0 or not np.array_equal(k[2], [0.0, 0.0, 1.0]):
            raise InvalidValueError(f"{owner}: K must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew), got {k.tolist()}")
        if isinstance(dist, torch.Tensor):
            dist = dist.detach().cpu().numpy()
        d = np.zeros(len(cls.DIST_NAMES)) if dist is None else cls._opencv_dist(dist)
        return cls(width, height, k[0, 0], k[1, 1], k[0, 2], k[1, 2], d, dtype=dtype, device=device)

    def copy(self) -> "CameraModel":
        """An independent copy (same values, dtype and device; new leaf parameters, no grads)."""
        new = _copy.deepcopy(self)
        for prm in new.parameters():
            prm.grad = None
        return new


class PinholeRadtan(CameraModel):
    """Pinhole camera with OpenCV 5-coefficient radial-tangential distortion (eKalibr pinhole_brown_t2).

    Args:
        width, height: image size [px], positive integers.
        fx, fy: focal lengths [px], finite and > 0.  cx, cy: principal point [px].
        dist: (k1, k2, p1, p2, k3), OpenCV order; zeros by default.
        dtype, device: of the parameters (float64 by default).

    Raises:
        InvalidValueError: non-positive/non-finite fx, fy, width or height, non-finite cx, cy or dist.
        ShapeError: dist not of length 5.
    """

    NAME: ClassVar[str] = "pinhole-radtan"
    DIST_NAMES: ClassVar[tuple[str, ...]] = ("k1", "k2", "p1", "p2", "k3")
    NUM_DIST: ClassVar[int] = 5

    def __init__(self, width, height, fx, fy, cx, cy, dist=(0.0,) * 5, *, dtype=torch.float64, device=None):
        super().__init__(width, height, fx, fy, cx, cy, dist, dtype=dtype, device=device)

    _project_fn = staticmethod(project_radtan)
    _undistort_fn = staticmethod(undistort_radtan)

    @classmethod
    def _opencv_dist(cls, dist) -> np.ndarray:
        # OpenCV accepts 4, 5, 8, 12 or 14 coefficients; beyond k3 they must be zero for this model.
        d = np.asarray(dist, dtype=np.float64).reshape(-1)
        if d.size == 4:
            return np.concatenate([d, [0.0]])
        if d.size in (8, 12, 14):
            if np.any(d[5:] != 0):
                raise InvalidValueError(
                    f"PinholeRadtan.from_opencv: only (k1, k2, p1, p2, k3) are modelled; coefficients 5.. must be "
                    f"zero, got {d[5:].tolist()}"
                )
            return d[:5]
        if d.size != 5:
            raise ShapeError(f"PinholeRadtan.from_opencv: dist must have 4, 5, 8, 12 or 14 elements, got {d.size}")
        return d


class KannalaBrandt4(CameraModel):
    """Equidistant fisheye (Kannala-Brandt 4, OpenCV ``cv2.fisheye``): theta_d = theta (1 + k1 theta^2 + ...).

    Args:
        width, height: image size [px], positive integers.
        fx, fy: focal lengths [px], finite and > 0.  cx, cy: principal point [px].
        dist: (k1, k2, k3, k4); zeros by default.
        dtype, device: of the parameters (float64 by default).

    Raises:
        InvalidValueError: non-positive/non-finite fx, fy, width or height, non-finite cx, cy or dist.
        ShapeError: dist not of length 4.
    """

    NAME: ClassVar[str] = "kannala-brandt4"
    DIST_NAMES: ClassVar[tuple[str, ...]] = ("k1", "k2", "k3", "k4")
    NUM_DIST: ClassVar[int] = 4

    def __init__(self, width, height, fx, fy, cx, cy, dist=(0.0,) * 4, *, dtype=torch.float64, device=None):
        super().__init__(width, height, fx, fy, cx, cy, dist, dtype=dtype, device=device)

    _project_fn = staticmethod(project_kb4)
    _undistort_fn = staticmethod(undistort_kb4)

    @classmethod
    def _opencv_dist(cls, dist) -> np.ndarray:
        d = np.asarray(dist, dtype=np.float64).reshape(-1)
        if d.size != 4:
            raise ShapeError(f"KannalaBrandt4.from_opencv: dist must have 4 elements (k1, k2, k3, k4), got {d.size}")
        return d
