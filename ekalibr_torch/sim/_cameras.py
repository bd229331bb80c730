"""Camera synthesis: adaptive render steps, event streams, frames with motion blur, true grid detections."""
from __future__ import annotations

import math

import numpy as np
import torch

from ekalibr_torch.data.detections import GridDetections
from ekalibr_torch.data.events import EventStream
from ekalibr_torch.data.frames import Frames
from ekalibr_torch.data.board import BoardType
from ekalibr_torch.sim._aprilgrid_texture import board_points_w
from ekalibr_torch.sim._band_kernels import band_constants, band_log_intensity, edge_band_circles, is_compiled_board
from ekalibr_torch.sim._config import CameraSpec, Scenario
from ekalibr_torch.sim._events import EventGenerator, assemble_stream, noise_events
from ekalibr_torch.sim._geometry import (circle_boundary, paper_outline, pixel_areas, pixel_rays, project_np,
                                         quat_wxyz_to_matrix_np, to_camera)
from ekalibr_torch.sim._render import BoardScene, edge_band, homography_inv, render_band, render_intensity
from ekalibr_torch.sim._trajectory import sensor_pose

_MOTION_GRID_S = 2e-3  # largest spacing of the grid on which image motion is measured


class CameraRig:
    """One camera's fixed data: model, extrinsics, pixel rays, key points for motion bounds."""

    def __init__(self, spec: CameraSpec, model, so3, pos, scene: BoardScene):
        self.spec = spec
        self.model = model
        self.so3, self.pos = so3, pos
        self.scene = scene
        self.R_br_c = quat_wxyz_to_matrix_np(spec.q_br_cj_wxyz)
        self.p_br_c = np.asarray(spec.p_br_cj, dtype=np.float64)
        self.dt = float(spec.dt_cj_to_br)
        self.W, self.H = int(spec.width), int(spec.height)
        self._rays = None
        self._areas = None
        board = scene.board
        # image motion is bounded at the paper's outline and the circle centres (the motion field of a plane
        # is smooth: interior points move like a blend of these)
        self.key_points = np.concatenate([board.points(), paper_outline(board, scene.margin, 4)])
        self.outline = paper_outline(board, scene.margin, 8)

    @property
    def rays(self):
        if self._rays is None:
            xy, ok = pixel_rays(self.model)
            self._rays = (torch.as_tensor(xy, dtype=torch.float32), torch.as_tensor(ok))
        return self._rays

    @property
    def pixel_area(self) -> torch.Tensor:
        """(H*W,) float64 pixel areas in undistorted normalised coordinates (the lens distortion's footprint)."""
        if self._areas is None:
            xy, ok = self.rays
            self._areas = torch.as_tensor(pixel_areas(xy.double().numpy(), ok.numpy(), self.W, self.H,
                                                      self.spec.fx, self.spec.fy))
        return self._areas

    def pose(self, t_s: np.ndarray):
        return sensor_pose(self.so3, self.pos, t_s, self.dt, self.R_br_c, self.p_br_c)

    def project_world(self, t_s: np.ndarray, p_w: np.ndarray, poses=None):
        """(uv (N, M, 2), valid (N, M)) of board points at camera times t_s (or given poses), in chunks."""
        uvs, vals = [], []
        n = len(t_s) if poses is None else poses[0].shape[0]
        step = max(1, 400_000 // max(1, p_w.shape[0]))
        for i in range(0, n, step):
            R, p = self.pose(t_s[i:i + step]) if poses is None else (poses[0][i:i + step], poses[1][i:i + step])
            uv, ok = project_np(self.model, to_camera(R, p, p_w))
            uvs.append(uv)
            vals.append(ok)
        if not uvs:
            return np.zeros((0, p_w.shape[0], 2)), np.zeros((0, p_w.shape[0]), bool)
        return np.concatenate(uvs), np.concatenate(vals)

    def render(self, t_s: np.ndarray, pix: np.ndarray | None = None) -> torch.Tensor:
        """(K, N) float32 intensity at camera times t_s for pixel indices pix (None: all pixels)."""
        xy, ok = self.rays
        area = self.pixel_area
        if pix is not None:
            pt = torch.as_tensor(pix)
            xy, ok, area = xy[pt], ok[pt], area[pt]
        R, p = self.pose(np.asarray(t_s, dtype=np.float64))
        A = homography_inv(R, p)
        return render_intensity(self.scene, xy, ok, A, self.spec.fx, self.spec.fy, area)

    # ---------------------------------------------------------------------------------------------- #
    def max_motion_px(self, t_grid: np.ndarray) -> np.ndarray:
        """(len(t_grid) - 1,) largest image displacement of a board key point between grid times, pixels."""
        uv, ok = self.project_world(t_grid, self.key_points)
        margin = 20.0
        inside = ok & (uv[..., 0] > -margin) & (uv[..., 0] < self.W + margin) & \
            (uv[..., 1] > -margin) & (uv[..., 1] < self.H + margin)
        both = inside[1:] & inside[:-1]
        disp = np.linalg.norm(uv[1:] - uv[:-1], axis=-1)
        disp = np.where(both, disp, 0.0)
        return disp.max(axis=1) if disp.shape[1] else np.zeros(len(t_grid) - 1)

    def bbox(self, t_s: np.ndarray | None, poses=None) -> tuple[int, int, int, int] | None:
        """Union pixel box (x0, y0, x1, y1) of the paper over the times (None: board not in the image).

        Falls back to the whole image when part of the paper's outline cannot be projected (behind the
        camera or outside the monotonic region of the distortion) while the board is in view.
        """
        uv, ok = self.project_world(t_s, self.outline, poses)
        return self.bbox_of(uv, ok)

    def bbox_of(self, uv: np.ndarray, ok: np.ndarray) -> tuple[int, int, int, int] | None:
        """:meth:`bbox` from projected outline points (K, M, 2) and their validity (K, M)."""
        if not ok.any():
            return None
        if not ok.all():
            return 0, 0, self.W, self.H
        m = 3.0
        x0 = int(math.floor(uv[..., 0].min() - m))
        x1 = int(math.ceil(uv[..., 0].max() + m)) + 1
        y0 = int(math.floor(uv[..., 1].min() - m))
        y1 = int(math.ceil(uv[..., 1].max() + m)) + 1
        x0, x1 = max(x0, 0), min(x1, self.W)
        y0, y1 = max(y0, 0), min(y1, self.H)
        if x1 <= x0 or y1 <= y0:
            return None
        return x0, y0, x1, y1


def render_steps(cam: CameraRig, t0: float, t1: float, max_motion: float, max_step: float):
    """Render times in [t0, t1] (camera clock) and a bound of the image motion of every step, pixels.

    Each interval of a grid (spacing min(2 ms, max_step)) is cut into equal sub-steps so that no board key point moves more than
    0.9 * max_motion pixels in a step (image motion is taken as linear within a grid interval) and no step
    exceeds max_step. Returns (times (S+1,), motion (S,)) where motion[k] bounds the step times[k]->times[k+1].
    """
    n = max(2, int(math.ceil((t1 - t0) / min(_MOTION_GRID_S, max_step))) + 1)
    grid = np.linspace(t0, t1, n)
    motion = cam.max_motion_px(grid)
    dtg = grid[1] - grid[0]
    sub = np.maximum(np.ceil(motion / (0.9 * max_motion)), math.ceil(dtg / max_step - 1e-9)).astype(np.int64)
    sub = np.maximum(sub, 1)
    starts = np.repeat(grid[:-1], sub)
    frac = (np.arange(int(sub.sum())) - np.repeat(np.cumsum(sub) - sub, sub) + 1) / np.repeat(sub, sub)
    times = np.concatenate([[t0], starts + frac * dtg])
    times[-1] = t1
    return times, np.repeat(motion / sub, sub)


def simulate_events(cam: CameraRig, sc: Scenario, rng: np.random.Generator, t_offset_ns: int = 0,
                    chunk_motion_px: float = 2.0) -> tuple[EventStream, dict]:
    """Event stream of one event camera over the recording [start_s, start_s + duration_s] (camera clock).

    Render steps are grouped into chunks over which the board moves by at most ``chunk_motion_px``; in each
    chunk only the pixels within that distance (+1.5 px) of an edge at the chunk's middle pose are rendered
    (:class:`~ekalibr_torch.sim._render.EdgeBand`); all other pixels keep their intensity exactly. Circle grids
    are rendered by the compiled kernels of :mod:`~ekalibr_torch.sim._band_kernels` (the same values as the torch
    render, which renders the other boards).
    """
    spec = cam.spec.events
    t0 = float(sc.start_s)
    t1 = t0 + float(sc.duration_s)
    times, motion = render_steps(cam, t0, t1, float(spec.max_pixel_motion), float(spec.max_step_s))
    eps = float(spec.log_eps)
    L0 = torch.log(cam.render(times[:1]) + eps)[0].numpy()
    gen = EventGenerator(cam.W, cam.H, spec, rng, L0, t0)
    cum = np.concatenate([[0.0], np.cumsum(motion)])
    R_all, p_all = cam.pose(times)
    outline_uv, outline_ok = cam.project_world(None, cam.outline, (R_all, p_all))
    band_render = (_CompiledBand if is_compiled_board(cam.scene.board) else _TorchBand)(cam, R_all, p_all, eps)
    i = 1
    n_rendered = 0
    n_chunks = 0
    while i < len(times):
        # steps i..j-1 (ending at times[j-1]); the motion from times[i-1] to times[j-1] stays below the bound
        j = int(np.searchsorted(cum, cum[i - 1] + chunk_motion_px, side="right"))
        j = int(np.clip(j, i + 1, min(len(times), i + 256)))
        tk = times[i:j]
        chunk_motion = float(cum[j - 1] - cum[i - 1])
        box = cam.bbox_of(outline_uv[i - 1:j], outline_ok[i - 1:j])
        band_pix = None
        if box is not None:
            # the middle pose in motion: every step of the chunk is within chunk_motion of it
            m = int(np.searchsorted(cum, 0.5 * (cum[i - 1] + cum[j - 1]))) if j - 1 > i - 1 else i - 1
            m = int(np.clip(m, i - 1, j - 1))
            band_pix, L = band_render(box, m, i, j, 0.5 * chunk_motion + 1.5)
        if band_pix is not None and band_pix.size:
            gen.feed(tk, band_pix, L)
            n_rendered += L.size
        else:
            gen.advance(tk)
        n_chunks += 1
        i = j
    parts = [gen.result(), noise_events(cam.W, cam.H, spec, t0, t1, rng)]
    stream = assemble_stream(parts, cam.W, cam.H, cam.spec.name, t_offset_ns)
    return stream, {"render_steps": int(len(times) - 1), "chunks": n_chunks, "pixel_renders": int(n_rendered),
                    "events": int(len(stream)), "signal_events": int(len(parts[0][0]))}



class _TorchBand:
    """Edge band and its log intensities for one chunk, by the torch render of ``_render`` (any board)."""

    def __init__(self, cam: CameraRig, R_all: np.ndarray, p_all: np.ndarray, eps: float):
        self.cam, self.R_all, self.p_all, self.eps = cam, R_all, p_all, eps

    def __call__(self, box, m: int, i: int, j: int, band_px: float):
        """(band pixel indices (M,), log intensities (j - i, M) at poses i..j-1) of the pixels of ``box`` within
        ``band_px`` of an edge at pose m."""
        cam = self.cam
        xy_all, ok_all = cam.rays
        x0, y0, x1, y1 = box
        pix = (np.arange(y0, y1)[:, None] * cam.W + np.arange(x0, x1)[None, :]).ravel()
        pt = torch.as_tensor(pix)
        xy, ok, area = xy_all[pt], ok_all[pt], cam.pixel_area[pt]
        band = edge_band(cam.scene, xy, ok, homography_inv(self.R_all[m:m + 1], self.p_all[m:m + 1]), cam.spec.fx,
                         cam.spec.fy, band_px, area)
        if not band.index.size:
            return pix[band.index], None
        bi = torch.as_tensor(band.index)
        I = render_band(cam.scene, xy[bi], ok[bi], homography_inv(self.R_all[i:j], self.p_all[i:j]), cam.spec.fx,
                        cam.spec.fy, band, area[bi])
        return pix[band.index], I.add_(self.eps).log_().numpy()


class _CompiledBand(_TorchBand):
    """The same for circle grids by the compiled kernels of ``_band_kernels`` (bit-identical values)."""

    def __init__(self, cam: CameraRig, R_all: np.ndarray, p_all: np.ndarray, eps: float):
        super().__init__(cam, R_all, p_all, eps)
        # every pose's plane homography at once (batch-independent: the values a chunk would get)
        A_all = homography_inv(R_all, p_all)
        self.A32 = A_all.astype(np.float32)
        self.det = torch.linalg.det(torch.as_tensor(A_all)).abs().clamp_min(1e-30).numpy()
        xy, ok = cam.rays
        self.rays = (xy.numpy(), ok.numpy(), cam.pixel_area.numpy(), float(cam.spec.fx * cam.spec.fy),
                     band_constants(cam.scene))
        b = cam.scene.board
        self.grid = (b.type == BoardType.ASYMMETRIC_GRID, int(b.rows), int(b.cols))
        self.eps32, self.bg32 = np.float32(eps), np.float32(cam.scene.background)

    def __call__(self, box, m: int, i: int, j: int, band_px: float):
        pix, cx, cy, has = edge_band_circles(np.asarray(box, np.int64), self.cam.W, self.A32[m], self.det[m],
                                             *self.rays, *self.grid, np.float32(band_px))
        if not pix.size:
            return pix, None
        return pix, band_log_intensity(self.A32[i:j], self.det[i:j], *self.rays, self.bg32, self.eps32, pix, cx,
                                       cy, has)


def simulate_frames(cam: CameraRig, sc: Scenario, rng: np.random.Generator, t_offset_ns: int = 0) -> Frames:
    """8-bit images at ``rate_hz``, stamped at mid-exposure, averaged over sub-exposure renders (motion blur)."""
    fs = cam.spec.frames
    t0 = float(sc.start_s)
    n = int(math.floor(float(sc.duration_s) * float(fs.rate_hz))) + 1
    t_mid = t0 + np.arange(n) / float(fs.rate_hz)
    exp = float(fs.exposure_s)
    t_mid = np.clip(t_mid, t0 + exp / 2, t0 + float(sc.duration_s) - exp / 2)
    images = np.empty((n, cam.H, cam.W), np.uint8)
    for k, tm in enumerate(t_mid):
        if exp > 0:
            motion = cam.max_motion_px(np.array([tm - exp / 2, tm + exp / 2]))[0]
            m = max(1, int(math.ceil(motion / float(fs.max_blur_step_px))) + 1)
            ts = tm - exp / 2 + (np.arange(m) + 0.5) * (exp / m)
        else:
            ts = np.array([tm])
        img = cam.render(ts).mean(dim=0).numpy().astype(np.float64).reshape(cam.H, cam.W)
        dn = float(fs.offset_dn) + float(fs.gain_dn) * img
        if fs.shot_noise:
            dn = dn + np.sqrt(np.maximum(dn, 0.0)) * rng.standard_normal(dn.shape)
        if fs.read_noise_dn > 0:
            dn = dn + float(fs.read_noise_dn) * rng.standard_normal(dn.shape)
        images[k] = np.clip(np.rint(dn), 0, 255).astype(np.uint8)
    if fs.color:
        images = np.repeat(images[..., None], 3, axis=3)
    stamps = np.rint(t_mid * 1e9).astype(np.int64) + np.int64(t_offset_ns)
    return Frames(stamps, images, cam.spec.name, np.full(n, int(round(exp * 1e9)), np.int64))


# ------------------------------------------------------------------------------------------- detections
def fit_ellipse_centres(uv: np.ndarray) -> np.ndarray:
    """Centres (..., 2) of least-squares conics x^2 + Bxy + Cy^2 + Dx + Ey + F = 0 fitted to (..., n, 2) points.

    Coordinates are centred and scaled per ellipse before the fit (conditioning).
    """
    mu = uv.mean(axis=-2, keepdims=True)
    sc = np.sqrt(((uv - mu) ** 2).sum(-1).mean(-1))[..., None, None] + 1e-12
    q = (uv - mu) / sc
    x, y = q[..., 0], q[..., 1]
    D = np.stack([x * y, y * y, x, y, np.ones_like(x)], axis=-1)
    M = np.einsum("...ni,...nj->...ij", D, D)
    rhs = -np.einsum("...ni,...n->...i", D, x * x)
    M = M + 1e-12 * np.eye(5)
    B, C, Dd, E, _ = np.moveaxis(np.linalg.solve(M, rhs[..., None])[..., 0], -1, 0)
    det = 4.0 * C - B * B
    det = np.where(np.abs(det) < 1e-15, 1e-15, det)
    x0 = (B * E - 2.0 * C * Dd) / det
    y0 = (B * Dd - 2.0 * E) / det
    return np.stack([x0, y0], axis=-1) * sc[..., 0] + mu[..., 0, :]


def true_detections(cam: CameraRig, sc: Scenario, n_boundary: int = 32, t_offset_ns: int = 0,
                    with_velocity: bool = False):
    """Ground-truth observations of the board every 1 / detection_rate_hz on the camera clock.

    Returns (GridDetections of the true imaged-ellipse centres, projected circle centres (G, P, 2)).
    A point is valid when its whole boundary projects validly inside the image. The centre is the centre
    of the conic fitted (least squares, algebraic distance) to the projected, distorted boundary.
    Entries that are not valid hold -1.
    """
    board = sc.board
    t0 = float(sc.start_s)
    n = int(math.floor(float(sc.duration_s) * float(sc.detection_rate_hz))) + 1
    t = t0 + np.arange(n) / float(sc.detection_rate_hz)
    t = t[t <= t0 + float(sc.duration_s)]
    pts = board_points_w(board)
    if board.is_circle_grid:
        ring = circle_boundary(board, n_boundary)  # (P, nb, 3)
    else:
        ring = None
    centres, proj_c, valid = _centres_at(cam, t, pts, ring)
    vel = None
    if with_velocity and ring is not None:
        h = 5e-4
        ring16 = circle_boundary(board, 16)
        cm, _, vm = _centres_at(cam, t - h, pts, ring16)
        cp_, _, vp = _centres_at(cam, t + h, pts, ring16)
        vel = np.where((vm & vp)[..., None], (cp_ - cm) / (2 * h), 0.0)
    centres = np.where(valid[..., None], centres, -1.0)
    proj_c = np.where(valid[..., None], proj_c, -1.0)
    t_ns = np.rint(t * 1e9).astype(np.int64) + np.int64(t_offset_ns)
    det = GridDetections(t_ns, centres, valid, board.points(), cam.W, cam.H, cam.spec.name, valid.all(axis=1), vel, None)
    return det, proj_c


def _centres_at(cam: CameraRig, t: np.ndarray, pts: np.ndarray, ring: np.ndarray | None):
    P = pts.shape[0]
    uvc, okc = cam.project_world(t, pts)
    inside = okc & cam_in_image(uvc, cam.W, cam.H)
    if ring is None:  # chessboard corners: the projected corner is the true image point
        return uvc, uvc, inside
    nb = ring.shape[1]
    uvr, okr = cam.project_world(t, ring.reshape(-1, 3))
    uvr = uvr.reshape(len(t), P, nb, 2)
    okr = okr.reshape(len(t), P, nb) & cam_in_image(uvr, cam.W, cam.H)
    valid = inside & okr.all(axis=2)
    safe = np.where(valid[..., None, None], uvr, np.broadcast_to(
        np.stack([np.cos(np.arange(nb)), np.sin(np.arange(nb))], -1), uvr.shape))
    centres = fit_ellipse_centres(safe)
    return centres, uvc, valid


def cam_in_image(uv: np.ndarray, w: int, h: int) -> np.ndarray:
    return (uv[..., 0] >= -0.5) & (uv[..., 0] < w - 0.5) & (uv[..., 1] >= -0.5) & (uv[..., 1] < h - 0.5)
