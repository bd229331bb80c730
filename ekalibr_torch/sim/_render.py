"""Analytic, anti-aliased rendering of the board seen through a camera (torch float32, batched over poses).

Each pixel centre's ray (undistorted normalised coordinates, precomputed once per camera with the library's
undistortion) is intersected with the board plane z_w = 0 through the plane homography
``[X, Y, 1] ~ A [x, y, 1]`` with ``A = [r1 r2 t]^-1`` of T_c_w. The pixel footprint on the board is
``sqrt(|det A| / |w|^3 * a)`` metres (the Jacobian determinant of the projective map) with ``a`` the pixel's
area in undistorted normalised coordinates: ``1 / (fx fy)`` for a pinhole, the local area of the undistortion
map with a lens distortion (:func:`~ekalibr_torch.sim._geometry.pixel_areas`; a barrel lens gives the outer
pixels a larger footprint, so their edges are as wide in pixels as the central ones, as on a sensor). Coverage of
a circle (or paper edge, or chessboard square) is the linear ramp ``clip(0.5 - d / footprint, 0, 1)`` of
the signed distance d to its boundary -- the exact box-filter coverage of a straight edge, a close one for
circles many pixels wide -- so intensity varies continuously with the pose, which the event generator needs.

Nearest circle without a loop over circles: the asymmetric grid's centres form the lattice
{(i, j) s : i + j even} (D2); the nearest lattice point is found by rounding both coordinates and, when
i + j is odd, moving the coordinate with the larger rounding error (Conway and Sloane, "Fast quantizing
and decoding algorithms for lattice quantizers", 1982). Symmetric grids round both coordinates.

The pattern is printed on both faces of the plane (the renderer does not test which side the camera is on).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ekalibr_torch.data.board import BoardType, CalibrationBoard
from ekalibr_torch.sim._geometry import board_paper


@dataclass
class BoardScene:
    """What the renderer needs to know about the board and the scene intensities."""

    board: CalibrationBoard
    margin: float
    white: float
    black: float
    background: float

    def __post_init__(self) -> None:
        lo, hi = board_paper(self.board, self.margin)
        self.paper_c = 0.5 * (lo + hi)
        self.paper_h = 0.5 * (hi - lo)
        pts = self.board.points()[:, :2]
        s = float(self.board.spacing)
        self.sq_c = 0.5 * (pts.min(0) - s + pts.max(0) + s)  # chessboard squares region
        self.sq_h = 0.5 * (pts.max(0) - pts.min(0) + 2 * s)


def homography_inv(R_w_c: np.ndarray, p_w_c: np.ndarray) -> np.ndarray:
    """(K, 3, 3) A = [r1 r2 t]^-1 mapping normalised rays to board coordinates (homogeneous)."""
    R_c_w = np.swapaxes(R_w_c, 1, 2)
    t_c_w = -np.einsum("kij,kj->ki", R_c_w, p_w_c)
    H = np.stack([R_c_w[:, :, 0], R_c_w[:, :, 1], t_c_w], axis=2)
    return np.linalg.inv(H)


def _plane_row(a: torch.Tensor, i: int, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """(K, N) row i of ``A [x, y, 1]``: ``a_i0 x + a_i1 y + a_i2``, rounded like the batched matmul it replaced
    (products, then left-to-right sums; no fused multiply-add), without its (K, N, 3) intermediate."""
    r = a[:, i, 0:1] * x[None]
    r.add_(a[:, i, 1:2] * y[None])
    return r.add_(a[:, i, 2:3])


def _board_coords(rays_xy: torch.Tensor, ray_ok: torch.Tensor, A: np.ndarray, fx: float, fy: float,
                  pixel_area: torch.Tensor | None = None):
    """(X, Y, inv_fp, front), each (K, N): board coordinates of the pixel rays, pixels per metre, hit mask.
    ``pixel_area``: (N,) area of each pixel in undistorted normalised coordinates (None: 1 / (fx fy)).

    Every (K, N) operation is in place: this is the renderer's inner loop (hundreds of millions of pixel
    renders for the default recording)."""
    dtype = rays_xy.dtype
    At = torch.as_tensor(A, dtype=torch.float64)
    detA = torch.linalg.det(At).abs().clamp_min(1e-30)
    a = At.to(dtype)
    x, y = rays_xy[:, 0], rays_xy[:, 1]
    w = _plane_row(a, 2, x, y)
    front = (w > 1e-9) & ray_ok[None]
    w.masked_fill_(~front, 1.0)
    iw = torch.reciprocal(w)
    X = _plane_row(a, 0, x, y).mul_(iw)
    Y = _plane_row(a, 1, x, y).mul_(iw)
    # 1 / footprint = sqrt(|w|^3 / (|det A| pixel_area)), pixel_area = 1 / (fx fy) for a pinhole
    if pixel_area is None:
        scale = torch.sqrt(float(fx * fy) / detA).to(dtype)[:, None]
    else:
        scale = torch.rsqrt(detA[:, None] * torch.as_tensor(pixel_area, dtype=torch.float64)[None]).to(dtype)
    inv_fp = torch.sqrt(w).mul_(w).mul_(scale)
    return X, Y, inv_fp, front


def render_intensity(scene: BoardScene, rays_xy: torch.Tensor, ray_ok: torch.Tensor, A: np.ndarray,
                     fx: float, fy: float, pixel_area: torch.Tensor | None = None) -> torch.Tensor:
    """Intensity in [0, 1] of N pixels for K poses.

    Args:
        scene: board and intensities.
        rays_xy: (N, 2) float32 undistorted normalised coordinates of the pixels.
        ray_ok: (N,) bool, False where the pixel has no valid ray (rendered as background).
        A: (K, 3, 3) inverse plane homographies (:func:`homography_inv`).
        fx, fy: focal lengths in pixels (footprint scale).
        pixel_area: (N,) pixel areas in undistorted normalised coordinates (None: the pinhole 1 / (fx fy)).

    Returns:
        (K, N) float32 intensities.
    """
    X, Y, inv_fp, front = _board_coords(rays_xy, ray_ok, A, fx, fy, pixel_area)
    b = scene.board
    s = float(b.spacing)
    paper = _paper_cov(scene, X, Y, inv_fp).masked_fill_(~front, 0.0)
    if b.type == BoardType.CHESSBOARD:
        dark = _chess_dark(scene, X, Y, inv_fp, s)
    elif b.type == BoardType.APRILGRID:
        from ekalibr_torch.sim._aprilgrid_texture import aprilgrid_dark

        dark = aprilgrid_dark(scene, X, Y, inv_fp)
    else:
        cx, cy, ok = _nearest_circle(b, X, Y)
        dark = _disc_cov(b, X, Y, cx, cy, inv_fp).masked_fill_(~ok, 0.0)
    return _combine(scene, paper, dark)


def _combine(scene: BoardScene, paper, dark):
    """``background + paper ((white - background) - dark (white - black))``, computed in ``dark``'s storage."""
    bg = float(scene.background)
    wh = float(scene.white)
    bl = float(scene.black)
    return dark.mul_(wh - bl).neg_().add_(wh - bg).mul_(paper).add_(bg)


def _paper_sd(scene: BoardScene, X, Y):
    dx = (X - float(scene.paper_c[0])).abs_().sub_(float(scene.paper_h[0]))
    dy = (Y - float(scene.paper_c[1])).abs_().sub_(float(scene.paper_h[1]))
    return torch.maximum(dx, dy, out=dx)


def _paper_cov(scene: BoardScene, X, Y, inv_fp):
    return _paper_sd(scene, X, Y).mul_(inv_fp).neg_().add_(0.5).clamp_(0.0, 1.0)


def _nearest_circle(b: CalibrationBoard, X, Y):
    """Board coordinates (cx, cy) of the nearest lattice point and whether it is a circle of the grid."""
    s = float(b.spacing)
    a = X * (1.0 / s)
    c = Y * (1.0 / s)
    ri = torch.round(a)
    rj = torch.round(c)
    if b.type == BoardType.ASYMMETRIC_GRID:
        da = a - ri
        db = c - rj
        odd = torch.remainder(ri + rj, 2.0) > 0.5
        move_a = odd & (da.abs() > db.abs())
        move_b = odd & ~move_a
        ri = ri + torch.sign(da) * move_a
        rj = rj + torch.sign(db) * move_b
        col2 = ri - torch.remainder(rj, 2.0)  # = 2 * column
        ok = (rj >= 0) & (rj <= b.rows - 1) & (col2 >= 0) & (col2 <= 2 * (b.cols - 1))
    else:
        ok = (rj >= 0) & (rj <= b.rows - 1) & (ri >= 0) & (ri <= b.cols - 1)
    return ri * s, rj * s, ok


def _disc_cov(b: CalibrationBoard, X, Y, cx, cy, inv_fp):
    """Coverage ``clip(0.5 - (|(X, Y) - (cx, cy)| - radius) inv_fp, 0, 1)`` of the disc around (cx, cy)."""
    dx = X - cx
    dx.mul_(dx)
    dy = Y - cy
    dx.add_(dy.mul_(dy))
    return dx.sqrt_().sub_(b.radius).mul_(inv_fp).neg_().add_(0.5).clamp_(0.0, 1.0)


def _chess_dark(scene: BoardScene, X, Y, inv_fp, s: float):
    def signed_wave(v):
        a = v * (1.0 / s)
        k = torch.floor(a)
        frac = a - k
        d = torch.minimum(frac, 1.0 - frac) * s
        parity = 1.0 - 2.0 * torch.remainder(k, 2.0)
        return parity * (2.0 * d * inv_fp).clamp_(max=1.0)

    hx = signed_wave(X)
    hy = signed_wave(Y)
    sd = torch.maximum((X - float(scene.sq_c[0])).abs() - float(scene.sq_h[0]),
                       (Y - float(scene.sq_c[1])).abs() - float(scene.sq_h[1]))
    region = (0.5 - sd * inv_fp).clamp_(0.0, 1.0)
    return region * (0.5 + 0.5 * hx * hy)


# ------------------------------------------------------------------------------------ sparse (edge-band) path
class EdgeBand:
    """Pixels near an edge of the pattern at one pose, with the circle each of them belongs to.

    Between two poses whose image motion is at most ``band - 1.5`` pixels, every pixel outside the band keeps
    exactly the same (saturated) intensity, so only the band has to be rendered: this is what makes event
    generation fast. Built by :func:`edge_band`; rendered by :func:`render_band`.
    """

    def __init__(self, index: np.ndarray, cx, cy, has_circle):
        self.index = index
        self.cx, self.cy, self.has_circle = cx, cy, has_circle


def edge_band(scene: BoardScene, rays_xy: torch.Tensor, ray_ok: torch.Tensor, A_mid: np.ndarray, fx: float,
              fy: float, band_px: float, pixel_area: torch.Tensor | None = None) -> EdgeBand:
    """Select the pixels within ``band_px`` of any edge (circle, paper, squares) at the pose A_mid (1, 3, 3)."""
    X, Y, inv_fp, front = _board_coords(rays_xy, ray_ok, A_mid, fx, fy, pixel_area)
    X, Y, inv_fp, front = X[0], Y[0], inv_fp[0], front[0]
    b = scene.board
    near = (_paper_sd(scene, X, Y) * inv_fp).abs() < band_px
    if b.type == BoardType.APRILGRID:  # edges everywhere on the paper: the paper and its border band
        idx = torch.nonzero((near | (_paper_sd(scene, X, Y) < 0)) & front).flatten()
        return EdgeBand(idx.numpy(), None, None, None)
    if b.type == BoardType.CHESSBOARD:
        s = float(b.spacing)
        fx_ = X / s - torch.round(X / s)
        fy_ = Y / s - torch.round(Y / s)
        d_line = torch.minimum(fx_.abs(), fy_.abs()) * s * inv_fp
        sd = torch.maximum((X - float(scene.sq_c[0])).abs() - float(scene.sq_h[0]),
                           (Y - float(scene.sq_c[1])).abs() - float(scene.sq_h[1]))
        near = near | (d_line < band_px) | ((sd * inv_fp).abs() < band_px)
        idx = torch.nonzero(near & front).flatten()
        return EdgeBand(idx.numpy(), None, None, None)
    cx, cy, ok = _nearest_circle(b, X, Y)
    dist = torch.sqrt((X - cx) ** 2 + (Y - cy) ** 2)
    near_c = ok & (((dist - b.radius) * inv_fp).abs() < band_px)
    idx = torch.nonzero((near | near_c) & front).flatten()
    return EdgeBand(idx.numpy(), cx[idx], cy[idx], ok[idx])


def render_band(scene: BoardScene, rays_xy: torch.Tensor, ray_ok: torch.Tensor, A: np.ndarray, fx: float,
                fy: float, band: EdgeBand, pixel_area: torch.Tensor | None = None) -> torch.Tensor:
    """(K, len(band.index)) intensities of the band pixels (rays_xy/ray_ok/pixel_area already restricted to
    them)."""
    if band.cx is None:
        return render_intensity(scene, rays_xy, ray_ok, A, fx, fy, pixel_area)
    X, Y, inv_fp, front = _board_coords(rays_xy, ray_ok, A, fx, fy, pixel_area)
    paper = _paper_cov(scene, X, Y, inv_fp).masked_fill_(~front, 0.0)
    dark = _disc_cov(scene.board, X, Y, band.cx[None], band.cy[None], inv_fp).masked_fill_(~band.has_circle[None], 0.0)
    return _combine(scene, paper, dark)
