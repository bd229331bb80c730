"""Camera-IMU (any number of cameras and IMUs) calibration: initialisation then continuous-time batch.

    init  = initialize(rig, cameras, config)           # ekalibr_torch.align (pipeline §5.1-5.6)
    out   = batch_optimize(rig, cameras, init, config) # ekalibr_torch.optim (pipeline §5.7-6.5)
    out.result                                          # CalibrationResult with std devs

Frames: w = board, br = reference IMU. Cameras' observations come from GridDetections (any source).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from ekalibr_torch._device import to_numpy as _np
from ekalibr_torch.calib.observability import covariance_blocks, imu_excitation, parameter_limits
from ekalibr_torch.data.result import CalibrationResult, CameraCalibration, Extrinsic, ImuCalibration
from ekalibr_torch.calib.unobservable import batch_verdicts, format_verdicts, weak_imu_maps
from ekalibr_torch.data import RigData
from ekalibr_torch.errors import ConfigError, DataFormatError, EkalibrError
from ekalibr_torch.sensors.models import model_name, projector as _projector


@dataclass
class CameraImuConfig:
    """Settings of the camera-IMU procedure (defaults = eKalibr's).

    knot_dt_s: spline knot spacing, s (eKalibr: 2.5 x decay = 0.05 s), or "auto": the largest spacing whose
    gyro-only spline fits the reference gyro to within 25 % of the finest grid's misfit (``calib.knot_spacing``;
    the choice and the misfit curve are in the diagnostics).
    quadrature: alignment integration rule.
    batch_stages: 1..3 cumulative batch stages (0: splines, gravity, camera extrinsics/offsets; 1: + IMU
    extrinsics/offsets/biases; 2: + IMU scale/misalignment maps). max_iterations per stage.
    huber_px: robust loss on reprojection. time_offset_padding_s: box bound on offsets around their value
    at the start of each stage. optimize_time_offsets: eKalibr OptTemporalParams.
    camera_sigma_px: reprojection noise (eKalibr: 1/1.25 = 0.8 px). imu_rate_hz: IMU factors downsampled to
    at most this rate (default: every sample of an IMU up to 400 Hz; eKalibr decimates to ~100 Hz, which
    costs sqrt(2) in the gyro-noise floor of the rotation extrinsics and time offsets at 200 Hz).
    estimate_gyro_rotation: also estimate each IMU's accelerometer-to-gyroscope rotation R_g_a in the last
    stage. Off by default, as in eKalibr (which never enables OPT_SO3_AtoG): next to the free gyro map it is
    weakly observable (0.1-0.2 deg std from 10-30 s of hand-held motion). Without it, an IMU whose triads
    are not aligned biases the rotation extrinsics by that misalignment (the spline follows the gyro triad).
    bias_knot_dt_s: 0 keeps each IMU bias constant over the recording (eKalibr); > 0 makes the biases
    piecewise linear in time with knots at most this far apart, tied by the IMU's random-walk densities
    (needs gyro/accel_random_walk > 0), which removes the bias drift's pull on lever arms and gravity.
    priors: :class:`ekalibr_torch.calib.priors.SpatTempPrior` s (eKalibr spat-temp-priori semantics: fixed
    when relative to the reference IMU, weight-1e4 soft factors otherwise).
    noise_reestimation_rounds: after the last stage, rescale each sensor group's noise sigma (gyro, accel per
    IMU; reprojection per camera) by its robust residual RMS in sigma units and solve the last stage again, at
    most this many times, until every factor is within 20 % of 1 (variance-component estimation). Datasheet
    IMU densities are routinely several times too small for a moving rig (EuRoC imu_april: gyro 7.7, accel 6.5
    sigma, reprojection 0.5 sigma at 0.8 px); left uncorrected, the misweighting biases the lever arm by mm and
    makes the reported std devs too small. 0: keep the configured noise (eKalibr).
    noise_reestimation_lower: False (default): the re-estimation only raises sigmas, so no sensor gets more
    weight than configured (docs/pipeline.md, "Noise re-estimation"): residuals smaller than the configured
    noise do not show that the detections are that accurate (the trajectory absorbs errors correlated with
    the motion: event centres 0.04 px off left 0.028 px residuals for a configured 0.2 px, and weighting by
    them moved the time offsets by 15 sigma). True: rescale both ways (variance-component estimation).
    gravity_norm: |g| in m/s^2 at the recording site (eKalibr's GravityNorm); the batch keeps it (S2 gravity).
    circle_radius_m: radius of the board's circles; when given, the batch corrects every detection from the
    imaged-ellipse centre to the projected circle centre (``calib.circle_bias``). None
    (chessboards, AprilGrids, unknown boards) leaves the detections as they are.
    covariance: "hac" (default): sandwich covariance with Newey-West over time bins of ``covariance_bin_s``
    (``optim.batch_covariance``; holds with time-correlated residuals and model error); "hessian": the plain
    inverse Gauss-Newton Hessian (eKalibr/Ceres). Both are computed; where they differ by more than 2x it is
    logged and reported. covariance_bandwidth_s: the Bartlett width [s], None: Andrews' rule.
    observability: :class:`ekalibr_torch.calib.unobservable.ObservabilityBounds` (the std dev and correlation
    limits beyond which a parameter is reported UNOBSERVABLE).
    correspondences: "window" (one per circle at the observation time) or "async" (event cameras: the
    time-varying centre sampled every async_step_s across its events, each sample at its own time, weighted for
    their correlation; ``calib.correspondences``).
    segment_max_gap_s, segment_min_length_s: board-tracking gaps at least this long split the batch into segments
    (eKalibr 0.5 s, 1.0 s; ``calib.segments``): observations and IMU factors only inside segments longer than the
    minimum. A recording with one segment is unchanged. 0 turns it off (one trajectory, IMU factors everywhere).
    """

    knot_dt_s: float | str = 0.05
    quadrature: str = "cubic"
    batch_stages: int = 3
    max_iterations: int = 50
    huber_px: float = 3.0
    time_offset_padding_s: float = 0.1
    optimize_time_offsets: bool = True
    camera_sigma_px: float = 0.8
    imu_rate_hz: float = 400.0
    knot_regularization: float = 1e-3
    estimate_gyro_rotation: bool = False
    bias_knot_dt_s: float = 0.0
    priors: tuple = ()
    circle_radius_m: float | None = None
    noise_reestimation_rounds: int = 2
    noise_reestimation_lower: bool = False
    covariance: str = "hac"
    covariance_bin_s: float = 0.1
    covariance_bandwidth_s: float | None = None
    observability: object = None
    correspondences: str = "window"
    async_step_s: float = 0.005
    segment_max_gap_s: float = 0.5
    segment_min_length_s: float = 1.0
    gravity_norm: float = 9.81

    @classmethod
    def from_mapping(cls, stages) -> "CameraImuConfig":
        """From the Hydra ``stages`` group (init / batch sub-sections)."""
        from ekalibr_torch.calib.correspondences import MODES

        init = stages.get("init", {}) or {}
        batch = stages.get("batch", {}) or {}
        if str(batch.get("correspondences", cls.correspondences)) not in MODES:
            raise ConfigError(f"stages.batch.correspondences: expected one of {list(MODES)}, got "
                              f"{batch.get('correspondences')!r}")
        return cls(knot_dt_s=_knot_dt(batch.get("knot_dt_s", init.get("knot_dt_s", 0.05))),
                   quadrature=str(init.get("quadrature", "cubic")),
                   batch_stages=int(batch.get("stages", 3)), max_iterations=int(batch.get("max_iterations", 50)),
                   huber_px=float(batch.get("huber_px", 3.0)),
                   time_offset_padding_s=float(batch.get("time_offset_padding_s", 0.1)),
                   optimize_time_offsets=bool(batch.get("optimize_time_offsets", True)),
                   imu_rate_hz=float(batch.get("imu_rate_hz", cls.imu_rate_hz)),
                   bias_knot_dt_s=float(batch.get("bias_knot_dt_s", cls.bias_knot_dt_s)),
                   estimate_gyro_rotation=bool(batch.get("estimate_gyro_rotation", cls.estimate_gyro_rotation)),
                   circle_radius_m=batch.get("circle_radius_m"),
                   noise_reestimation_rounds=int(batch.get("noise_reestimation_rounds", cls.noise_reestimation_rounds)),
                   noise_reestimation_lower=bool(batch.get("noise_reestimation_lower", cls.noise_reestimation_lower)),
                   correspondences=str(batch.get("correspondences", cls.correspondences)),
                   async_step_s=float(batch.get("async_step_s", cls.async_step_s)),
                   segment_max_gap_s=float(batch.get("segment_max_gap_s", cls.segment_max_gap_s)),
                   segment_min_length_s=float(batch.get("segment_min_length_s", cls.segment_min_length_s)),
                   covariance=str(batch.get("covariance", cls.covariance)),
                   covariance_bin_s=float(batch.get("covariance_bin_s", cls.covariance_bin_s)),
                   covariance_bandwidth_s=_opt_float(batch.get("covariance_bandwidth_s")),
                   observability=_bounds(batch.get("observability")))


def _opt_float(v) -> float | None:
    return None if v is None else float(v)


def _check_covariance(cfg: CameraImuConfig) -> None:
    """Refuse a bad covariance setting before the solve, not after it."""
    from ekalibr_torch.optim._sandwich import COVARIANCE_METHODS

    if cfg.covariance not in COVARIANCE_METHODS:
        raise ConfigError(f"stages.batch.covariance: expected one of {COVARIANCE_METHODS}, got {cfg.covariance!r}")
    if not float(cfg.covariance_bin_s) > 0:
        raise ConfigError(f"stages.batch.covariance_bin_s: expected seconds > 0, got {cfg.covariance_bin_s!r}")
    if cfg.covariance_bandwidth_s is not None and not float(cfg.covariance_bandwidth_s) >= 0:
        raise ConfigError(f"stages.batch.covariance_bandwidth_s: expected seconds >= 0 or null, "
                          f"got {cfg.covariance_bandwidth_s!r}")


def _bounds(mapping):
    from ekalibr_torch.calib.unobservable import ObservabilityBounds

    return ObservabilityBounds.from_mapping(mapping)


def _knot_dt(value) -> float | str:
    """A knot spacing setting: seconds > 0, or "auto"."""
    if isinstance(value, str) and value.strip().lower() == "auto":
        return "auto"
    try:
        v = float(value)
    except (TypeError, ValueError):
        v = float("nan")
    if not (v > 0 and np.isfinite(v)):
        raise ConfigError(f"stages.batch.knot_dt_s: expected seconds > 0 or 'auto', got {value!r}")
    return v


def resolve_knot_spacing(rig: RigData, cfg: CameraImuConfig) -> tuple[float, dict | None]:
    """(knot spacing in s, the automatic choice's evidence or None) for ``cfg.knot_dt_s``."""
    from ekalibr_torch.calib.knot_spacing import select_knot_spacing

    dt = _knot_dt(cfg.knot_dt_s)
    if dt != "auto":
        return float(dt), None
    imu = rig.imus[rig.reference_imu]
    ch = select_knot_spacing(imu.t_ns, imu.gyro, white_sigma_rad_s=imu.gyro_noise_density * imu.rate_hz ** 0.5)
    return ch.dt_s, ch.as_dict()


@dataclass
class InitialState:
    """The initial estimate as a CalibrationResult plus the objects the batch stage starts from."""

    result: CalibrationResult
    estimate: object | None = None  # align.InitialEstimate when computed in this run
    extras: dict = field(default_factory=dict)

    @classmethod
    def from_result(cls, result: CalibrationResult, rig: RigData, cameras: dict, cfg: CameraImuConfig,
                    folder=None):
        """Resume from a saved initial estimate: the parameters and the world-frame rotation spline that
        :func:`save_initial_state` wrote into ``folder``."""
        from pathlib import Path
        from types import SimpleNamespace

        from ekalibr_torch.spline import SO3Spline

        missing = [n for n in list(rig.imus) + list(rig.detections) if n not in result.extrinsics]
        if missing:
            raise ConfigError(f"resume_from: the saved initial estimate has no parameters for {missing}")
        f = Path(folder) / "so3_spline.npz" if folder is not None else None
        if f is None or not f.exists():
            raise ConfigError(f"resume_from: {f} is missing (the rotation spline of the init stage)")
        try:
            z = np.load(f, allow_pickle=False)
            spline = SO3Spline(torch.as_tensor(z["q_wxyz"]), int(z["t0_ns"]), int(z["dt_ns"]), int(z["order"]))
        except EkalibrError:
            raise
        except Exception as exc:  # truncated / damaged / foreign npz (zipfile, pickle, key and shape errors)
            raise DataFormatError(f"resume_from: {f} is damaged or not an init-stage rotation spline "
                                  f"({type(exc).__name__}: {exc})") from None
        return cls(result, SimpleNamespace(spline=spline, poses={}))


def save_initial_state(state: InitialState, folder) -> None:
    """Write the init stage's world-frame rotation spline (so3_spline.npz) next to its parameter file."""
    import io
    from pathlib import Path

    from ekalibr_torch._atomic import atomic_write_bytes

    sp = state.estimate.spline
    buf = io.BytesIO()
    np.savez(buf, q_wxyz=sp.knot_quaternions().detach().cpu().numpy(), t0_ns=sp.t0_ns, dt_ns=sp.dt_ns, order=sp.order)
    atomic_write_bytes(Path(folder) / "so3_spline.npz", buf.getvalue())


def camera_calibration(model) -> CameraCalibration:
    kind = model_name(model)
    return CameraCalibration(int(model.width), int(model.height), _np(model.intrinsics), _np(model.distortion), kind)


def estimate_to_result(est, rig: RigData, cameras: dict) -> CalibrationResult:
    """align.InitialEstimate -> CalibrationResult."""
    ref = rig.reference_imu
    ex, imus, cams = {}, {}, {}
    for n, s in rig.imus.items():
        ex[n] = Extrinsic(_np(est.R_br_bi.get(n, torch.eye(3))), _np(est.p_br_bi.get(n, torch.zeros(3))),
                          float(est.dt_bi_to_br.get(n, 0.0)))
        imus[n] = ImuCalibration(gyro_bias=_np(est.gyro_bias.get(n, torch.zeros(3))),
                                 accel_bias=_np(est.accel_bias.get(n, torch.zeros(3))),
                                 gyro_noise_density=s.gyro_noise_density, accel_noise_density=s.accel_noise_density,
                                 gyro_random_walk=s.gyro_random_walk, accel_random_walk=s.accel_random_walk,
                                 rate_hz=s.rate_hz)
    for c in rig.detections:
        ex[c] = Extrinsic(_np(est.R_br_cj[c]), _np(est.p_br_cj.get(c, torch.zeros(3))), float(est.dt_cj_to_br[c]))
        if cameras.get(c) is not None:
            cams[c] = camera_calibration(cameras[c])
    g = None if est.gravity_w is None else _np(est.gravity_w)
    diag = {"init": _summarise(est.diagnostics)}
    return CalibrationResult(ref, ex, cams, imus, g, {}, diag)


def _summarise(d, depth: int = 0):
    """Keep the numbers of a diagnostics tree that fit in a report (drop tensors of more than a few values)."""
    if isinstance(d, dict):
        return {k: _summarise(v, depth + 1) for k, v in d.items()}
    if isinstance(d, torch.Tensor):
        d = d.detach().cpu().numpy()
    if isinstance(d, np.ndarray):
        return d.round(6).tolist() if d.size <= 12 else f"array{tuple(d.shape)}"
    if isinstance(d, (list, tuple)) and len(d) > 12:
        return f"list[{len(d)}]"
    if isinstance(d, float):
        return round(d, 6)
    return d


def debias_rig(rig: RigData, cameras: dict, radius_m: float, poses: dict | None = None) -> tuple[RigData, dict]:
    """A copy of ``rig`` whose circle detections are corrected to projected circle centres
    (:func:`ekalibr_torch.calib.circle_bias.debias_detections`), with PnP poses computed when not given."""
    import dataclasses

    from ekalibr_torch.align import board_poses
    from ekalibr_torch.calib.circle_bias import debias_detections

    dets, info = {}, {}
    for c, det in rig.detections.items():
        pc = (poses or {}).get(c)
        if pc is None:
            pc = board_poses(det, cameras[c])
        dets[c], info[c] = debias_detections(det, cameras[c], radius_m, pc)
    return dataclasses.replace(rig, detections=dets), info


def initialize(rig: RigData, cameras: dict, cfg: CameraImuConfig | None = None, device=None,
               dtype=torch.float64, poses: dict | None = None) -> InitialState:
    """eKalibr's initialisation (ekalibr_torch.align.initialize) on a rig with detections; ``poses``: PnP board
    poses (align.CameraPoses) already computed for some cameras, used instead of their detections.

    ``device`` is checked (a ConfigError for CUDA without a GPU) but the initialiser itself runs on the CPU:
    it is a chain of small sequential solves (3x3 to ~100x100 systems, OpenCV PnP per frame) whose kernel
    launches and host syncs would cost more than they compute on a GPU; its result is numbers (and a spline
    that :func:`batch_optimize` moves to its device).
    """
    from ekalibr_torch.align import InitConfig, initialize as align_initialize
    from ekalibr_torch._device import resolve_device

    resolve_device(device, "initialize: device")
    cfg = cfg or CameraImuConfig()
    missing = [c for c in rig.detections if cameras.get(c) is None]
    if missing:
        raise ConfigError(f"initialize: cameras {missing} have no intrinsics (run the intrinsics stage or give them)")
    knot_dt, choice = resolve_knot_spacing(rig, cfg)
    icfg = InitConfig(knot_dt_s=knot_dt, quadrature=cfg.quadrature, optimize_time_offsets=cfg.optimize_time_offsets,
                      time_offset_padding_s=cfg.time_offset_padding_s, gravity_norm=float(cfg.gravity_norm))
    est = align_initialize(rig, {**rig.detections, **(poses or {})} if poses else None, icfg, cameras)
    result = estimate_to_result(est, rig, cameras)
    if choice is not None:
        result.diagnostics = {"knot_spacing": choice, **(result.diagnostics or {})}
    return InitialState(result, est)


# --------------------------------------------------------------------------------------------- batch
@dataclass
class BatchOutput:
    """Result of :func:`batch_optimize`: the CalibrationResult (with std devs and residual statistics) and
    extras for outputs: splines (R_w_br, p_w_br), residuals per group (t_ns, values) for plots, sigmas, the last
    stage's ``solution`` (optim.Solution) and its ``covariance`` (optim.BatchCovariance, both std devs)."""

    result: CalibrationResult
    extras: dict = field(default_factory=dict)
    summaries: list = field(default_factory=list)


def _camera_position_samples(est_poses, R_br_c, p_br_c):
    """p_w_br at tau = t_c + dt from the board poses: p_w_br = p_w_c - R_w_c R_br_c^T p_br_c."""
    t = est_poses.t_ns
    p = est_poses.p_w_c - (est_poses.R_w_c @ (R_br_c.T @ p_br_c))
    return t, p


def _stats_dict(stats, sigmas=None, noise_scale=None, counts=None) -> dict:
    """Per group: count, rms (physical units: rad/s, m/s^2, px, where the group's sigma is known), normalised_rms
    (in units of the *configured* sigma), noise_factor (re-estimation factor, 1 when none), chi2 per dof and the
    largest residual norm (both in units of the final sigma). ``counts``: independent observations of groups
    whose residuals are down-weighted for their correlation (asynchronous samples): their rms is per observation."""
    sigmas, noise_scale, counts = sigmas or {}, noise_scale or {}, counts or {}
    out = {}
    for n, s in stats.items():
        f = noise_scale.get(n, 1.0)
        c = (s.count / counts[n]) ** 0.5 if counts.get(n) else 1.0
        out[n] = {"count": s.count, "rms": c * (s.rms * sigmas[n] if n in sigmas else s.rms), "normalised_rms": c * s.rms * f,
                  "noise_factor": f, "chi2_per_dof": s.chi2_per_dof, "max_norm": s.max_norm}
    return out


_PRIOR_KEY = {"rotation": "R", "position": "p", "time_offset": "dt"}
MAX_NORMALISED_RMS = 30.0  # a sensor's residuals this many sigma off: diverged, or its noise settings are wrong


NOISE_FACTOR_TOLERANCE = 1.2  # re-estimation stops when every group's factor is within [1/1.2, 1.2]


def noise_factors(stats, sigmas, tolerance: float = NOISE_FACTOR_TOLERANCE, counts: dict | None = None,
                  lower: bool = False, scale: dict | None = None) -> dict:
    """{group: factor} by which each noise sigma should be multiplied so that its residuals are 1 sigma RMS,
    from the robust (loss-weighted) chi^2 per degree of freedom; {} when every factor is within
    ``tolerance`` of 1. Factors are clipped to [1e-2, 1e2] (a wild factor means divergence, reported apart).
    ``counts``: {group: number of independent observations} where it differs from the residual count
    (correlated asynchronous samples, ``calib.correspondences``).

    ``lower`` False (the default): a sigma is never brought below its configured value, ``scale[group]`` being
    the product of the factors already applied (1 when None): small residuals do not prove accurate
    detections when the trajectory absorbs their errors (docs/pipeline.md, "Noise re-estimation")."""
    out = {}
    scale = scale or {}
    for name in sigmas:
        st = stats.get(name)
        if st is None or st.count * st.dim < 10:
            continue
        f = (2.0 * st.cost / ((counts or {}).get(name, st.count) * st.dim)) ** 0.5
        if not lower:
            f = max(f, 1.0 / scale.get(name, 1.0))
        if np.isfinite(f) and f > 0:
            out[name] = float(np.clip(f, 1e-2, 1e2))
    if all(1.0 / tolerance <= f <= tolerance for f in out.values()):
        return {}
    return out


def _health_warnings(summaries, stats, sigmas, noise_scale=None, stages=None) -> list[str]:
    """Divergence / misfit checks of the batch solve (reported, never silently passed). ``noise_scale``: the
    re-estimation factors; residuals are judged against the *configured* noise. ``stages``: the stage index of
    each solve (a stage solved again after a noise re-estimation appears twice)."""
    out = []
    noise_scale = noise_scale or {}
    stages = list(stages) if stages is not None else list(range(len(summaries)))
    for k, s in enumerate(summaries):
        label = f"stage {stages[k]}" + (" (after noise re-estimation)" if stages[k] in stages[:k] else "")
        if not s.success:
            out.append(f"{label} did not converge ({s.termination}: {s.message})")
        elif s.final_cost > s.initial_cost * (1 + 1e-9):
            out.append(f"{label} ended above its initial cost ({s.initial_cost:.6g} -> {s.final_cost:.6g})")
    for name, st in stats.items():
        if name not in sigmas:
            continue
        rms = st.rms * noise_scale.get(name, 1.0)
        if rms > MAX_NORMALISED_RMS:
            out.append(f"{name}: residual RMS {rms:.3g} sigma (> {MAX_NORMALISED_RMS:g}): the solve diverged or the "
                       f"noise setting of this sensor is far too small; do not trust the result")
        elif noise_scale.get(name, 1.0) > 3.0 or noise_scale.get(name, 1.0) < 1.0 / 3.0:
            hint = ""
            if name.startswith("gyro") and noise_scale[name] > 3.0:
                # a smooth spline through fast motion leaves a misfit that looks like gyro noise
                hint = ("; or the spline knots are too far apart for this motion (stages.batch.knot_dt_s=auto "
                        "chooses them from the gyro misfit)")
            out.append(f"{name}: the configured noise is off by a factor {noise_scale[name]:.3g} (re-estimated from "
                       f"the residuals); check this sensor's noise settings{hint}")
    return out


def _weak_maps(sol, cfg: CameraImuConfig) -> tuple[dict, object]:
    """({"gyro_map <imu>" / "accel_map <imu>": reason} of the free IMU maps the solution does not determine,
    the BatchCovariance it was judged by, or None when the Hessian is singular)."""
    from ekalibr_torch.calib.observability import covariance_blocks
    from ekalibr_torch.optim import batch_covariance

    try:
        bc = batch_covariance(sol, cfg.covariance, cfg.covariance_bin_s, cfg.covariance_bandwidth_s)
    except Exception:  # noqa: BLE001 - a singular Hessian: reported by the final covariance, not here
        return {}, None
    return weak_imu_maps(bc.reported.matrix, covariance_blocks(bc.reported), cfg.observability), bc


def _imu_only_held(ref: str) -> set:
    """What a batch without cameras holds at its initial value: gravity (the position spline absorbs any common
    acceleration) and the reference IMU's biases and scale maps (absorbed by the splines); the other IMUs' biases
    and maps are then estimated relative to the reference's."""
    return {"gravity"} | {(k, ref) for k in ("bg", "ba", "mg", "ma", "Rga")}


def _apply_reference_priors(priors, cur: dict, ref: str, sensors: set, dtype, device=None) -> set:
    """Priors relative to the reference IMU set the first sensor's parameter and fix it; returns the keys."""
    from ekalibr_torch.calib.priors import check_priors

    check_priors(priors, sensors, ref)
    fixed = set()
    for p in priors:
        if p.second == ref:
            key = (_PRIOR_KEY[p.kind], p.first)
            cur[key] = torch.as_tensor(p.value, dtype=dtype, device=device)
            fixed.add(key)
    return fixed


def _prior_costs(priors, V: dict, ref: str) -> list:
    """eKalibr's soft PR / PP / PT factors (weight 1e4) for priors between two non-reference sensors."""
    from functools import partial

    from ekalibr_torch.calib import priors as pri
    from ekalibr_torch.optim import AutoDiffCost

    out = []
    w = pri.PRIOR_WEIGHT
    dev = next(iter(V.values())).init.device if V else None
    for p in priors:
        if p.second == ref:
            continue
        a, b = p.first, p.second
        name = f"prior {p.kind} {a}->{b}"
        if p.kind == "rotation":
            fn = partial(pri.rotation_prior_residual, prior=torch.as_tensor(p.value, dtype=torch.float64, device=dev), w=w)
            out.append(AutoDiffCost(fn, [V[("R", a)], V[("R", b)]], name=name))
        elif p.kind == "position":
            fn = partial(pri.position_prior_residual, prior=torch.as_tensor(p.value, dtype=torch.float64, device=dev), w=w)
            out.append(AutoDiffCost(fn, [V[("R", b)], V[("p", a)], V[("p", b)]], name=name))
        else:
            fn = partial(pri.time_prior_residual, prior=torch.tensor(float(p.value), dtype=torch.float64, device=dev), w=w)
            out.append(AutoDiffCost(fn, [V[("dt", a)], V[("dt", b)]], name=name))
    return out


def batch_optimize(rig: RigData, cameras: dict, init: InitialState, cfg: CameraImuConfig | None = None,
                   device=None, dtype=torch.float64, progress=None) -> BatchOutput:
    """eKalibr's continuous-time batch optimisation (pipeline §5.9, §6): position-spline initialisation, then
    ``cfg.batch_stages`` cumulative stages over splines, gravity and every extrinsic / offset / IMU intrinsic.

    Uses one spline pair over the reference IMU's span. Gaps in board tracking longer than
    ``cfg.segment_max_gap_s`` split it into segments (``calib.segments``): disjoint knot ranges with their own
    observations and IMU factors, the knots in the gaps tied by a weak knot-difference chain.

    ``device`` (default: CPU) is where the problem lives: every measurement, variable, residual, Jacobian
    block and the normal equations are built and evaluated there; the banded Cholesky of the knot block runs
    in scipy/LAPACK on the host (torch has no banded factorisation). The returned CalibrationResult holds
    numpy arrays, the extras' splines live on ``device``.
    """
    from ekalibr_torch.align import board_poses
    from ekalibr_torch.optim import (AccelCost, BiasRandomWalk, GyroCost, HuberLoss, KnotRegularization, PositionCost,
                                     Problem, RnKnots, S2Var, SO3Knots, SO3Var, SolverConfig, TimeOffsetVar, VectorVar,
                                     VisualProjectionCost, batch_covariance, bias_interpolation, bias_knot_count,
                                     residual_statistics, solve)
    from ekalibr_torch.spline import RnSpline

    cfg = cfg or CameraImuConfig()
    _check_covariance(cfg)
    say = progress or (lambda m: None)
    est, res0 = init.estimate, init.result
    if est is None or getattr(est, "spline", None) is None:
        raise ConfigError("batch_optimize: needs the initial rotation spline (run the init stage in this run)")
    bias_info = None
    if cfg.circle_radius_m:
        # imaged-ellipse centres -> projected circle centres, with the init's PnP poses (the offset varies
        # slowly with the pose: their mm-level errors do not matter); the init itself is not sensitive to it
        rig, bias_info = debias_rig(rig, cameras, float(cfg.circle_radius_m), est.poses if est.poses else None)
        say("batch: circle-centre correction " + ", ".join(f"{c} {i['rms_px']:.3f} px RMS" for c, i in bias_info.items()))
    ref = rig.reference_imu
    imu_names = [ref] + sorted(n for n in rig.imus if n != ref)
    cam_names = sorted(rig.detections)
    from ekalibr_torch._device import resolve_device

    dev = resolve_device(device, "batch_optimize: device")

    def on(x):  # numpy / CPU values onto the problem's device and dtype
        return torch.as_tensor(x, dtype=dtype, device=dev)

    # no camera (calib.multi_imu): gravity and the reference IMU's biases/maps are gauge freedoms of the splines
    held = _imu_only_held(ref) if not cam_names else set()
    so3_spline = est.spline.to(dev)
    t0_ns, dt_ns = so3_spline.t0_ns, so3_spline.dt_ns
    # position spline initialisation (§5.9): camera-derived positions + reference accelerometer
    so3_fixed = SO3Knots.from_spline(so3_spline, fixed=True)
    pos0 = RnKnots(torch.zeros(so3_spline.num_knots, 3, dtype=dtype, device=dev), t0_ns, dt_ns, so3_spline.order,
                   name="pos_knots")
    g0 = on(res0.gravity_w)
    pos_costs = []
    sig = {}
    for c in cam_names:
        ex = res0.extrinsics[c]
        poses = est.poses.get(c) if est.poses else None
        if poses is None:
            poses = board_poses(rig.detections[c], cameras[c])
        pdev = poses.p_w_c.device  # the board poses come from OpenCV (CPU): combine there, then move
        t_c, p_c = _camera_position_samples(poses, torch.as_tensor(ex.R_br_sensor, device=pdev),
                                            torch.as_tensor(ex.p_br_sensor, device=pdev))
        pos_costs.append(PositionCost(torch.as_tensor(t_c).to(dev) + int(round(ex.dt_sensor_to_br * 1e9)), on(p_c), pos0, weight=10.0,
                                      name=f"position {c}"))
    imu = {n: rig.imus[n] for n in imu_names}
    step = {n: max(1, int(imu[n].rate_hz // cfg.imu_rate_hz)) for n in imu_names}
    data = {}
    for n in imu_names:
        t, g, a = imu[n].to_torch(dtype)
        sl = slice(None, None, step[n])
        data[n] = (t[sl].to(dev), g[sl].to(dev), a[sl].to(dev))
        sig[f"gyro {n}"] = imu[n].gyro_noise_density * imu[n].rate_hz ** 0.5
        sig[f"accel {n}"] = imu[n].accel_noise_density * imu[n].rate_hz ** 0.5
    from ekalibr_torch.calib.correspondences import visual_correspondences
    from ekalibr_torch.calib.segments import gap_bridges, segment_batch_inputs

    obs = {c: visual_correspondences(rig.detections[c], cfg.correspondences, cfg.async_step_s, dtype)
           for c in cam_names}
    # board-tracking gaps (eKalibr §5.7): observations and IMU factors only inside the segments
    timeline, seg_t = segment_batch_inputs(rig.detections, res0.extrinsics, data, obs, cfg.segment_max_gap_s,
                                           cfg.segment_min_length_s)
    eff_counts = {f"reprojection {c}": o.effective_count for c, o in obs.items() if o.samples_per_circle != 1.0}
    if seg_t is not None:
        say(f"batch: {len(timeline.segments)} segments of board tracking, gaps "
            + ", ".join(f"{n:.2f} s at {a:.2f} s" for a, n in timeline.gaps) + "; IMU factors inside the segments only")
        pos_costs += gap_bridges([pos0], seg_t)
    t_r, _, a_r = data[ref]
    ab_ref = on(res0.imus[ref].accel_bias)
    pos_costs.append(AccelCost(t_r, a_r - ab_ref, so3_fixed, pos0, g0, weight=1.0 / sig[f"accel {ref}"], name="accel init"))
    pos_costs.append(KnotRegularization(pos0, 1e-3))
    # a linear least-squares problem (rotation fixed): Levenberg-Marquardt with (almost) no damping takes the
    # exact Gauss-Newton step. The dogleg's relative regulariser (1e-8 diag H) is not negligible here: the
    # accelerometer rows make diag H ~1e10 while the modes the accelerometer leaves open (offsets, detection
    # gaps, the span between frames on fine knot grids) have eigenvalues ~1e2, so 20 dogleg iterations did not
    # converge on EuRoC with 0.0125 s knots and left the board behind the camera.
    sol = solve(Problem(pos_costs), config=SolverConfig(strategy="levenberg_marquardt", max_iterations=20,
                                                        initial_trust_region_radius=1e12))
    pos_knots = sol[pos0]
    say(f"batch: position spline initialised ({sol.summary.brief()})")

    # time-varying biases: K knots per IMU over its own samples (K = 1: constant, as eKalibr)
    bias_w, bias_dt = {}, {}
    for n in imu_names:
        t_n = data[n][0]
        r = rig.imus[n]
        rw_ok = r.gyro_random_walk > 0 and r.accel_random_walk > 0
        if cfg.bias_knot_dt_s > 0 and not rw_ok:
            say(f"batch: {n} declares no bias random walk (gyro/accel_random_walk = 0); its biases stay constant")
        if cfg.bias_knot_dt_s > 0 and rw_ok and t_n.numel() > 1:
            t_first, t_last = int(t_n[0]), int(t_n[-1])
            k = bias_knot_count(t_first, t_last, cfg.bias_knot_dt_s)
            bias_w[n] = bias_interpolation(t_n, t_first, t_last, k).to(dtype)
            bias_dt[n] = (t_last - t_first) * 1e-9 / (k - 1)
    # current values of everything, carried across stages
    cur = {"so3": so3_spline.knot_quaternions().detach().to(dtype), "pos": pos_knots.detach(), "g": g0}
    for n in imu_names:
        e, ic = res0.extrinsics[n], res0.imus[n]
        cur[("R", n)] = on(e.R_br_sensor)
        cur[("p", n)] = on(e.p_br_sensor)
        cur[("dt", n)] = on(float(e.dt_sensor_to_br))
        nk = bias_w[n].shape[1] if n in bias_w else 1
        cur[("bg", n)] = on(ic.gyro_bias).repeat(nk)
        cur[("ba", n)] = on(ic.accel_bias).repeat(nk)
        cur[("mg", n)] = on(ic.gyro_map)
        cur[("ma", n)] = on(ic.accel_map)
        cur[("Rga", n)] = on(ic.R_g_a)
    for c in cam_names:
        e = res0.extrinsics[c]
        cur[("R", c)] = on(e.R_br_sensor)
        cur[("p", c)] = on(e.p_br_sensor)
        cur[("dt", c)] = on(float(e.dt_sensor_to_br))
    fixed_by_prior = _apply_reference_priors(cfg.priors, cur, ref, set(imu_names) | set(cam_names), dtype, dev)
    if fixed_by_prior:
        say(f"batch: held fixed by priors relative to {ref}: {sorted(f'{k[0]} {k[1]}' for k in fixed_by_prior)}")
    pad = cfg.time_offset_padding_s
    for c in cam_names:
        sig[f"reprojection {c}"] = cfg.camera_sigma_px
    noise_scale = {k: 1.0 for k in sig}  # cumulative re-estimation factors of each group's sigma
    summaries = []
    sol = None
    n_stages = max(1, min(3, cfg.batch_stages))
    schedule = list(range(n_stages))
    rounds = 0
    i_sched = 0
    frozen_maps, maps_checked, bcov_checked = {}, False, None
    while i_sched < len(schedule):
        stage = schedule[i_sched]
        i_sched += 1
        imu_free = stage >= 1
        map_free = stage >= 2
        so3 = SO3Knots(cur["so3"], t0_ns, dt_ns, so3_spline.order, name="so3_knots")
        pos = RnKnots(cur["pos"], t0_ns, dt_ns, so3_spline.order, name="pos_knots")
        grav = S2Var(cur["g"], fixed="gravity" in held, name="gravity")
        V = {}
        for n in imu_names:
            is_ref = n == ref
            V[("R", n)] = SO3Var(cur[("R", n)], fixed=is_ref or not imu_free, name=f"R_br_bi {n}")
            V[("p", n)] = VectorVar(cur[("p", n)], fixed=is_ref or not imu_free, name=f"p_br_bi {n}")
            V[("dt", n)] = TimeOffsetVar(cur[("dt", n)], fixed=is_ref or not imu_free or not cfg.optimize_time_offsets,
                                         padding=pad, name=f"dt_bi_to_br {n}")
            V[("bg", n)] = VectorVar(cur[("bg", n)], fixed=not imu_free, name=f"gyro_bias {n}")
            V[("ba", n)] = VectorVar(cur[("ba", n)], fixed=not imu_free, name=f"accel_bias {n}")
            V[("mg", n)] = VectorVar(cur[("mg", n)], fixed=not map_free or f"gyro_map {n}" in frozen_maps,
                                     name=f"gyro_map {n}")
            V[("ma", n)] = VectorVar(cur[("ma", n)], fixed=not map_free or f"accel_map {n}" in frozen_maps,
                                     name=f"accel_map {n}")
            V[("Rga", n)] = SO3Var(cur[("Rga", n)], fixed=not (map_free and cfg.estimate_gyro_rotation),
                                   name=f"R_g_a {n}")
        for c in cam_names:
            V[("R", c)] = SO3Var(cur[("R", c)], name=f"R_br_cj {c}")
            V[("p", c)] = VectorVar(cur[("p", c)], name=f"p_br_cj {c}")
            V[("dt", c)] = TimeOffsetVar(cur[("dt", c)], fixed=not cfg.optimize_time_offsets, padding=pad,
                                         name=f"dt_cj_to_br {c}")
        for key in fixed_by_prior | (held - {"gravity"}):
            V[key].fixed = True
        costs = []
        for n in imu_names:
            t, g, a = data[n]
            bw = bias_w.get(n)
            costs.append(GyroCost(t, g, so3, 1.0 / sig[f"gyro {n}"], V[("bg", n)], V[("mg", n)], V[("Rga", n)], V[("R", n)],
                                  V[("dt", n)], bias_weights=bw, name=f"gyro {n}"))
            costs.append(AccelCost(t, a, so3, pos, grav, 1.0 / sig[f"accel {n}"], V[("ba", n)], V[("ma", n)],
                                   V[("R", n)], V[("p", n)], V[("dt", n)], bias_weights=bw, name=f"accel {n}"))
            if bw is not None and imu_free:
                r = rig.imus[n]
                costs.append(BiasRandomWalk(V[("bg", n)], r.gyro_random_walk, bias_dt[n], name=f"gyro bias walk {n}"))
                costs.append(BiasRandomWalk(V[("ba", n)], r.accel_random_walk, bias_dt[n], name=f"accel bias walk {n}"))
        for c in cam_names:
            o = obs[c]
            wsc = o.weight_scale.to(dev) if torch.is_tensor(o.weight_scale) else o.weight_scale
            costs.append(VisualProjectionCost(o.t_ns.to(dev), o.uv.to(dev), o.points_w.to(dev), so3, pos,
                                              _projector(cameras[c]), V[("R", c)],
                                              V[("p", c)], V[("dt", c)], weight=wsc / sig[f"reprojection {c}"],
                                              loss=HuberLoss(cfg.huber_px), name=f"reprojection {c}"))
        costs += _prior_costs(cfg.priors, V, ref)
        costs.append(KnotRegularization(so3, cfg.knot_regularization, name="so3 regularisation"))
        costs.append(KnotRegularization(pos, cfg.knot_regularization, name="pos regularisation"))
        if seg_t is not None:
            costs += gap_bridges([so3, pos], seg_t)
        problem = Problem(costs)
        t_stage = time.perf_counter()

        def tick(it, cost, accepted, sec, stage=stage):
            say(f"  stage {stage} iteration {it}/{cfg.max_iterations}: cost {cost:.6g} "
                f"({'accepted' if accepted else 'rejected'}, {sec:.2f} s; {time.perf_counter() - t_stage:.0f} s in stage)")

        sol = solve(problem, config=SolverConfig(max_iterations=cfg.max_iterations, callback=tick if progress else None))
        summaries.append(sol.summary)
        say(f"batch stage {stage}: {sol.summary.brief()}")
        cur["so3"], cur["pos"], cur["g"] = sol[so3], sol[pos], sol[grav]
        for key, var in V.items():
            cur[key] = sol[var]
        if i_sched == len(schedule) and rounds < cfg.noise_reestimation_rounds:
            factors = noise_factors(residual_statistics(sol), sig, counts=eff_counts,
                                    lower=cfg.noise_reestimation_lower, scale=noise_scale)
            if factors:
                rounds += 1
                for k, f in factors.items():
                    sig[k] *= f
                    noise_scale[k] *= f
                # the last stage frees everything: re-solving it reaches the same point as restarting every stage
                # from the init (checked on EuRoC imu_april: identical to 1e-3 mm), at a third of the cost
                schedule.append(stage)
                say(f"batch: noise re-estimated from the residuals (round {rounds}): "
                    + ", ".join(f"{k} x{f:.3g}" for k, f in factors.items()) + f"; stage {stage} again")
        if i_sched == len(schedule) and map_free and not maps_checked:
            # weakly observed IMU scale/misalignment maps absorb rotation: freeze them at their prior
            maps_checked = True
            weak, bcov_checked = _weak_maps(sol, cfg)
            if weak:
                bcov_checked = None
                frozen_maps.update(weak)
                for k in weak:
                    kind, n = k.split(" ", 1)
                    cur[("mg" if kind == "gyro_map" else "ma", n)] = on(getattr(res0.imus[n], kind))
                schedule.append(stage)
                say("batch: IMU maps frozen at their prior (weakly observed; rotate and accelerate the rig "
                    "about all axes to calibrate them): " + ", ".join(f"{k} ({r})" for k, r in weak.items())
                    + f"; stage {stage} again")
    # uncertainty and statistics of the last stage
    cov, bcov = None, None
    try:
        bcov = bcov_checked or batch_covariance(sol, cfg.covariance, cfg.covariance_bin_s, cfg.covariance_bandwidth_s)
        cov = bcov.reported
        say("batch: " + bcov.summary())
    except Exception as exc:  # reported, not fatal: the estimate itself is still valid
        say(f"batch: covariance not available ({exc})")
    stats = residual_statistics(sol)
    warnings = _health_warnings(summaries, stats, sig, noise_scale, schedule)
    for w in warnings:
        say(f"batch: WARNING: {w}")
    ex, imus_out, cams_out = {}, {}, {}
    deg = 180.0 / np.pi

    def std(var, scale=1.0):
        if cov is None or var.fixed or var not in cov.offsets:
            return None
        return _np(cov.stddev(var)) * scale

    for n in imu_names:
        s_r, s_p, s_t = std(V[("R", n)], deg), std(V[("p", n)], 1e3), std(V[("dt", n)], 1e3)
        ex[n] = Extrinsic(_np(cur[("R", n)]), _np(cur[("p", n)]), float(cur[("dt", n)]), s_r, s_p,
                          None if s_t is None else float(s_t[0]))
        r = rig.imus[n]
        # a time-varying bias is reported by its time average (the knots are in the diagnostics)
        imus_out[n] = ImuCalibration(_np(cur[("bg", n)]).reshape(-1, 3).mean(0), _np(cur[("ba", n)]).reshape(-1, 3).mean(0), _np(cur[("mg", n)]), _np(cur[("ma", n)]),
                                     _np(cur[("Rga", n)]), r.gyro_noise_density, r.accel_noise_density, r.gyro_random_walk,
                                     r.accel_random_walk, r.rate_hz)
    for c in cam_names:
        s_r, s_p, s_t = std(V[("R", c)], deg), std(V[("p", c)], 1e3), std(V[("dt", c)], 1e3)
        ex[c] = Extrinsic(_np(cur[("R", c)]), _np(cur[("p", c)]), float(cur[("dt", c)]), s_r, s_p,
                          None if s_t is None else float(s_t[0]))
        cams_out[c] = camera_calibration(cameras[c])
    diag = dict(res0.diagnostics)
    diag["batch"] = [{"stage": schedule[k], "termination": s.termination, "iterations": s.iterations, "initial_cost": round(s.initial_cost, 3),
                      "final_cost": round(s.final_cost, 3), "seconds": round(s.total_time, 3)} for k, s in enumerate(summaries)]
    if warnings:
        diag["warnings"] = warnings
    if bias_info is not None:
        diag["circle_centre_correction"] = bias_info
    if rounds:
        diag["noise_scale"] = {k: round(v, 4) for k, v in noise_scale.items()}
    if cov is not None and grav in cov.offsets:
        # the S2 tangent (x <- Exp(B d) x) is a rotation angle in rad: std of the direction, deg
        diag["gravity_std_deg"] = (_np(cov.stddev(grav)) * deg).round(5).tolist()
    if bcov is not None:
        diag["covariance"] = bcov.as_dict()
    if cov is not None:
        diag["limits"] = [lim.as_dict() for lim in parameter_limits(cov.matrix, covariance_blocks(cov))]
        verdicts = batch_verdicts(cov, res0, cfg.observability)
        for line in format_verdicts(verdicts):
            say(f"batch: {line}")
        if verdicts:
            diag["unobservable"] = verdicts
    if frozen_maps:
        diag["frozen_imu_maps"] = frozen_maps
    if timeline is not None:
        diag["timeline"] = timeline.as_dict()
    diag["excitation"] = {n: imu_excitation(rig.imus[n].t_ns, rig.imus[n].gyro, rig.imus[n].accel) for n in imu_names}
    if bias_w:
        diag["bias_knots"] = {n: {"knot_dt_s": round(bias_dt[n], 6),
                                  "gyro_bias": _np(cur[("bg", n)]).reshape(-1, 3).round(7).tolist(),
                                  "accel_bias": _np(cur[("ba", n)]).reshape(-1, 3).round(6).tolist()} for n in bias_w}
    result = CalibrationResult(ref, ex, cams_out, imus_out, _np(cur["g"]), _stats_dict(stats, sig, noise_scale, eff_counts), diag)
    # residuals for plots, in physical units
    residuals = {}
    with torch.no_grad():
        for cst in sol.problem.costs:
            if cst.name in sig:
                r = cst.residual(sol.values) * sig[cst.name]
                residuals[cst.name] = (cst.t.cpu().numpy(), r.cpu().numpy())
    extras = {"so3_spline": SO3Knots.to_spline(so3, cur["so3"]), "pos_spline": RnSpline(cur["pos"], t0_ns, dt_ns,
                                                                                      so3_spline.order),
              "residuals": residuals, "sigmas": {k: v for k, v in sig.items() if k in residuals},
              "solution": sol, "covariance": bcov}
    return BatchOutput(result, extras, summaries)
