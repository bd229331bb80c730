"""End-to-end refinement: gradient descent on a downstream loss, through the batch solve's implicit gradients.

A rig of one IMU (the reference ``br``) and one camera ``c`` watches a planar board. The camera extrinsic
(R_br_c, p_br_c) starts deliberately wrong (about 2 deg and 2 cm). The detections are split in time:
*training* windows and *held-out* gaps (0.4 s of every 1 s), so that inside a gap the trajectory is
predicted by the IMU alone.

Inner problem (the batch solve, ``optim.solve(..., differentiable=True)``): for a calibration theta, the
spline trajectory T_w_br(t) (SO(3) and R^3 knots), gravity and the IMU biases are fitted to the gyro and
accelerometer samples and to the body poses implied by the training board poses (PnP) and theta,

    R_w_br(t_k) ~ R_w_c(t_k) R_br_c^T,    p_w_br(t_k) ~ p_w_c(t_k) - R_w_br(t_k) p_br_c,

which are the ``R_meas`` / ``p_meas`` inputs of ``SO3Cost`` / ``PositionCost``, i.e. differentiable cost
inputs. The optimum x*(theta) therefore carries an implicit-differentiation graph back to theta
(``implicit_hessian="exact"``: the residuals are nonlinear and non-zero).

Downstream loss: the reprojection error of the *held-out* detections predicted by x*(theta) and theta,
through the continuous-time reprojection of ``optim.VisualProjectionCost`` (its residual is plain torch in
the values). Both paths carry gradients: directly through theta, and through the trajectory x*(theta).
theta = (R_wrong Exp(phi), p_wrong + dp) is refined by L-BFGS on (phi, dp).

Reference: simply re-running the batch solve with the extrinsic free (the continuous-time reprojection of
the *training* detections, the IMU factors) from the same wrong start. Both are printed with their errors
against the simulator's truth and their held-out reprojection RMS.

Run (one CPU thread):

    python examples/refine_end_to_end.py                 # full size
    python examples/refine_end_to_end.py --size small    # the reduced size of the tests
    python examples/refine_end_to_end.py --device cuda   # on a GPU (a clear error where there is none)

Device: the scene is simulated on the CPU (seeded CPU generators; OpenCV PnP of the board poses on the host)
and moved to ``--device``; the inner solves, their implicit gradients, the downstream loss and L-BFGS run there.

Frames: w = board, br = reference IMU, c = camera (time offset 0: a hardware-synchronised camera).
Units: rad, m, s, px; int64 ns stamps.
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from ekalibr_torch import ConfigError, optim, resolve_device
from ekalibr_torch.align import board_poses
from ekalibr_torch.data import GridDetections
from ekalibr_torch.lie import so3_exp, so3_log
from ekalibr_torch.sensors import PinholeRadtan, predict_accel, predict_gyro
from ekalibr_torch.spline import RnSpline, SO3Spline, fit_rn_spline, fit_so3_spline

Tensor = torch.Tensor
F64 = torch.float64
SIGMA_G = 1.87e-4  # rad/s/sqrt(Hz)
SIGMA_A = 1.86e-3  # m/s^2/sqrt(Hz)
TIGHT = optim.SolverConfig(function_tolerance=1e-15, parameter_tolerance=1e-15, gradient_tolerance=1e-14,
                           max_iterations=100)


# ------------------------------------------------------------------------------------------------ the scene
@dataclass
class Scene:
    """A simulated recording and its truth.

    t_imu_ns (N,) int64, gyro (N, 3) rad/s, accel (N, 3) m/s^2 of br. camera: PinholeRadtan (fixed
    intrinsics). detections: GridDetections of all frames. train / held_out / test: (G,) bool frame masks
    (training windows; the gaps of odd / even periods).
    Truth: R_br_c (3, 3), p_br_c (3,) m, gravity_w (3,) m/s^2.
    """

    t_imu_ns: Tensor
    gyro: Tensor
    accel: Tensor
    camera: PinholeRadtan
    detections: GridDetections
    train: np.ndarray
    held_out: np.ndarray
    test: np.ndarray
    R_br_c: Tensor
    p_br_c: Tensor
    gravity_w: Tensor
    pixel_sigma: float
    rate_hz: float

    @property
    def device(self) -> torch.device:
        return self.gyro.device

    def to(self, device) -> "Scene":
        """The samples, the camera model and the truth on ``device`` (the detections stay numpy)."""
        cam = PinholeRadtan(self.camera.width, self.camera.height, *self.camera.intrinsics.tolist(),
                            self.camera.distortion.detach().cpu(), device=device)
        cam.requires_grad_(False)
        moved = {f: getattr(self, f).to(device) for f in ("t_imu_ns", "gyro", "accel", "R_br_c", "p_br_c",
                                                          "gravity_w")}
        return replace(self, camera=cam, **moved)


def simulate_scene(seed: int = 0, duration_s: float = 8.0, imu_rate_hz: float = 100.0, cam_rate_hz: float = 20.0,
                   pixel_sigma: float = 0.3, gap_s: float = 0.4, period_s: float = 1.0, device=None) -> Scene:
    """Smooth hand-held motion in front of a 6 x 6 board (0.08 m pitch, board frame z = 0) at ~0.9 m.

    The truth is a cubic SO3Spline / RnSpline pair (20 ms knots) of T_w_br; the IMU samples come from
    ``predict_gyro`` / ``predict_accel`` plus white noise, the detections from the camera model plus
    N(0, pixel_sigma^2) px. Frames with (t mod period_s) >= period_s - gap_s are not used for training: those of
    odd periods are the held-out set of the downstream loss, those of even periods the test set (used by
    neither method, only to score them). Simulated on the CPU, returned on ``device`` (None: the CPU).
    """
    gen = torch.Generator().manual_seed(int(seed))
    knot_ns, order, t0_ns = 20_000_000, 4, -1_000_000_000
    n_knots = int(math.ceil((duration_s + 2.0) / 0.02)) + order
    tk = (t0_ns + (torch.arange(n_knots, dtype=F64) - 1) * knot_ns) * 1e-9
    base = torch.tensor([0.31, 0.73, 1.13], dtype=F64)
    ph = 2 * math.pi * torch.rand(2, 3, 3, generator=gen, dtype=F64)
    phi = sum(0.3 / (h + 1) * torch.sin(2 * math.pi * base[h] * tk[:, None] + ph[0, :, h]) for h in range(3))
    pos = sum(0.12 / (h + 1) * torch.sin(1.6 * math.pi * base[h] * tk[:, None] + ph[1, :, h]) for h in range(3))
    R_br_c = so3_exp(torch.tensor([0.6, -1.2, 0.9], dtype=F64))
    p_br_c = torch.tensor([0.03, 0.06, -0.01], dtype=F64)
    R0 = R_br_c.T  # nominal camera attitude R_w_c = I: looking along +z at the board
    so3 = SO3Spline(R0 @ so3_exp(phi), t0_ns, knot_ns, order)
    pos_spline = RnSpline(pos + torch.tensor([0.2, 0.2, -0.9], dtype=F64), t0_ns, knot_ns, order)
    gravity_w = torch.tensor([0.1, 1.0, 0.15], dtype=F64)
    gravity_w = 9.81 * gravity_w / gravity_w.norm()
    n = int(duration_s * imu_rate_hz)
    t_imu_ns = torch.round(torch.arange(n, dtype=F64) / imu_rate_hz * 1e9).to(torch.int64)
    sg, sa = SIGMA_G * math.sqrt(imu_rate_hz), SIGMA_A * math.sqrt(imu_rate_hz)
    camera = PinholeRadtan(640, 480, 420.0, 418.0, 320.0, 240.0, (-0.12, 0.03, 1e-4, -2e-4, 0.0))
    camera.requires_grad_(False)
    gx, gy = np.meshgrid(np.arange(6) * 0.08, np.arange(6) * 0.08, indexing="xy")
    board = np.stack([gx.ravel(), gy.ravel(), np.zeros(36)], axis=1)
    t_cam = np.arange(int(duration_s * cam_rate_hz)) / cam_rate_hz + 0.01
    t_cam_ns = np.round(t_cam * 1e9).astype(np.int64)
    with torch.no_grad():
        gyro = predict_gyro(so3, t_imu_ns) + sg * torch.randn(n, 3, generator=gen, dtype=F64)
        accel = predict_accel(so3, pos_spline, t_imu_ns, gravity_w) + sa * torch.randn(n, 3, generator=gen, dtype=F64)
        tc = torch.as_tensor(t_cam_ns)
        R_w_c = so3.rotation(tc) @ R_br_c
        p_w_c = pos_spline.evaluate(tc) + so3.rotation(tc) @ p_br_c
        p_c = torch.einsum("gji,gpj->gpi", R_w_c, torch.as_tensor(board)[None] - p_w_c[:, None])
        uv, valid = camera.project(p_c)
        uv = uv + pixel_sigma * torch.randn(uv.shape, generator=gen, dtype=F64)
    uv, valid = uv.numpy(), valid.numpy()
    valid = valid & (uv[..., 0] > 0) & (uv[..., 0] < 639) & (uv[..., 1] > 0) & (uv[..., 1] < 479)
    uv = np.where(valid[..., None], uv, -1.0)
    dets = GridDetections(t_cam_ns, uv, valid, board, 640, 480, "cam")
    gap = np.mod(t_cam, period_s) >= period_s - gap_s
    odd = np.floor(t_cam / period_s).astype(np.int64) % 2 == 1
    enough = valid.sum(1) >= 8
    scene = Scene(t_imu_ns, gyro, accel, camera, dets, ~gap & enough, gap & odd & enough, gap & ~odd & enough,
                  R_br_c, p_br_c, gravity_w, pixel_sigma, imu_rate_hz)
    return scene if device is None else scene.to(device)


def subset(d: GridDetections, mask: np.ndarray) -> GridDetections:
    return GridDetections(d.t_ns[mask], d.pixels[mask], d.valid[mask], d.board_points, d.width, d.height, d.name)


def flatten(d: GridDetections, device=None):
    """(t_ns (M,) int64, uv (M, 2), points_w (M, 3)) of every valid observation, on ``device``."""
    g, p = np.nonzero(d.valid)
    return (torch.as_tensor(d.t_ns[g], device=device), torch.as_tensor(d.pixels[g, p], dtype=F64, device=device),
            torch.as_tensor(d.board_points[p], dtype=F64, device=device))


# ----------------------------------------------------------------------------------------- the inner solve
class TrajectoryProblem:
    """The batch solve of the trajectory for a given camera extrinsic (the inner problem).

    Variables (reused across solves, so a solution warm-starts the next one): SO3Knots R_w_br and RnKnots
    p_w_br on one grid (``knot_dt_s``), S2Var gravity, VectorVar gyro / accel biases.
    Costs: GyroCost, AccelCost (whitened by the noise densities), SO3Cost and PositionCost on the training
    board poses mapped to br through theta (weights 1 / sigma_rot, 1 / sigma_pos), knot regularisation.
    """

    def __init__(self, scene: Scene, R_br_c0: Tensor, p_br_c0: Tensor, knot_dt_s: float = 0.05,
                 sigma_rot: float = 5e-4, sigma_pos: float = 5e-4):
        self.scene = scene
        dev = scene.device
        # OpenCV PnP on the host, refined on the camera's device and returned there
        self.poses = board_poses(subset(scene.detections, scene.train), scene.camera)
        self.t_pose_ns = self.poses.t_ns
        dt_ns = int(round(knot_dt_s * 1e9))
        t0 = int(scene.t_imu_ns[0])
        R_b, p_b = self.body_poses(R_br_c0, p_br_c0)
        t_end = int(scene.t_imu_ns[-1])
        n_knots = SO3Spline.from_range(t0, t_end, dt_ns, device=dev).num_knots  # the grid covers every IMU sample
        with torch.no_grad():
            rot = fit_so3_spline(self.t_pose_ns, R_b.detach(), t0, dt_ns, n_knots=n_knots)
            pos = fit_rn_spline(self.t_pose_ns, p_b.detach(), t0, dt_ns, n_knots=n_knots, reg=1e-6)
            # gravity: the mean specific force in w is a_mean - g ~ -g over a to-and-fro motion
            f_w = (rot.rotation(scene.t_imu_ns) @ scene.accel[..., None])[..., 0]
        self.so3 = optim.SO3Knots.from_spline(rot, name="R_w_br")
        self.pos = optim.RnKnots.from_spline(pos, name="p_w_br")
        g0 = -f_w.mean(0)
        self.gravity = optim.S2Var(9.81 * g0 / g0.norm())
        self.bg = optim.VectorVar(torch.zeros(3, dtype=F64, device=dev), name="gyro_bias")
        self.ba = optim.VectorVar(torch.zeros(3, dtype=F64, device=dev), name="accel_bias")
        self.sigma_rot, self.sigma_pos = sigma_rot, sigma_pos
        self.warm: optim.Values | None = None

    def body_poses(self, R_br_c: Tensor, p_br_c: Tensor) -> tuple[Tensor, Tensor]:
        """R_w_br (P, 3, 3), p_w_br (P, 3) implied by the board poses and the extrinsic (differentiable)."""
        R_w_br = self.poses.R_w_c @ R_br_c.T
        return R_w_br, self.poses.p_w_c - (R_w_br @ p_br_c[:, None])[..., 0]

    def problem(self, R_br_c: Tensor, p_br_c: Tensor) -> optim.Problem:
        s = self.scene
        R_b, p_b = self.body_poses(R_br_c, p_br_c)
        rate = s.rate_hz
        return optim.Problem([
            optim.GyroCost(s.t_imu_ns, s.gyro, self.so3, weight=1.0 / (SIGMA_G * math.sqrt(rate)), bias=self.bg),
            optim.AccelCost(s.t_imu_ns, s.accel, self.so3, self.pos, gravity=self.gravity,
                            weight=1.0 / (SIGMA_A * math.sqrt(rate)), bias=self.ba),
            optim.SO3Cost(self.t_pose_ns, R_b, self.so3, weight=1.0 / self.sigma_rot),
            optim.PositionCost(self.t_pose_ns, p_b, self.pos, weight=1.0 / self.sigma_pos),
            optim.KnotRegularization(self.so3, 1e-3), optim.KnotRegularization(self.pos, 1e-3, name="reg_pos"),
        ])

    def solve(self, R_br_c: Tensor, p_br_c: Tensor, differentiable: bool = True,
              config: optim.SolverConfig = TIGHT, warm: bool = True) -> optim.Solution:
        """x*(theta); with ``differentiable`` its values carry the implicit gradient to R_br_c, p_br_c."""
        prob = self.problem(R_br_c, p_br_c)
        sol = optim.solve(prob, initial=self.warm if warm else None, config=config,
                          differentiable=differentiable, implicit_hessian="exact")
        if warm:
            self.warm = sol.values.detach()
        return sol


class HeldOutReprojection:
    """Downstream loss: 0.5 mean |pi(x_c) - uv|^2 / sigma_px^2 over the observations of the frames ``mask``
    (default: the held-out set), with x_c from the continuous-time reprojection (``optim.VisualProjectionCost``)
    at the trajectory ``so3``/``pos`` and the extrinsic passed in (plain autograd in both)."""

    def __init__(self, scene: Scene, so3: optim.SO3Knots, pos: optim.RnKnots, mask: np.ndarray | None = None):
        dev = scene.device
        t, uv, pw = flatten(subset(scene.detections, scene.held_out if mask is None else mask), dev)
        self.R_var = optim.SO3Var(torch.eye(3, dtype=F64, device=dev), name="R_br_c")
        self.p_var = optim.VectorVar(torch.zeros(3, dtype=F64, device=dev), name="p_br_c")
        self.cost = optim.VisualProjectionCost(t, uv, pw, so3, pos, scene.camera.project, self.R_var, self.p_var,
                                               weight=1.0 / scene.pixel_sigma, name="held_out")
        self.so3, self.pos = so3, pos

    def __call__(self, values: optim.Values, R_br_c: Tensor, p_br_c: Tensor) -> Tensor:
        vals = optim.Values({self.so3: values[self.so3], self.pos: values[self.pos], self.R_var: R_br_c,
                             self.p_var: p_br_c})
        r = self.cost.residual(vals)
        return 0.5 * r.pow(2).sum() / r.shape[0]

    def rms_px(self, values: optim.Values, R_br_c: Tensor, p_br_c: Tensor) -> float:
        """RMS of the 2-D reprojection error over the observations [px] (no graph)."""
        with torch.no_grad():
            return math.sqrt(2.0 * float(self(values, R_br_c, p_br_c))) * self.cost_sigma

    @property
    def cost_sigma(self) -> float:
        return 1.0 / float(self.cost.weight)


# ------------------------------------------------------------------------------------------- refinement
def extrinsic(R0: Tensor, p0: Tensor, x: Tensor) -> tuple[Tensor, Tensor]:
    """theta from the refined coordinates x (6,) = (phi / 0.01 rad, dp / 0.01 m): R0 Exp(phi), p0 + dp."""
    return R0 @ so3_exp(0.01 * x[:3]), p0 + 0.01 * x[3:]


def downstream_loss(x: Tensor, R0: Tensor, p0: Tensor, inner: TrajectoryProblem, held: HeldOutReprojection,
                    warm: bool = True) -> Tensor:
    """Held-out loss as a function of the refinement coordinates x (6,): inner solve + reprojection."""
    R, p = extrinsic(R0, p0, x)
    sol = inner.solve(R, p, warm=warm)
    return held(sol.values, R, p)


@dataclass
class Config:
    """Sizes (recording length [s], IMU / camera rates [Hz]), L-BFGS iterations, seed, and the start error
    (rotation [deg] about a fixed axis, position [m] along a fixed direction). Presets: full(), small()."""

    duration_s: float = 8.0
    imu_rate_hz: float = 100.0
    cam_rate_hz: float = 20.0
    iterations: int = 12
    seed: int = 0
    rot_error_deg: float = 2.0
    pos_error_m: float = 0.02
    device: str = "cpu"

    @classmethod
    def full(cls) -> "Config":
        return cls()

    @classmethod
    def small(cls) -> "Config":
        return cls(duration_s=4.0, imu_rate_hz=50.0, cam_rate_hz=15.0, iterations=6)


@dataclass
class Report:
    """Per extrinsic (the wrong start, the true one, the end-to-end refinement, the re-run batch solve): errors
    against the truth (rotation deg, position mm) and the held-out / test reprojection RMS (px) predicted by
    the inner solve at it; the end-to-end loss curve; timings [s]."""

    start: dict = field(default_factory=dict)
    truth: dict = field(default_factory=dict)
    end_to_end: dict = field(default_factory=dict)
    batch: dict = field(default_factory=dict)
    loss_curve: list = field(default_factory=list)
    seconds_end_to_end: float = 0.0
    seconds_batch: float = 0.0
    seconds: float = 0.0


def wrong_start(scene: Scene, cfg: Config) -> tuple[Tensor, Tensor]:
    """The truth moved by cfg.rot_error_deg about a fixed axis and cfg.pos_error_m along a fixed direction."""
    axis = torch.tensor([1.0, -2.0, 0.5], dtype=F64, device=scene.device)
    d = torch.tensor([1.0, 1.0, -1.0], dtype=F64, device=scene.device)
    return (scene.R_br_c @ so3_exp(math.radians(cfg.rot_error_deg) * axis / axis.norm()),
            scene.p_br_c + cfg.pos_error_m * d / d.norm())


def score(scene: Scene, inner: "TrajectoryProblem", held: HeldOutReprojection, test: HeldOutReprojection,
          R: Tensor, p: Tensor) -> dict:
    """Errors of an extrinsic against the truth and the reprojection RMS [px] it gives on the held-out and the
    test frames, both predicted by the inner solve at that extrinsic (cold start: independent of history)."""
    with torch.no_grad():
        sol = inner.solve(R, p, differentiable=False, warm=False)
        return {"rotation_deg": math.degrees(float(so3_log(scene.R_br_c.T @ R).norm())),
                "position_mm": 1e3 * float((p - scene.p_br_c).norm()),
                "held_out_rms_px": held.rms_px(sol.values, R, p), "test_rms_px": test.rms_px(sol.values, R, p)}


def batch_resolve(scene: Scene, inner: "TrajectoryProblem", R0: Tensor, p0: Tensor):
    """The reference: the batch solve with the extrinsic free (IMU factors + continuous-time reprojection of
    the training detections, Huber 3 px), from the wrong start and the trajectory solved at it (inner.warm).
    Returns (R_br_c, p_br_c, Solution)."""
    t, uv, pw = flatten(subset(scene.detections, scene.train), scene.device)
    R_var, p_var = optim.SO3Var(R0, name="R_br_c"), optim.VectorVar(p0, name="p_br_c")
    rate = scene.rate_hz
    costs = [optim.GyroCost(scene.t_imu_ns, scene.gyro, inner.so3, weight=1.0 / (SIGMA_G * math.sqrt(rate)),
                            bias=inner.bg),
             optim.AccelCost(scene.t_imu_ns, scene.accel, inner.so3, inner.pos, gravity=inner.gravity,
                             weight=1.0 / (SIGMA_A * math.sqrt(rate)), bias=inner.ba),
             optim.VisualProjectionCost(t, uv, pw, inner.so3, inner.pos, scene.camera.project, R_var, p_var,
                                        weight=1.0 / scene.pixel_sigma, loss=optim.HuberLoss(3.0 / scene.pixel_sigma)),
             optim.KnotRegularization(inner.so3, 1e-3), optim.KnotRegularization(inner.pos, 1e-3, name="reg_pos")]
    init = optim.Values(inner.warm)
    init[R_var], init[p_var] = R0, p0
    sol = optim.solve(optim.Problem(costs), initial=init, config=replace(TIGHT, function_tolerance=1e-12))
    return sol[R_var], sol[p_var], sol


def run(cfg: Config, verbose: bool = True) -> Report:
    """Simulate, refine end to end, re-run the batch solve, print the comparison."""
    tic = time.perf_counter()
    say = print if verbose else (lambda *a, **k: None)
    scene = simulate_scene(cfg.seed, cfg.duration_s, cfg.imu_rate_hz, cfg.cam_rate_hz,
                           device=resolve_device(cfg.device, "--device"))
    R0, p0 = wrong_start(scene, cfg)
    inner = TrajectoryProblem(scene, R0, p0)
    held = HeldOutReprojection(scene, inner.so3, inner.pos)
    test = HeldOutReprojection(scene, inner.so3, inner.pos, scene.test)
    say(f"{cfg.duration_s:g} s, IMU {cfg.imu_rate_hz:g} Hz, camera {cfg.cam_rate_hz:g} Hz: "
        f"{int(scene.train.sum())} training, {int(scene.held_out.sum())} held-out and {int(scene.test.sum())} test "
        f"frames; start {cfg.rot_error_deg:g} deg / {1e3 * cfg.pos_error_m:g} mm off")
    rep = Report()
    rep.start = score(scene, inner, held, test, R0, p0)
    rep.truth = score(scene, inner, held, test, scene.R_br_c, scene.p_br_c)
    with torch.no_grad():
        sol0 = inner.solve(R0, p0, differentiable=False)  # warm start of both methods
    # --- end-to-end: L-BFGS on the held-out loss through the implicit gradients of the inner solve
    t_e2e = time.perf_counter()
    x = torch.zeros(6, dtype=F64, device=scene.device, requires_grad=True)
    opt = torch.optim.LBFGS([x], lr=1.0, max_iter=cfg.iterations, history_size=10, line_search_fn="strong_wolfe",
                            tolerance_grad=1e-10, tolerance_change=1e-14)

    def closure():
        opt.zero_grad()
        loss = downstream_loss(x, R0, p0, inner, held)
        loss.backward()
        rep.loss_curve.append(float(loss.detach()))
        return loss

    opt.step(closure)
    R1, p1 = (v.detach() for v in extrinsic(R0, p0, x.detach()))
    rep.seconds_end_to_end = time.perf_counter() - t_e2e
    rep.end_to_end = score(scene, inner, held, test, R1, p1)
    # --- reference: re-run the batch solve with the extrinsic free
    t_b = time.perf_counter()
    inner.warm = sol0.values.detach()
    R2, p2, sol2 = batch_resolve(scene, inner, R0, p0)
    rep.seconds_batch = time.perf_counter() - t_b
    rep.batch = score(scene, inner, held, test, R2, p2)
    rep.seconds = time.perf_counter() - tic
    say(f"downstream (held-out) loss, L-BFGS, {len(rep.loss_curve)} evaluations: "
        + " ".join(f"{v:.4g}" for v in rep.loss_curve))
    say(f"batch re-solve: {sol2.summary.brief()}")
    say(f"{'':24s} {'rotation':>10s} {'position':>10s} {'held-out RMS':>13s} {'test RMS':>9s} {'time':>6s}")
    say(f"{'':24s} {'[deg]':>10s} {'[mm]':>10s} {'[px]':>13s} {'[px]':>9s} {'[s]':>6s}")
    for name, row, sec in (("wrong start", rep.start, math.nan), ("(true extrinsic)", rep.truth, math.nan),
                           ("end-to-end refinement", rep.end_to_end, rep.seconds_end_to_end),
                           ("batch re-solve", rep.batch, rep.seconds_batch)):
        say(f"{name:24s} {row['rotation_deg']:10.4f} {row['position_mm']:10.3f} {row['held_out_rms_px']:13.4f} "
            f"{row['test_rms_px']:9.4f} {sec:6.1f}")
    say(f"total {rep.seconds:.1f} s on {scene.device} (torch threads: {torch.get_num_threads()})")
    return rep


def main(argv: list[str] | None = None) -> Report:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--size", choices=("full", "small"), default="full")
    p.add_argument("--iterations", type=int)
    p.add_argument("--seed", type=int)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--device", default="cpu", help="cpu (default), cuda or cuda:N")
    a = p.parse_args(argv)
    try:
        resolve_device(a.device, "--device")
    except ConfigError as exc:
        p.error(str(exc))
    torch.set_num_threads(a.threads)
    cfg = Config.full() if a.size == "full" else Config.small()
    over = {k: v for k, v in (("iterations", a.iterations), ("seed", a.seed)) if v is not None}
    return run(replace(cfg, device=a.device, **over))


if __name__ == "__main__":
    main(sys.argv[1:])
