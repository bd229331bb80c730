"""Small numpy geometry helpers of the simulator and the bridge to the library's camera models."""
from __future__ import annotations

import numpy as np
import torch

from ekalibr_torch.data.board import BoardType, CalibrationBoard
from ekalibr_torch.sensors.camera import KannalaBrandt4, PinholeRadtan, undistort_kb4, undistort_radtan


def rotvec_to_matrix_np(v: np.ndarray) -> np.ndarray:
    """Rodrigues: (..., 3) rotation vectors -> (..., 3, 3) float64 (exact at 0 via the series)."""
    v = np.asarray(v, dtype=np.float64)
    th2 = (v * v).sum(-1)[..., None, None]
    th = np.sqrt(th2)
    small = th2 < 1e-12
    safe = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    K = hat_np(v)
    eye = np.broadcast_to(np.eye(3), K.shape)
    return eye + a * K + b * (K @ K)


def hat_np(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    z = np.zeros(v.shape[:-1])
    return np.stack([np.stack([z, -v[..., 2], v[..., 1]], -1),
                     np.stack([v[..., 2], z, -v[..., 0]], -1),
                     np.stack([-v[..., 1], v[..., 0], z], -1)], -2)


def quat_wxyz_to_matrix_np(q) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def make_camera_model(spec):
    """The library camera model (PinholeRadtan / KannalaBrandt4, float64) of a CameraSpec."""
    cls = PinholeRadtan if spec.model == "pinhole_radtan" else KannalaBrandt4
    cam = cls(int(spec.width), int(spec.height), spec.fx, spec.fy, spec.cx, spec.cy, tuple(spec.dist))
    for prm in cam.parameters():
        prm.requires_grad_(False)
    return cam


def project_np(cam, p_c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project (..., 3) camera-frame points with a library camera: (uv (..., 2), valid (...))."""
    with torch.no_grad():
        uv, valid = cam.project(torch.as_tensor(np.ascontiguousarray(p_c, dtype=np.float64)))
    return uv.numpy(), valid.numpy()


def pixel_rays(cam) -> tuple[np.ndarray, np.ndarray]:
    """Undistorted normalised coordinates (H*W, 2) of every pixel centre and a (H*W,) validity mask."""
    h, w = int(cam.height), int(cam.width)
    v, u = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing="ij")
    uv = torch.as_tensor(np.stack([u.ravel(), v.ravel()], axis=1))
    fn = undistort_radtan if isinstance(cam, PinholeRadtan) else undistort_kb4
    with torch.no_grad():
        xy, ok = fn(uv, cam.intrinsics, cam.distortion, max_iter=30)
    xy = xy.numpy()
    ok = ok.numpy() & np.isfinite(xy).all(axis=1)
    return np.where(ok[:, None], xy, 0.0), ok


def pixel_areas(xy: np.ndarray, ok: np.ndarray, width: int, height: int, fx: float, fy: float) -> np.ndarray:
    """(H*W,) area of every pixel in undistorted normalised coordinates: |det d(x, y) / d(u, v)| of the
    undistortion map ``xy`` of :func:`pixel_rays` (central differences of the neighbouring pixels' rays).
    1 / (fx fy) for a pinhole and where a neighbour has no valid ray; larger towards the border of a barrel
    (k1 < 0) lens, whose outer pixels see more of the scene each."""
    h, w = int(height), int(width)
    g = xy.reshape(h, w, 2)
    valid = ok.reshape(h, w)
    du = np.gradient(g, axis=1)
    dv = np.gradient(g, axis=0)
    area = np.abs(du[..., 0] * dv[..., 1] - du[..., 1] * dv[..., 0])
    # a neighbour without a ray spoils the difference: keep the pinhole value there
    good = valid.copy()
    good[:, 1:] &= valid[:, :-1]
    good[:, :-1] &= valid[:, 1:]
    good[1:] &= valid[:-1]
    good[:-1] &= valid[1:]
    pin = 1.0 / (float(fx) * float(fy))
    area = np.where(good & np.isfinite(area) & (area > 0), area, pin)
    return area.reshape(-1)


def board_paper(board: CalibrationBoard, margin: float) -> tuple[np.ndarray, np.ndarray]:
    """(lo (2,), hi (2,)) corners of the white paper in the board plane, metres."""
    if board.type == BoardType.APRILGRID:
        from ekalibr_torch.sim._aprilgrid_texture import paper_extent

        return paper_extent(board, margin)
    pts = board.points()[:, :2]
    if board.is_circle_grid:
        return pts.min(0) - margin, pts.max(0) + margin
    s = float(board.spacing)
    # a chessboard has (cols+1) x (rows+1) squares around the inner corners, plus the white margin
    return pts.min(0) - s - margin, pts.max(0) + s + margin


def paper_outline(board: CalibrationBoard, margin: float, per_side: int = 12) -> np.ndarray:
    """(4*per_side, 3) points on the paper's border (board frame)."""
    lo, hi = board_paper(board, margin)
    s = np.linspace(0.0, 1.0, per_side, endpoint=False)
    xs = lo[0] + (hi[0] - lo[0]) * s
    ys = lo[1] + (hi[1] - lo[1]) * s
    top = np.stack([xs, np.full_like(xs, lo[1])], 1)
    right = np.stack([np.full_like(ys, hi[0]), ys], 1)
    bottom = np.stack([xs[::-1] + (hi[0] - lo[0]) / per_side, np.full_like(xs, hi[1])], 1)
    left = np.stack([np.full_like(ys, lo[0]), ys[::-1] + (hi[1] - lo[1]) / per_side], 1)
    xy = np.concatenate([top, right, bottom, left])
    return np.concatenate([xy, np.zeros((xy.shape[0], 1))], 1)


def circle_boundary(board: CalibrationBoard, n: int) -> np.ndarray:
    """(P, n, 3) points on each circle's boundary (board frame); for a chessboard the square corners' ring
    of radius spacing/4 (used for motion bounds only)."""
    r = board.radius if board.is_circle_grid else 0.25 * float(board.spacing)
    a = np.arange(n) * (2 * np.pi / n)
    ring = np.stack([r * np.cos(a), r * np.sin(a), np.zeros(n)], 1)
    return board.points()[:, None, :] + ring[None]


def to_camera(R_w_c: np.ndarray, p_w_c: np.ndarray, p_w: np.ndarray) -> np.ndarray:
    """Points in w (..., M, 3) or (M, 3) -> camera frame for poses (N, 3, 3), (N, 3): (N, M, 3)."""
    R_c_w = np.swapaxes(R_w_c, -1, -2)
    return np.einsum("nij,nmj->nmi", R_c_w, np.broadcast_to(p_w, (R_w_c.shape[0],) + p_w.shape[-2:])
                     - p_w_c[:, None, :])
