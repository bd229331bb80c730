"""Camera rotation extrinsic and time offset against the gyro spline (pipeline §5.2-5.5).

* ``board_poses`` : PnP (cv2.solvePnP, IPPE + LM refinement) of every board observation -> CameraPoses.
* ``camera_angular_velocity`` : body angular velocity from consecutive poses (central rotation difference).
* ``align_camera_rotation`` : FFT cross-correlation of |omega| against the spline for dt_cj_to_br, the
  quaternion hand-eye with eKalibr's excitation check, then Gauss-Newton on eKalibr's continuous hand-eye
  residual (factor H) for (R_br_cj, dt_cj_to_br) with the spline fixed.
* ``rotate_spline_to_world`` / ``refine_world_spline`` : pipeline §5.5 (spline frame b0 -> board frame w).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ekalibr_torch.align._gyro import _gyro_blocks, angular_speed_on_grid, fd_knot_jacobian
from ekalibr_torch.align._handeye import handeye_residuals, relative_quaternions, solve_handeye_rotation
from ekalibr_torch.align._xcorr import xcorr_time_offset
from ekalibr_torch.data import GridDetections
from ekalibr_torch.errors import InvalidValueError, UnobservableError
from ekalibr_torch.lie import (hat, matrix_to_quat, quat_conjugate, quat_log, quat_multiply, so3_exp,
                              so3_left_jacobian_inv, so3_log)
from ekalibr_torch.spline import SO3Spline, solve_banded_normal_equations

Tensor = torch.Tensor

# grid step of the angular-speed cross-correlation (s): 2 ms resolves the offset far below a 50 Hz pose spacing
# before Gauss-Newton refines it
_XCORR_STEP_S = 0.002
# Gauss-Newton stops when no parameter moves by more than this (rad, s, rad/s)
_GN_STEP_TOL = 1e-9


@dataclass
class CameraPoses:
    """Board poses of one camera: T_w_c at its stamps (camera clock).

    Attributes:
        t_ns: (P,) int64 stamps. R_w_c: (P, 3, 3). p_w_c: (P, 3) metres (camera centre in the board frame).
        name: camera name. reprojection_rms: optional (P,) px of the PnP fits.
        p_cov: optional (P, 3, 3) covariance of p_w_c [m^2] predicted by the PnP fit (Gauss-Newton Hessian
            scaled by the fit's own residual variance). A planar board seen small in the image has a strongly
            anisotropic position error (depth / tilt ambiguity), which is why a full 3x3 is kept.
        R_cov: optional (P, 3, 3) covariance [rad^2] of the rotation error phi in the camera frame
            (R_c_w = Exp(phi) R_c_w_true), from the same fit: tilts about the image axes are poorly determined,
            the roll about the optical axis well.
    """

    t_ns: Tensor
    R_w_c: Tensor
    p_w_c: Tensor
    name: str = "cam"
    reprojection_rms: Tensor | None = None
    p_cov: Tensor | None = None
    R_cov: Tensor | None = None

    def __post_init__(self):
        self.t_ns = torch.as_tensor(self.t_ns, dtype=torch.int64)
        self.R_w_c = torch.as_tensor(self.R_w_c, dtype=torch.float64) if not isinstance(self.R_w_c, Tensor) else self.R_w_c
        self.p_w_c = torch.as_tensor(self.p_w_c, dtype=torch.float64) if not isinstance(self.p_w_c, Tensor) else self.p_w_c
        p = self.t_ns.shape[0]
        if self.R_w_c.shape != (p, 3, 3) or self.p_w_c.shape != (p, 3):
            raise InvalidValueError(f"CameraPoses[{self.name}]: expected R_w_c ({p}, 3, 3) and p_w_c ({p}, 3), got "
                                    f"{tuple(self.R_w_c.shape)}, {tuple(self.p_w_c.shape)}")

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])

    def select(self, mask) -> "CameraPoses":
        rr = None if self.reprojection_rms is None else self.reprojection_rms[mask]
        pc = None if self.p_cov is None else self.p_cov[mask]
        rc = None if self.R_cov is None else self.R_cov[mask]
        return CameraPoses(self.t_ns[mask], self.R_w_c[mask], self.p_w_c[mask], self.name, rr, pc, rc)


def board_poses(detections: GridDetections, camera, min_points: int = 8, max_rms_px: float = 3.0,
                refine_iterations: int = 5) -> CameraPoses:
    """PnP pose of every observation with >= min_points points.

    Initial poses by cv2.solvePnP (IPPE for planar boards, on undistorted points for KannalaBrandt4), then
    a Gauss-Newton refinement of the reprojection error of *all* observations at once (batched torch,
    the camera model's own projection), replacing OpenCV's per-frame LM (3x slower here, and model-bound).

    Args:
        detections: GridDetections of one camera. camera: a sensors.camera model (PinholeRadtan or
            KannalaBrandt4) with its intrinsics. max_rms_px: drop poses whose reprojection RMS exceeds it.
    Returns the poses on the camera's device (where the batched refinement runs; OpenCV's PnP on the host).
    """
    import cv2

    K, dist = camera.to_opencv()
    n_threads = cv2.getNumThreads()
    cv2.setNumThreads(1)  # per-frame PnP is tiny: OpenCV's thread pool only adds overhead (3x here)
    try:
        g_idx, R0, t0 = _initial_poses(cv2, detections, K, dist, camera, min_points)
    finally:
        cv2.setNumThreads(n_threads)
    if len(g_idx) < 2:
        raise UnobservableError(f"board_poses[{detections.name}]: only {len(g_idx)} usable board observations",
                                {"num_poses": len(g_idx)})
    dev = camera.intrinsics.device
    gi = torch.as_tensor(np.array(g_idx), device=dev)
    obj = torch.as_tensor(detections.board_points, dtype=torch.float64, device=dev)
    uv = torch.as_tensor(detections.pixels[g_idx], dtype=torch.float64, device=dev)
    mask = torch.as_tensor(detections.valid[g_idx], device=dev)
    R, t, rms, hmat = refine_poses(camera, obj, uv, mask, torch.as_tensor(np.array(R0), device=dev),
                                   torch.as_tensor(np.array(t0), device=dev), refine_iterations, return_hessian=True)
    ok = rms <= max_rms_px
    R_w_c = R.transpose(-1, -2)[ok]
    p_w_c = -(R_w_c @ t[ok][..., None])[..., 0]
    p_cov, R_cov = _pose_covariances(R[ok], t[ok], hmat[ok], rms[ok], mask[ok].sum(-1))
    if int(ok.sum()) < 2:
        raise UnobservableError(f"board_poses[{detections.name}]: only {int(ok.sum())} poses with reprojection RMS "
                                f"<= {max_rms_px} px", {"num_poses": int(ok.sum())})
    return CameraPoses(torch.as_tensor(detections.t_ns, device=dev)[gi[ok]], R_w_c, p_w_c, detections.name, rms[ok],
                       p_cov, R_cov)


def _pose_covariances(R_c_w: Tensor, t_c_w: Tensor, hmat: Tensor, rms: Tensor, n_points: Tensor):
    """(G, 3, 3) covariances of the camera centre p_w_c = -R^T t and of the camera-frame rotation error,
    from the PnP Gauss-Newton Hessian (G, 6, 6) in (dphi, dt).

    sigma^2 per pixel coordinate from the fit itself (rms is per point, over 2 coordinates, with 6 dof used);
    with the update R <- Exp(dphi) R, t <- t + dt: d p_w_c = -R^T hat(t) dphi - R^T dt.
    """
    dof = (2 * n_points - 6).clamp_min(1).to(rms.dtype)
    sig2 = (rms ** 2 * n_points.to(rms.dtype) / dof).clamp_min(1e-12)
    cov6 = torch.linalg.inv(hmat + 1e-12 * torch.eye(6, dtype=hmat.dtype, device=hmat.device)) * sig2[:, None, None]
    rt = R_c_w.transpose(-1, -2)
    jac = torch.cat([-rt @ hat(t_c_w), -rt], dim=-1)  # (G, 3, 6)
    cov = jac @ cov6 @ jac.transpose(-1, -2)
    rot = cov6[:, :3, :3]
    return 0.5 * (cov + cov.transpose(-1, -2)), 0.5 * (rot + rot.transpose(-1, -2))


def _initial_poses(cv2, detections, K, dist, camera, min_points):
    from ekalibr_torch.sensors.models import model_name

    fisheye = model_name(camera) == "pinhole-equi"
    planar = bool(np.ptp(detections.board_points[:, 2]) < 1e-9)
    flag = cv2.SOLVEPNP_IPPE if planar else cv2.SOLVEPNP_ITERATIVE
    g_idx, Rs, ts = [], [], []
    counts = detections.valid.sum(axis=1)
    for g in np.nonzero(counts >= max(min_points, 4))[0]:
        m = detections.valid[g]
        obj = detections.board_points[m]
        img = detections.pixels[g][m]
        if fisheye:
            und = cv2.fisheye.undistortPoints(img[:, None, :], K, dist).reshape(-1, 2)
            ok, rvec, tvec = cv2.solvePnP(obj, und, np.eye(3), np.zeros(5), flags=flag)
        else:
            ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=flag)
        if not ok:
            continue
        g_idx.append(int(g))
        Rs.append(cv2.Rodrigues(rvec)[0])
        ts.append(tvec.reshape(3))
    return g_idx, Rs, ts


def refine_poses(camera, obj: Tensor, uv: Tensor, mask: Tensor, R_c_w: Tensor, t_c_w: Tensor,
                 iterations: int = 5, h: float = 1e-7, return_hessian: bool = False):
    """Batched Gauss-Newton on the reprojection error of G board observations.

    Args:
        camera: camera model (its ``project``). obj: (P, 3) board points. uv: (G, P, 2) pixels.
        mask: (G, P) valid points. R_c_w, t_c_w: (G, 3, 3), (G, 3) initial poses (p_c = R p_w + t).
    Returns:
        (R_c_w, t_c_w, rms_px (G,)) and, with ``return_hessian``, the (G, 6, 6) Gauss-Newton Hessian J^T J
        in (dphi, dt) at the last linearisation. Update R <- Exp(dphi) R, t <- t + dt; projection Jacobian
        w.r.t. p_c by forward differences (3 extra projections of all points per iteration).
    """
    w = mask.to(obj.dtype)[..., None]
    with torch.no_grad():
        intr, dist = camera.intrinsics.detach(), camera.distortion.detach()
        proj = lambda p: type(camera)._project_fn(p, intr, dist)[0]  # noqa: E731
        R, t = R_c_w.clone(), t_c_w.clone()
        for _ in range(iterations):
            rx = torch.einsum("gij,pj->gpi", R, obj)
            pc = rx + t[:, None]
            r = (proj(pc) - uv) * w
            jp = []
            for a in range(3):
                d = torch.zeros(3, dtype=obj.dtype, device=obj.device)
                d[a] = h * torch.clamp(pc[..., 2].abs().mean(), min=1e-3)
                jp.append((proj(pc + d) - proj(pc)) / d[a])
            jpc = torch.stack(jp, dim=-1) * w[..., None]  # (G, P, 2, 3)
            jac = torch.cat([-jpc @ hat(rx), jpc], dim=-1)  # d p_c / d phi = -hat(R p_w)
            hmat = torch.einsum("gpki,gpkj->gij", jac, jac)
            gvec = torch.einsum("gpki,gpk->gi", jac, r)
            dx = -torch.linalg.solve(hmat + 1e-9 * torch.eye(6, dtype=obj.dtype, device=obj.device), gvec)
            R = so3_exp(dx[:, :3]) @ R
            t = t + dx[:, 3:]
            if float(dx.abs().max()) < 1e-10:
                break
        pc = torch.einsum("gij,pj->gpi", R, obj) + t[:, None]
        r = (proj(pc) - uv) * w
        rms = (r.pow(2).sum(-1).sum(-1) / mask.sum(-1).clamp_min(1)).sqrt()
    if return_hessian:
        return R, t, rms, hmat
    return R, t, rms


def camera_angular_velocity(t_ns: Tensor, R_w_c: Tensor, max_gap_s: float | None = None):
    """Body angular velocity of the camera from poses i-1, i+1: Log(R_{i-1}^T R_{i+1}) / (t_{i+1} - t_{i-1}).

    Returns (t_mid_s (Q,), omega (Q, 3)); triples with a neighbour gap above max_gap_s (default 2.5 x the
    median spacing) are skipped (eKalibr skips gaps > 0.1 s).
    """
    t = t_ns.double() * 1e-9
    d = t[1:] - t[:-1]
    if max_gap_s is None:
        max_gap_s = 2.5 * float(d.median())
    ok = (d[:-1] <= max_gap_s) & (d[1:] <= max_gap_s)
    phi = so3_log(R_w_c[:-2].transpose(-1, -2) @ R_w_c[2:])
    span = (t[2:] - t[:-2])
    w = phi / span[:, None]
    tm = 0.5 * (t[2:] + t[:-2])
    return tm[ok], w[ok]


def make_pairs(t_ns: Tensor, step: int, min_dt_s: float = 1e-3, max_dt_s: float = 0.5) -> Tensor:
    """(Q, 2) index pairs (i, i + step) with min_dt <= t_e - t_s <= max_dt (eKalibr: step 5, [1 ms, 0.5 s])."""
    n = t_ns.shape[0]
    if n <= step:
        return torch.zeros(0, 2, dtype=torch.int64, device=t_ns.device)
    i = torch.arange(n - step, device=t_ns.device)
    dt = (t_ns[step:] - t_ns[:-step]).double() * 1e-9
    ok = (dt >= min_dt_s) & (dt <= max_dt_s)
    return torch.stack([i[ok], i[ok] + step], dim=-1)


def default_pair_step(t_ns: Tensor, pair_dt_s: float = 0.1) -> int:
    """Pose step giving pairs ~pair_dt_s apart (eKalibr: 5 poses at 50 Hz = 0.1 s)."""
    med = float((t_ns[1:] - t_ns[:-1]).double().median()) * 1e-9
    return max(1, int(round(pair_dt_s / med)))


def _in_window(spline: SO3Spline, t_s: Tensor, pad_s: float) -> Tensor:
    return (t_s >= spline.t_min_ns * 1e-9 + pad_s) & (t_s < spline.t_max_ns * 1e-9 - pad_s)


def align_camera_rotation(spline: SO3Spline, poses: CameraPoses, dt_init: float | None = None,
                          estimate_time_offset: bool = True, pair_step: int | None = None,
                          pair_dt_s: float = 0.1, max_lag_s: float = 0.5, pad_s: float = 0.1,
                          iterations: int = 8, min_pairs: int = 15, min_sv3: float = 0.25,
                          min_sv_ratio: float = 0.01, refine_max_pair_dt_s: float = 1.0,
                          estimate_gyro_bias: bool = False, R_init: Tensor | None = None,
                          use_pose_covariance: bool = True,
                          spline_rotation_sigma: float = 2e-4) -> tuple[Tensor, Tensor, dict]:
    """R_br_c and dt_c_to_br of one camera with the spline fixed (pipeline §5.2-5.4).

    Steps: (1) dt from the FFT cross-correlation of |omega_c| (poses) against |omega_b| (spline);
    (2) closed-form quaternion hand-eye on pairs (i, i + step) with the spline queried at t + dt (eKalibr
    queries it without dt, quirk 5; fixed here knowingly); (3) Gauss-Newton on (R_br_c, dt) with eKalibr's
    continuous hand-eye residual H.

    estimate_gyro_bias: also estimate a constant bias b of the gyro the spline was fitted to. The spline's
        relative rotation then moves by Exp(-K b) with K = int_ts^te R(te)^T R(tau) dtau (first order), so
        the estimate is exact only for a small |b| (te - ts): refit the spline to gyro - b and call again
        (``initialize`` does). Returned in diagnostics["gyro_bias"] (rad/s, reference-IMU frame).
    R_init: skip the cross-correlation-free hand-eye and start the refinement from this rotation.
    use_pose_covariance: whiten each pair's residual by the PnP rotation covariances of its two poses
        (``poses.R_cov``) plus ``spline_rotation_sigma`` [rad] of the spline's relative rotation: the tilt
        of a small board is 10x less certain than its roll, and unit weights let the tilt noise dominate.
    Returns (R_br_c (3, 3), dt 0-d tensor, diagnostics incl. "handeye_singular_values").
    """
    diag: dict = {}
    dt0 = _initial_time_offset(spline, poses, dt_init, estimate_time_offset, max_lag_s, diag)
    step = default_pair_step(poses.t_ns, pair_dt_s) if pair_step is None else int(pair_step)
    pairs = _pairs_in_window(spline, poses, make_pairs(poses.t_ns, step), dt0, pad_s)
    diag.update({"pair_step": step, "num_pairs": int(pairs.shape[0])})
    if R_init is None:
        R = _handeye_rotation(spline, poses, pairs, dt0, min_pairs, min_sv3, min_sv_ratio, diag)
    else:
        R = torch.as_tensor(R_init, dtype=torch.float64)
    rp = _refinement_pairs(spline, poses, pairs, step, dt0, pad_s, refine_max_pair_dt_s)
    diag["num_refine_pairs"] = int(rp.shape[0])
    prob = _HandEyeProblem(spline, poses, rp, estimate_time_offset, estimate_gyro_bias, dt0)
    if use_pose_covariance and poses.R_cov is not None:
        prob.set_pose_covariance_weights(R, spline_rotation_sigma)
        diag["pose_covariance_weighting"] = True
    R_it, dt_it, b_it, it = prob.gauss_newton(R.detach(), dt0, iterations)
    return prob.final_step(R_it, dt_it, b_it, it, diag)


def _initial_time_offset(spline: SO3Spline, poses: CameraPoses, dt_init: float | None, estimate_time_offset: bool,
                         max_lag_s: float, diag: dict) -> float:
    """dt_c_to_br to start from: the FFT cross-correlation of the angular speeds (2 ms grid), unless given."""
    if dt_init is None and estimate_time_offset:
        tm, w_c = camera_angular_velocity(poses.t_ns, poses.R_w_c.detach())
        t_a, s_a = angular_speed_on_grid(spline, step_s=_XCORR_STEP_S)
        dt0, xc = xcorr_time_offset(t_a, s_a, tm, w_c.norm(dim=-1), max_lag_s=max_lag_s, step_s=_XCORR_STEP_S)
        diag["xcorr"] = xc
    else:
        dt0 = 0.0 if dt_init is None else float(dt_init)
    diag["dt_xcorr"] = dt0
    return dt0


def _pairs_in_window(spline: SO3Spline, poses: CameraPoses, pairs: Tensor, dt0: float, pad_s: float) -> Tensor:
    """The pose pairs whose two stamps, shifted by dt0, lie inside the spline's padded time range."""
    t_s = poses.t_ns.double() * 1e-9
    ok = _in_window(spline, t_s[pairs[:, 0]] + dt0, pad_s) & _in_window(spline, t_s[pairs[:, 1]] + dt0, pad_s)
    return pairs[ok]


def _handeye_rotation(spline: SO3Spline, poses: CameraPoses, pairs: Tensor, dt0: float, min_pairs: int,
                      min_sv3: float, min_sv_ratio: float, diag: dict) -> Tensor:
    """Closed-form quaternion hand-eye R_br_c on the pairs, with eKalibr's excitation check (§5.3)."""
    t_s = poses.t_ns.double() * 1e-9
    R_c_rel = poses.R_w_c[pairs[:, 0]].transpose(-1, -2) @ poses.R_w_c[pairs[:, 1]]
    with torch.no_grad():
        R_b_s = spline.rotation(t_s[pairs[:, 0]], dt0)
        R_b_e = spline.rotation(t_s[pairs[:, 1]], dt0)
    q_b = relative_quaternions(R_b_s, R_b_e)
    q_c = matrix_to_quat(R_c_rel)
    R, hd = solve_handeye_rotation(q_b, q_c, min_pairs=min_pairs, min_sv3=min_sv3, min_sv_ratio=min_sv_ratio)
    diag["handeye_singular_values"] = hd["singular_values"]
    diag["R_handeye"] = R.detach().clone()
    return R


def _refinement_pairs(spline: SO3Spline, poses: CameraPoses, pairs: Tensor, step: int, dt0: float, pad_s: float,
                      refine_max_pair_dt_s: float) -> Tensor:
    """The hand-eye pairs plus pairs of strides 2, 4, 8, ... x step up to ``refine_max_pair_dt_s``: longer pairs
    carry more rotation, hence more information on R_br_c (and keep a gyro-bias estimate free of the bias)."""
    all_pairs = [pairs]
    spacing_ns = float((poses.t_ns[1:] - poses.t_ns[:-1]).double().median())
    mult = 2
    while True:
        sp = make_pairs(poses.t_ns, step * mult, max_dt_s=refine_max_pair_dt_s)
        if sp.shape[0] == 0 or mult * step * spacing_ns * 1e-9 > refine_max_pair_dt_s:
            break
        all_pairs.append(_pairs_in_window(spline, poses, sp, dt0, pad_s))
        mult *= 2
    return torch.cat(all_pairs)


class _HandEyeProblem:
    """eKalibr's continuous hand-eye residual (factor H) on the pose pairs ``rp`` with the spline fixed, in the
    unknowns (R_br_c, dt_c_to_br [if estimated], gyro bias [if estimated]); Gauss-Newton and its last,
    differentiable step."""

    def __init__(self, spline: SO3Spline, poses: CameraPoses, rp: Tensor, estimate_time_offset: bool,
                 estimate_gyro_bias: bool, dt0: float):
        self.spline, self.poses, self.rp = spline, poses, rp
        self.estimate_time_offset, self.estimate_gyro_bias = estimate_time_offset, estimate_gyro_bias
        self.dt0 = dt0
        t_s = poses.t_ns.double() * 1e-9
        self.ts, self.te = t_s[rp[:, 0]], t_s[rp[:, 1]]
        self.R_c_rel = poses.R_w_c[rp[:, 0]].transpose(-1, -2) @ poses.R_w_c[rp[:, 1]]
        self.ib = 3 + int(estimate_time_offset)  # first gyro-bias column
        self.kmat = None
        if estimate_gyro_bias:
            with torch.no_grad():
                self.kmat = _rotation_integral(spline, self.ts + dt0, self.te + dt0)
        self.wmat = None
        used, inv = torch.unique(rp.reshape(-1), return_inverse=True)  # evaluate each pose time once
        self.inv = inv.reshape(-1, 2)
        self.t_used = t_s[used]

    def set_pose_covariance_weights(self, R: Tensor, spline_rotation_sigma: float) -> None:
        """Whitening of each pair's residual by its poses' rotation covariances, evaluated once at R.

        The residual noise is ~ M (phi_s - R_c_rel phi_e) with M ~ R^T R_b_rel^T R (near a rotation): the
        covariance is taken in the residual's frame, plus the spline's own relative-rotation noise."""
        with torch.no_grad():
            spl = self.spline
            R_b_rel = spl.rotation(self.ts, self.dt0).transpose(-1, -2) @ spl.rotation(self.te, self.dt0)
            m = R.T @ R_b_rel.transpose(-1, -2) @ R
            R_c_rel, rp = self.R_c_rel, self.rp
            cs, ce = self.poses.R_cov[rp[:, 0]].to(R_c_rel.dtype), self.poses.R_cov[rp[:, 1]].to(R_c_rel.dtype)
            cov = cs + R_c_rel @ ce @ R_c_rel.transpose(-1, -2)
            cov = m @ cov @ m.transpose(-1, -2) + spline_rotation_sigma ** 2 * torch.eye(3, dtype=cov.dtype, device=cov.device)
            self.wmat = torch.linalg.inv(torch.linalg.cholesky(0.5 * (cov + cov.transpose(-1, -2))))

    def eval_at(self, dt_0):
        ev = self.spline.evaluate(self.t_used, dt_0, derivatives=1)
        inv = self.inv
        return ev.R[inv[:, 0]], ev.omega_b[inv[:, 0]], ev.R[inv[:, 1]], ev.omega_b[inv[:, 1]]

    def residual(self, R0, ev, bias=None):
        R_s, _, R_e, _ = ev
        r = handeye_residuals(R_s, R_e, self.R_c_rel, R0)
        if bias is not None:  # first-order effect of a gyro bias on the spline's relative rotation
            r = r + (so3_left_jacobian_inv(r.detach()) @ (R0.T @ (self.kmat @ bias)[..., None]))[..., 0]
        return r

    def whiten(self, r, jac):
        """Whitened residual (P*3,) and Jacobian (P*3, npar) (unit weights without pose covariances)."""
        if self.wmat is None:
            return r.reshape(-1), jac
        rw = (self.wmat @ r.reshape(-1, 3)[..., None])[..., 0].reshape(-1)
        jw = (self.wmat @ jac.reshape(-1, 3, jac.shape[-1])).reshape(-1, jac.shape[-1])
        return rw, jw

    def jacobian(self, R0, ev, r):
        """Analytic (P*3, npar) Jacobian of the residual w.r.t. (R0 Exp(phi), dt + d).

        With M = R0^T R_b_rel^T R0 and Q0 = M R_c_rel: Q(phi) ~ Exp((M - I) phi) Q0 and, from
        R(t + d) ~ R(t) Exp(omega_b d), Q(d) ~ Exp(-M R0^T (R_rel omega_e - omega_s) d) Q0; the residual
        Log(Q) then moves by J_l^-1(r) times those tangents."""
        R_s, w_s, R_e, w_e = ev
        R_rel = R_s.transpose(-1, -2) @ R_e
        m = R0.T @ R_rel.transpose(-1, -2) @ R0
        jl = so3_left_jacobian_inv(r)
        cols = [jl @ (m - torch.eye(3, dtype=m.dtype, device=m.device))]
        if self.estimate_time_offset:
            u = (R_rel @ w_e[..., None])[..., 0] - w_s
            cols.append(-(jl @ m @ (R0.T @ u[..., None])))
        if self.estimate_gyro_bias:
            cols.append(jl @ R0.T @ self.kmat)
        jac = torch.cat(cols, dim=-1)
        return jac.reshape(-1, jac.shape[-1])

    def gauss_newton(self, R_it: Tensor, dt0: float, iterations: int):
        """(R, dt, bias or None, iterations done) of Gauss-Newton from (R_it, dt0, 0), without gradients."""
        dev = self.R_c_rel.device
        dt_it = torch.tensor(dt0, dtype=torch.float64, device=dev)
        b_it = torch.zeros(3, dtype=torch.float64, device=dev) if self.estimate_gyro_bias else None
        ib = self.ib
        it = 0
        for it in range(1, iterations + 1):
            with torch.no_grad():
                ev = self.eval_at(dt_it)
                r = self.residual(R_it, ev, b_it)
                rw, jac = self.whiten(r, self.jacobian(R_it, ev, r))
                dx = -torch.linalg.solve(jac.T @ jac, jac.T @ rw)
            R_it = R_it @ so3_exp(dx[:3])
            if self.estimate_time_offset:
                dt_it = dt_it + dx[3]
            if self.estimate_gyro_bias:
                b_it = b_it + dx[ib:ib + 3]
            if float(dx.abs().max()) < _GN_STEP_TOL:
                break
        return R_it, dt_it, b_it, it

    def final_step(self, R_it: Tensor, dt_it: Tensor, b_it: Tensor | None, it: int, diag: dict):
        """One differentiable Gauss-Newton step at the solution (its derivative w.r.t. the poses and the spline is
        the implicit-function derivative of the least-squares estimate) and the covariance of the estimate.

        Returns (R_br_c, dt, diag) with "std_rot_rad", "std_dt_s", "rms_rad", "iterations" (and the gyro-bias
        entries) added."""
        ib = self.ib
        ev = self.eval_at(dt_it)
        r0 = self.residual(R_it, ev, b_it)
        with torch.no_grad():
            jac0 = self.jacobian(R_it, ev, r0.detach())
        r, jac = self.whiten(r0, jac0)
        dx = -torch.linalg.solve(jac.T @ jac, jac.T @ r)
        R = R_it @ so3_exp(dx[:3])
        dt = dt_it + dx[3] if self.estimate_time_offset else dt_it
        if self.estimate_gyro_bias:
            diag["gyro_bias"] = (b_it + dx[ib:ib + 3]).detach()
        with torch.no_grad():
            res = r.detach().reshape(-1, 3)
            # the residual's variance (per pair, 3 components) scales the inverse information
            sigma2 = float(res.pow(2).mean()) * 3.0
            cov = torch.linalg.inv(jac.T @ jac) * float(res.pow(2).mean()) * 3.0
        diag["std_rot_rad"] = cov.diagonal()[:3].sqrt().tolist()
        if self.estimate_time_offset:
            diag["std_dt_s"] = float(cov[3, 3].sqrt())
        if self.estimate_gyro_bias:
            diag["std_gyro_bias"] = cov.diagonal()[ib:ib + 3].sqrt().tolist()
            diag["gyro_bias_information"] = (jac.T @ jac)[ib:ib + 3, ib:ib + 3] / sigma2
        diag.update({"rms_rad": float(res.pow(2).sum(-1).mean().sqrt()), "iterations": it + 1})
        return R, dt, diag


def _rotation_integral(spline: SO3Spline, ts: Tensor, te: Tensor, n_gauss: int = 5) -> Tensor:
    """(P, 3, 3) K = int_ts^te R(te)^T R(tau) dtau (Gauss-Legendre): d Log-rotation / d gyro bias."""
    import numpy as np

    x, w = np.polynomial.legendre.leggauss(n_gauss)
    half = 0.5 * (te - ts)
    mid = 0.5 * (te + ts)
    tq = (mid[:, None] + half[:, None] * torch.as_tensor(x, device=ts.device)[None]).reshape(-1)
    r_q = spline.rotation(tq).reshape(ts.shape[0], n_gauss, 3, 3)
    r_e = spline.rotation(te)
    k = torch.einsum("pji,pgjk,g->pik", r_e, r_q, torch.as_tensor(w, dtype=r_q.dtype, device=r_q.device))
    return k * half[:, None, None]


def world_rotation(spline: SO3Spline, poses: CameraPoses, R_br_c: Tensor, dt_c_to_br: float,
                   pad_s: float = 0.1) -> Tensor:
    """R_w_b0 (chordal L2 mean) with R_w_c(t) = R_w_b0 R_b0_br(t + dt) R_br_c over all poses of one camera."""
    t_s = poses.t_ns.double() * 1e-9 + dt_c_to_br
    ok = _in_window(spline, t_s, pad_s)
    with torch.no_grad():
        R_b = spline.rotation(t_s[ok])
    m = (poses.R_w_c[ok].detach() @ R_br_c.detach().T @ R_b.transpose(-1, -2)).sum(0)
    u, _, vh = torch.linalg.svd(m)
    d = torch.sign(torch.linalg.det(u @ vh))
    return u @ torch.diag(torch.stack([torch.ones_like(d), torch.ones_like(d), d])) @ vh


def rotate_spline(spline: SO3Spline, R_new_old: Tensor) -> SO3Spline:
    """A copy of the spline with every knot left-multiplied by R_new_old (frame change of the world)."""
    knots = R_new_old[None] @ spline.knot_rotations().detach()
    return SO3Spline(knots, spline.t0_ns, spline.dt_ns, spline.order)


def refine_world_spline(spline: SO3Spline, t_ns: Tensor, gyro: Tensor, cams: list, sigma_gyro: float,
                        sigma_rot: float = 2e-3, iterations: int = 4, tol: float = 1e-7, pad_s: float = 0.1):
    """Joint refit of the world-frame spline to the reference gyro and the camera rotations (pipeline §5.5).

    cams: list of (CameraPoses, R_br_c, dt_c_to_br). Residuals: (omega_b(t) - gyro) / sigma_gyro and
    Log(R_target^T R(t + dt)) / sigma_rot with R_target = R_w_c R_br_c^T (eKalibr weights 0.1 / 10).
    Returns (spline (in place), diagnostics).
    """
    keep = (t_ns >= spline.t_min_ns) & (t_ns < spline.t_max_ns)
    t_g, g = t_ns[keep], gyro[keep]
    targets, times = [], []
    for poses, R_br_c, dt in cams:
        t_s = poses.t_ns.double() * 1e-9 + float(dt)
        ok = _in_window(spline, t_s, pad_s)
        targets.append(poses.R_w_c[ok].detach() @ R_br_c.detach().T)
        times.append(t_s[ok])
    tgt = torch.cat(targets)
    tc = torch.cat(times)
    q_tgt_inv = quat_conjugate(matrix_to_quat(tgt))

    def rot_fn(spl):
        ev = spl.evaluate(tc, derivatives=0)
        return quat_log(quat_multiply(q_tgt_inv, ev.q)), ev.first_index

    n_it = 0
    jg = jc = None
    step = float("inf")
    with torch.no_grad():
        for n_it in range(1, iterations + 1):
            if jg is None or step > 1e-3:  # chord Gauss-Newton (see fit_gyro_spline)
                rg, jg, sg = _gyro_blocks(spline, t_g, g)
                rc, jc, sc = fd_knot_jacobian(spline, rot_fn)
            else:
                rg = spline.evaluate(t_g, derivatives=1).omega_b - g
                rc, _ = rot_fn(spline)
            w = torch.cat([torch.full((rg.shape[0],), 1.0 / sigma_gyro ** 2, dtype=g.dtype, device=g.device),
                           torch.full((rc.shape[0],), 1.0 / sigma_rot ** 2, dtype=g.dtype, device=g.device)])
            dx = solve_banded_normal_equations(torch.cat([jg, jc]), torch.cat([rg, rc]), torch.cat([sg, sc]),
                                               spline.num_knots, 3, weights=w, prior=1e-9)
            spline.delta.copy_(dx)
            spline.retract_()
            step = float(dx.abs().max())
            if step < tol:
                break
        rg = spline.evaluate(t_g, derivatives=1).omega_b - g
        rc, _ = rot_fn(spline)
    return spline, {"iterations": n_it, "gyro_rms_rad_s": float(rg.pow(2).mean().sqrt()),
                    "camera_rotation_rms_rad": float(rc.pow(2).sum(-1).mean().sqrt())}
