"""The composed initialiser: pipeline §5.1-5.6 in eKalibr's order.

1. SO(3) spline from the reference gyro (§5.1, ``fit_gyro_spline``).
2. Further IMUs: time offset by cross-correlation, then R_br_bi (+ dt) with the spline fixed (§5.1.3).
3. Cameras: board poses (PnP), dt_cj_to_br by cross-correlation (§5.2), discrete hand-eye (§5.3),
   continuous hand-eye refinement (§5.4). With ``estimate_gyro_bias`` (default) the refinement also
   estimates the reference gyro bias; the spline is refitted to gyro - bias and the refinement repeated,
   and the cameras run before the further IMUs (whose rotation fit then uses the bias-free spline).
4. Spline into the board frame w: chordal-mean R_w_b0, then a joint refit to the gyro and the camera
   rotations (§5.5; eKalibr's restore-and-left-multiply heuristic, quirk 6, is replaced by the direct
   closed-form R_w_b0, which is what it approximates).
5. Inertial alignment of the IMU lever arms (§5.6, >= 2 IMUs). With cameras its UnobservableError is kept
   in diagnostics["inertial_alignment"]["error"] and stage 6 (which re-estimates and re-checks the IMU
   lever arms) decides; without cameras it is raised.
6. Visual-inertial alignment: camera lever arms, IMU lever arms, gravity (§5.6).
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import Mapping

import torch

from ekalibr_torch._deprecated import renamed_fields
from ekalibr_torch.align._camera import (CameraPoses, align_camera_rotation, board_poses, refine_world_spline,
                                         rotate_spline)
from ekalibr_torch.align._gyro import align_imu_rotation, fit_gyro_spline
from ekalibr_torch.align._inertial import InertialAlignment
from ekalibr_torch.align._visual_inertial import VisualInertialAlignment
from ekalibr_torch.data import GridDetections, RigData
from ekalibr_torch.errors import ConfigError, UnobservableError
from ekalibr_torch.spline import SO3Spline

Tensor = torch.Tensor


@renamed_fields(estimate_time_offsets="optimize_time_offsets", time_padding_s="time_offset_padding_s",
                pnp_min_points="min_pnp_points", handeye_min_pairs="min_handeye_pairs")
@dataclass(frozen=True)
class InitConfig:
    """Settings of :func:`initialize` (defaults = eKalibr's where it has one).

    Attributes:
        knot_dt_s: SO(3) knot spacing (2.5 x decay = 0.05 s).
        optimize_time_offsets: estimate dt_bi_to_br / dt_cj_to_br (eKalibr OptTemporalParams).
        max_lag_s: cross-correlation search range. time_offset_padding_s: margin kept inside the spline range
            (eKalibr TimeOffsetPadding 0.1 s).
        pair_dt_s: hand-eye / visual-inertial pose-pair spacing (eKalibr 5 poses ~ 0.1 s).
        refine_max_pair_dt_s: longest pairs used in the continuous hand-eye refinement.
        min_handeye_pairs, handeye_min_sv3, handeye_min_sv_ratio: excitation test (eKalibr: 15, 0.25).
        refine_world_spline: refit the world-frame spline to gyro + camera rotations (§5.5).
        camera_rotation_sigma: PnP rotation noise [rad] weighting that refit.
        inertial_block_s: inertial-alignment block length (0.1 s). quadrature: "cubic" | "trapezoid".
        gravity_norm: |g| [m/s^2]. camera_position_sigma: PnP position noise [m].
        estimate_accel_bias: solve one accelerometer bias per IMU in the visual-inertial alignment (linear
            unknowns; eKalibr's alignment has none, but on EuRoC they cut the lever-arm error from 25 to 6 mm).
        estimate_gyro_bias: estimate constant gyro biases (reference: from the camera hand-eye pairs, then
            the spline is refitted to gyro - bias; others: in their rotation alignment). Not in eKalibr's
            initialiser, whose spline silently absorbs the bias (EuRoC's ADIS16448 has ~0.08 rad/s, which
            costs 0.4 deg of hand-eye rotation there). The reference's needs >= 1 camera; without one the
            other IMUs' biases are relative to the reference's (omega_i - R^T omega_br, the spline keeping
            the reference's bias).
        use_pose_covariance: weight the camera hand-eye refinement by each PnP pose's own rotation
            covariance (tilt of a small board ~10x less certain than its roll).
        max_position_std: lever arms with a larger predicted std [m] are unobservable (raise).
        min_pnp_points, pnp_max_rms_px: PnP acceptance.

    The names are those of the batch and multi-camera configs; the former names estimate_time_offsets,
    time_padding_s, pnp_min_points and handeye_min_pairs are still accepted with a DeprecationWarning.
    """

    knot_dt_s: float = 0.05
    optimize_time_offsets: bool = True
    max_lag_s: float = 0.5
    time_offset_padding_s: float = 0.1
    pair_dt_s: float = 0.1
    refine_max_pair_dt_s: float = 1.0
    min_handeye_pairs: int = 15
    handeye_min_sv3: float = 0.25
    handeye_min_sv_ratio: float = 0.01
    refine_world_spline: bool = True
    camera_rotation_sigma: float = 2e-3
    inertial_block_s: float = 0.1
    quadrature: str = "cubic"
    gravity_norm: float = 9.81
    camera_position_sigma: float = 2e-3
    estimate_accel_bias: bool = True
    estimate_gyro_bias: bool = True
    use_pose_covariance: bool = True
    max_position_std: float = 0.02
    min_pnp_points: int = 8
    pnp_max_rms_px: float = 3.0


@dataclass
class InitialEstimate:
    """Everything the initialiser estimates (frames: w board, br reference IMU; see docs/alignment.md).

    spline: SO3Spline R_w_br(t) on the reference-IMU clock. Dicts are keyed by sensor name; rotations (3, 3),
    positions (3,) [m], time offsets float [s] (t_br = t_sensor + dt). gravity_w (3,) [m/s^2].
    poses: the board poses used. diagnostics: per stage (singular values, residual RMS, blocks, timings).
    """

    spline: SO3Spline
    R_br_bi: dict = field(default_factory=dict)
    p_br_bi: dict = field(default_factory=dict)
    dt_bi_to_br: dict = field(default_factory=dict)
    R_br_cj: dict = field(default_factory=dict)
    p_br_cj: dict = field(default_factory=dict)
    dt_cj_to_br: dict = field(default_factory=dict)
    gravity_w: Tensor | None = None
    accel_bias: dict = field(default_factory=dict)
    gyro_bias: dict = field(default_factory=dict)
    poses: dict = field(default_factory=dict)
    diagnostics: dict = field(default_factory=dict)


def _poses_on(p: CameraPoses, device) -> CameraPoses:
    """``p`` with its tensors on ``device``."""
    moved = {f: getattr(p, f).to(device) for f in ("t_ns", "R_w_c", "p_w_c", "reprojection_rms", "p_cov", "R_cov")
             if getattr(p, f) is not None}
    return dataclasses.replace(p, **moved)


def _to_poses(name, obs, cameras, cfg: InitConfig, device) -> CameraPoses:
    if isinstance(obs, CameraPoses):
        return _poses_on(obs, device)
    if isinstance(obs, GridDetections):
        if cameras is None or name not in cameras:
            raise ConfigError(f"initialize: detections of {name!r} need its camera model (cameras[{name!r}])")
        cam = cameras[name]
        if cam.intrinsics.device != device:  # PnP on the host, its batched refinement on the camera's device
            cam = cam.copy().to(device)
        return board_poses(obs, cam, cfg.min_pnp_points, cfg.pnp_max_rms_px)
    raise ConfigError(f"initialize: {name!r}: expected GridDetections or CameraPoses, got {type(obs).__name__}")


def initialize(rig_data: RigData, detections_or_poses: Mapping | None = None, config: InitConfig | None = None,
               cameras: Mapping | None = None, device=None) -> InitialEstimate:
    """Run the initialisation stages 1-6 (module docstring) and return every estimate with diagnostics.

    Args:
        rig_data: RigData with the IMUs (reference = ``rig_data.reference_imu``) and, unless given
            separately, the board detections.
        detections_or_poses: camera name -> GridDetections (needs ``cameras``) or CameraPoses; default
            ``rig_data.detections``.
        config: InitConfig. cameras: camera name -> camera model (PinholeRadtan / KannalaBrandt4).
        device: torch device of the computation (None: the CPU). The samples and poses are moved there; the
            cross-correlations (numpy FFT) and OpenCV's PnP run on the host. The estimate lives on it.
    Raises:
        UnobservableError: a degenerate stage (no/one-axis rotation, too few pairs or blocks), with numbers.
        ConfigError: missing reference IMU or camera models.
    """
    cfg = config or InitConfig()
    if not rig_data.imus or rig_data.reference_imu is None:
        raise ConfigError("initialize: the rig has no IMU (the camera-only path, pipeline §5B, is not this one)")
    obs = dict(rig_data.detections if detections_or_poses is None else detections_or_poses)
    diag: dict = {"timings_s": {}}
    tic = time.perf_counter()
    ref = rig_data.reference_imu
    names = [ref] + sorted(n for n in rig_data.imus if n != ref)
    dev = torch.device("cpu") if device is None else torch.device(device)
    imu = {n: tuple(x.to(dev) for x in rig_data.imus[n].to_torch()) for n in names}
    # 1. gyro spline
    t_r, g_r, _ = imu[ref]
    gyro_cache: dict = {}
    spline_b0, d = fit_gyro_spline(t_r, g_r, dt_ns=int(round(cfg.knot_dt_s * 1e9)), cache=gyro_cache)
    diag["gyro_spline"] = d
    diag["timings_s"]["gyro_spline"] = time.perf_counter() - tic
    est = InitialEstimate(spline_b0)
    est.R_br_bi[ref], est.dt_bi_to_br[ref] = torch.eye(3, dtype=torch.float64, device=dev), 0.0
    est.gyro_bias[ref] = torch.zeros(3, dtype=torch.float64, device=dev)
    # 3. cameras (before the further IMUs when the reference gyro bias is estimated from them)
    tic = time.perf_counter()
    diag["camera_rotation"] = {}
    cam_names = sorted(obs)
    for c in cam_names:
        est.poses[c] = _to_poses(c, obs[c], cameras, cfg, dev)
    diag["timings_s"]["pnp"] = time.perf_counter() - tic
    tic = time.perf_counter()
    cam_kw = dict(estimate_time_offset=cfg.optimize_time_offsets, pair_dt_s=cfg.pair_dt_s, max_lag_s=cfg.max_lag_s,
                  pad_s=cfg.time_offset_padding_s, min_pairs=cfg.min_handeye_pairs, min_sv3=cfg.handeye_min_sv3,
                  min_sv_ratio=cfg.handeye_min_sv_ratio, refine_max_pair_dt_s=cfg.refine_max_pair_dt_s,
                  estimate_gyro_bias=cfg.estimate_gyro_bias and bool(cam_names),
                  use_pose_covariance=cfg.use_pose_covariance)
    n_pass = 2 if cam_kw["estimate_gyro_bias"] else 1
    g_ref = g_r
    for npass in range(n_pass):
        info = torch.zeros(3, 3, dtype=torch.float64, device=dev)
        ib = torch.zeros(3, dtype=torch.float64, device=dev)
        for c in cam_names:
            with torch.no_grad():
                kw = dict(cam_kw)
                if npass > 0:
                    kw.update(dt_init=est.dt_cj_to_br[c], R_init=est.R_br_cj[c])
                R, dt, d = align_camera_rotation(spline_b0, est.poses[c], **kw)
            est.R_br_cj[c], est.dt_cj_to_br[c] = R, float(dt)
            d.pop("R_handeye", None)
            if "gyro_bias" in d:
                info_c = d.pop("gyro_bias_information")
                info, ib = info + info_c, ib + info_c @ d["gyro_bias"]
                d["gyro_bias"] = d["gyro_bias"].tolist()
            diag["camera_rotation"][c] = dict(diag["camera_rotation"].get(c, {}), **d) if npass else d
        if cam_kw["estimate_gyro_bias"]:
            # combine the cameras' bias estimates (information-weighted), refit the spline to gyro - bias
            est.gyro_bias[ref] = est.gyro_bias[ref] + torch.linalg.solve(info, ib)
            g_ref = g_r - est.gyro_bias[ref]
            spline_b0, d = fit_gyro_spline(t_r, g_ref, dt_ns=int(round(cfg.knot_dt_s * 1e9)), init=spline_b0,
                                           cache=gyro_cache)
            diag["gyro_spline"] = d
    diag["gyro_bias"] = {ref: est.gyro_bias[ref].tolist()}
    diag["timings_s"]["camera_rotation"] = time.perf_counter() - tic
    # 2. further IMUs (time offset, rotation, and their own gyro bias when estimated)
    tic = time.perf_counter()
    diag["imu_rotation"] = {}
    for n in names[1:]:
        t_i, g_i, _ = imu[n]
        with torch.no_grad():
            R, dt, d = align_imu_rotation(spline_b0, t_i, g_i, estimate_time_offset=cfg.optimize_time_offsets,
                                          max_lag_s=cfg.max_lag_s, pad_s=cfg.time_offset_padding_s, ref_t_ns=t_r,
                                          ref_gyro=g_ref, estimate_gyro_bias=cfg.estimate_gyro_bias)
        est.R_br_bi[n], est.dt_bi_to_br[n] = R, float(dt)
        est.gyro_bias[n] = d.pop("gyro_bias", torch.zeros(3, dtype=torch.float64, device=dev))
        diag["imu_rotation"][n] = d
        diag["gyro_bias"][n] = est.gyro_bias[n].tolist()
    diag["timings_s"]["imu_rotation"] = time.perf_counter() - tic
    # 4. spline into the board frame
    tic = time.perf_counter()
    spline = spline_b0
    if cam_names:
        m = torch.zeros(3, 3, dtype=torch.float64, device=dev)
        for c in cam_names:
            p = est.poses[c]
            t_s = p.t_ns.double() * 1e-9 + est.dt_cj_to_br[c]
            pad = cfg.time_offset_padding_s
            ok = (t_s >= spline_b0.t_min_ns * 1e-9 + pad) & (t_s < spline_b0.t_max_ns * 1e-9 - pad)
            with torch.no_grad():
                R_b = spline_b0.rotation(t_s[ok])
            m = m + (p.R_w_c[ok] @ est.R_br_cj[c].T @ R_b.transpose(-1, -2)).sum(0)
        u, _, vh = torch.linalg.svd(m)
        dd = torch.sign(torch.linalg.det(u @ vh))
        R_w_b0 = u @ torch.diag(torch.stack([torch.ones_like(dd), torch.ones_like(dd), dd])) @ vh
        spline = rotate_spline(spline_b0, R_w_b0)
        if cfg.refine_world_spline:
            sig_g = rig_data.imus[ref].gyro_noise_density * rig_data.imus[ref].rate_hz ** 0.5
            spline, d = refine_world_spline(spline, t_r, g_ref, [(est.poses[c], est.R_br_cj[c], est.dt_cj_to_br[c])
                                                               for c in cam_names], sigma_gyro=sig_g,
                                            sigma_rot=cfg.camera_rotation_sigma, pad_s=cfg.time_offset_padding_s)
            diag["world_spline"] = d
    est.spline = spline
    diag["timings_s"]["world_spline"] = time.perf_counter() - tic
    rng = (spline.t_min_ns * 1e-9, spline.t_max_ns * 1e-9)
    accels = [imu[n][2] for n in names]
    Rs = [est.R_br_bi[n] for n in names]
    sig_a = [rig_data.imus[n].accel_noise_density for n in names]
    # 5. inertial alignment
    tic = time.perf_counter()
    p_init = {n: torch.zeros(3, dtype=torch.float64, device=dev) for n in names}
    if len(names) >= 2:
        try:
            ia = InertialAlignment([imu[n][0] for n in names], [est.dt_bi_to_br[n] for n in names],
                                   t_range_s=(rng[0] + cfg.time_offset_padding_s, rng[1] - cfg.time_offset_padding_s),
                                   block_s=cfg.inertial_block_s, quadrature=cfg.quadrature, accel_noise_density=sig_a,
                                   gravity_norm=cfg.gravity_norm, max_position_std=cfg.max_position_std)
            with torch.no_grad():
                res = ia(spline, accels, Rs)
        except UnobservableError as exc:
            if not cam_names:
                raise
            # the visual-inertial alignment below re-estimates (and re-checks) the IMU lever arms
            diag["inertial_alignment"] = {"error": str(exc), **exc.diagnostics}
        else:
            for k, n in enumerate(names):
                p_init[n] = res.p_br_bi[k]
            d = dict(res.diagnostics)
            d["p_br_bi"] = {n: res.p_br_bi[k].tolist() for k, n in enumerate(names)}
            d["gravity"] = res.gravity.tolist()
            diag["inertial_alignment"] = d
            est.gravity_w = res.gravity
    est.p_br_bi.update(p_init)
    diag["timings_s"]["inertial_alignment"] = time.perf_counter() - tic
    # 6. visual-inertial alignment
    tic = time.perf_counter()
    if cam_names:
        via = VisualInertialAlignment([imu[n][0] for n in names], [est.dt_bi_to_br[n] for n in names],
                                      [est.poses[c].t_ns for c in cam_names], [est.dt_cj_to_br[c] for c in cam_names],
                                      rng, pair_dt_s=cfg.pair_dt_s, quadrature=cfg.quadrature,
                                      accel_noise_density=sig_a, camera_position_sigma=cfg.camera_position_sigma,
                                      gravity_norm=cfg.gravity_norm, estimate_accel_bias=cfg.estimate_accel_bias,
                                      max_position_std=cfg.max_position_std, pad_s=cfg.time_offset_padding_s)
        with torch.no_grad():
            res = via(spline, accels, Rs, [est.poses[c].p_w_c for c in cam_names])
        for j, c in enumerate(cam_names):
            est.p_br_cj[c] = res.p_br_cj[j]
        for k, n in enumerate(names):
            est.p_br_bi[n] = res.p_br_bi[k]
            est.accel_bias[n] = res.accel_bias[k]
        est.gravity_w = res.gravity
        diag["visual_inertial_alignment"] = res.diagnostics
    diag["timings_s"]["visual_inertial_alignment"] = time.perf_counter() - tic
    diag["timings_s"]["total"] = sum(diag["timings_s"].values())
    est.diagnostics = diag
    return est
