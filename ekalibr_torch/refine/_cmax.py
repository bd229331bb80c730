"""Contrast maximisation of rotation-warped events: targetless camera-IMU rotation / time-offset refinement.

Model (Gallego et al., "A unifying contrast maximization framework for event cameras", CVPR 2018; the
rotational case of Gallego & Scaramuzza, RA-L 2017). An event e = (x_e, t_e) of camera j is warped to the
reference time t_ref of its window by the camera rotation only:

    x_ref = pi( R_c(t_ref)^T R_c(t_e) pi^-1(x_e) ),   R_c(t) = R_w_br(t + dt_cj_to_br) R_br_cj

where R_w_br is the (gyro-fitted) rotation spline on the reference-IMU clock and pi the camera model. The
warped events vote bilinearly into an image of warped events (IWE) per window (``scatter_add`` of the four
bilinear weights, differentiable w.r.t. the warped coordinates); its focus (variance, sum of squares or
squared gradient magnitude, after an optional Gaussian blur) is maximal at the right calibration.

Speed: the spline is not evaluated per event. Per window it is evaluated on a grid of nodes
``t_ref + k h`` (|k| <= G, h = ``grid_dt_s``, about 0.5 ms) with ``offset_s = dt`` (differentiable), and each
event's rotation is the geodesic interpolation ``R_k Exp(s phi_k)``, ``phi_k = Log(R_k^T R_{k+1})``,
applied to its bearing with a third-order series (|s phi_k| < 1e-2 rad: error < 1e-9 rad). Bearings
``pi^-1`` come from a per-pixel table (recomputed, differentiably, only when intrinsics are optimised).
Everything is vectorised over events and windows; the loops are over optimiser iterations only.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor, nn

from ekalibr_torch._device import resolve_device
from ekalibr_torch.errors import InvalidValueError, OutOfRangeError, ShapeError
from ekalibr_torch.lie import so3_exp, so3_log
from ekalibr_torch.sensors.camera import (KannalaBrandt4, PinholeRadtan, project_kb4, project_radtan,
                                          undistort_kb4, undistort_radtan)

LOSSES = ("variance", "sos", "gradient")
OPTIMIZERS = ("adam", "lbfgs")
_SPLINE_CHUNK = 40_000


@dataclass
class RefineConfig:
    """Settings of :func:`refine_camera_imu_rotation` / :class:`ContrastMaximization`.

    Attributes:
        window_s: length of a window, seconds; each window has its own t_ref (its centre). Longer windows
            see more motion, hence a stronger signal, as long as the pure-rotation warp holds (the image
            moves by tens of pixels in 0.3 s: that is what makes 0.1 deg / 0.5 ms observable; with 30 ms
            windows a 2 deg rotation error moves the warped events by about 0.1 px only).
        stride_s: spacing of the window starts, seconds (None: ``window_s``, no overlap).
        max_windows: at most this many windows, spread evenly over the events (None: all).
        events_per_window: at most this many events per window (an even stride through the window).
        loss: focus measure: "variance" (of the IWE), "sos" (mean of squares) or "gradient" (mean squared
            magnitude of the IWE's gradient).
        blur_sigma_px: Gaussian blur of the IWE before the focus, pixels (0 disables).
        grid_dt_s: spacing of the spline nodes per window, seconds.
        optimizer: "lbfgs" (strong-Wolfe line search, on parameters scaled by 10 x the Adam steps) or "adam".
        iterations: Adam steps, or the LBFGS iteration limit (max_iter).
        lr_rot: Adam step of the rotation tangent, radians (cosine decay to ``lr_final_ratio``).
        lr_dt: Adam step of the time offset, seconds.
        lr_focal: Adam step of the log focal scale.
        lr_final_ratio: the learning rates decay (cosine) to this fraction at the last step.
        optimize_rotation, optimize_dt, optimize_focal: which parameters are refined (focal: one log-scale
            factor on fx and fy).
        dtype: dtype of the per-event computation (the spline is evaluated in its own dtype).
        device: device of the per-event computation ("cpu", "cuda", "cuda:N"; None: the spline's device). The
            spline is evaluated on its own device at the window nodes (a few thousand rotations per step) and
            the rotations moved, differentiably, to this one.
        coverage_margin_s: a window is used only if the spline covers its nodes shifted by dt_init +- (this
            margin + |dt_init|) (room for dt to move during the optimisation).
        iwe_padding_px: the IWE canvas extends this many pixels beyond the image on each side; only events
            that warp into the image at the initial parameters are used (constant IWE mass).
        min_coverage: OutOfRangeError if fewer than this fraction of the event windows are covered.
    """

    window_s: float = 0.3
    stride_s: float | None = 0.15
    max_windows: int | None = 40
    events_per_window: int = 8000
    loss: str = "variance"
    blur_sigma_px: float = 1.0
    grid_dt_s: float = 5e-4
    optimizer: str = "lbfgs"
    iterations: int = 40
    lr_rot: float = 2e-3
    lr_dt: float = 4e-4
    lr_focal: float = 2e-3
    lr_final_ratio: float = 0.02
    optimize_rotation: bool = True
    optimize_dt: bool = True
    optimize_focal: bool = False
    dtype: torch.dtype = torch.float32
    device: str | torch.device | None = None
    coverage_margin_s: float = 0.02
    min_coverage: float = 0.5
    iwe_padding_px: int = 24


@dataclass
class RefineResult:
    """Output of :func:`refine_camera_imu_rotation`.

    Attributes:
        R_br_cj: (3, 3) float64 refined camera-to-reference rotation.
        dt_cj_to_br: refined time offset, seconds.
        intrinsics: (4,) float64 [fx, fy, cx, cy] (changed only with ``optimize_focal``).
        loss_history: the loss (negative mean focus) at every evaluation (LBFGS: line-search trials included),
            starting with the initial value and ending with the final one.
        focus_init, focus_final: mean focus over the windows at the start and the end.
        n_events, n_windows: events and windows used.
        seconds: wall time of the optimisation.
    """

    R_br_cj: np.ndarray
    dt_cj_to_br: float
    intrinsics: np.ndarray
    loss_history: list = field(default_factory=list)
    focus_init: float = float("nan")
    focus_final: float = float("nan")
    n_events: int = 0
    n_windows: int = 0
    seconds: float = 0.0


# ----------------------------------------------------------------------------------------------- helpers
def _as_events(events):
    """(x, y, t_ns, width, height) numpy arrays from an EventStream-like object."""
    for a in ("x", "y", "t_ns", "width", "height"):
        if not hasattr(events, a):
            raise InvalidValueError(f"refine: events must be an EventStream (x, y, t_ns, width, height); missing {a!r}")
    x = np.asarray(events.x).astype(np.int64)
    y = np.asarray(events.y).astype(np.int64)
    t = np.asarray(events.t_ns).astype(np.int64)
    if t.size == 0:
        raise InvalidValueError(f"refine: the event stream {getattr(events, 'name', '')!r} is empty")
    return x, y, t, int(events.width), int(events.height)


def _check_rotation(R, dtype, device) -> Tensor:
    R = torch.as_tensor(R, dtype=dtype, device=device)
    if R.shape != (3, 3):
        raise ShapeError(f"refine: R_br_cj must have shape (3, 3), got {tuple(R.shape)}")
    if not bool(torch.isfinite(R.detach()).all()):
        raise InvalidValueError("refine: R_br_cj contains NaN/Inf")
    err = float((R.detach().T @ R.detach() - torch.eye(3, dtype=dtype, device=device)).abs().max())
    if err > 1e-5:
        raise InvalidValueError(f"refine: R_br_cj is not a rotation (|R^T R - I| = {err:.3g})")
    return R


def _check_scalar(name: str, v) -> None:
    f = float(v.detach()) if isinstance(v, Tensor) else float(v)
    if not math.isfinite(f):
        raise InvalidValueError(f"refine: {name} must be finite, got {f}")


def _camera_fns(camera):
    if isinstance(camera, PinholeRadtan):
        return project_radtan, undistort_radtan
    if isinstance(camera, KannalaBrandt4):
        return project_kb4, undistort_kb4
    raise InvalidValueError(f"refine: unsupported camera model {type(camera).__name__}")


def _cross(a: Tensor, b: Tensor) -> Tensor:
    return torch.linalg.cross(a, b, dim=-1)


def _gauss_kernel(sigma: float, dtype, device) -> Tensor:
    r = max(1, int(math.ceil(3.0 * sigma)))
    x = torch.arange(-r, r + 1, dtype=dtype, device=device)
    k = torch.exp(-0.5 * (x / sigma) ** 2)
    return k / k.sum()


def blur_images(img: Tensor, sigma_px: float) -> Tensor:
    """Separable Gaussian blur of (B, H, W) images (zero padding); identity for sigma <= 0.

    Written as a sum of shifted copies (a few taps): on the CPU this is several times faster than conv2d's
    backward pass for these small kernels.
    """
    if sigma_px <= 0:
        return img
    k = _gauss_kernel(float(sigma_px), img.dtype, img.device)
    r = (k.numel() - 1) // 2
    H, W = img.shape[-2:]
    x = torch.nn.functional.pad(img, (r, r, 0, 0))
    x = sum(k[i] * x[..., :, i:i + W] for i in range(k.numel()))
    x = torch.nn.functional.pad(x, (0, 0, r, r))
    return sum(k[i] * x[..., i:i + H, :] for i in range(k.numel()))


def accumulate_iwe(uv: Tensor, valid: Tensor, window: Tensor, n_windows: int, width: int, height: int,
                   weight: Tensor | None = None) -> Tensor:
    """Image of warped events: bilinear votes of pixels ``uv`` (M, 2) into (n_windows, H, W) images.

    Differentiable w.r.t. ``uv`` (and ``weight``); events with ``valid`` False or outside give no vote.
    """
    x, y = uv[:, 0], uv[:, 1]
    x0 = torch.floor(x.detach())
    y0 = torch.floor(y.detach())
    wx1 = x - x0
    wy1 = y - y0
    wx = (1.0 - wx1, wx1)
    wy = (1.0 - wy1, wy1)
    base = window.to(torch.int64) * (height * width)
    xi0 = x0.to(torch.int64)
    yi0 = y0.to(torch.int64)
    idx, w = [], []
    for dy in (0, 1):
        for dx in (0, 1):
            xi = xi0 + dx
            yi = yi0 + dy
            inside = valid & (xi >= 0) & (xi < width) & (yi >= 0) & (yi < height)
            wi = wx[dx] * wy[dy] * inside.to(uv.dtype)
            if weight is not None:
                wi = wi * weight
            idx.append(torch.where(inside, base + yi * width + xi, torch.zeros_like(base)))
            w.append(wi)
    out = torch.zeros(n_windows * height * width, dtype=uv.dtype, device=uv.device)
    out = out.scatter_add(0, torch.cat(idx), torch.cat(w))
    return out.view(n_windows, height, width)


def focus(img: Tensor, loss: str) -> Tensor:
    """(B,) focus of (B, H, W) images: "variance", "sos" (mean of squares) or "gradient" (mean |grad|^2)."""
    if loss == "variance":
        m = img.mean(dim=(1, 2), keepdim=True)
        return ((img - m) ** 2).mean(dim=(1, 2))
    if loss == "sos":
        return (img * img).mean(dim=(1, 2))
    if loss == "gradient":
        gx = img[:, :, 1:] - img[:, :, :-1]
        gy = img[:, 1:, :] - img[:, :-1, :]
        return (gx * gx).mean(dim=(1, 2)) + (gy * gy).mean(dim=(1, 2))
    raise InvalidValueError(f"refine: unknown loss {loss!r}; expected one of {list(LOSSES)}")


# --------------------------------------------------------------------------------------------- the module
class ContrastMaximization(nn.Module):
    """Contrast-maximisation objective over windows of events (see the module docstring).

    Parameters (``nn.Parameter``; which ones require grad follows the config):
        rot: (3,) right tangent perturbation of R_br_cj: R_br_cj = R_init Exp(rot).
        dt: (,) the time offset dt_cj_to_br, seconds (t_br = t_cj + dt).
        log_focal: (,) log scale factor on fx and fy.

    ``forward()`` returns the loss (the negative mean focus over the windows, to be minimised);
    :meth:`loss_at` evaluates it for explicit tensors (R_br_cj, dt, intrinsics), which is what carries
    gradients to inputs of an outer graph.

    Args:
        events: EventStream of the camera (camera clock, int64 ns).
        spline: SO3Spline of R_w_br on the reference clock (e.g. ``align.fit_gyro_spline``).
        camera: PinholeRadtan or KannalaBrandt4 (initial intrinsics and the distortion).
        R_br_cj_init: (3, 3) initial rotation; dt_init: initial offset, seconds.
        config: RefineConfig.

    Raises:
        InvalidValueError: empty events, non-finite or non-rotation inputs, bad config values.
        OutOfRangeError: the spline does not cover the windows (shifted by dt +- coverage margin).
        ShapeError: R_br_cj_init not (3, 3).
    """

    def __init__(self, events, spline, camera, R_br_cj_init, dt_init: float = 0.0,
                 config: RefineConfig | None = None):
        super().__init__()
        cfg = config or RefineConfig()
        self.config = cfg
        if cfg.loss not in LOSSES:
            raise InvalidValueError(f"refine: config.loss must be one of {list(LOSSES)}, got {cfg.loss!r}")
        if cfg.optimizer not in OPTIMIZERS:
            raise InvalidValueError(f"refine: config.optimizer must be one of {list(OPTIMIZERS)}, "
                                    f"got {cfg.optimizer!r}")
        for name in ("window_s", "grid_dt_s"):
            v = float(getattr(cfg, name))
            if not (math.isfinite(v) and v > 0):
                raise InvalidValueError(f"refine: config.{name} must be finite and > 0, got {v}")
        if int(cfg.events_per_window) < 1:
            raise InvalidValueError(f"refine: config.events_per_window must be >= 1, got {cfg.events_per_window}")
        self.spline = spline
        dev = resolve_device(cfg.device, "refine: config.device") if cfg.device is not None else spline.q_ref.device
        self.device_ = dev
        self._project, self._undistort = _camera_fns(camera)
        _check_scalar("dt_init", dt_init)
        R0 = _check_rotation(R_br_cj_init, torch.float64, dev)
        intr = camera.intrinsic_params.detach().to(device=dev, dtype=torch.float64)
        dist = camera.distortion_params.detach().to(device=dev, dtype=torch.float64)
        if not (bool(torch.isfinite(intr).all()) and bool(torch.isfinite(dist).all())):
            raise InvalidValueError("refine: camera intrinsics/distortion contain NaN/Inf")
        self.register_buffer("R_init", R0)
        self.register_buffer("intr_init", intr)
        self.register_buffer("dist", dist)
        self.rot = nn.Parameter(torch.zeros(3, dtype=torch.float64, device=dev),
                                requires_grad=bool(cfg.optimize_rotation))
        self.dt = nn.Parameter(torch.tensor(float(dt_init), dtype=torch.float64, device=dev),
                               requires_grad=bool(cfg.optimize_dt))
        self.log_focal = nn.Parameter(torch.zeros((), dtype=torch.float64, device=dev),
                                      requires_grad=bool(cfg.optimize_focal))
        self._lut = None
        self._prepare(events, float(dt_init))
        self._keep_inside()

    # ------------------------------------------------------------------------------------------------ #
    def _prepare(self, events, dt_init: float) -> None:
        cfg = self.config
        x, y, t, W, H = _as_events(events)
        self.width, self.height = W, H
        win_ns = int(round(cfg.window_s * 1e9))
        t_first, t_last = int(t[0]), int(t[-1])
        stride_ns = win_ns if cfg.stride_s is None else int(round(float(cfg.stride_s) * 1e9))
        if stride_ns <= 0:
            raise InvalidValueError(f"refine: config.stride_s must be > 0, got {cfg.stride_s}")
        n_all = max(1, (t_last - t_first - win_ns) // stride_ns + 1)
        starts = t_first + stride_ns * np.arange(n_all, dtype=np.int64)
        h_ns = int(round(cfg.grid_dt_s * 1e9))
        G = int(math.ceil((win_ns / 2) / h_ns)) + 1
        self.G, self.h_ns = G, h_ns
        # windows whose spline nodes (shifted by dt_init +- margin) leave the spline are dropped
        sp = self.spline
        margin_ns = int(round(float(cfg.coverage_margin_s) * 1e9)) + abs(int(round(dt_init * 1e9)))
        c0 = starts + win_ns // 2
        first = c0 - G * h_ns + int(round(dt_init * 1e9)) - margin_ns
        last = c0 + G * h_ns + int(round(dt_init * 1e9)) + margin_ns
        covered = (first >= sp.t_min_ns) & (last < sp.t_max_ns)
        if covered.mean() < float(cfg.min_coverage) or not covered.any():
            raise OutOfRangeError(
                f"refine: the spline covers [{sp.t_min_ns * 1e-9:.6f}, {sp.t_max_ns * 1e-9:.6f}) s but only "
                f"{int(covered.sum())} of {covered.size} event windows in "
                f"[{t_first * 1e-9:.6f}, {t_last * 1e-9:.6f}] s "
                f"(+ dt_init {dt_init:+.6f} s +- {cfg.coverage_margin_s} s margin) lie inside it (min_coverage = "
                f"{cfg.min_coverage}); fit the spline over the events' span")
        starts = starts[covered]
        if cfg.max_windows is not None and starts.size > int(cfg.max_windows):
            sel = np.unique(np.round(np.linspace(0, starts.size - 1, int(cfg.max_windows))).astype(np.int64))
            starts = starts[sel]
        lo = np.searchsorted(t, starts, side="left")
        hi = np.searchsorted(t, starts + win_ns, side="left")
        keep = hi > lo
        starts, lo, hi = starts[keep], lo[keep], hi[keep]
        if starts.size == 0:
            raise InvalidValueError("refine: no window contains events")
        t_ref = starts + win_ns // 2
        idx, win = [], []
        for w, (a, b) in enumerate(zip(lo, hi)):  # per-window index ranges (O(windows), not per event)
            n = b - a
            m = min(n, int(cfg.events_per_window))
            ii = a + (np.arange(m) * n) // m
            idx.append(ii)
            win.append(np.full(m, w, dtype=np.int64))
        idx = np.concatenate(idx)
        win = np.concatenate(win)
        nodes = t_ref[:, None] + h_ns * np.arange(-G, G + 1, dtype=np.int64)[None]
        dev = self.device_
        tau_ns = t[idx] - t_ref[win]
        kf = tau_ns.astype(np.float64) / h_ns + G
        k0 = np.clip(np.floor(kf), 0, 2 * G - 1).astype(np.int64)
        self.register_buffer("nodes_ns", torch.as_tensor(nodes.reshape(-1), device=dev))
        self.register_buffer("ev_pix", torch.as_tensor(y[idx] * W + x[idx], device=dev))
        self.register_buffer("ev_win", torch.as_tensor(win, device=dev))
        self.register_buffer("ev_k", torch.as_tensor(k0, device=dev))
        self.register_buffer("ev_s", torch.as_tensor(kf - k0, dtype=self.config.dtype, device=dev))
        counts = np.bincount(win, minlength=len(t_ref)).astype(np.float64)
        self.register_buffer("win_norm", torch.as_tensor(W * H / counts, dtype=self.config.dtype, device=dev))
        self.t_ref_ns = t_ref
        self.n_windows = int(len(t_ref))
        self.n_events = int(idx.size)

    @torch.no_grad()
    def _keep_inside(self) -> None:
        """Keep only the events that warp into the image at the initial parameters.

        The IWE is then accumulated on a canvas padded by ``iwe_padding_px``, so that the kept events stay on
        it while the parameters move: the total mass of every window's IWE is constant. (Letting events
        leave the image changes the mass, and the variance scales with the mass squared: a bias towards
        parameters that warp events *into* the image.)
        """
        uv, valid = self.warp(self.R_br_cj, self.dt, self.intrinsics, padded=False)
        W, H = self.width, self.height
        inside = valid & (uv[:, 0] >= 0) & (uv[:, 0] <= W - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= H - 1)
        if not bool(inside.any()):
            raise InvalidValueError("refine: no event warps into the image at the initial parameters")
        for name in ("ev_pix", "ev_win", "ev_k", "ev_s"):
            setattr(self, name, getattr(self, name)[inside])
        counts = torch.bincount(self.ev_win, minlength=self.n_windows).to(self.config.dtype)
        self.win_norm = (W * H) / counts.clamp_min(1.0)
        self.n_events = int(inside.sum())

    # ------------------------------------------------------------------------------------------------ #
    @property
    def R_br_cj(self) -> Tensor:
        return self.R_init @ so3_exp(self.rot)

    @property
    def intrinsics(self) -> Tensor:
        s = torch.exp(self.log_focal)
        i0 = self.intr_init
        return torch.stack([i0[0] * s, i0[1] * s, i0[2], i0[3]])

    def _bearings(self, intrinsics: Tensor) -> Tensor:
        """(H*W, 3) [x, y, 1] undistorted rays of every pixel (cached unless intrinsics carry gradient)."""
        grad = intrinsics.requires_grad
        if not grad and self._lut is not None and torch.equal(self._lut[0], intrinsics.detach()):
            return self._lut[1]
        H, W = self.height, self.width
        v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64, device=intrinsics.device),
                              torch.arange(W, dtype=torch.float64, device=intrinsics.device), indexing="ij")
        uv = torch.stack([u.reshape(-1), v.reshape(-1)], dim=1)
        with torch.set_grad_enabled(grad):
            xy, _ = self._undistort(uv, intrinsics, self.dist, 20, None)
            b = torch.cat([xy, torch.ones_like(xy[:, :1])], dim=1).to(self.config.dtype)
        if not grad:
            self._lut = (intrinsics.detach().clone(), b)
        return b

    def warp(self, R_br_cj: Tensor, dt: Tensor, intrinsics: Tensor, padded: bool = False) -> tuple[Tensor, Tensor]:
        """Warped pixels (M, 2) at each window's t_ref and their validity (M,) (``padded``: canvas pixels)."""
        _check_scalar("dt_cj_to_br", dt)
        if not bool(torch.isfinite(R_br_cj.detach()).all()) or not bool(torch.isfinite(intrinsics.detach()).all()):
            raise InvalidValueError("refine: R_br_cj / intrinsics contain NaN/Inf")
        dtype = self.config.dtype
        G = self.G
        # spline queries in chunks below the size at which the spline kernels switch to torch.compile
        sdev = self.spline.q_ref.device  # the spline stays where it is (its knots may belong to an outer graph)
        dt_s = dt.to(sdev)
        R = torch.cat([self.spline.rotation(c, offset_s=dt_s)
                       for c in torch.split(self.nodes_ns.to(sdev), _SPLINE_CHUNK)]).to(self.device_)
        R = R.view(self.n_windows, 2 * G + 1, 3, 3)
        R_ref = R[:, G]
        rel = R_ref.transpose(-1, -2)[:, None] @ R  # R_br(t_ref)^T R_br(t_k)
        phi = so3_log(R[:, :-1].transpose(-1, -2) @ R[:, 1:])  # (Nw, 2G, 3) body-frame increments
        C = R_br_cj.to(rel.dtype)
        M = (C.transpose(0, 1) @ rel).to(dtype)  # (Nw, 2G+1, 3, 3): C^T R_ref^T R_k
        phi = phi.to(dtype)
        b = self._bearings(intrinsics)[self.ev_pix]  # (M, 3)
        v = b @ C.to(dtype).transpose(0, 1)  # C b, in br
        a = self.ev_s[:, None] * phi[self.ev_win, self.ev_k]
        av = _cross(a, v)
        aav = _cross(a, av)
        v1 = v + av + 0.5 * aav + (1.0 / 6.0) * _cross(a, aav)  # Exp(a) v to third order
        p = (M[self.ev_win, self.ev_k] @ v1[..., None])[..., 0]
        uv, valid = self._project(p, intrinsics.to(dtype), self.dist.to(dtype))
        if padded:
            uv = uv + float(self.config.iwe_padding_px)
        return uv, valid

    def iwe(self, R_br_cj: Tensor | None = None, dt: Tensor | None = None, intrinsics: Tensor | None = None,
            blur: bool = True) -> Tensor:
        """(n_windows, H + 2 pad, W + 2 pad) images of warped events (about 1 event per image pixel)."""
        R_br_cj = self.R_br_cj if R_br_cj is None else R_br_cj
        dt = self.dt if dt is None else dt
        intrinsics = self.intrinsics if intrinsics is None else intrinsics
        uv, valid = self.warp(R_br_cj, torch.as_tensor(dt, dtype=torch.float64, device=self.device_), intrinsics,
                              padded=True)
        pad = 2 * int(self.config.iwe_padding_px)
        img = accumulate_iwe(uv, valid, self.ev_win, self.n_windows, self.width + pad, self.height + pad)
        img = img * self.win_norm[:, None, None]
        return blur_images(img, float(self.config.blur_sigma_px)) if blur else img

    def loss_at(self, R_br_cj: Tensor, dt, intrinsics: Tensor) -> Tensor:
        """Negative mean focus for explicit (R_br_cj (3, 3), dt (s), intrinsics (4,)); differentiable."""
        img = self.iwe(R_br_cj, dt, intrinsics)
        return -focus(img, self.config.loss).mean().to(torch.float64)

    def forward(self) -> Tensor:
        return self.loss_at(self.R_br_cj, self.dt, self.intrinsics)


# ------------------------------------------------------------------------------------------ entry points
def refine_camera_imu_rotation(events, spline, camera, R_br_cj_init, dt_init: float = 0.0,
                               config: RefineConfig | None = None) -> RefineResult:
    """Refine R_br_cj (and dt_cj_to_br, optionally the focal length) by contrast maximisation.

    Args:
        events: EventStream of camera j (its own clock).
        spline: SO3Spline R_w_br(t) on the reference-IMU clock, e.g. from ``align.fit_gyro_spline``.
        camera: PinholeRadtan / KannalaBrandt4 model of camera j.
        R_br_cj_init: (3, 3) initial rotation; dt_init: initial time offset, seconds.
        config: RefineConfig (windows, loss, optimiser, learning rates).

    Returns:
        RefineResult.

    Raises:
        InvalidValueError, OutOfRangeError, ShapeError: see :class:`ContrastMaximization`.
    """
    cfg = config or RefineConfig()
    t_start = time.perf_counter()
    cm = ContrastMaximization(events, spline, camera, R_br_cj_init, dt_init, cfg)
    params = [p for p in (cm.rot, cm.dt, cm.log_focal) if p.requires_grad]
    history = []
    if not params:
        raise InvalidValueError("refine: nothing to optimise (optimize_rotation/dt/focal are all False)")
    n_it = int(cfg.iterations)
    if cfg.optimizer == "adam":
        groups = []
        for p, lr in ((cm.rot, cfg.lr_rot), (cm.dt, cfg.lr_dt), (cm.log_focal, cfg.lr_focal)):
            if p.requires_grad:
                groups.append({"params": [p], "lr": float(lr), "lr0": float(lr)})
        opt = torch.optim.Adam(groups, betas=(0.9, 0.99))
        for it in range(n_it):
            c = 0.5 * (1.0 + math.cos(math.pi * it / max(1, n_it - 1)))
            for g in opt.param_groups:
                g["lr"] = g["lr0"] * (cfg.lr_final_ratio + (1.0 - cfg.lr_final_ratio) * c)
            opt.zero_grad(set_to_none=True)
            loss = cm()
            loss.backward()
            history.append(float(loss.detach()))
            opt.step()
    else:
        # scale the parameters so that one unit is about one Adam step (LBFGS is not scale-invariant)
        scales = {id(cm.rot): cfg.lr_rot * 10, id(cm.dt): cfg.lr_dt * 10, id(cm.log_focal): cfg.lr_focal * 10}
        z = [torch.zeros_like(p, requires_grad=True) for p in params]
        p0 = [p.detach().clone() for p in params]
        opt = torch.optim.LBFGS(z, lr=1.0, max_iter=n_it, line_search_fn="strong_wolfe", history_size=20,
                                tolerance_grad=1e-12, tolerance_change=1e-14)

        def closure():
            opt.zero_grad(set_to_none=True)
            with torch.no_grad():
                for p, a, zz in zip(params, p0, z):
                    p.copy_(a + scales[id(p)] * zz)
            for p in params:
                p.grad = None
            loss = cm()
            loss.backward()
            for p, zz in zip(params, z):
                zz.grad = p.grad * scales[id(p)]
            history.append(float(loss.detach()))
            return loss

        opt.step(closure)
        with torch.no_grad():
            for p, a, zz in zip(params, p0, z):
                p.copy_(a + scales[id(p)] * zz)
    with torch.no_grad():
        final = float(cm())
    history.append(final)
    return RefineResult(R_br_cj=cm.R_br_cj.detach().cpu().numpy(), dt_cj_to_br=float(cm.dt.detach()),
                        intrinsics=cm.intrinsics.detach().cpu().numpy(), loss_history=history,
                        focus_init=-history[0], focus_final=-final, n_events=cm.n_events, n_windows=cm.n_windows,
                        seconds=time.perf_counter() - t_start)


@torch.no_grad()
def contrast_curve(events, spline, camera, R_br_cj, dt_values, config: RefineConfig | None = None,
                   module: ContrastMaximization | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Mean focus of the IWE versus the time offset (for plots); R_br_cj and intrinsics fixed.

    Args:
        dt_values: (K,) time offsets dt_cj_to_br, seconds.
        module: reuse a prepared :class:`ContrastMaximization` (events/spline/camera are then ignored).

    Returns:
        (dt_values (K,), focus (K,)) numpy float64.
    """
    dts = np.asarray(dt_values, dtype=np.float64).reshape(-1)
    if dts.size == 0 or not np.isfinite(dts).all():
        raise InvalidValueError("contrast_curve: dt_values must be a non-empty array of finite numbers")
    cfg = config or RefineConfig()
    cm = module
    if cm is None:
        margin = float(np.abs(dts - dts.mean()).max())
        cfg = RefineConfig(**{**cfg.__dict__, "coverage_margin_s": cfg.coverage_margin_s + margin})
        cm = ContrastMaximization(events, spline, camera, R_br_cj, float(dts.mean()), cfg)
        R = cm.R_br_cj
    else:
        R = _check_rotation(R_br_cj, torch.float64, cm.device_)
    out = np.empty_like(dts)
    for i, d in enumerate(dts):  # one full IWE per offset (the curve is for inspection)
        out[i] = -float(cm.loss_at(R, torch.tensor(float(d), dtype=torch.float64, device=cm.device_), cm.intrinsics))
    return dts, out


__all__ = ["ContrastMaximization", "RefineConfig", "RefineResult", "accumulate_iwe", "blur_images",
           "contrast_curve", "focus", "refine_camera_imu_rotation"]
