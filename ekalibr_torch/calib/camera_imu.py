"""Camera-IMU (any number of cameras and IMUs) calibration: initialisation then continuous-time batch.

    init  = initialize(rig, cameras, config)           # ekalibr_torch.align (pipeline §5.1-5.6)
    out   = batch_optimize(rig, cameras, init, config) # ekalibr_torch.optim (pipeline §5.7-6.5)
    out.result                                          # CalibrationResult with std devs

Frames: w = board, br = reference IMU. Cameras' observations come from GridDetections (any source).
"""
from __future__ import annotations

import dataclasses
import io
import math
import time
from dataclasses import dataclass, field, fields
from functools import partial
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch

from ekalibr_torch._atomic import atomic_write_bytes
from ekalibr_torch._device import resolve_device, to_numpy
from ekalibr_torch.align import InitConfig, board_poses
from ekalibr_torch.align import initialize as align_initialize
from ekalibr_torch.calib import priors as pri
from ekalibr_torch.calib._batch_common import (COVARIANCE_ERRORS, DEG, CameraBlock, camera_calibration,
                                                extrinsic_stddev, group_residuals, group_statistics,
                                                residual_summary, solution_residuals)
from ekalibr_torch.calib.circle_bias import debias_detections
from ekalibr_torch.calib.correspondences import MODES as CORRESPONDENCE_MODES
from ekalibr_torch.calib.correspondences import visual_correspondences
from ekalibr_torch.calib.knot_spacing import select_knot_spacing
from ekalibr_torch.calib.observability import covariance_blocks, imu_excitation, parameter_limits
from ekalibr_torch.calib.priors import check_priors
from ekalibr_torch.data.result import CalibrationResult, Extrinsic, ImuCalibration
from ekalibr_torch.calib.segments import gap_bridges, segment_batch_inputs
from ekalibr_torch.calib.unobservable import ObservabilityBounds, batch_verdicts, format_verdicts, weak_imu_maps
from ekalibr_torch.data import RigData
from ekalibr_torch.errors import ConfigError, DataFormatError, EkalibrError, UnobservableError
from ekalibr_torch.optim import (AccelCost, AutoDiffCost, BiasRandomWalk, GyroCost, HuberLoss, KnotRegularization,
                                 PositionCost, Problem, RnKnots, S2Var, SO3Knots, SO3Var, SolverConfig, TimeOffsetVar,
                                 VectorVar, VisualProjectionCost, batch_covariance, bias_interpolation,
                                 bias_knot_count, solve)
from ekalibr_torch.optim._sandwich import COVARIANCE_METHODS
from ekalibr_torch.sensors.models import projector
from ekalibr_torch.spline import RnSpline, SO3Spline

Tensor = torch.Tensor
__all__ = ["BatchOutput", "CameraImuConfig", "InitialState", "batch_optimize", "camera_calibration", "debias_rig",
           "estimate_to_result", "initialize", "noise_factors", "resolve_knot_spacing", "save_initial_state"]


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
        init = stages.get("init", {}) or {}
        batch = stages.get("batch", {}) or {}
        if str(batch.get("correspondences", cls.correspondences)) not in CORRESPONDENCE_MODES:
            raise ConfigError(f"stages.batch.correspondences: expected one of {list(CORRESPONDENCE_MODES)}, got "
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
    if cfg.covariance not in COVARIANCE_METHODS:
        raise ConfigError(f"stages.batch.covariance: expected one of {COVARIANCE_METHODS}, got {cfg.covariance!r}")
    if not float(cfg.covariance_bin_s) > 0:
        raise ConfigError(f"stages.batch.covariance_bin_s: expected seconds > 0, got {cfg.covariance_bin_s!r}")
    if cfg.covariance_bandwidth_s is not None and not float(cfg.covariance_bandwidth_s) >= 0:
        raise ConfigError(f"stages.batch.covariance_bandwidth_s: expected seconds >= 0 or null, "
                          f"got {cfg.covariance_bandwidth_s!r}")


def _bounds(mapping):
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
    sp = state.estimate.spline
    buf = io.BytesIO()
    np.savez(buf, q_wxyz=sp.knot_quaternions().detach().cpu().numpy(), t0_ns=sp.t0_ns, dt_ns=sp.dt_ns, order=sp.order)
    atomic_write_bytes(Path(folder) / "so3_spline.npz", buf.getvalue())


def estimate_to_result(est, rig: RigData, cameras: dict) -> CalibrationResult:
    """align.InitialEstimate -> CalibrationResult."""
    ref = rig.reference_imu
    ex, imus, cams = {}, {}, {}
    for n, s in rig.imus.items():
        ex[n] = Extrinsic(to_numpy(est.R_br_bi.get(n, np.eye(3))), to_numpy(est.p_br_bi.get(n, np.zeros(3))),
                          float(est.dt_bi_to_br.get(n, 0.0)))
        imus[n] = ImuCalibration(gyro_bias=to_numpy(est.gyro_bias.get(n, np.zeros(3))),
                                 accel_bias=to_numpy(est.accel_bias.get(n, np.zeros(3))),
                                 gyro_noise_density=s.gyro_noise_density, accel_noise_density=s.accel_noise_density,
                                 gyro_random_walk=s.gyro_random_walk, accel_random_walk=s.accel_random_walk,
                                 rate_hz=s.rate_hz)
    for c in rig.detections:
        ex[c] = Extrinsic(to_numpy(est.R_br_cj[c]), to_numpy(est.p_br_cj.get(c, np.zeros(3))), float(est.dt_cj_to_br[c]))
        if cameras.get(c) is not None:
            cams[c] = camera_calibration(cameras[c])
    g = None if est.gravity_w is None else to_numpy(est.gravity_w)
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

    ``device`` (None: CPU; a ConfigError for CUDA without a GPU): where the gyro spline fit, the alignments and
    the PnP pose refinement run (the cross-correlations and OpenCV's PnP stay on the host). The initialiser is
    a chain of small sequential solves (3x3 to ~100x100 systems), so a GPU gains little here
    (``scripts/bench_device.py`` prints both); the result is numbers, the estimate (spline, poses) lives on the
    device, where :func:`batch_optimize` uses it.
    """
    dev = resolve_device(device, "initialize: device")
    cfg = cfg or CameraImuConfig()
    missing = [c for c in rig.detections if cameras.get(c) is None]
    if missing:
        raise ConfigError(f"initialize: cameras {missing} have no intrinsics (run the intrinsics stage or give them)")
    knot_dt, choice = resolve_knot_spacing(rig, cfg)
    icfg = InitConfig(knot_dt_s=knot_dt, quadrature=cfg.quadrature, optimize_time_offsets=cfg.optimize_time_offsets,
                      time_offset_padding_s=cfg.time_offset_padding_s, gravity_norm=float(cfg.gravity_norm))
    est = align_initialize(rig, {**rig.detections, **(poses or {})} if poses else None, icfg, cameras, device=dev)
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


# Position-spline initialisation (pipeline §5.9, eKalibr InitPosSpline): camera-derived positions with eKalibr's
# weight 10 (about 1 / (0.1 m) against the accelerometer's 1 / sigma)
POSITION_INIT_WEIGHT = 10.0
# eKalibr's InitPosSpline has no regularisation; here the knots that neither a camera position nor an
# accelerometer sample reaches (before the first frame, in tracking gaps) need one: eKalibr's knot weight (R factor)
POSITION_INIT_REGULARIZATION = 1e-3
# a linear least-squares problem (rotation fixed): Levenberg-Marquardt with (almost) no damping takes the exact
# Gauss-Newton step. The dogleg's relative regulariser (1e-8 diag H) is not negligible here: the accelerometer
# rows make diag H ~1e10 while the modes the accelerometer leaves open (offsets, detection gaps, the span between
# frames on fine knot grids) have eigenvalues ~1e2, so 20 dogleg iterations did not converge on EuRoC with
# 0.0125 s knots and left the board behind the camera.
POSITION_INIT_SOLVER = dict(strategy="levenberg_marquardt", max_iterations=20, initial_trust_region_radius=1e12)
MAX_BATCH_STAGES = 3  # 0: splines, gravity, cameras; 1: + IMU extrinsics and biases; 2: + IMU maps
MAX_NORMALISED_RMS = 30.0  # a sensor's residuals this many sigma off: diverged, or its noise settings are wrong
NOISE_FACTOR_TOLERANCE = 1.2  # re-estimation stops when every group's factor is within [1/1.2, 1.2]
NOISE_FACTOR_CLIP = (1e-2, 1e2)  # a wilder factor means divergence (reported apart), not misweighting
NOISE_FACTOR_WARN = 3.0  # a configured noise off by more than this factor (either way) is reported
MIN_NOISE_RESIDUALS = 10  # residual components below which a group's noise is not re-estimated (too few)
COST_RISE_TOLERANCE = 1e-9  # relative rise of a stage's cost that is round-off, not an uphill solve


@dataclass
class ImuBlock:
    """One IMU's batch quantities: current values (tensors) or the stage's optim variables.

    R: R_br_bi. p: p_br_bi [m]. dt: dt_bi_to_br [s]. bg, ba: gyro [rad/s] / accel [m/s^2] bias, (3K,) for K bias
    knots (K = 1: constant). mg, ma: gyro / accel scale-misalignment map (6,) (upper triangular). Rga: R_g_a."""

    R: object
    p: object
    dt: object
    bg: object
    ba: object
    mg: object
    ma: object
    Rga: object


@dataclass
class BatchState:
    """Everything the batch estimates, as values (carried across stages) or as one stage's variables:
    so3 (n, 4) wxyz knots of R_w_br / SO3Knots, pos (n, 3) knots of p_w_br / RnKnots, gravity (3,) g_w / S2Var,
    and one block per sensor."""

    so3: object
    pos: object
    gravity: object
    imus: dict
    cameras: dict

    def sensor(self, name: str):
        return self.imus[name] if name in self.imus else self.cameras[name]

    def items(self):
        """((sensor, field), value) of every sensor quantity."""
        for name, block in (*self.imus.items(), *self.cameras.items()):
            for f in fields(block):
                yield (name, f.name), getattr(block, f.name)


# the block field of each prior kind (calib.priors) and of each IMU map name (as the covariance blocks name them)
_PRIOR_FIELD = {"rotation": "R", "position": "p", "time_offset": "dt"}
_MAP_FIELD = {"gyro_map": "mg", "accel_map": "ma"}


@dataclass
class _BatchInputs:
    """What every stage is built from: names, device, the knot grid, the (downsampled) IMU samples, the visual
    correspondences, the noise sigmas per residual group, the bias interpolation, segments and held values."""

    rig: RigData
    cameras: dict
    cfg: CameraImuConfig
    ref: str
    imu_names: list
    cam_names: list
    device: object
    dtype: torch.dtype
    grid: tuple  # (t0_ns, dt_ns, order) of the spline pair
    imu_data: dict  # {imu: (t (N,) int64 ns, gyro (N, 3), accel (N, 3))}
    obs: dict  # {camera: calib.correspondences.VisualCorrespondences}
    sig: dict  # {group: sigma}: "gyro <imu>" rad/s, "accel <imu>" m/s^2, "reprojection <camera>" px
    eff_counts: dict  # {group: independent observations} of correlated (asynchronous) groups
    timeline: object  # calib.segments timeline or None
    seg_t: object  # segment bounds for the gap bridges or None
    bias_w: dict  # {imu: (N, K) bias interpolation} of time-varying biases
    bias_dt: dict  # {imu: bias knot spacing s}
    held: set  # {(sensor, field)} held at their value in every stage (gauge freedoms, priors)
    hold_gravity: bool

    def on(self, x) -> Tensor:
        """numpy / CPU values onto the problem's device and dtype."""
        return torch.as_tensor(x, dtype=self.dtype, device=self.device)


def _imu_only_held(ref: str) -> set:
    """What a batch without cameras holds at its initial value besides gravity (the position spline absorbs any
    common acceleration): the reference IMU's biases and scale maps (absorbed by the splines); the other IMUs'
    biases and maps are then estimated relative to the reference's."""
    return {(ref, f) for f in ("bg", "ba", "mg", "ma", "Rga")}


def _apply_reference_priors(priors, state: BatchState, ref: str, sensors: set, dtype, device=None) -> set:
    """Priors relative to the reference IMU set the first sensor's parameter and fix it; returns the
    {(sensor, field)} they fix."""
    check_priors(priors, sensors, ref)
    fixed = set()
    for p in priors:
        if p.second == ref:
            key = (p.first, _PRIOR_FIELD[p.kind])
            setattr(state.sensor(p.first), key[1], torch.as_tensor(p.value, dtype=dtype, device=device))
            fixed.add(key)
    return fixed


def _prior_costs(priors, V: BatchState, ref: str) -> list:
    """eKalibr's soft PR / PP / PT factors (weight 1e4) for priors between two non-reference sensors."""
    out = []
    w = pri.PRIOR_WEIGHT
    dev = V.so3.init.device
    for p in priors:
        if p.second == ref:
            continue
        a, b = V.sensor(p.first), V.sensor(p.second)
        name = f"prior {p.kind} {p.first}->{p.second}"
        if p.kind == "rotation":
            fn = partial(pri.rotation_prior_residual, prior=torch.as_tensor(p.value, dtype=torch.float64, device=dev), w=w)
            out.append(AutoDiffCost(fn, [a.R, b.R], name=name))
        elif p.kind == "position":
            fn = partial(pri.position_prior_residual, prior=torch.as_tensor(p.value, dtype=torch.float64, device=dev), w=w)
            out.append(AutoDiffCost(fn, [b.R, a.p, b.p], name=name))
        else:
            fn = partial(pri.time_prior_residual, prior=torch.tensor(float(p.value), dtype=torch.float64, device=dev), w=w)
            out.append(AutoDiffCost(fn, [a.dt, b.dt], name=name))
    return out


def _camera_position_samples(est_poses, R_br_c, p_br_c):
    """p_w_br at tau = t_c + dt from the board poses: p_w_br = p_w_c - R_w_c R_br_c^T p_br_c."""
    t = est_poses.t_ns
    p = est_poses.p_w_c - (est_poses.R_w_c @ (R_br_c.T @ p_br_c))
    return t, p


def noise_factors(stats, sigmas, tolerance: float = NOISE_FACTOR_TOLERANCE, counts: dict | None = None,
                  lower: bool = False, scale: dict | None = None) -> dict:
    """{group: factor} by which each noise sigma should be multiplied so that its residuals are 1 sigma RMS,
    from the robust (loss-weighted) chi^2 per degree of freedom; {} when every factor is within
    ``tolerance`` of 1. Factors are clipped to ``NOISE_FACTOR_CLIP`` (a wild factor means divergence, reported
    apart). ``counts``: {group: number of independent observations} where it differs from the residual count
    (correlated asynchronous samples, ``calib.correspondences``).

    ``lower`` False (the default): a sigma is never brought below its configured value, ``scale[group]`` being
    the product of the factors already applied (1 when None): small residuals do not prove accurate
    detections when the trajectory absorbs their errors (docs/pipeline.md, "Noise re-estimation")."""
    out = {}
    scale = scale or {}
    for name in sigmas:
        st = stats.get(name)
        if st is None or st.count * st.dim < MIN_NOISE_RESIDUALS:
            continue
        f = (2.0 * st.cost / ((counts or {}).get(name, st.count) * st.dim)) ** 0.5
        if not lower:
            f = max(f, 1.0 / scale.get(name, 1.0))
        if np.isfinite(f) and f > 0:
            out[name] = float(np.clip(f, *NOISE_FACTOR_CLIP))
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
        elif s.final_cost > s.initial_cost * (1 + COST_RISE_TOLERANCE):
            out.append(f"{label} ended above its initial cost ({s.initial_cost:.6g} -> {s.final_cost:.6g})")
    for name, st in stats.items():
        if name not in sigmas:
            continue
        f = noise_scale.get(name, 1.0)
        rms = st.rms * f
        if rms > MAX_NORMALISED_RMS:
            out.append(f"{name}: residual RMS {rms:.3g} sigma (> {MAX_NORMALISED_RMS:g}): the solve diverged or the "
                       f"noise setting of this sensor is far too small; do not trust the result")
        elif f > NOISE_FACTOR_WARN or f < 1.0 / NOISE_FACTOR_WARN:
            hint = ""
            if name.startswith("gyro") and f > NOISE_FACTOR_WARN:
                # a smooth spline through fast motion leaves a misfit that looks like gyro noise
                hint = ("; or the spline knots are too far apart for this motion (stages.batch.knot_dt_s=auto "
                        "chooses them from the gyro misfit)")
            out.append(f"{name}: the configured noise is off by a factor {f:.3g} (re-estimated from "
                       f"the residuals); check this sensor's noise settings{hint}")
    return out


def _covariance(sol, cfg: CameraImuConfig):
    """The BatchCovariance of the solution with the configured method."""
    return batch_covariance(sol, cfg.covariance, cfg.covariance_bin_s, cfg.covariance_bandwidth_s)


def _weak_maps(sol, cfg: CameraImuConfig) -> tuple[dict, object]:
    """({"gyro_map <imu>" / "accel_map <imu>": reason} of the free IMU maps the solution does not determine,
    the BatchCovariance it was judged by, or None when the Hessian is singular)."""
    try:
        bc = _covariance(sol, cfg)
    except COVARIANCE_ERRORS:  # a singular Hessian: reported by the final covariance, not here
        return {}, None
    return weak_imu_maps(bc.reported.matrix, covariance_blocks(bc.reported), cfg.observability), bc


# --------------------------------------------------------------------------------------- batch stages
def _batch_inputs(rig: RigData, cameras: dict, init: InitialState, cfg: CameraImuConfig, device, dtype,
                  say) -> tuple[_BatchInputs, Tensor]:
    """The inputs of every stage and the initial position knots (n, 3) (pipeline §5.9: camera-derived positions
    and the reference accelerometer, rotation fixed)."""
    est, res0 = init.estimate, init.result
    ref = rig.reference_imu
    imu_names = [ref] + sorted(n for n in rig.imus if n != ref)
    cam_names = sorted(rig.detections)
    dev = resolve_device(device, "batch_optimize: device")
    so3_spline = est.spline.to(dev)
    grid = (so3_spline.t0_ns, so3_spline.dt_ns, so3_spline.order)
    sig, data = {}, {}
    for n in imu_names:
        imu = rig.imus[n]
        step = max(1, int(imu.rate_hz // cfg.imu_rate_hz))
        t, g, a = imu.to_torch(dtype)
        sl = slice(None, None, step)
        data[n] = (t[sl].to(dev), g[sl].to(dev), a[sl].to(dev))
        sig[f"gyro {n}"] = imu.gyro_noise_density * imu.rate_hz ** 0.5
        sig[f"accel {n}"] = imu.accel_noise_density * imu.rate_hz ** 0.5
    obs = {c: visual_correspondences(rig.detections[c], cfg.correspondences, cfg.async_step_s, dtype)
           for c in cam_names}
    # board-tracking gaps (eKalibr §5.7): observations and IMU factors only inside the segments
    timeline, seg_t = segment_batch_inputs(rig.detections, res0.extrinsics, data, obs, cfg.segment_max_gap_s,
                                           cfg.segment_min_length_s)
    if seg_t is not None:
        say(f"batch: {len(timeline.segments)} segments of board tracking, gaps "
            + ", ".join(f"{n:.2f} s at {a:.2f} s" for a, n in timeline.gaps) + "; IMU factors inside the segments only")
    bias_w, bias_dt = _bias_knots(rig, data, imu_names, cfg, dtype, say)
    for c in cam_names:
        sig[f"reprojection {c}"] = cfg.camera_sigma_px
    # no camera (calib.multi_imu): gravity and the reference IMU's biases/maps are gauge freedoms of the splines
    held = _imu_only_held(ref) if not cam_names else set()
    inp = _BatchInputs(rig, cameras, cfg, ref, imu_names, cam_names, dev, dtype, grid, data, obs, sig,
                       {f"reprojection {c}": o.effective_count for c, o in obs.items() if o.samples_per_circle != 1.0},
                       timeline, seg_t, bias_w, bias_dt, held, not cam_names)
    return inp, _init_position_knots(inp, init, so3_spline, say)


def _init_position_knots(inp: _BatchInputs, init: InitialState, so3_spline, say) -> Tensor:
    """Position knots (n, 3) fitted to the camera-derived positions p_w_br(t_c + dt) and the reference IMU's
    accelerometer with the rotation spline fixed (pipeline §5.9)."""
    est, res0 = init.estimate, init.result
    t0_ns, dt_ns, order = inp.grid
    so3_fixed = SO3Knots.from_spline(so3_spline, fixed=True)
    pos0 = RnKnots(torch.zeros(so3_spline.num_knots, 3, dtype=inp.dtype, device=inp.device), t0_ns, dt_ns, order,
                   name="pos_knots")
    costs = []
    for c in inp.cam_names:
        ex = res0.extrinsics[c]
        poses = est.poses.get(c) if est.poses else None
        if poses is None:
            poses = board_poses(inp.rig.detections[c], inp.cameras[c])
        pdev = poses.p_w_c.device  # the board poses come from OpenCV (CPU): combine there, then move
        t_c, p_c = _camera_position_samples(poses, torch.as_tensor(ex.R_br_sensor, device=pdev),
                                            torch.as_tensor(ex.p_br_sensor, device=pdev))
        costs.append(PositionCost(torch.as_tensor(t_c).to(inp.device) + int(round(ex.dt_sensor_to_br * 1e9)), inp.on(p_c),
                                  pos0, weight=POSITION_INIT_WEIGHT, name=f"position {c}"))
    if inp.seg_t is not None:
        costs += gap_bridges([pos0], inp.seg_t)
    ref = inp.ref
    t_r, _, a_r = inp.imu_data[ref]
    costs.append(AccelCost(t_r, a_r - inp.on(res0.imus[ref].accel_bias), so3_fixed, pos0, inp.on(res0.gravity_w),
                           weight=1.0 / inp.sig[f"accel {ref}"], name="accel init"))
    costs.append(KnotRegularization(pos0, POSITION_INIT_REGULARIZATION))
    sol = solve(Problem(costs), config=SolverConfig(**POSITION_INIT_SOLVER))
    say(f"batch: position spline initialised ({sol.summary.brief()})")
    return sol[pos0]


def _bias_knots(rig: RigData, data: dict, imu_names: list, cfg: CameraImuConfig, dtype, say) -> tuple[dict, dict]:
    """Time-varying biases: ({imu: (N, K) interpolation of its K bias knots}, {imu: knot spacing s}) for the IMUs
    with ``cfg.bias_knot_dt_s`` > 0 and random-walk densities; the others keep a constant bias (K = 1, eKalibr)."""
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
    return bias_w, bias_dt


def _initial_state(inp: _BatchInputs, res0: CalibrationResult, so3_knots: Tensor, pos_knots: Tensor) -> BatchState:
    """The values the first stage starts from (the init's parameters, constant biases repeated per bias knot)."""
    on = inp.on
    imus, cams = {}, {}
    for n in inp.imu_names:
        e, ic = res0.extrinsics[n], res0.imus[n]
        nk = inp.bias_w[n].shape[1] if n in inp.bias_w else 1
        imus[n] = ImuBlock(on(e.R_br_sensor), on(e.p_br_sensor), on(float(e.dt_sensor_to_br)), on(ic.gyro_bias).repeat(nk),
                           on(ic.accel_bias).repeat(nk), on(ic.gyro_map), on(ic.accel_map), on(ic.R_g_a))
    for c in inp.cam_names:
        e = res0.extrinsics[c]
        cams[c] = CameraBlock(on(e.R_br_sensor), on(e.p_br_sensor), on(float(e.dt_sensor_to_br)))
    return BatchState(so3_knots.detach().to(inp.dtype), pos_knots.detach(), on(res0.gravity_w), imus, cams)


def _stage_variables(inp: _BatchInputs, cur: BatchState, stage: int, frozen_maps: dict) -> BatchState:
    """The optim variables of one stage, initialised at ``cur``: stage 0 frees the splines, gravity and the
    cameras; 1 also the IMU extrinsics, offsets and biases; 2 also the IMU maps (and R_g_a when configured)."""
    cfg, pad = inp.cfg, inp.cfg.time_offset_padding_s
    t0_ns, dt_ns, order = inp.grid
    imu_free, map_free = stage >= 1, stage >= 2
    imus, cams = {}, {}
    for n in inp.imu_names:
        v, fix = cur.imus[n], n == inp.ref or not imu_free
        imus[n] = ImuBlock(
            SO3Var(v.R, fixed=fix, name=f"R_br_bi {n}"), VectorVar(v.p, fixed=fix, name=f"p_br_bi {n}"),
            TimeOffsetVar(v.dt, fixed=fix or not cfg.optimize_time_offsets, padding=pad, name=f"dt_bi_to_br {n}"),
            VectorVar(v.bg, fixed=not imu_free, name=f"gyro_bias {n}"),
            VectorVar(v.ba, fixed=not imu_free, name=f"accel_bias {n}"),
            VectorVar(v.mg, fixed=not map_free or f"gyro_map {n}" in frozen_maps, name=f"gyro_map {n}"),
            VectorVar(v.ma, fixed=not map_free or f"accel_map {n}" in frozen_maps, name=f"accel_map {n}"),
            SO3Var(v.Rga, fixed=not (map_free and cfg.estimate_gyro_rotation), name=f"R_g_a {n}"))
    for c in inp.cam_names:
        v = cur.cameras[c]
        cams[c] = CameraBlock(SO3Var(v.R, name=f"R_br_cj {c}"), VectorVar(v.p, name=f"p_br_cj {c}"),
                              TimeOffsetVar(v.dt, fixed=not cfg.optimize_time_offsets, padding=pad,
                                            name=f"dt_cj_to_br {c}"))
    V = BatchState(SO3Knots(cur.so3, t0_ns, dt_ns, order, name="so3_knots"),
                   RnKnots(cur.pos, t0_ns, dt_ns, order, name="pos_knots"),
                   S2Var(cur.gravity, fixed=inp.hold_gravity, name="gravity"), imus, cams)
    for sensor, f in inp.held:
        getattr(V.sensor(sensor), f).fixed = True
    return V


def _bias_walk_density(inp: _BatchInputs, n: str, kind: str) -> float | None:
    """Random-walk density of the ``kind`` ("gyro" / "accel") bias knots of IMU ``n`` as the batch estimates
    them (rad/s^2/sqrt(Hz) or m/s^3/sqrt(Hz)), or None when that bias is held (no walk factor).

    With a camera every IMU's bias is its own, so its own density q_n. Without one (calib.multi_imu) the splines
    absorb the reference IMU's bias, which is held, and the other IMUs' biases are estimated relative to it:
    b_n - R_bn_br b_ref (gyro; the accelerometer's likewise), the difference of two independent random walks, whose
    density is sqrt(q_n^2 + q_ref^2) (a rotation keeps an isotropic density).
    """
    fld = "bg" if kind == "gyro" else "ba"
    if (n, fld) in inp.held:
        return None
    q = float(getattr(inp.rig.imus[n], f"{kind}_random_walk"))
    if (inp.ref, fld) in inp.held and n != inp.ref:
        q = math.hypot(q, float(getattr(inp.rig.imus[inp.ref], f"{kind}_random_walk")))
    return q


def _stage_costs(inp: _BatchInputs, V: BatchState, stage: int) -> tuple[list, dict]:
    """(costs, {cost: noise group}) of one stage: gyro and accelerometer factors per IMU (+ bias random walks),
    reprojection per camera, priors, knot regularisation and the segments' gap bridges."""
    cfg, sig, dev = inp.cfg, inp.sig, inp.device
    costs, groups = [], {}
    for n in inp.imu_names:
        t, g, a = inp.imu_data[n]
        bw, b = inp.bias_w.get(n), V.imus[n]
        gyro = GyroCost(t, g, V.so3, 1.0 / sig[f"gyro {n}"], b.bg, b.mg, b.Rga, b.R, b.dt, bias_weights=bw,
                        name=f"gyro {n}")
        accel = AccelCost(t, a, V.so3, V.pos, V.gravity, 1.0 / sig[f"accel {n}"], b.ba, b.ma, b.R, b.p, b.dt,
                          bias_weights=bw, name=f"accel {n}")
        costs += [gyro, accel]
        groups[gyro], groups[accel] = f"gyro {n}", f"accel {n}"
        if bw is not None and stage >= 1:
            for f, var in (("gyro", b.bg), ("accel", b.ba)):
                q = _bias_walk_density(inp, n, f)
                if q is not None:
                    costs.append(BiasRandomWalk(var, q, inp.bias_dt[n], name=f"{f} bias walk {n}"))
    for c in inp.cam_names:
        o, b = inp.obs[c], V.cameras[c]
        wsc = o.weight_scale.to(dev) if torch.is_tensor(o.weight_scale) else o.weight_scale
        cost = VisualProjectionCost(o.t_ns.to(dev), o.uv.to(dev), o.points_w.to(dev), V.so3, V.pos,
                                    projector(inp.cameras[c]), b.R, b.p, b.dt,
                                    weight=wsc / sig[f"reprojection {c}"], loss=HuberLoss(cfg.huber_px),
                                    name=f"reprojection {c}")
        if cost.num_residuals == 0:  # its extrinsic and time offset would be solved from nothing
            raise UnobservableError(
                f"batch: camera {c!r} has no board observation inside the spline's time range "
                f"[{V.so3.t_min_s:.3f}, {V.so3.t_max_s:.3f}) s (of the recording's segments); its "
                f"extrinsic and time offset are unobservable: drop the camera or record it seeing the board",
                {"camera": c, "num_observations": int(o.t_ns.shape[0])})
        costs.append(cost)
        groups[cost] = f"reprojection {c}"
    costs += _prior_costs(cfg.priors, V, inp.ref)
    costs.append(KnotRegularization(V.so3, cfg.knot_regularization, name="so3 regularisation"))
    costs.append(KnotRegularization(V.pos, cfg.knot_regularization, name="pos regularisation"))
    if inp.seg_t is not None:
        costs += gap_bridges([V.so3, V.pos], inp.seg_t)
    return costs, groups


def _solve_stage(inp: _BatchInputs, V: BatchState, stage: int, say, progress) -> tuple:
    """(solution, {cost: noise group}) of one stage."""
    costs, groups = _stage_costs(inp, V, stage)
    max_it = inp.cfg.max_iterations
    t_stage = time.perf_counter()

    def tick(it, cost, accepted, sec):
        say(f"  stage {stage} iteration {it}/{max_it}: cost {cost:.6g} "
            f"({'accepted' if accepted else 'rejected'}, {sec:.2f} s; {time.perf_counter() - t_stage:.0f} s in stage)")

    sol = solve(Problem(costs), config=SolverConfig(max_iterations=max_it, callback=tick if progress else None))
    say(f"batch stage {stage}: {sol.summary.brief()}")
    return sol, groups


def _solution_state(sol, V: BatchState) -> BatchState:
    """The values of every variable of ``V`` at the solution."""
    def block(b):
        return type(b)(**{f.name: sol[getattr(b, f.name)] for f in fields(b)})

    return BatchState(sol[V.so3], sol[V.pos], sol[V.gravity], {n: block(b) for n, b in V.imus.items()},
                      {c: block(b) for c, b in V.cameras.items()})


@dataclass
class _StageRun:
    """The last stage's solve and what the schedule of stages did."""

    sol: object
    V: BatchState
    groups: dict
    cur: BatchState
    summaries: list
    schedule: list
    rounds: int
    noise_scale: dict
    frozen_maps: dict
    bcov: object  # the covariance the IMU maps were judged by (reused when nothing changed since), or None
    residuals: dict | None  # {cost: residual} at ``sol`` when already evaluated


def _run_stages(inp: _BatchInputs, cur: BatchState, res0: CalibrationResult, say, progress) -> _StageRun:
    """The cumulative stages, each started from the previous one's values; after the last stage the noise is
    re-estimated (``cfg.noise_reestimation_rounds``) and weakly observed IMU maps are frozen at their prior, each
    followed by the last stage again."""
    cfg, sig = inp.cfg, inp.sig
    noise_scale = {k: 1.0 for k in sig}  # cumulative re-estimation factors of each group's sigma
    summaries, frozen_maps = [], {}
    schedule = list(range(max(1, min(MAX_BATCH_STAGES, cfg.batch_stages))))
    rounds, i_sched, maps_checked, bcov = 0, 0, False, None
    sol = V = groups = None
    while i_sched < len(schedule):
        residuals = None  # of this stage's solution, when evaluated
        stage = schedule[i_sched]
        i_sched += 1
        V = _stage_variables(inp, cur, stage, frozen_maps)
        sol, groups = _solve_stage(inp, V, stage, say, progress)
        summaries.append(sol.summary)
        cur = _solution_state(sol, V)
        last = i_sched == len(schedule)
        if last and rounds < cfg.noise_reestimation_rounds:
            residuals = solution_residuals(sol)
            factors = noise_factors(group_statistics(sol, groups, residuals), sig, counts=inp.eff_counts,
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
        if i_sched == len(schedule) and stage >= 2 and not maps_checked:
            # weakly observed IMU scale/misalignment maps absorb rotation: freeze them at their prior
            maps_checked = True
            weak, bcov = _weak_maps(sol, cfg)
            if weak:
                bcov = None
                frozen_maps.update(weak)
                for k in weak:
                    kind, n = k.split(" ", 1)
                    setattr(cur.imus[n], _MAP_FIELD[kind], inp.on(getattr(res0.imus[n], kind)))
                schedule.append(stage)
                say("batch: IMU maps frozen at their prior (weakly observed; rotate and accelerate the rig "
                    "about all axes to calibrate them): " + ", ".join(f"{k} ({r})" for k, r in weak.items())
                    + f"; stage {stage} again")
    return _StageRun(sol, V, groups, cur, summaries, schedule, rounds, noise_scale, frozen_maps, bcov, residuals)


def _batch_result(inp: _BatchInputs, run: _StageRun, res0: CalibrationResult, bcov, bias_info,
                  say) -> tuple[CalibrationResult, dict]:
    """The CalibrationResult of the last stage (values, std devs, residual statistics, diagnostics) and the
    residual series per group (physical units)."""
    rig, cur, V, sig = inp.rig, run.cur, run.V, inp.sig
    cov = None if bcov is None else bcov.reported
    residuals = run.residuals if run.residuals is not None else solution_residuals(run.sol)
    stats = group_statistics(run.sol, run.groups, residuals)
    warnings = _health_warnings(run.summaries, stats, sig, run.noise_scale, run.schedule)
    for w in warnings:
        say(f"batch: WARNING: {w}")
    ex, imus_out, cams_out = {}, {}, {}
    for n in inp.imu_names:
        b, v = cur.imus[n], V.imus[n]
        ex[n] = Extrinsic(to_numpy(b.R), to_numpy(b.p), float(b.dt), *extrinsic_stddev(cov, v.R, v.p, v.dt))
        r = rig.imus[n]
        # a time-varying bias is reported by its time average (the knots are in the diagnostics)
        imus_out[n] = ImuCalibration(to_numpy(b.bg).reshape(-1, 3).mean(0), to_numpy(b.ba).reshape(-1, 3).mean(0),
                                     to_numpy(b.mg), to_numpy(b.ma), to_numpy(b.Rga), r.gyro_noise_density,
                                     r.accel_noise_density, r.gyro_random_walk, r.accel_random_walk, r.rate_hz)
    for c in inp.cam_names:
        b, v = cur.cameras[c], V.cameras[c]
        ex[c] = Extrinsic(to_numpy(b.R), to_numpy(b.p), float(b.dt), *extrinsic_stddev(cov, v.R, v.p, v.dt))
        cams_out[c] = camera_calibration(inp.cameras[c])
    diag = dict(res0.diagnostics)
    diag["batch"] = [{"stage": run.schedule[k], "termination": s.termination, "iterations": s.iterations,
                      "initial_cost": round(s.initial_cost, 3), "final_cost": round(s.final_cost, 3),
                      "seconds": round(s.total_time, 3)} for k, s in enumerate(run.summaries)]
    if warnings:
        diag["warnings"] = warnings
    if bias_info is not None:
        diag["circle_centre_correction"] = bias_info
    if run.rounds:
        diag["noise_scale"] = {k: round(v, 4) for k, v in run.noise_scale.items()}
    if cov is not None and V.gravity in cov.offsets:
        # the S2 tangent (x <- Exp(B d) x) is a rotation angle in rad: std of the direction, deg
        diag["gravity_std_deg"] = (to_numpy(cov.stddev(V.gravity)) * DEG).round(5).tolist()
    if bcov is not None:
        diag["covariance"] = bcov.as_dict()
    if cov is not None:
        diag["limits"] = [lim.as_dict() for lim in parameter_limits(cov.matrix, covariance_blocks(cov))]
        verdicts = batch_verdicts(cov, res0, inp.cfg.observability)
        for line in format_verdicts(verdicts):
            say(f"batch: {line}")
        if verdicts:
            diag["unobservable"] = verdicts
    if run.frozen_maps:
        diag["frozen_imu_maps"] = run.frozen_maps
    if inp.timeline is not None:
        diag["timeline"] = inp.timeline.as_dict()
    diag["excitation"] = {n: imu_excitation(rig.imus[n].t_ns, rig.imus[n].gyro, rig.imus[n].accel)
                          for n in inp.imu_names}
    if inp.bias_w:
        diag["bias_knots"] = {n: {"knot_dt_s": round(inp.bias_dt[n], 6),
                                  "gyro_bias": to_numpy(cur.imus[n].bg).reshape(-1, 3).round(7).tolist(),
                                  "accel_bias": to_numpy(cur.imus[n].ba).reshape(-1, 3).round(6).tolist()}
                              for n in inp.bias_w}
    result = CalibrationResult(inp.ref, ex, cams_out, imus_out, to_numpy(cur.gravity),
                               residual_summary(stats, sig, run.noise_scale, inp.eff_counts), diag)
    return result, group_residuals(run.sol, run.groups, sig, residuals)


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
    cfg = cfg or CameraImuConfig()
    _check_covariance(cfg)
    if dtype != torch.float64:  # measured: float32 fails inside the solver (float64 stamps and PnP inputs)
        raise ConfigError(f"batch_optimize: dtype {dtype} is not supported; the batch runs in float64 only "
                          "(dtype=float64, the default)")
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
    inp, pos_knots = _batch_inputs(rig, cameras, init, cfg, device, dtype, say)
    cur = _initial_state(inp, res0, est.spline.to(inp.device).knot_quaternions(), pos_knots)
    fixed_by_prior = _apply_reference_priors(cfg.priors, cur, inp.ref, set(inp.imu_names) | set(inp.cam_names),
                                             dtype, inp.device)
    if fixed_by_prior:
        say(f"batch: held fixed by priors relative to {inp.ref}: {sorted(f'{f} {n}' for n, f in fixed_by_prior)}")
    inp.held |= fixed_by_prior
    run = _run_stages(inp, cur, res0, say, progress)
    # uncertainty and statistics of the last stage
    bcov = None
    try:
        bcov = run.bcov or _covariance(run.sol, cfg)
        say("batch: " + bcov.summary())
    except COVARIANCE_ERRORS as exc:  # reported, not fatal: the estimate itself is still valid
        say(f"batch: covariance not available ({exc})")
    result, residuals = _batch_result(inp, run, res0, bcov, bias_info, say)
    t0_ns, dt_ns, order = inp.grid
    extras = {"so3_spline": SO3Knots.to_spline(run.V.so3, run.cur.so3),
              "pos_spline": RnSpline(run.cur.pos, t0_ns, dt_ns, order),
              "residuals": residuals, "sigmas": {k: v for k, v in inp.sig.items() if k in residuals},
              "solution": run.sol, "covariance": bcov}
    return BatchOutput(result, extras, run.summaries)
