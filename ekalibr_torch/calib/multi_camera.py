"""Multi-camera spatiotemporal calibration without an IMU (eKalibr-Stereo, pipeline.md §5B).

    out = calibrate_multi_camera(rig, cameras, MultiCameraConfig())
    out.reference                       # the reference camera cr (frame br := cr, its clock is the spline clock)
    out.extrinsics["cam_right"]         # R_cr_cj, p_cr_cj, dt_cj_to_cr (t_cr = t_cj + dt) with 1-sigma std devs
    out.T_s1_s2(out.reference, "cam_right")   # T_cr_cj (4, 4)

Steps (each one a function below):

1. checks: >= 2 cameras with detections and intrinsics, one ASYMMETRIC circle grid shared by all of them
   (a symmetric grid's point order is ambiguous under a 180 deg rotation, so two cameras could disagree on
   the board frame w);
2. PnP board poses T_w_cj per camera (``align.board_poses``) and each camera's continuous segments
   (neighbour gap 0.1 s, length > 1.0 s); the reference camera is the one whose segments cover the longest
   total duration (or ``config.reference_camera``);
3. splines R_w_cr(t), p_w_cr(t) from the reference camera's poses: a rough fit (knots 0.2 s, pose weight 10,
   knot regularisation 1e-3), then a fine one (knots 0.05 s) fitted to the rough splines sampled every 10 ms;
4. per other camera, (R_cr_cj, p_cr_cj, dt_cj_to_cr) from the SE(3) hand-eye residual on pose pairs (i, i+5)
   of one segment with the splines fixed (starting from the absolute board-pose alignment at dt = 0);
5. the splines refitted (rough + fine) to every camera's poses mapped into cr with the current extrinsics;
6. one bundle adjustment: continuous-time reprojection of every camera (reference fixed) + knot
   regularisation, optimising both splines and every other camera's R/p/dt; covariance of the extrinsics.

eKalibr keeps one spline pair per continuous segment. Here one spline pair (the solver holds one knot grid)
covers the reference camera's segments, from its first to its last one; only observations inside a segment of
their camera are used. Knots that (almost) no observation touches -- inside a gap between segments, or at a
gap's edge -- are tied to their neighbours by a knot-difference chain (``_GapBridge``) besides eKalibr's knot
regularisation, which alone would leave the batch ill-conditioned. Gaps are reported in ``diagnostics``.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from ekalibr_torch._device import to_numpy
from ekalibr_torch.align import board_poses
from ekalibr_torch.calib._batch_common import (COVARIANCE_ERRORS, CameraBlock, camera_calibration,
                                               extrinsic_stddev, group_residuals, group_statistics,
                                               residual_summary, solution_residuals)
from ekalibr_torch.data.result import CalibrationResult, Extrinsic
from ekalibr_torch.data import RigData
from ekalibr_torch.data.board import BoardType, CalibrationBoard
from ekalibr_torch.errors import ConfigError, UnobservableError
from ekalibr_torch.lie import (matrix_to_quat, quat_conjugate, quat_log, quat_multiply, so3_exp, so3_log,
                               so3_right_jacobian_inv)
from ekalibr_torch.optim import (Cost, HuberLoss, KnotRegularization, Linearization, PositionCost, Problem, RnKnots,
                                 SO3Cost, SO3Knots, SO3Var, SolverConfig, TimeOffsetVar, VectorVar,
                                 VisualProjectionCost, estimate_covariance, solve)
from ekalibr_torch.sensors.models import projector
from ekalibr_torch.spline import RnSpline, SO3Spline

Tensor = torch.Tensor
_NS = 1_000_000_000

__all__ = ["MultiCameraConfig", "MultiCameraResult", "calibrate_multi_camera", "choose_reference_camera",
           "continuous_segments", "fit_pose_splines", "handeye_se3", "infer_board_type", "merge_segments",
           "relative_to"]


# ------------------------------------------------------------------------------------------------ config
@dataclass
class MultiCameraConfig:
    """Settings of :func:`calibrate_multi_camera` (defaults = eKalibr-Stereo's, pipeline.md §5B).

    Attributes:
        reference_camera: name of the reference camera cr, or None to pick the one whose continuous segments
            cover the longest total duration.
        board_type: "asymmetric_grid" / "symmetric_grid" / "chessboard" of the board behind the detections,
            or None to infer it from the board points. Anything but an asymmetric grid is refused.
        segment_max_gap_s: neighbouring board poses further apart than this (seconds) split a segment
            (eKalibr SEG_NEIGHBOR = 5 x decay = 0.1 s).
        segment_min_length_s: a segment must be longer than this, seconds (SEG_LENGTH = 50 x decay = 1.0 s).
        rough_knot_dt_s, knot_dt_s: knot spacing of the rough and the fine (batch) splines, seconds.
        fine_sample_dt_s: the fine splines are fitted to the rough ones sampled every this many seconds.
        pose_fit_weight: weight of the pose constraints of the rough fit (eKalibr 10).
        fine_fit_weight: weight of the rough-spline samples in the fine fit (eKalibr 1).
        knot_regularization: weight of the L2 knot regularisation of every fit and the batch (eKalibr 1e-3).
        handeye_pair_step: hand-eye pose pairs (i, i + step) (eKalibr 5).
        handeye_iterations: Levenberg-Marquardt iterations of the hand-eye solve.
        min_handeye_pairs: fewer pose pairs of a camera inside the reference segments raise UnobservableError.
        camera_sigma_px: reprojection noise, pixels (eKalibr: 1 / 1.25 = 0.8 px); weights are 1 / sigma.
        huber_px: Huber threshold on the whitened reprojection residual (eKalibr Huber(3.0)).
        max_iterations: trust-region iterations of the bundle adjustment.
        optimize_time_offsets: eKalibr OptTemporalParams (False holds every dt_cj_to_cr at 0, in the hand-eye
            solve and in the batch).
        time_offset_padding_s: box bound of every time offset around its starting value (eKalibr 0.1 s), in the
            hand-eye solve and in the batch.
        bundle_adjustment: False stops after step 5 (the initial estimate).
        covariance_from_residuals: scale the covariance by the a-posteriori residual variance 2 cost / (m - n)
            (True: std devs that do not depend on ``camera_sigma_px`` being right; False: the Cramer-Rao bound
            for the configured sigma, as the camera-IMU batch).
        min_pnp_points: board observations with fewer points get no PnP pose.
        gap_bridge_weight: weight (per rad / m of knot difference) of the chain that ties the knots inside gaps
            between segments to their neighbours (not in eKalibr, which keeps one spline per segment; see
            ``_GapBridge``); 0 leaves them to the knot regularisation alone.
    """

    reference_camera: str | None = None
    board_type: str | None = None
    segment_max_gap_s: float = 0.1
    segment_min_length_s: float = 1.0
    rough_knot_dt_s: float = 0.2
    knot_dt_s: float = 0.05
    fine_sample_dt_s: float = 0.01
    pose_fit_weight: float = 10.0
    fine_fit_weight: float = 1.0
    knot_regularization: float = 1e-3
    handeye_pair_step: int = 5
    handeye_iterations: int = 30
    min_handeye_pairs: int = 15
    camera_sigma_px: float = 0.8
    huber_px: float = 3.0
    max_iterations: int = 50
    optimize_time_offsets: bool = True
    time_offset_padding_s: float = 0.1
    bundle_adjustment: bool = True
    covariance_from_residuals: bool = True
    min_pnp_points: int = 8
    gap_bridge_weight: float = 1.0

    def __post_init__(self) -> None:
        for f in ("segment_max_gap_s", "segment_min_length_s", "rough_knot_dt_s", "knot_dt_s", "fine_sample_dt_s",
                  "pose_fit_weight", "fine_fit_weight", "camera_sigma_px", "huber_px", "time_offset_padding_s"):
            v = float(getattr(self, f))
            if not (np.isfinite(v) and v > 0):
                raise ConfigError(f"MultiCameraConfig.{f}: must be a finite number > 0, got {getattr(self, f)!r}")
        for f in ("knot_regularization", "gap_bridge_weight"):
            v = float(getattr(self, f))
            if not (np.isfinite(v) and v >= 0):
                raise ConfigError(f"MultiCameraConfig.{f}: must be a finite number >= 0, got {getattr(self, f)!r}")
        for f in ("handeye_pair_step", "handeye_iterations", "min_handeye_pairs", "max_iterations", "min_pnp_points"):
            if int(getattr(self, f)) < 1:
                raise ConfigError(f"MultiCameraConfig.{f}: must be an integer >= 1, got {getattr(self, f)!r}")
        if self.board_type is not None:
            try:
                BoardType(self.board_type)
            except ValueError:
                raise ConfigError(f"MultiCameraConfig.board_type: unknown board type {self.board_type!r}; expected "
                                  f"one of {[b.value for b in BoardType]} or None (infer)") from None

    @classmethod
    def from_mapping(cls, stages) -> "MultiCameraConfig":
        """From the Hydra ``stages`` group: the ``multi_camera`` section, falling back to ``batch`` for the shared
        settings (huber_px, max_iterations, time offsets, camera_sigma_px)."""
        mc = dict(stages.get("multi_camera", {}) or {})
        batch = stages.get("batch", {}) or {}
        known = {f for f in cls.__dataclass_fields__}
        unknown = sorted(k for k in mc if k not in known)
        if unknown:
            raise ConfigError(f"stages.multi_camera: unknown key(s) {unknown}; known keys are {sorted(known)}")
        for k in ("huber_px", "max_iterations", "optimize_time_offsets", "time_offset_padding_s", "camera_sigma_px"):
            if k not in mc and batch.get(k) is not None:
                mc[k] = batch.get(k)
        mc = {k: v for k, v in mc.items() if v is not None}
        return cls(**mc)


# ------------------------------------------------------------------------------------------------ result
@dataclass
class MultiCameraResult(CalibrationResult):
    """A CalibrationResult (reference = the reference camera cr) plus what the procedure produced on the way.

    ``extrinsics[c]`` holds R_cr_cj (3, 3), p_cr_cj (3,) m, dt_cj_to_cr s and their 1-sigma std devs (rotation
    as a right-perturbation tangent in deg, translation in mm, offset in ms); the reference has identity / 0.

    Attributes (beyond CalibrationResult):
        initial: the estimate before the bundle adjustment (after the hand-eye and the spline refit).
        extras: "so3_spline" (SO3Spline of R_w_cr on the cr clock), "pos_spline" (RnSpline of p_w_cr),
            "residuals" {group: (t_ns (N,), residual px (N, 2))}, "sigmas" {group: px}, "poses" {camera:
            CameraPoses}, "segments" {camera: [(start_ns, end_ns)]} on each camera's own clock.
        summaries: SolveSummary of the bundle adjustment (empty without it).
    """

    initial: CalibrationResult | None = None
    extras: dict = field(default_factory=dict, repr=False)
    summaries: list = field(default_factory=list, repr=False)

    @property
    def result(self) -> CalibrationResult:
        """Self (the runner treats the outputs of every procedure alike: ``out.result``)."""
        return self


def relative_to(result: CalibrationResult, reference: str) -> CalibrationResult:
    """The same calibration with every extrinsic re-expressed relative to sensor ``reference``.

    R_ref_sensor = R_br_ref^T R_br_sensor, p_ref_sensor = R_br_ref^T (p_br_sensor - p_br_ref), dt_sensor_to_ref = dt_sensor_to_br -
    dt_ref_to_br (since t_br = t_sensor + dt_sensor_to_br = t_ref + dt_ref_to_br). Std devs are dropped (they do not
    transform independently). Used to compare a camera-only result with a simulator truth given relative to
    an IMU.
    """
    if reference not in result.extrinsics:
        raise ConfigError(f"relative_to: {reference!r} is not one of the sensors {sorted(result.extrinsics)}")
    e0 = result.extrinsics[reference]
    ex = {}
    for n, e in result.extrinsics.items():
        ex[n] = Extrinsic(e0.R_br_sensor.T @ e.R_br_sensor, e0.R_br_sensor.T @ (e.p_br_sensor - e0.p_br_sensor), e.dt_sensor_to_br - e0.dt_sensor_to_br)
    ex[reference] = Extrinsic()
    g = None if result.gravity_w is None else np.array(result.gravity_w)
    return CalibrationResult(reference, ex, dict(result.cameras), dict(result.imus), g, dict(result.residual_stats),
                             dict(result.diagnostics), dict(result.topics))


# ------------------------------------------------------------------------------------------------ segments
def continuous_segments(t_ns, max_gap_s: float = 0.1, min_length_s: float = 1.0) -> list[tuple[int, int]]:
    """Continuous stretches of a sorted stamp sequence (eKalibr ``BreakTimelineToSegments``).

    Args:
        t_ns: (N,) int64 sorted stamps (ns). max_gap_s: neighbours this far apart or more split a segment.
        min_length_s: keep segments with >= 2 stamps and a length > this.
    Returns:
        [(start_ns, end_ns)], the first and last stamp of every kept segment, in time order.
    """
    t = np.asarray(t_ns, dtype=np.int64).reshape(-1)
    if t.size < 2:
        return []
    cut = np.nonzero(np.diff(t) >= int(round(max_gap_s * _NS)))[0]
    starts = np.concatenate([[0], cut + 1])
    ends = np.concatenate([cut, [t.size - 1]])
    min_ns = int(round(min_length_s * _NS))
    return [(int(t[a]), int(t[b])) for a, b in zip(starts, ends) if b > a and int(t[b] - t[a]) > min_ns]


def merge_segments(segments, max_gap_s: float = 0.1) -> list[tuple[int, int]]:
    """Union of (start_ns, end_ns) intervals; intervals closer than ``max_gap_s`` are merged."""
    segs = sorted((int(a), int(b)) for a, b in segments)
    out: list[list[int]] = []
    gap = int(round(max_gap_s * _NS))
    for a, b in segs:
        if out and a < out[-1][1] + gap:
            out[-1][1] = max(out[-1][1], b)
        else:
            out.append([a, b])
    return [(a, b) for a, b in out]


def _inside(t_ns: np.ndarray, segments, margin_ns: int = 0) -> np.ndarray:
    """(N,) bool: stamp inside one of the segments shrunk by margin_ns at both ends."""
    t = np.asarray(t_ns, dtype=np.int64)
    ok = np.zeros(t.shape, dtype=bool)
    for a, b in segments:
        ok |= (t >= a + margin_ns) & (t <= b - margin_ns)
    return ok


def _segment_id(t_ns: np.ndarray, segments, margin_ns: int = 0) -> np.ndarray:
    """(N,) int64 index of the segment (shrunk by margin_ns) holding each stamp, -1 if none."""
    t = np.asarray(t_ns, dtype=np.int64)
    sid = np.full(t.shape, -1, dtype=np.int64)
    for i, (a, b) in enumerate(segments):
        sid[(t >= a + margin_ns) & (t <= b - margin_ns)] = i
    return sid


# ------------------------------------------------------------------------------------------------ board
def infer_board_type(board_points) -> BoardType | None:
    """The circle-grid layout of a board-point set in OpenCV order (index = cols * r + c), or None.

    Recognises the layouts of :meth:`CalibrationBoard.points` (up to a translation): asymmetric
    ((2c + r mod 2) s, r s) and symmetric / chessboard (c s, r s); None for anything else.
    """
    p = np.asarray(board_points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 4:
        return None
    p = p - p.min(axis=0)
    ys = np.unique(np.round(p[:, 1], 9))
    rows = ys.size
    if rows < 2 or p.shape[0] % rows:
        return None
    cols = p.shape[0] // rows
    s = float(ys[1] - ys[0])
    if cols < 2 or not s > 0:
        return None
    tol = 1e-6 * max(s, 1e-9) + 1e-9
    for kind in (BoardType.ASYMMETRIC_GRID, BoardType.SYMMETRIC_GRID):
        q = CalibrationBoard(kind, cols, rows, s, 2.5).points()
        if np.abs((q - q.min(axis=0)) - p).max() <= tol:
            return kind
    return None


def _check_inputs(rig: RigData, cameras: dict, cfg: MultiCameraConfig) -> list[str]:
    names = sorted(rig.detections)
    if len(names) < 2:
        raise ConfigError(
            f"multi-camera calibration needs detections of >= 2 cameras, got {len(names)} ({names}); a single camera "
            "without an IMU can only be calibrated for its intrinsics (calibrate_intrinsics)")
    missing = [c for c in names if cameras.get(c) is None]
    if missing:
        raise ConfigError(f"multi-camera calibration: cameras {missing} have no intrinsics (run the intrinsics stage "
                          "or give them)")
    ref_pts = rig.detections[names[0]].board_points
    for c in names[1:]:
        pts = rig.detections[c].board_points
        if pts.shape != ref_pts.shape or np.abs(pts - ref_pts).max() > 1e-9:
            raise ConfigError(f"multi-camera calibration: cameras {names[0]!r} and {c!r} observe different boards "
                              f"({ref_pts.shape[0]} vs {pts.shape[0]} points or different coordinates); all cameras "
                              "must see the same board")
    declared = BoardType(cfg.board_type) if cfg.board_type is not None else None
    kind = declared if declared is not None else infer_board_type(ref_pts)
    if kind != BoardType.ASYMMETRIC_GRID:
        what = (f"the board is declared as {declared.value!r}" if declared is not None else
                ("the board points of camera(s) " + ", ".join(repr(c) for c in names) + " form "
                 + ("a symmetric layout (c s, r s): 'symmetric_grid' or a chessboard" if kind is not None
                    else "no circle-grid layout")))
        raise ConfigError(
            f"multi-camera calibration needs an ASYMMETRIC circle grid, but {what}: a symmetric pattern's point "
            "order is ambiguous under a 180 deg rotation, so the cameras could disagree on the board frame "
            "(eKalibr-Stereo refuses it too); record with an asymmetric circle grid")
    if cfg.reference_camera is not None and cfg.reference_camera not in names:
        raise ConfigError(f"MultiCameraConfig.reference_camera: {cfg.reference_camera!r} is not one of the cameras "
                          f"{names}")
    return names


def choose_reference_camera(segments: dict, override: str | None = None) -> tuple[str, dict]:
    """(name, total segment duration per camera in s): the camera whose segments cover the longest time
    (ties: the first name in sorted order), unless ``override`` names one."""
    total = {c: sum(b - a for a, b in segs) * 1e-9 for c, segs in sorted(segments.items())}
    if override is not None:
        return override, total
    best = max(total.values())
    return next(c for c, v in total.items() if v == best), total


# ------------------------------------------------------------------------------------------------ splines
def _span_grid(hull: tuple[int, int], dt_s: float, order: int) -> tuple[int, int, int]:
    """(t0_ns, dt_ns, n_knots) of a uniform grid whose valid range covers the data hull [a, b] (ns).

    The grid is centred on the data: the m = ceil(span / dt) segments start half the spare time before a, so
    the first and the last knot both keep a basis weight >= 1/48 at the data ends. Started at a, a span that is
    (nearly) a multiple of dt ends at u ~ 0 of a new segment, whose last knot then has (almost) no data (basis
    u^3 / 6): it is held by the knot regularisation only, which makes the batch ill-conditioned (slow, stalled
    trust-region steps). The hull must be where data really are (see ``calibrate_multi_camera``).
    """
    dt_ns = int(round(dt_s * _NS))
    a, b = int(hull[0]), int(hull[1])
    m = max(1, -(-(b - a + 1) // dt_ns))  # segments needed for [a, b] (b inclusive)
    t0 = a - (m * dt_ns - (b - a + 1)) // 2
    return t0, dt_ns, m + order - 1


def _nearest(t_src: np.ndarray, t_q: np.ndarray) -> np.ndarray:
    i = np.clip(np.searchsorted(t_src, t_q), 1, max(t_src.size - 1, 1))
    left = np.abs(t_q - t_src[i - 1]) <= np.abs(t_src[np.minimum(i, t_src.size - 1)] - t_q)
    return np.where(left, i - 1, i).clip(0, t_src.size - 1)


class _GapBridge(Cost):
    """Knot-difference prior across data-free knots: r = w Log(R_i^-1 R_i+1) (SO3Knots) or w (P_i+1 - P_i)
    (RnKnots), (N, 3), for the knot pairs (i, i+1) with i in ``first`` (N,) (a 2-knot window).

    One spline covers every segment, so the knots inside a gap between segments touch no data. eKalibr's
    regularisation w Log(R_i), w P_i (weight 1e-3) alone pulls them towards the identity / the board origin, far
    from the poses on either side, and the partly observed knots at the gap's edges then sit between weak data
    and that pull: the batch becomes ill-conditioned (stalled trust-region steps). This chain makes the gap knots
    interpolate between the edges instead; it is a straight line at equilibrium and pulls the edge knots with a
    stiffness w^2 / (gap knots + 1), negligible against their data.
    """

    def __init__(self, knots, first: Tensor, weight: float, name: str):
        self.knots, self.first, self.name = knots, torch.as_tensor(first, dtype=torch.int64), name
        self.weight = float(weight)
        self.loss = None
        self.dim = knots.dof_per_knot
        self._so3 = isinstance(knots, SO3Knots)

    @property
    def num_residuals(self) -> int:
        return int(self.first.shape[0])

    def knot_vars(self):
        return [self.knots]

    def knot_window(self) -> int:
        return 2

    def linearize(self, values, jacobians: bool = True, cache=None):
        x = values[self.knots]
        a, b = x[self.first], x[self.first + 1]
        e = quat_log(quat_multiply(quat_conjugate(a), b)) if self._so3 else b - a
        lin = Linearization(self.weight * e, self.first)
        if jacobians and not self.knots.fixed:
            if self._so3:  # R_a Exp(d_a), R_b Exp(d_b): de/dd_b = Jr^-1(e), de/dd_a = -Jl^-1(e) = -Jr^-1(-e)
                j_b = so3_right_jacobian_inv(e)
                j_a = -so3_right_jacobian_inv(-e)
            else:
                eye = torch.eye(self.dim, dtype=x.dtype, device=x.device).expand(e.shape[0], self.dim, self.dim)
                j_a, j_b = -eye, eye
            jac = torch.stack([j_a, j_b], dim=1) * self.weight  # (N, W=2, m, p)
            lin.knot_jac_soa[self.knots] = jac.permute(2, 3, 1, 0).contiguous()  # (m, p, W, N)
        return lin


def _gap_pairs(t_ns: Tensor, grid: tuple[int, int, int], order: int, weak: float = 0.1) -> Tensor:
    """(Q,) first knot i of every knot pair (i, i+1) with a weakly observed knot: the pairs _GapBridge ties.

    The data weight of knot j is the sum of its basis values B_j(t) over the distinct sample times; a knot whose
    weight is below ``weak`` x the median knot weight (inside a gap, or at a gap's edge where only the tail of its
    basis meets data) is weak.
    """
    t0, dt_ns, n = grid
    proto = RnSpline(torch.zeros(n, 1, dtype=torch.float64), t0, dt_ns, order)
    t = torch.unique(torch.as_tensor(t_ns, dtype=torch.int64))
    t = t[(t >= proto.t_min_ns) & (t < proto.t_max_ns)]
    w = torch.zeros(n, dtype=torch.float64)
    if t.numel():
        s, u = proto.segment(t)
        b = proto.basis(u)  # (N, k)
        w.index_add_(0, (s[:, None] + torch.arange(order)).reshape(-1), b.reshape(-1))
    low = w < weak * float(w.median())
    return torch.nonzero(low[:-1] | low[1:]).reshape(-1)


def fit_pose_splines(t_ns: Tensor, R_w_b: Tensor, p_w_b: Tensor, grid: tuple[int, int, int], weight: float,
                     regularization: float, order: int = 4, init=None, max_iterations: int = 20,
                     gap_bridge: float = 1.0):
    """Splines R_w_b(t), p_w_b(t) through pose samples (eKalibr S and P factors + knot regularisation R).

    Args:
        t_ns: (N,) int64 sample times on the spline clock. R_w_b: (N, 3, 3). p_w_b: (N, 3) metres.
        grid: (t0_ns, dt_ns, n_knots). weight: of every pose residual (rotation rad, position m).
        regularization: weight of w Log(knot) and w knot. init: optional (SO3Spline, RnSpline) whose values at
            the knot times start the solve; default: the nearest samples.
        gap_bridge: weight of the knot-difference chain over knots without samples (_GapBridge; 0: none).
    Returns:
        (SO3Spline, RnSpline, SolveSummary).
    """
    t0, dt_ns, n = grid
    dtype = R_w_b.dtype
    proto = RnSpline(torch.zeros(n, 3, dtype=dtype), t0, dt_ns, order)
    kt = proto.knot_times_ns().clamp(proto.t_min_ns, proto.t_max_ns - 1)
    if init is not None:
        so3_i, pos_i = init
        lo, hi = max(so3_i.t_min_ns, pos_i.t_min_ns), min(so3_i.t_max_ns, pos_i.t_max_ns) - 1
        kq = kt.clamp(lo, hi)
        with torch.no_grad():
            q0 = so3_i.evaluate(kq, derivatives=0).q.to(dtype)
            p0 = pos_i.evaluate(kq).to(dtype)
    else:
        idx = torch.as_tensor(_nearest(t_ns.numpy(), kt.numpy()))
        q0, p0 = matrix_to_quat(R_w_b[idx]), p_w_b[idx].clone()
    so3 = SO3Knots(q0, t0, dt_ns, order, name="so3_knots")
    pos = RnKnots(p0, t0, dt_ns, order, name="pos_knots")
    costs = [SO3Cost(t_ns, R_w_b, so3, weight=weight, name="pose rotation"),
             PositionCost(t_ns, p_w_b, pos, weight=weight, name="pose position")]
    if regularization > 0:
        costs += [KnotRegularization(so3, regularization, name="so3 regularisation"),
                  KnotRegularization(pos, regularization, name="pos regularisation")]
    gaps = _gap_pairs(t_ns, grid, order)
    if gap_bridge > 0 and gaps.numel():
        costs += [_GapBridge(so3, gaps, gap_bridge, "so3 gap bridge"),
                  _GapBridge(pos, gaps, gap_bridge, "pos gap bridge")]
    sol = solve(Problem(costs), config=SolverConfig(max_iterations=max_iterations))
    return SO3Spline(sol[so3].detach(), t0, dt_ns, order), RnSpline(sol[pos].detach(), t0, dt_ns, order), sol.summary


def _rough_and_fine(t_ns: Tensor, R_w_b: Tensor, p_w_b: Tensor, segments, hull: tuple[int, int],
                    cfg: MultiCameraConfig, order: int = 4):
    """eKalibr ``InitSplineSegmentsOfRefCamUsingCamPose``: rough pose fit, then a fine fit to the rough splines
    sampled every ``fine_sample_dt_s`` inside the segments; both grids cover ``hull`` (ns).
    Returns (SO3Spline, RnSpline, diagnostics)."""
    rough = _span_grid(hull, cfg.rough_knot_dt_s, order)
    so3_r, pos_r, s_r = fit_pose_splines(t_ns, R_w_b, p_w_b, rough, cfg.pose_fit_weight, cfg.knot_regularization,
                                         order, gap_bridge=cfg.gap_bridge_weight)
    step = int(round(cfg.fine_sample_dt_s * _NS))
    ts = np.concatenate([np.arange(a, b + 1, step, dtype=np.int64) for a, b in segments])
    ts = torch.as_tensor(ts[(ts >= so3_r.t_min_ns) & (ts < so3_r.t_max_ns)])
    with torch.no_grad():
        R_s = so3_r.rotation(ts)
        p_s = pos_r.evaluate(ts)
    fine = _span_grid(hull, cfg.knot_dt_s, order)
    so3_f, pos_f, s_f = fit_pose_splines(ts, R_s, p_s, fine, cfg.fine_fit_weight, cfg.knot_regularization, order,
                                         init=(so3_r, pos_r), gap_bridge=cfg.gap_bridge_weight)
    with torch.no_grad():  # how well the fine splines follow the poses themselves
        ok = (t_ns >= so3_f.t_min_ns) & (t_ns < so3_f.t_max_ns)
        e_r = so3_log(R_w_b[ok].transpose(-1, -2) @ so3_f.rotation(t_ns[ok])).norm(dim=-1)
        e_p = (pos_f.evaluate(t_ns[ok]) - p_w_b[ok]).norm(dim=-1)
    diag = {"rough_knots": rough[2], "fine_knots": fine[2], "num_pose_samples": int(t_ns.shape[0]),
            "pose_rms_deg": float(e_r.pow(2).mean().sqrt()) * 180 / np.pi,
            "pose_rms_mm": float(e_p.pow(2).mean().sqrt()) * 1e3,
            "rough_fit": s_r.termination, "fine_fit": s_f.termination}
    return so3_f, pos_f, diag


# ------------------------------------------------------------------------------------------------ hand-eye
def handeye_se3(so3, pos, t_a_ns: Tensor, t_b_ns: Tensor, R_c_rel: Tensor, p_c_rel: Tensor, R_init: Tensor,
                p_init: Tensor, dt_init: float = 0.0, dt_bounds: tuple[float, float] | None = None,
                estimate_time_offset: bool = True, iterations: int = 30) -> tuple[Tensor, Tensor, float, dict]:
    """(R_r_c, p_r_c, dt_c_to_r) from relative camera motions against fixed splines (eKalibr HT factor).

    For a pair of camera stamps (t_a, t_b): T_c_rel = T_w_c(t_a)^-1 T_w_c(t_b) (from PnP) and the spline motion
    T_r_rel = T_w_r(t_a + dt)^-1 T_w_r(t_b + dt); with X = T_r_c the residual is E = (T_r_rel X)^-1 (X T_c_rel),
    r = [Log(R_E) (rad), p_E (m)] (6,) -- the rotation/translation split of eKalibr's Log_SE3 residual (equal at
    first order at E = I). Solved by Levenberg-Marquardt over (R <- R Exp(phi), p, dt) with central-difference
    Jacobians (7 parameters); dt is clamped to ``dt_bounds``.

    Args:
        so3, pos: SO3Spline (R_w_r) and RnSpline (p_w_r) on the r clock; every t + dt in the bounds must be in range.
        t_a_ns, t_b_ns: (Q,) int64 camera stamps of the pairs. R_c_rel: (Q, 3, 3), p_c_rel: (Q, 3) metres.
        R_init (3, 3), p_init (3,), dt_init (s): the starting point.
    Returns:
        (R_r_c (3, 3), p_r_c (3,), dt_c_to_r s, diagnostics {"iterations", "rms_rot_deg", "rms_trans_mm",
        "information_condition", "dt_at_bound"}).
    """
    lo, hi = dt_bounds if dt_bounds is not None else (-np.inf, np.inf)
    npar = 7 if estimate_time_offset else 6

    def residual(R, p, dt):
        with torch.no_grad():
            Ra, Rb = so3.rotation(t_a_ns, dt), so3.rotation(t_b_ns, dt)
            pa, pb = pos.evaluate(t_a_ns, dt), pos.evaluate(t_b_ns, dt)
        R_r = Ra.transpose(-1, -2) @ Rb
        p_r = (Ra.transpose(-1, -2) @ (pb - pa)[..., None])[..., 0]
        R_l = R_r @ R
        p_l = R_r @ p + p_r
        R_h = R @ R_c_rel
        p_h = (R @ p_c_rel[..., None])[..., 0] + p
        R_e = R_l.transpose(-1, -2) @ R_h
        p_e = (R_l.transpose(-1, -2) @ (p_h - p_l)[..., None])[..., 0]
        return torch.cat([so3_log(R_e), p_e], dim=-1).reshape(-1)

    def apply(x, d):
        R, p, dt = x
        dt_new = float(np.clip(dt + (float(d[6]) if npar == 7 else 0.0), lo, hi))
        return R @ so3_exp(d[:3]), p + d[3:6], dt_new

    def jacobian(x):
        cols = []
        for k in range(npar):
            h = 1e-6 if k < 6 else 1e-5
            e = torch.zeros(7, dtype=torch.float64)
            e[k] = h
            cols.append((residual(*apply(x, e)) - residual(*apply(x, -e))) / (2 * h))
        return torch.stack(cols, dim=-1)

    x = (R_init.to(torch.float64), p_init.to(torch.float64), float(np.clip(dt_init, lo, hi)))
    r = residual(*x)
    cost = float(r @ r)
    lam = 1e-4
    it = 0
    jac = None
    for it in range(1, iterations + 1):
        jac = jacobian(x)
        h = jac.T @ jac
        g = jac.T @ r
        improved = False
        for _ in range(10):
            d = -torch.linalg.solve(h + lam * torch.diag(h.diagonal().clamp_min(1e-12)), g)
            full = torch.zeros(7, dtype=torch.float64)
            full[:npar] = d
            x_new = apply(x, full)
            r_new = residual(*x_new)
            c_new = float(r_new @ r_new)
            if c_new < cost:
                x, r, improved = x_new, r_new, True
                step, cost = float(d.abs().max()), c_new
                lam = max(lam / 10, 1e-12)
                break
            lam *= 10
        if not improved or step < 1e-10:
            break
    res = r.reshape(-1, 6)
    ev = torch.linalg.eigvalsh(jac.T @ jac) if jac is not None else torch.ones(npar)
    diag = {"iterations": it, "num_pairs": int(t_a_ns.shape[0]),
            "rms_rot_deg": float(res[:, :3].pow(2).sum(-1).mean().sqrt()) * 180 / np.pi,
            "rms_trans_mm": float(res[:, 3:].pow(2).sum(-1).mean().sqrt()) * 1e3,
            "information_condition": float(ev[-1] / ev[0].clamp_min(1e-300)),
            "dt_at_bound": bool(estimate_time_offset and (x[2] <= lo or x[2] >= hi))}
    return x[0], x[1], x[2], diag


def _absolute_alignment(so3, pos, t_ns: Tensor, R_w_c: Tensor, p_w_c: Tensor) -> tuple[Tensor, Tensor]:
    """(R_r_c, p_r_c) = chordal mean of T_w_r(t)^-1 T_w_c(t) over the camera poses (dt = 0)."""
    with torch.no_grad():
        R_r = so3.rotation(t_ns)
        p_r = pos.evaluate(t_ns)
    R_k = R_r.transpose(-1, -2) @ R_w_c
    p_k = (R_r.transpose(-1, -2) @ (p_w_c - p_r)[..., None])[..., 0]
    u, _, vh = torch.linalg.svd(R_k.sum(0))
    d = torch.sign(torch.linalg.det(u @ vh))
    R = u @ torch.diag(torch.stack([torch.ones_like(d), torch.ones_like(d), d])) @ vh
    return R, p_k.mean(0)


# ------------------------------------------------------------------------------------------------ helpers
def _poses_in_reference(poses, R_r_c: Tensor, p_r_c: Tensor, dt_s: float):
    """Camera poses mapped to the reference frame: (t on the r clock (int64 ns), R_w_r, p_w_r)."""
    R_w_r = poses.R_w_c @ R_r_c.T
    p_w_r = poses.p_w_c - (R_w_r @ p_r_c)
    return poses.t_ns + int(round(dt_s * _NS)), R_w_r, p_w_r


def _reference_of(result: CalibrationResult, names: list[str]) -> str:
    """The camera of ``result`` with identity extrinsics (its reference; a parameter file does not name it),
    else result.reference if that is a camera."""
    for n in [result.reference] + names:
        e = result.extrinsics.get(n)
        if n in names and e is not None and np.allclose(e.R_br_sensor, np.eye(3), atol=1e-12) and not e.p_br_sensor.any() \
                and e.dt_sensor_to_br == 0:
            return n
    if result.reference in names:
        return result.reference
    raise ConfigError(f"calibrate_multi_camera(initial=...): none of the cameras {names} is the reference of the "
                      "initial estimate (identity extrinsics)")


def _gaps(segments) -> list[tuple[float, float]]:
    """[(start_s, length_s)] of the gaps between consecutive segments."""
    return [(b0 * 1e-9, (a1 - b0) * 1e-9) for (_, b0), (a1, _) in zip(segments[:-1], segments[1:])]


# ------------------------------------------------------------------------------------------------ steps
def _poses_and_segments(rig: RigData, cameras: dict, names: list, cfg: MultiCameraConfig, say) -> tuple[dict, dict]:
    """({camera: PnP board poses}, {camera: its continuous segments [(a_ns, b_ns)]}) (step 2)."""
    poses, segs = {}, {}
    for c in names:
        poses[c] = board_poses(rig.detections[c], cameras[c], min_points=cfg.min_pnp_points)
        segs[c] = continuous_segments(poses[c].t_ns.numpy(), cfg.segment_max_gap_s, cfg.segment_min_length_s)
        if not segs[c]:
            t = poses[c].t_ns.numpy()
            gaps = np.diff(t) * 1e-9
            raise UnobservableError(
                f"camera {c!r}: no continuous stretch of board observations longer than {cfg.segment_min_length_s} s "
                f"(neighbouring poses < {cfg.segment_max_gap_s} s apart); it has {len(t)} board poses over "
                f"{(t[-1] - t[0]) * 1e-9:.2f} s, largest gap {gaps.max() if gaps.size else 0.0:.3f} s. Record the "
                "board continuously for longer (or relax segment_max_gap_s / segment_min_length_s)",
                {"camera": c, "num_poses": len(t), "span_s": float((t[-1] - t[0]) * 1e-9)})
        say(f"multi-camera: {c}: {len(poses[c])} board poses, {len(segs[c])} segment(s) "
            f"{sum(b - a for a, b in segs[c]) * 1e-9:.2f} s")
    return poses, segs


def _handeye_extrinsics(poses: dict, segs: dict, ref: str, others: list, so3, pos, cfg: MultiCameraConfig,
                        say) -> tuple[dict, dict]:
    """({camera: CameraBlock(R_cr_cj, p_cr_cj, dt_cj_to_cr)}, {camera: hand-eye diagnostics}) of the other
    cameras against the reference camera's splines (step 4)."""
    pad = float(cfg.time_offset_padding_s)
    pad_ns = int(round(pad * _NS))
    step = int(cfg.handeye_pair_step)
    out, handeye = {}, {}
    for c in others:
        pc = poses[c]
        t = pc.t_ns.numpy()
        i = np.arange(max(len(t) - step, 0))
        j = i + step
        own = _segment_id(t, segs[c])
        in_ref = _segment_id(t, segs[ref], pad_ns)
        ok = (own[i] >= 0) & (own[i] == own[j]) & (in_ref[i] >= 0) & (in_ref[i] == in_ref[j])
        i, j = torch.as_tensor(i[ok]), torch.as_tensor(j[ok])
        if int(i.shape[0]) < cfg.min_handeye_pairs:
            raise UnobservableError(
                f"camera {c!r}: only {int(i.shape[0])} hand-eye pose pairs (i, i+{step}) inside one of its own "
                f"segments and one of the reference camera {ref!r}'s segments (need >= {cfg.min_handeye_pairs}); "
                "the cameras must see the board at the same time for long enough",
                {"camera": c, "num_pairs": int(i.shape[0])})
        sel = torch.as_tensor(_inside(t, segs[ref], pad_ns))
        R0, p0 = _absolute_alignment(so3, pos, pc.t_ns[sel], pc.R_w_c[sel], pc.p_w_c[sel])
        Ra, Rb = pc.R_w_c[i], pc.R_w_c[j]
        R_c_rel = Ra.transpose(-1, -2) @ Rb
        p_c_rel = (Ra.transpose(-1, -2) @ (pc.p_w_c[j] - pc.p_w_c[i])[..., None])[..., 0]
        R, p, dt, hd = handeye_se3(so3, pos, pc.t_ns[i], pc.t_ns[j], R_c_rel, p_c_rel, R0, p0, 0.0, (-pad, pad),
                                   cfg.optimize_time_offsets, cfg.handeye_iterations)
        hd["start_to_result_deg"] = float(so3_log(R0.T @ R).norm()) * 180 / np.pi
        out[c] = CameraBlock(R, p, dt)
        handeye[c] = hd
        say(f"multi-camera: hand-eye {c}: {hd['num_pairs']} pairs, rms {hd['rms_rot_deg']:.3f} deg "
            f"{hd['rms_trans_mm']:.2f} mm, dt {dt * 1e3:+.3f} ms")
    return out, handeye


def _extrinsics_from(initial: CalibrationResult, ref: str, others: list, dtype) -> dict:
    """{camera: CameraBlock} of the other cameras from a previous estimate, relative to ``ref``."""
    out = {}
    rel = relative_to(initial, ref)
    for c in others:
        e = rel.extrinsics.get(c)
        if e is None:
            raise ConfigError(f"calibrate_multi_camera(initial=...): the initial estimate has no extrinsics for {c!r}")
        out[c] = CameraBlock(torch.as_tensor(e.R_br_sensor, dtype=dtype), torch.as_tensor(e.p_br_sensor, dtype=dtype),
                             float(e.dt_sensor_to_br))
    return out


def _refit_splines(poses: dict, segs: dict, names: list, ext: dict, hull: tuple[int, int], cfg: MultiCameraConfig,
                   order: int):
    """(SO3Spline, RnSpline, fit diagnostics, union of the segments on the reference clock): the splines refitted
    to every camera's poses mapped into the reference frame with the current extrinsics (step 5)."""
    t_all, R_all, p_all, mapped = [], [], [], []
    for c in names:
        pc, e = poses[c], ext[c]
        keep = torch.as_tensor(_inside(pc.t_ns.numpy(), segs[c]))
        t_r, R_r, p_r = _poses_in_reference(pc.select(keep), e.R, e.p, e.dt)
        t_all.append(t_r)
        R_all.append(R_r)
        p_all.append(p_r)
        shift = int(round(e.dt * _NS))
        mapped += [(a + shift, b + shift) for a, b in segs[c]]
    union = merge_segments(mapped, cfg.segment_max_gap_s)
    order_t = torch.argsort(torch.cat(t_all), stable=True)
    so3, pos, d1 = _rough_and_fine(torch.cat(t_all)[order_t], torch.cat(R_all)[order_t], torch.cat(p_all)[order_t],
                                   union, hull, cfg, order)
    return so3, pos, d1, union


def _bundle_adjustment(rig: RigData, cameras: dict, names: list, ref: str, segs: dict, ext: dict, so3, pos,
                       cfg: MultiCameraConfig, order: int, say):
    """(solution, {camera: CameraBlock of variables}, {cost: group}, {group: sigma px}, {camera: observation
    counts}, knot variables (so3, pos), number of gap-bridge knot pairs) of step 6: continuous-time reprojection
    of every camera (reference fixed) + knot regularisation over both splines and the other cameras' R/p/dt."""
    dtype = torch.float64
    pad = float(cfg.time_offset_padding_s)
    so3_v = SO3Knots.from_spline(so3, name="so3_knots")
    pos_v = RnKnots.from_spline(pos, name="pos_knots")
    V, costs, groups, sig, n_obs = {}, [], {}, {}, {}
    for c in names:
        is_ref = c == ref
        e = ext[c]
        V[c] = CameraBlock(SO3Var(e.R, fixed=is_ref, name=f"R_cr_cj {c}"), VectorVar(e.p, fixed=is_ref, name=f"p_cr_cj {c}"),
                           None if is_ref else TimeOffsetVar(torch.tensor(e.dt, dtype=dtype),
                                                             fixed=not cfg.optimize_time_offsets, padding=pad,
                                                             name=f"dt_cj_to_cr {c}"))
        _, t_obs, _, uv, pts = rig.detections[c].flat(dtype)
        keep = torch.as_tensor(_inside(t_obs.numpy(), segs[c]))
        cost = VisualProjectionCost(t_obs[keep], uv[keep], pts[keep], so3_v, pos_v, projector(cameras[c]),
                                    V[c].R, V[c].p, V[c].dt, weight=1.0 / cfg.camera_sigma_px,
                                    loss=HuberLoss(cfg.huber_px), name=f"reprojection {c}")
        n_obs[c] = {"used": cost.num_residuals, "outside_segments": int((~keep).sum()),
                    "outside_spline": int(cost.num_dropped)}
        costs.append(cost)
        groups[cost] = cost.name
        sig[cost.name] = cfg.camera_sigma_px
    if cfg.knot_regularization > 0:
        costs.append(KnotRegularization(so3_v, cfg.knot_regularization, name="so3 regularisation"))
        costs.append(KnotRegularization(pos_v, cfg.knot_regularization, name="pos regularisation"))
    # knots without observations (gaps between segments): tied to their neighbours
    t_used = torch.cat([cst.t if c == ref else cst.t + int(round(ext[c].dt * _NS)) for c, cst in zip(names, costs)])
    gaps = _gap_pairs(t_used, (so3_v.t0_ns, so3_v.dt_ns, so3_v.num_knots), order)
    if cfg.gap_bridge_weight > 0 and gaps.numel():
        costs += [_GapBridge(so3_v, gaps, cfg.gap_bridge_weight, "so3 gap bridge"),
                  _GapBridge(pos_v, gaps, cfg.gap_bridge_weight, "pos gap bridge")]
    sol = solve(Problem(costs), config=SolverConfig(max_iterations=cfg.max_iterations))
    say(f"multi-camera: bundle adjustment: {sol.summary.brief()}")
    return sol, V, groups, sig, n_obs, (so3_v, pos_v), int(gaps.numel())


# ------------------------------------------------------------------------------------------------ main
def calibrate_multi_camera(rig: RigData, cameras: dict, config: MultiCameraConfig | None = None, progress=None,
                           initial: CalibrationResult | None = None) -> MultiCameraResult:
    """eKalibr-Stereo: extrinsics and time offsets of >= 2 cameras watching one asymmetric circle grid, no IMU.

    Args:
        rig: RigData with GridDetections of every camera (IMUs, if any, are ignored).
        cameras: camera name -> camera model (PinholeRadtan / KannalaBrandt4) with its intrinsics (held fixed).
        config: MultiCameraConfig (defaults = eKalibr's).
        progress: optional callable(str) receiving one line per step.
        initial: optional previous estimate (e.g. a saved init stage): skips the reference choice and the
            hand-eye and starts from its extrinsics (its reference = the camera with identity extrinsics).
    Returns:
        MultiCameraResult: reference = the reference camera cr; extrinsics R_cr_cj, p_cr_cj, dt_cj_to_cr with std
        devs; residual statistics per camera; diagnostics (segments, gaps, hand-eye, solves, timings).
    Raises:
        ConfigError: fewer than 2 cameras, missing intrinsics, different boards, a board that is not an
            asymmetric circle grid, an unknown reference camera.
        UnobservableError: a camera without a continuous segment (too little data / only short bursts), or
            without enough hand-eye pose pairs overlapping the reference camera's segments.
    """
    cfg = config or MultiCameraConfig()
    say = progress or (lambda m: None)
    t_start = time.perf_counter()
    timings: dict = {}
    names = _check_inputs(rig, cameras, cfg)
    dtype = torch.float64
    order = 4  # cubic B-splines, as eKalibr

    poses, segs = _poses_and_segments(rig, cameras, names, cfg, say)
    timings["poses_s"] = time.perf_counter() - t_start

    # reference camera
    if initial is not None:
        ref = _reference_of(initial, names)
        _, total = choose_reference_camera(segs, ref)
    else:
        ref, total = choose_reference_camera(segs, cfg.reference_camera)
    others = [c for c in names if c != ref]
    durations = ", ".join(f"{k} {v:.2f} s" for k, v in total.items())
    say(f"multi-camera: reference camera {ref!r} (segment durations {durations})")
    diag: dict = {"reference_camera": ref, "reference_chosen_by": "initial" if initial is not None else
                  ("config" if cfg.reference_camera else "longest segments"),
                  "segments": {c: {"count": len(s), "total_s": round(total[c], 4),
                                   "span_s": [round(s[0][0] * 1e-9, 4), round(s[-1][1] * 1e-9, 4)],
                                   "gaps_s": [(round(a, 4), round(g, 4)) for a, g in _gaps(s)]}
                               for c, s in segs.items()}}

    # splines from the reference camera, then every other camera's extrinsics. Every spline covers the reference
    # camera's hull (its first to last segment), where its observations hold the end knots; the other cameras'
    # observations within the offset padding of the ends are dropped by the costs, so a hull extended to them
    # would leave end knots without data (see _span_grid).
    t1 = time.perf_counter()
    hull = (segs[ref][0][0], segs[ref][-1][1])
    diag["spline_span_s"] = [round(hull[0] * 1e-9, 4), round(hull[1] * 1e-9, 4)]
    ext = {ref: CameraBlock(torch.eye(3, dtype=dtype), torch.zeros(3, dtype=dtype), 0.0)}
    if initial is None:
        pr = poses[ref]
        keep = torch.as_tensor(_inside(pr.t_ns.numpy(), segs[ref]))
        so3, pos, d0 = _rough_and_fine(pr.t_ns[keep], pr.R_w_c[keep], pr.p_w_c[keep], segs[ref], hull, cfg, order)
        diag["spline_init"] = d0
        say(f"multi-camera: splines from {ref!r}: {d0['fine_knots']} knots, pose fit rms {d0['pose_rms_deg']:.3f} deg "
            f"{d0['pose_rms_mm']:.2f} mm")
        other_ext, diag["handeye"] = _handeye_extrinsics(poses, segs, ref, others, so3, pos, cfg, say)
    else:
        other_ext = _extrinsics_from(initial, ref, others, dtype)
    ext.update(other_ext)
    so3, pos, d1, union = _refit_splines(poses, segs, names, ext, hull, cfg, order)
    diag["spline_refit"] = d1
    diag["union_segments"] = {"count": len(union), "total_s": round(sum(b - a for a, b in union) * 1e-9, 4),
                              "gaps_s": [(round(a, 4), round(g, 4)) for a, g in _gaps(union)]}
    timings["init_s"] = time.perf_counter() - t1
    say(f"multi-camera: splines refitted to all cameras: pose fit rms {d1['pose_rms_deg']:.3f} deg "
        f"{d1['pose_rms_mm']:.2f} mm ({timings['init_s']:.2f} s)")
    cams_out = {c: camera_calibration(cameras[c]) for c in names}

    def make_result(blocks, std=None, stats=None, extra_diag=None, cls=CalibrationResult, **kw):
        ex = {}
        for c in names:
            b = blocks[c]
            ex[c] = Extrinsic(to_numpy(b.R), to_numpy(b.p), float(b.dt), *(std or {}).get(c, (None, None, None)))
        d = dict(diag)
        d.update(extra_diag or {})
        return cls(ref, ex, dict(cams_out), {}, None, stats or {}, d, **kw)

    init_result = make_result(ext)
    extras = {"so3_spline": so3, "pos_spline": pos, "poses": poses, "segments": segs}
    if not cfg.bundle_adjustment:
        timings["total_s"] = time.perf_counter() - t_start
        diag["timings_s"] = {k: round(v, 3) for k, v in timings.items()}
        return make_result(ext, cls=MultiCameraResult, initial=init_result, extras=extras)

    t2 = time.perf_counter()
    sol, V, groups, sig, n_obs, (so3_v, pos_v), n_gaps = _bundle_adjustment(rig, cameras, names, ref, segs, ext, so3,
                                                                           pos, cfg, order, say)
    ba = {c: CameraBlock(sol[V[c].R], sol[V[c].p], 0.0 if V[c].dt is None else float(sol[V[c].dt])) for c in names}
    cov = None
    try:
        cov = estimate_covariance(sol, scale_by_residual_variance=cfg.covariance_from_residuals)
    except COVARIANCE_ERRORS as exc:  # reported, not fatal: the estimate itself is still valid
        say(f"multi-camera: covariance not available ({exc})")
    stds = {c: extrinsic_stddev(cov, V[c].R, V[c].p, V[c].dt) for c in others}
    res = solution_residuals(sol)
    stats = residual_summary(group_statistics(sol, groups, res), sig)
    residuals = group_residuals(sol, groups, sig, res)
    extras.update({"so3_spline": so3_v.to_spline(sol[so3_v]), "pos_spline": pos_v.to_spline(sol[pos_v]),
                   "residuals": residuals, "sigmas": dict(sig)})
    timings["batch_s"] = time.perf_counter() - t2
    timings["total_s"] = time.perf_counter() - t_start
    s = sol.summary
    extra = {"observations": n_obs, "gap_bridge_knot_pairs": n_gaps,
             "batch": {"termination": s.termination, "iterations": s.iterations,
                       "initial_cost": round(s.initial_cost, 3), "final_cost": round(s.final_cost, 3),
                       "seconds": round(s.total_time, 3)},
             "covariance_scale": None if cov is None else round(float(cov.scale), 6),
             "timings_s": {k: round(v, 3) for k, v in timings.items()}}
    return make_result(ba, stds, stats, extra, cls=MultiCameraResult, initial=init_result, extras=extras,
                       summaries=[s])
