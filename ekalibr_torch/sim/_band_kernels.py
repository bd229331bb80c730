"""Compiled edge-band render of a circle-grid board: the event simulator's inner loop (numba).

Same maths, operation for operation, as the torch path of :mod:`ekalibr_torch.sim._render` (``edge_band`` and
``render_band`` for circle grids): every product and sum is done in float32 in the same order, without fused
multiply-adds (numba does not contract without ``fastmath``), the per-pixel footprint scale in float64 rounded to
float32 once; the square roots and the log are left to torch (:func:`band_log_intensity`), because torch's
float32 ``sqrt`` is not the correctly rounded one. So a pixel's intensity is bit-identical to the torch path's
(tests/sim/test_sim_kernels.py). What changes is the memory traffic: the torch path makes ~30 passes over (K, N)
temporaries per chunk, these kernels three (plus torch's two square roots and log), and the band's pixels are
found in the bounding box without building index arrays first.

Kernels take numpy arrays (rays (H*W, 2) float32, validity (H*W,) bool, pixel areas (H*W,) float64) and the
scene's constants as float32 scalars (:func:`band_constants`), as the torch path rounds Python scalars.
"""
from __future__ import annotations

import numpy as np
import torch

from ekalibr_torch._jit import njit
from ekalibr_torch.data.board import BoardType

_F32 = np.float32
_W_MIN = np.float32(1e-9)


def band_constants(scene) -> np.ndarray:
    """(9,) float32: paper centre x, y, paper half-size x, y, 1 / spacing, spacing, radius, white - black,
    white - background (the scalars of the torch path, rounded to float32 as torch rounds them)."""
    b = scene.board
    s = float(b.spacing)
    return np.array([float(scene.paper_c[0]), float(scene.paper_c[1]), float(scene.paper_h[0]),
                     float(scene.paper_h[1]), 1.0 / s, s, float(b.radius), float(scene.white) - float(scene.black),
                     float(scene.white) - float(scene.background)], dtype=np.float32)


def is_compiled_board(board) -> bool:
    """Whether the compiled band kernels render this board (circle grids; others take the torch path)."""
    return board.type in (BoardType.ASYMMETRIC_GRID, BoardType.SYMMETRIC_GRID)


@njit(inline="always")
def _coefficients(a):
    """The 9 coefficients of a (3, 3) float32 homography as scalars (hoisted out of the pixel loops)."""
    return (a[0, 0], a[0, 1], a[0, 2], a[1, 0], a[1, 1], a[1, 2], a[2, 0], a[2, 1], a[2, 2])


@njit(inline="always")
def _plane_point(h, x, y, ok):
    """(X, Y, w, front) of one pixel ray (x, y) under the coefficients ``h`` of :func:`_coefficients`: the
    board point ``(h0 x + h1 y + h2, h3 x + h4 y + h5) / w``, ``w = h6 x + h7 y + h8`` (1 off the plane's
    front), each product and sum in float32 in the torch path's order."""
    w = h[6] * x
    w = w + h[7] * y
    w = w + h[8]
    front = ok and w > _W_MIN
    w = w if front else _F32(1.0)
    iw = _F32(1.0) / w
    X = h[0] * x
    X = X + h[1] * y
    X = (X + h[2]) * iw
    Y = h[3] * x
    Y = Y + h[4] * y
    Y = (Y + h[5]) * iw
    return X, Y, w, front


@njit
def _scale(det_a, area, n, fxfy):
    """1 / footprint scale, float64 rounded to float32: ``rsqrt(|det A| area)``, pinhole ``sqrt(fx fy / |det A|)``."""
    if area.shape[0] == 0:  # torch evaluates ``fx fy / det`` as ``reciprocal(det) * fx fy``
        return _F32(np.sqrt((1.0 / det_a) * fxfy))
    return _F32(1.0 / np.sqrt(det_a * area[n]))


@njit
def _fmax(a, b):
    return a if a >= b else b


@njit
def _paper_sd(X, Y, c):
    dx = np.abs(X - c[0]) - c[2]
    dy = np.abs(Y - c[1]) - c[3]
    return _fmax(dx, dy)


@njit
def _mod2(v):
    """torch.remainder(v, 2) for integer-valued floats: the sign of the divisor, in [0, 2)."""
    # exact for integer-valued floats (v / 2, its floor and 2 floor are representable); no libm fmod call
    return v - _F32(2.0) * np.floor(v * _F32(0.5))


@njit
def _nearest_circle(X, Y, c, asymmetric, rows, cols):
    """(cx, cy, is a circle of the grid): nearest lattice point, as ``_render._nearest_circle``."""
    a = X * c[4]
    b = Y * c[4]
    ri = np.rint(a)
    rj = np.rint(b)
    if asymmetric:
        da = a - ri
        db = b - rj
        if _mod2(ri + rj) > _F32(0.5):
            if np.abs(da) > np.abs(db):
                ri = ri + np.sign(da)
            else:
                rj = rj + np.sign(db)
        col2 = ri - _mod2(rj)
        ok = rj >= _F32(0.0) and rj <= _F32(rows - 1) and col2 >= _F32(0.0) and col2 <= _F32(2 * (cols - 1))
    else:
        ok = rj >= _F32(0.0) and rj <= _F32(rows - 1) and ri >= _F32(0.0) and ri <= _F32(cols - 1)
    return ri * c[5], rj * c[5], ok


@njit
def _head(a, m):
    """Copy of a[:m] (a loop: numba's slicing takes seconds to compile)."""
    out = np.empty(m, a.dtype)
    for i in range(m):
        out[i] = a[i]
    return out


@njit
def edge_band_circles(box, width, a, det_a, rays, ray_ok, area, fxfy, c, asymmetric, rows, cols, band_px):
    """Pixels of the box (x0, y0, x1, y1) within ``band_px`` (float32) of the paper edge or a circle's edge at
    the pose ``a`` (3, 3) float32 (|det| ``det_a``): (pixel index (M,) int64 in row-major box order, circle
    centre cx, cy (M,) float32, has-circle (M,) bool), as ``_render.edge_band``.

    (Per box row: a branch-free pass over the pixels that LLVM vectorises, then the compaction.)"""
    x0, y0, x1, y1 = box[0], box[1], box[2], box[3]
    nx = x1 - x0
    n_box = nx * (y1 - y0)
    idx = np.empty(n_box, np.int64)
    cxs = np.empty(n_box, np.float32)
    cys = np.empty(n_box, np.float32)
    has = np.empty(n_box, np.bool_)
    keep = np.empty(nx, np.bool_)
    row_cx = np.empty(nx, np.float32)
    row_cy = np.empty(nx, np.float32)
    row_ok = np.empty(nx, np.bool_)
    h = _coefficients(a)
    one = _F32(1.0)
    pinhole = area.shape[0] == 0
    s_pin = _scale(det_a, area, 0, fxfy) if pinhole else one
    m = 0
    for yy in range(y0, y1):
        base = yy * width + x0
        for q in range(nx):
            n = base + q
            X, Y, w, front = _plane_point(h, rays[n, 0], rays[n, 1], ray_ok[n])
            inv_fp = _F32(np.sqrt(w)) * w * (s_pin if pinhole else _F32(1.0 / np.sqrt(det_a * area[n])))
            near = np.abs(_paper_sd(X, Y, c) * inv_fp) < band_px
            cx, cy, ok = _nearest_circle(X, Y, c, asymmetric, rows, cols)
            dx = X - cx
            dy = Y - cy
            dist = _F32(np.sqrt(dx * dx + dy * dy))
            near_c = ok and np.abs((dist - c[6]) * inv_fp) < band_px
            keep[q] = front and (near or near_c)
            row_cx[q] = cx
            row_cy[q] = cy
            row_ok[q] = ok
        for q in range(nx):
            if keep[q]:
                idx[m] = base + q
                cxs[m] = row_cx[q]
                cys[m] = row_cy[q]
                has[m] = row_ok[q]
                m += 1
    return _head(idx, m), _head(cxs, m), _head(cys, m), _head(has, m)


@njit
def band_w(a, x, y, ray_ok):
    """(K, M) float32 plane depth w of the M band pixels' rays (x, y, ray_ok) at the K poses (1 off the plane's
    front); torch takes its square root next (torch's float32 sqrt is not the correctly rounded one numba gives)."""
    K = a.shape[0]
    M = x.shape[0]
    out = np.empty((K, M), np.float32)
    one = _F32(1.0)
    for k in range(K):
        a20, a21, a22 = a[k, 2, 0], a[k, 2, 1], a[k, 2, 2]
        ok_ = out[k]
        for j in range(M):
            w = a20 * x[j]
            w = w + a21 * y[j]
            w = w + a22
            ok_[j] = w if (ray_ok[j] and w > _W_MIN) else one
    return out


@njit
def band_coverage(a, det_a, x, y, ray_ok, area, fxfy, c, cx, cy, sqrt_w):
    """Paper coverage, 1 / footprint and squared distance to the pixel's circle centre, each (K, M) float32,
    from the torch square roots ``sqrt_w`` of :func:`band_w`; torch takes the distance's square root next.

    (Written branch-free over rows, with the pose's coefficients hoisted, so that LLVM vectorises the pixel loop:
    3x faster than calling the per-pixel helpers.)"""
    K = a.shape[0]
    M = x.shape[0]
    paper = np.empty((K, M), np.float32)
    inv_fp = np.empty((K, M), np.float32)
    d2 = np.empty((K, M), np.float32)
    c0, c1, c2, c3 = c[0], c[1], c[2], c[3]
    zero, one, half = _F32(0.0), _F32(1.0), _F32(0.5)
    pinhole = area.shape[0] == 0
    for k in range(K):
        h = _coefficients(a[k])
        dk = det_a[k]
        s_pin = _scale(dk, area, 0, fxfy) if pinhole else one
        sw, pk, fk, dd = sqrt_w[k], paper[k], inv_fp[k], d2[k]
        for j in range(M):
            X, Y, w, front = _plane_point(h, x[j], y[j], ray_ok[j])
            f = sw[j] * w * (s_pin if pinhole else _F32(1.0 / np.sqrt(dk * area[j])))
            fk[j] = f
            sx = np.abs(X - c0) - c2
            sy = np.abs(Y - c1) - c3
            pv = half - (sx if sx >= sy else sy) * f
            pv = zero if pv < zero else pv
            pv = one if pv > one else pv
            pk[j] = pv if front else zero
            dx = X - cx[j]
            dy = Y - cy[j]
            dd[j] = dx * dx + dy * dy
    return paper, inv_fp, d2


@njit
def band_intensity(c, background, eps, has, paper, inv_fp, dist):
    """(K, M) float32 ``intensity + eps`` from :func:`band_coverage`'s outputs and the torch distances ``dist``
    (written into ``dist``)."""
    K, M = dist.shape
    r, c7, c8 = c[6], c[7], c[8]
    zero, one, half = _F32(0.0), _F32(1.0), _F32(0.5)
    for k in range(K):
        dk, pk, fk = dist[k], paper[k], inv_fp[k]
        for j in range(M):
            dark = half - (dk[j] - r) * fk[j]
            dark = zero if dark < zero else dark
            dark = one if dark > one else dark
            dark = dark if has[j] else zero
            dk[j] = ((c8 - dark * c7) * pk[j] + background) + eps
    return dist


def band_log_intensity(a, det_a, rays, ray_ok, area, fxfy, c, background, eps, pix, cx, cy, has) -> np.ndarray:
    """(K, M) float32 log(intensity + eps) of the band pixels ``pix`` (M,) with their circles (cx, cy, has) at
    the K poses ``a`` (K, 3, 3) float32 (|det| ``det_a`` (K,) float64): ``_render.render_band``, then
    ``log(I + eps)``, bit for bit. The square roots and the log are torch's (as in the torch path), the rest is
    compiled."""
    x, y, ok = np.ascontiguousarray(rays[pix, 0]), np.ascontiguousarray(rays[pix, 1]), ray_ok[pix]
    area = area[pix] if area.shape[0] else area
    sqrt_w = torch.from_numpy(band_w(a, x, y, ok)).sqrt_().numpy()
    paper, inv_fp, d2 = band_coverage(a, det_a, x, y, ok, area, fxfy, c, cx, cy, sqrt_w)
    dist = torch.from_numpy(d2).sqrt_().numpy()
    return torch.from_numpy(band_intensity(c, background, eps, has, paper, inv_fp, dist)).log_().numpy()
