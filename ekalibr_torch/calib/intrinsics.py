"""Camera intrinsic calibration from board detections (eKalibr ``calib_solver_intr_impl.cpp``, pipeline.md section 3).

Steps (docs/intrinsics.md has the details):

1. Initial guess: the lowest-RMS of ``init_attempts`` OpenCV calibrations (``cv2.calibrateCamera`` with
   ``CALIB_USE_QR``, or ``cv2.fisheye.calibrate`` for ``"pinhole-equi"``) on random subsets of
   ``min(grids_per_attempt, #complete)`` complete grids; skipped when ``fixed`` intrinsics are given.
2. Poses: ``cv2.solvePnP`` (ITERATIVE) on the valid points of every grid (>= ``min_pnp_points``); failed views
   are dropped (``IntrinsicsResult.used``).
3. Bundle adjustment: Levenberg-Marquardt over all poses T_c_w and [fx, fy, cx, cy, dist] with Huber(3 px) in
   float64, Schur complement on the 6x6 pose blocks, Ceres' termination rules.

Standard deviations (docs/intrinsics.md, "Uncertainty"): by default (``covariance="hac"``) the square roots of
the diagonal of the sandwich ``S^-1 Omega S^-1``, where S is the Gauss-Newton information on the intrinsic block
with the poses marginalised (the Schur complement) and Omega the Newey-West (Bartlett-kernel, in time) estimate of
the covariance of the summed per-view scores, which holds the correlation of the detection errors within a grid
and between grids close in time (event windows 20 ms apart see nearly the same error); with
``covariance="white"`` (or fewer than ``hac_min_views`` views) ``s^2 S^-1``, where ``s^2`` is the a posteriori
variance factor (weighted squared residuals / (2 M - #parameters), as ``cv2.calibrateCameraExtended``), which
assumes independent pixel noise. Neither includes systematic detection errors (see the docs).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from ekalibr_torch._device import resolve_device
from ekalibr_torch.calib._intrinsics_ba import (BAProblem, BAState, BASummary, bartlett_meat, normal_equations,
                                                reduced_information, residuals, solve_ba, view_scores)
from ekalibr_torch.calib._intrinsics_init import best_of_n_initial_guess, max_normal_angle_deg, pnp_poses
from ekalibr_torch.data.result import CameraCalibration
from ekalibr_torch.data import GridDetections
from ekalibr_torch.errors import ConfigError, ConvergenceError, UnobservableError
from ekalibr_torch.optim._sandwich import andrews_bandwidth_lags
from ekalibr_torch.sensors.camera import CameraModel
from ekalibr_torch.sensors.models import MODELS as _REGISTRY

Tensor = torch.Tensor

__all__ = ["IntrinsicsConfig", "IntrinsicsResult", "calibrate_intrinsics", "andrews_bandwidth_lags", "MODELS"]

#: model name -> camera class (the names of data.result.CameraCalibration.model)
MODELS: dict[str, type[CameraModel]] = {n: m.cls for n, m in _REGISTRY.items()}


@dataclass(frozen=True)
class IntrinsicsConfig:
    """Settings of :func:`calibrate_intrinsics` (defaults = eKalibr's).

    Attributes:
        init_attempts: number of OpenCV calibrations on random subsets for the initial guess (eKalibr: 50).
        grids_per_attempt: complete grids per attempt, capped at the number of complete grids (eKalibr: 20).
        init_use_qr: pass ``CALIB_USE_QR`` to cv2.calibrateCamera (ignored by cv2.fisheye.calibrate).
        init_max_iter, init_eps: OpenCV termination criteria (COUNT + EPS, 30, 1e-6).
        seed: seed of the subset draws (numpy default_rng); the result is deterministic.
        init_threads: threads running the OpenCV attempts (eKalibr: 3); does not change the result.
        min_complete_grids: fewer complete grids than this raises UnobservableError (when estimating).
        min_pnp_points: grids with fewer valid points are not used (solvePnP ITERATIVE needs >= 6 points).
        min_tilt_range_deg: the largest angle between two board normals must reach this, else the focal
            length is unobservable (fronto-parallel or parallel boards) and UnobservableError is raised.
        max_relative_focal_std: after the BA, std(f) / f above this raises UnobservableError.
        huber_px: Huber threshold on the reprojection error norm [px]; None for plain least squares.
        max_iterations, function_tolerance, parameter_tolerance, gradient_tolerance: Ceres' defaults.
        covariance: "hac" (default): sandwich covariance with a Newey-West (Bartlett) estimate of the score
            covariance, robust to detection errors correlated within a grid and between grids close in time;
            "white": ``s^2 S^-1``, the classical covariance for independent pixel noise (OpenCV's).
            Only the reported std / covariance depend on it, not the estimate.
        hac_bandwidth_s: Bartlett kernel width [s] over the grid stamps; None (default) picks it from the
            data (Andrews' AR(1) plug-in rule on the per-view scores: 0.34-0.46 s for the simulated event
            cameras, ~2 views for independent views); 0 = one cluster per grid.
        hac_min_views: with fewer used views the score covariance is too poorly estimated (a sum of few
            outer products of 8-9 vectors) and the white-noise covariance is reported instead.
        circle_radius_m: radius of the board's circles; when given, the detections are corrected from the
            imaged-ellipse centre to the projected circle centre (:mod:`ekalibr_torch.calib.circle_bias`,
            offsets from the BA's camera and poses) and the BA is solved again. The offset (0.022 px RMS
            on the default simulated rig, coherent over the image) biases fx, fy and k1 by 1.2-1.5 sigma
            over 30 s of events. None (default): no correction (eKalibr's behaviour).
    """

    init_attempts: int = 50
    grids_per_attempt: int = 20
    init_use_qr: bool = True
    init_max_iter: int = 30
    init_eps: float = 1e-6
    seed: int = 0
    init_threads: int = 3
    min_complete_grids: int = 3
    min_pnp_points: int = 6
    min_tilt_range_deg: float = 5.0
    max_relative_focal_std: float = 0.05
    huber_px: float | None = 3.0
    max_iterations: int = 50
    function_tolerance: float = 1e-6
    parameter_tolerance: float = 1e-8
    gradient_tolerance: float = 1e-10
    covariance: str = "hac"
    hac_bandwidth_s: float | None = None
    hac_min_views: int = 30
    circle_radius_m: float | None = None

    def __post_init__(self) -> None:
        if self.covariance not in ("hac", "white"):
            raise ConfigError(f"IntrinsicsConfig.covariance must be 'hac' or 'white', got {self.covariance!r}")
        if self.hac_bandwidth_s is not None and not float(self.hac_bandwidth_s) >= 0:
            raise ConfigError(f"IntrinsicsConfig.hac_bandwidth_s must be >= 0 s or None, got {self.hac_bandwidth_s}")
        if self.circle_radius_m is not None and not float(self.circle_radius_m) > 0:
            raise ConfigError(f"IntrinsicsConfig.circle_radius_m must be > 0 m or None, got {self.circle_radius_m}")
        for name in ("init_attempts", "grids_per_attempt", "init_max_iter", "max_iterations", "min_complete_grids",
                     "init_threads"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"IntrinsicsConfig.{name} must be >= 1, got {getattr(self, name)}")
        if int(self.min_pnp_points) < 6:
            raise ConfigError(f"IntrinsicsConfig.min_pnp_points must be >= 6 (solvePnP ITERATIVE), "
                              f"got {self.min_pnp_points}")
        if self.huber_px is not None and not float(self.huber_px) > 0:
            raise ConfigError(f"IntrinsicsConfig.huber_px must be > 0 px or None, got {self.huber_px}")


@dataclass
class IntrinsicsResult:
    """Output of :func:`calibrate_intrinsics`. G = number of input grids; tensors (and ``camera``) are float64
    on the CPU, whatever device the bundle adjustment ran on (a host record, like the calibration results).

    Attributes:
        camera: the estimated (or the fixed, copied) camera model.
        model: "pinhole-radtan" or "pinhole-equi".
        std_intrinsics: (4,) 1-sigma of [fx, fy, cx, cy] [px] (``IntrinsicsConfig.covariance``); zeros when
            the intrinsics were fixed.
        std_distortion: (n_dist,) 1-sigma of the distortion (model order); zeros when fixed.
        covariance: (4 + n_dist, 4 + n_dist) marginal covariance of [fx, fy, cx, cy, dist], or None when fixed.
        R_c_w: (G, 3, 3), p_c_w: (G, 3) [m] board poses T_c_w (x_c = R_c_w x_w + p_c_w); NaN where not used.
        used: (G,) bool, views whose PnP succeeded and that entered the BA.
        t_ns: (G,) int64 grid stamps (copied from the detections).
        rms_px: sqrt(sum |r|^2 / #points) over all used points (OpenCV's definition).
        per_view_rms_px: (G,) the same per view; NaN where not used.
        init_rms_px: RMS of the best OpenCV initial guess (on its subset); NaN when fixed.
        intrinsics_fixed: True when ``fixed`` was given.
        summary: BA iterations, termination reason, cost history.
        diagnostics: counts, tilt range, timings, a posteriori variance factor; ``covariance`` ("hac" or
            "white": which one the std devs are), ``std_white`` (the white-noise std of [fx, fy, cx, cy, dist]),
            ``hac_bandwidth_s`` and ``std_inflation`` (reported / white std) when "hac"; ``circle_correction``
            (offset RMS / max [px]) when ``circle_radius_m`` was given.
    """

    camera: CameraModel
    model: str
    std_intrinsics: Tensor
    std_distortion: Tensor
    covariance: Tensor | None
    R_c_w: Tensor
    p_c_w: Tensor
    used: Tensor
    t_ns: Tensor
    rms_px: float
    per_view_rms_px: Tensor
    init_rms_px: float
    intrinsics_fixed: bool
    summary: BASummary
    diagnostics: dict = field(default_factory=dict)

    def to_calibration(self, is_event_camera: bool = True) -> CameraCalibration:
        """The estimate as a :class:`data.result.CameraCalibration` (std_* None when the intrinsics were fixed)."""
        intr = self.camera.intrinsics.detach().cpu().numpy().astype(np.float64)
        dist = self.camera.distortion.detach().cpu().numpy().astype(np.float64)
        std_i = None if self.intrinsics_fixed else self.std_intrinsics.cpu().numpy().copy()
        std_d = None if self.intrinsics_fixed else self.std_distortion.cpu().numpy().copy()
        return CameraCalibration(self.camera.width, self.camera.height, intr, dist, self.model, std_i, std_d,
                                 is_event_camera)


def _check_model(model: str, fixed: CameraModel | None, det: GridDetections) -> type[CameraModel]:
    if model not in MODELS:
        raise ConfigError(f"calibrate_intrinsics: model must be one of {sorted(MODELS)}, got {model!r}")
    cls = MODELS[model]
    if fixed is not None:
        if type(fixed) is not cls:
            raise ConfigError(f"calibrate_intrinsics: fixed camera is a {type(fixed).__name__} but model={model!r} "
                              f"needs a {cls.__name__}")
        if (fixed.width, fixed.height) != (det.width, det.height):
            raise ConfigError(f"calibrate_intrinsics: fixed camera is {fixed.width}x{fixed.height} but the "
                              f"detections of {det.name!r} are {det.width}x{det.height}")
    return cls


def _hac_covariance(prob: BAProblem, st: BAState, cfg: IntrinsicsConfig, S_inv: Tensor,
                    t_ns: Tensor) -> tuple[Tensor, float]:
    """Sandwich covariance S^-1 Omega S^-1 of theta and the Bartlett bandwidth [s] it used.

    Omega = V / (V - 1) * sum_ij k(|t_i - t_j| / b) g_i g_j^T over the per-view scores g_v (poses eliminated,
    :func:`view_scores`). At the optimum g_v = g_v(noise) - S_v dtheta: a view's own pose takes nothing out of
    its score (the reduced Jacobian is orthogonal to the pose directions), only the shared theta does, which
    is the V / (V - 1). b: ``cfg.hac_bandwidth_s``, or Andrews' rule in lags times the median grid spacing.
    """
    g = view_scores(prob, st, cfg.huber_px)
    t_s = (t_ns - t_ns[0]).to(torch.float64) * 1e-9
    V = int(g.shape[0])
    if cfg.hac_bandwidth_s is not None:
        bw = float(cfg.hac_bandwidth_s)
    else:
        spacing = float(torch.diff(t_s).median()) if V > 1 else 0.0
        bw = andrews_bandwidth_lags(g) * spacing
    omega = bartlett_meat(g, t_s, bw) * (V / max(V - 1, 1))
    cov = S_inv @ omega @ S_inv
    return 0.5 * (cov + cov.T), bw


def calibrate_intrinsics(detections: GridDetections, model: str = "pinhole-radtan",
                         config: IntrinsicsConfig | None = None, fixed: CameraModel | None = None,
                         device=None) -> IntrinsicsResult:
    """Calibrate one camera's intrinsics (or only its board poses) from board detections.

    Args:
        detections: board observations of one camera; complete grids feed the initial guess, every grid with
            >= ``min_pnp_points`` valid points enters the BA (tracked-incomplete grids with their valid points).
        model: "pinhole-radtan" (PinholeRadtan, OpenCV k1, k2, p1, p2, k3) or "pinhole-equi" (KannalaBrandt4).
        config: settings; ``IntrinsicsConfig()`` (eKalibr's defaults) when None.
        fixed: known intrinsics; when given they are held constant (not modified) and only the poses are solved.
        device: where the bundle adjustment (residuals, Jacobians, Schur solves), the circle-centre correction
            and the covariances run ("cpu", "cuda", "cuda:N"; None: CPU). The OpenCV initial guess and PnP run
            on the host; the result is returned on the CPU.

    Returns:
        IntrinsicsResult.

    Raises:
        ConfigError: unknown model, ``fixed`` of another model / image size, or a device that is not there.
        UnobservableError: fewer than ``min_complete_grids`` complete grids, boards without tilt diversity,
            a focal length whose std exceeds ``max_relative_focal_std``, or no view with a PnP pose.
        ConvergenceError: every OpenCV initial-guess attempt failed.
    """
    cfg = IntrinsicsConfig() if config is None else config
    cls = _check_model(model, fixed, detections)
    dev = resolve_device(device, f"calibrate_intrinsics[{detections.name}]: device")
    det = detections
    G = len(det)
    t0 = time.perf_counter()
    diag: dict = {"num_grids": G, "num_complete": int(det.complete.sum())}
    complete_idx = np.nonzero(det.complete & det.valid.all(axis=1))[0]
    if fixed is None:
        n_c = int(complete_idx.size)
        if n_c < cfg.min_complete_grids:
            raise UnobservableError(
                f"calibrate_intrinsics[{det.name}]: need >= {cfg.min_complete_grids} complete board views at "
                f"different tilts; got {n_c}", {"num_complete": n_c, "num_grids": G})
        init = best_of_n_initial_guess(model, det, complete_idx, cfg.init_attempts, cfg.grids_per_attempt, cfg.seed,
                                       cfg.init_max_iter, cfg.init_eps, cfg.init_use_qr, cfg.init_threads)
        if init is None:
            raise ConvergenceError(f"calibrate_intrinsics[{det.name}]: every OpenCV initial-guess attempt failed "
                                   f"({cfg.init_attempts} attempts on {n_c} complete grids, model {model!r})")
        init_rms, K, D, n_ok = init
        diag["init_attempts_ok"] = n_ok
    else:
        K, D = fixed.to_opencv()
        init_rms = math.nan
    diag["time_init_s"] = time.perf_counter() - t0

    ok, R0, p0 = pnp_poses(model, det, K, D, cfg.min_pnp_points)
    used_idx = np.nonzero(ok)[0]
    diag["num_pnp_ok"] = int(used_idx.size)
    if used_idx.size == 0:
        raise UnobservableError(f"calibrate_intrinsics[{det.name}]: solvePnP failed on every one of the {G} grids "
                                f"(need >= {cfg.min_pnp_points} valid points and a pose in front of the camera)",
                                dict(diag))
    if fixed is None:
        used_complete = np.intersect1d(used_idx, complete_idx)
        tilt = max_normal_angle_deg(R0[used_complete])
        diag["tilt_range_deg"] = tilt
        if used_complete.size < cfg.min_complete_grids or tilt < cfg.min_tilt_range_deg:
            raise UnobservableError(
                f"calibrate_intrinsics[{det.name}]: need >= {cfg.min_complete_grids} complete board views at "
                f"different tilts (board normals >= {cfg.min_tilt_range_deg:g} deg apart); got "
                f"{used_complete.size} posed complete views whose normals span only {tilt:.2f} deg "
                f"(fronto-parallel or parallel boards leave the focal length unobservable)", dict(diag))

    # ---------------------------------------------------------------- bundle adjustment
    dt = torch.float64
    sub = det.select(used_idx)
    prob = BAProblem(model, torch.as_tensor(sub.board_points, dtype=dt, device=dev),
                     torch.as_tensor(sub.pixels, dtype=dt, device=dev), torch.as_tensor(sub.valid, device=dev))
    theta0 = np.concatenate([[K[0, 0], K[1, 1], K[0, 2], K[1, 2]], np.asarray(D, dtype=np.float64).reshape(-1)])
    st = BAState(torch.as_tensor(R0[used_idx], dtype=dt, device=dev),
                 torch.as_tensor(p0[used_idx], dtype=dt, device=dev), torch.as_tensor(theta0, dtype=dt, device=dev))
    t1 = time.perf_counter()
    st, summ = solve_ba(prob, st, huber=cfg.huber_px, free_theta=fixed is None, max_iterations=cfg.max_iterations,
                        function_tolerance=cfg.function_tolerance, parameter_tolerance=cfg.parameter_tolerance,
                        gradient_tolerance=cfg.gradient_tolerance)
    if cfg.circle_radius_m is not None:
        # imaged-ellipse centres -> projected circle centres with this solution's camera and poses, then again
        from ekalibr_torch.calib.circle_bias import ellipse_centre_offsets

        th = st.theta.detach().cpu().numpy()
        cam_dev = cls(det.width, det.height, *th[:4], th[4:], dtype=dt, device=dev)
        off = ellipse_centre_offsets(cam_dev, st.R_c_w, st.p_c_w, prob.points_w, float(cfg.circle_radius_m))
        use = prob.mask & torch.isfinite(off).all(-1)
        prob = BAProblem(model, prob.points_w, torch.where(use[..., None], prob.pixels - off, prob.pixels),
                         prob.mask)
        mag = off.norm(dim=-1)[use]
        diag["circle_correction"] = {"rms_px": float(mag.square().mean().sqrt()) if mag.numel() else 0.0,
                                     "max_px": float(mag.max()) if mag.numel() else 0.0,
                                     "first_pass_iterations": summ.iterations}
        st, summ = solve_ba(prob, st, huber=cfg.huber_px, free_theta=fixed is None,
                            max_iterations=cfg.max_iterations, function_tolerance=cfg.function_tolerance,
                            parameter_tolerance=cfg.parameter_tolerance, gradient_tolerance=cfg.gradient_tolerance)
    diag["time_ba_s"] = time.perf_counter() - t1

    # ---------------------------------------------------------------- statistics
    r, valid = residuals(prob, st, with_jacobians=False)
    sq = torch.where(prob.mask, (r * r).sum(-1), torch.zeros_like(r[..., 0]))
    V = int(used_idx.size)
    cnt = prob.mask.sum(1).to(dt)
    host = torch.device("cpu")  # the result record lives on the host
    idx_host = torch.as_tensor(used_idx, device=host)
    per_view = torch.full((G,), math.nan, dtype=dt, device=host)
    per_view[idx_host] = (sq.sum(1) / cnt).sqrt().to(host)
    n_pts = int(prob.mask.sum())
    rms = float((sq.sum() / n_pts).sqrt())
    diag["num_points"] = n_pts
    diag["num_invalid_projections"] = int((prob.mask & ~valid).sum())

    n_th = 4 + cls.NUM_DIST
    if fixed is None:
        H_pp, H_pt, H_tt, _, _, info = normal_equations(prob, st, cfg.huber_px, free_theta=True)
        S = reduced_information(H_pp, H_pt, H_tt)
        dof = 2 * info["num_valid"] - 6 * V - n_th
        s2 = info["weighted_sq"] / max(dof, 1)
        diag["variance_factor"] = s2
        d = torch.diagonal(S).clamp_min(1e-300).rsqrt()
        Sn = S * d[:, None] * d[None, :]
        evals = torch.linalg.eigvalsh(Sn)
        diag["reduced_information_cond"] = float(evals[-1] / evals[0].clamp_min(1e-300))
        S_inv = torch.linalg.pinv(Sn, hermitian=True) * d[:, None] * d[None, :]
        cov = s2 * S_inv
        std = torch.diagonal(cov).clamp_min(0).sqrt()
        rel_f = float((std[:2] / st.theta[:2]).max())  # the observability test uses the white-noise std
        diag["relative_focal_std"] = rel_f
        rank_deficient = float(evals[0]) <= 1e-12 * float(evals[-1])
        if not math.isfinite(rel_f) or rel_f > cfg.max_relative_focal_std or rank_deficient:
            raise UnobservableError(
                f"calibrate_intrinsics[{det.name}]: focal length unobservable after the BA (relative std "
                f"{rel_f:.3g} > {cfg.max_relative_focal_std:g} or rank-deficient information, condition "
                f"{diag['reduced_information_cond']:.3g}); need more complete board views at different tilts",
                dict(diag))
        diag["std_white"] = std.tolist()
        diag["covariance"] = "white"
        if cfg.covariance == "hac" and V >= cfg.hac_min_views:
            cov, bw = _hac_covariance(prob, st, cfg, S_inv, torch.as_tensor(sub.t_ns, device=dev))
            std = torch.diagonal(cov).clamp_min(0).sqrt()
            diag["covariance"] = "hac"
            diag["hac_bandwidth_s"] = bw
            diag["std_inflation"] = (std / torch.as_tensor(diag["std_white"], dtype=dt, device=dev)).tolist()
        th = st.theta.detach().cpu().numpy()
        camera = cls(det.width, det.height, *th[:4], th[4:], dtype=dt, device=host)
        std_i, std_d, cov = std[:4].to(host, copy=True), std[4:].to(host, copy=True), cov.to(host)
    else:
        cov = None
        camera = fixed.copy().to(host)
        std_i = torch.zeros(4, dtype=dt, device=host)
        std_d = torch.zeros(cls.NUM_DIST, dtype=dt, device=host)

    R_all = torch.full((G, 3, 3), math.nan, dtype=dt, device=host)
    p_all = torch.full((G, 3), math.nan, dtype=dt, device=host)
    R_all[idx_host] = st.R_c_w.to(host)
    p_all[idx_host] = st.p_c_w.to(host)
    used = torch.zeros(G, dtype=torch.bool, device=host)
    used[idx_host] = True
    diag["time_total_s"] = time.perf_counter() - t0
    return IntrinsicsResult(camera=camera, model=model, std_intrinsics=std_i, std_distortion=std_d, covariance=cov,
                            R_c_w=R_all, p_c_w=p_all, used=used, t_ns=torch.as_tensor(det.t_ns, device=host),
                            rms_px=rms,
                            per_view_rms_px=per_view, init_rms_px=float(init_rms), intrinsics_fixed=fixed is not None,
                            summary=summ, diagnostics=diag)
