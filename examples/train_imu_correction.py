"""Training through calibration: learn an IMU correction end to end through the alignment layers.

A rig carries a reference IMU ``br`` (well calibrated) and a second, cheap IMU ``bi`` of a model with a
*systematic* error: gyroscope scale/misalignment and triad rotation, gyroscope and accelerometer biases,
accelerometer scale/misalignment (eKalibr's IMU model, ``sensors.ImuIntrinsics``). The closed-form
initialiser does not model these, so they bias its estimates of the extrinsics of ``bi``:

    gyro of bi  --align_imu_rotation-->  R_br_bi, dt_bi_to_br   (Kabsch + Gauss-Newton, fixed spline)
    accel of bi --InertialAlignment-->   p_br_bi                (closed form, uses R_br_bi above)

A learnable per-IMU-model correction (:class:`ImuCorrection`, 24 parameters)

    omega_corr = (I + G) omega_meas - b_g        f_corr = (I + A) f_meas - b_a

is applied to the raw samples of ``bi`` *before* the two layers, and trained with Adam on a loss defined on
the layers' outputs only (rotation, time-offset and lever-arm errors against the simulator's truth),
over many simulated rigs (random extrinsics, time offsets and motions; the same IMU model). The
gradient reaches the correction through the layers' autograd graphs: the unrolled Gauss-Newton of
``align_imu_rotation`` and the closed-form solves of ``InertialAlignment``. Evaluation re-runs the whole
(non-differentiable parts included) initialiser on held-out rigs with and without the learned correction.

What is held fixed during training (see docs/differentiable.md): the spline of the reference gyro
(``fit_gyro_spline`` returns no graph; it does not depend on the correction anyway), the
cross-correlation start ``dt_init`` of the rotation stage (a discrete argmax) and the time offset that fixes
``InertialAlignment``'s quadrature (a constructor float): both come from a first, uncorrected pass and stay
constant, so the training loss is a smooth function of the correction whose gradient is exact (checked
against central differences in tests/test_examples.py). Evaluation recomputes both from scratch.

Run (one CPU thread):

    python examples/train_imu_correction.py                 # full size
    python examples/train_imu_correction.py --size small    # the reduced size of the tests
    python examples/train_imu_correction.py --steps 40 --train-rigs 8
    python examples/train_imu_correction.py --device cuda   # on a GPU (a clear error where there is none)

Device: the rigs are simulated on the CPU (seeded CPU generators, so the data do not depend on the device) and
then moved to ``--device``; the spline fit, both layers, the correction and the optimiser run there.

Frames: w = the spline world (the reference IMU at its first knot), br = reference IMU, bi = IMU under
test. Units: rad, m, s (printed as deg, mm, ms). t_br = t_bi + dt_bi_to_br.
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import dataclass, field, replace

import torch
from torch import nn

from ekalibr_torch import ConfigError, resolve_device
from ekalibr_torch.align import InertialAlignment, align_imu_rotation, fit_gyro_spline
from ekalibr_torch.lie import so3_exp, so3_log
from ekalibr_torch.sensors import ImuIntrinsics, predict_accel, predict_gyro, upper_triangular
from ekalibr_torch.spline import RnSpline, SO3Spline
from ekalibr_torch.testing import random_rotations

Tensor = torch.Tensor
F64 = torch.float64
SIGMA_G = 1.87e-4  # gyro white-noise density [rad/s/sqrt(Hz)] (eKalibr dataset configs)
SIGMA_A = 1.86e-3  # accel white-noise density [m/s^2/sqrt(Hz)]
GRAVITY_NORM = 9.81


def systematic_error() -> ImuIntrinsics:
    """The IMU model's systematic error (the same on every rig): what the correction has to undo.

    About 0.5 deg of triad misalignment and 1-2 % scale errors, 0.01 rad/s gyro bias and 0.1 m/s^2 accel
    bias: a consumer MEMS part without factory calibration.
    """
    return ImuIntrinsics(
        gyro_bias=torch.tensor([0.010, -0.008, 0.012], dtype=F64),
        accel_bias=torch.tensor([0.08, -0.05, 0.10], dtype=F64),
        gyro_map=torch.tensor([1.02, 0.985, 1.01, 0.006, -0.004, 0.008], dtype=F64),
        accel_map=torch.tensor([1.01, 0.99, 1.005, 0.004, -0.003, 0.002], dtype=F64),
        R_g_a=so3_exp(torch.tensor([0.004, -0.006, 0.003], dtype=F64)),
    )


# ------------------------------------------------------------------------------------------- simulated rigs
@dataclass
class Rig:
    """One simulated recording of the two IMUs and its truth.

    t_br_ns / t_bi_ns: (N,) int64 stamps on each IMU's clock. gyro_*: (N, 3) rad/s, accel_*: (N, 3) m/s^2
    (frames br and bi). Truth: R_br_bi (3, 3), p_br_bi (3,) m, dt_bi_to_br s.
    spline: the SO3Spline R_w_br fitted to the reference gyro (no graph; computed once).
    dt_init: dt_bi_to_br of an uncorrected first pass (cross-correlation + Gauss-Newton), s.
    inertial: the InertialAlignment layer built with dt_init (its quadrature offset, fixed in training).
    """

    t_br_ns: Tensor
    gyro_br: Tensor
    accel_br: Tensor
    t_bi_ns: Tensor
    gyro_bi: Tensor
    accel_bi: Tensor
    R_br_bi: Tensor
    p_br_bi: Tensor
    dt_bi_to_br: float
    spline: SO3Spline | None = None
    dt_init: float = 0.0
    inertial: InertialAlignment | None = None

    def to(self, device) -> "Rig":
        """The samples and the truth on ``device`` (before :func:`prepare`: the spline and layer are made there)."""
        if self.spline is not None:
            raise ValueError("Rig.to: move the rig before prepare()")
        return replace(self, **{f: getattr(self, f).to(device) for f in (
            "t_br_ns", "gyro_br", "accel_br", "t_bi_ns", "gyro_bi", "accel_bi", "R_br_bi", "p_br_bi")})


def _motion(gen: torch.Generator, t_s: Tensor, rot_amp: float = 0.5, pos_amp: float = 0.15):
    """Rotation vectors (n, 3) [rad] and positions (n, 3) [m]: sums of 3 sinusoids per axis, random phases
    and frequency scales (0.25-1.4 Hz), i.e. hand-held calibration motion about all axes."""
    base = torch.tensor([0.31, 0.73, 1.13], dtype=F64)
    ph = 2 * math.pi * torch.rand(2, 3, 3, generator=gen, dtype=F64)
    fs = 0.8 + 0.4 * torch.rand(2, 3, generator=gen, dtype=F64)
    phi = sum(rot_amp / (h + 1) * torch.sin(2 * math.pi * base[h] * fs[0] * t_s[:, None] + ph[0, :, h])
              for h in range(3))
    pos = sum(pos_amp / (h + 1) * torch.sin(1.6 * math.pi * base[h] * fs[1] * t_s[:, None] + ph[1, :, h])
              for h in range(3))
    return phi, pos


def simulate_rig(seed: int, duration_s: float = 10.0, rate_hz: float = 200.0,
                 error: ImuIntrinsics | None = None, noise: bool = True, device=None) -> Rig:
    """A random rig (extrinsic rotation uniform on SO(3), lever arm in a 12 cm cube, |dt| <= 10 ms) and
    its IMU samples from the library's IMU model (``predict_gyro`` / ``predict_accel``) plus white noise.

    The truth is a cubic SO3Spline / RnSpline pair with 20 ms knots; ``error`` (default
    :func:`systematic_error`) is applied to the IMU under test only. Simulated on the CPU, returned on
    ``device`` (None: the CPU).
    """
    gen = torch.Generator().manual_seed(int(seed))
    error = systematic_error() if error is None else error
    knot_ns, order, t0_ns = 20_000_000, 4, -1_000_000_000
    n_knots = int(math.ceil((duration_s + 2.0) / 0.02)) + order
    t_knots = (t0_ns + (torch.arange(n_knots, dtype=F64) - 1) * knot_ns) * 1e-9
    phi, pos = _motion(gen, t_knots)
    so3 = SO3Spline(so3_exp(phi), t0_ns, knot_ns, order)
    pos_spline = RnSpline(pos, t0_ns, knot_ns, order)
    gravity_w = torch.tensor([0.1, 1.0, 0.15], dtype=F64)
    gravity_w = GRAVITY_NORM * gravity_w / gravity_w.norm()
    R_br_bi = random_rotations(1, generator=gen)[0]
    p_br_bi = 0.12 * (torch.rand(3, generator=gen, dtype=F64) - 0.5)
    dt_bi_to_br = float(0.02 * (torch.rand((), generator=gen, dtype=F64) - 0.5))
    n = int(duration_s * rate_hz)
    t_br_ns = torch.round(torch.arange(n, dtype=F64) / rate_hz * 1e9).to(torch.int64)
    t_bi_ns = t_br_ns + 1_300_000  # the second IMU samples 1.3 ms later on its own clock
    sg, sa = (SIGMA_G * math.sqrt(rate_hz), SIGMA_A * math.sqrt(rate_hz)) if noise else (0.0, 0.0)
    white = lambda s: s * torch.randn(n, 3, generator=gen, dtype=F64)  # noqa: E731
    with torch.no_grad():
        gyro_br = predict_gyro(so3, t_br_ns) + white(sg)
        accel_br = predict_accel(so3, pos_spline, t_br_ns, gravity_w) + white(sa)
        gyro_bi = predict_gyro(so3, t_bi_ns, R_br_bi, dt_bi_to_br, error) + white(sg)
        accel_bi = predict_accel(so3, pos_spline, t_bi_ns, gravity_w, R_br_bi, p_br_bi, dt_bi_to_br, error) + white(sa)
    rig = Rig(t_br_ns, gyro_br, accel_br, t_bi_ns, gyro_bi, accel_bi, R_br_bi, p_br_bi, dt_bi_to_br)
    return rig if device is None else rig.to(device)


def inertial_layer(rig: Rig, dt_bi_to_br: float, spline: SO3Spline) -> InertialAlignment:
    """InertialAlignment of (br, bi) over the spline range (0.1 s padding), quadrature at ``dt_bi_to_br``."""
    lo, hi = spline.t_min_ns * 1e-9 + 0.1, spline.t_max_ns * 1e-9 - 0.1
    return InertialAlignment([rig.t_br_ns, rig.t_bi_ns], [0.0, float(dt_bi_to_br)], t_range_s=(lo, hi),
                             accel_noise_density=SIGMA_A, gravity_norm=GRAVITY_NORM, check=False)


def prepare(rig: Rig) -> Rig:
    """Fit the reference spline and run the uncorrected rotation stage once (dt_init, the inertial layer)."""
    spline, _ = fit_gyro_spline(rig.t_br_ns, rig.gyro_br, dt_ns=50_000_000)
    spline.requires_grad_(False)  # a fixed input here: no graph through its knots (2x faster backward)
    with torch.no_grad():
        _, dt, _ = align_imu_rotation(spline, rig.t_bi_ns, rig.gyro_bi, ref_t_ns=rig.t_br_ns, ref_gyro=rig.gyro_br)
    return replace(rig, spline=spline, dt_init=float(dt), inertial=inertial_layer(rig, float(dt), spline))


# -------------------------------------------------------------------------------------------- the network
class ImuCorrection(nn.Module):
    """Learnable affine correction of one IMU model's raw samples (identity at initialisation).

    omega_corr = (I + 1e-2 G) omega_meas - 1e-2 b_g   [rad/s]
    f_corr     = (I + 1e-2 A) f_meas     - 1e-1 b_a   [m/s^2]

    G, A: (3, 3) parameters (scale, misalignment, triad rotation), b_g, b_a: (3,) biases. The fixed
    scale factors make every parameter O(1) for the expected errors (1 % maps, 0.01 rad/s, 0.1 m/s^2), so
    one Adam learning rate suits all of them. Inputs (N, 3) in the IMU's frame; outputs (N, 3).
    """

    def __init__(self, dtype=F64, device=None):
        super().__init__()
        self.gyro_matrix = nn.Parameter(torch.zeros(3, 3, dtype=dtype, device=device))
        self.gyro_bias = nn.Parameter(torch.zeros(3, dtype=dtype, device=device))
        self.accel_matrix = nn.Parameter(torch.zeros(3, 3, dtype=dtype, device=device))
        self.accel_bias = nn.Parameter(torch.zeros(3, dtype=dtype, device=device))

    def gyro(self, omega: Tensor) -> Tensor:
        return omega + 1e-2 * omega @ self.gyro_matrix.T - 1e-2 * self.gyro_bias

    def accel(self, f: Tensor) -> Tensor:
        return f + 1e-2 * f @ self.accel_matrix.T - 1e-1 * self.accel_bias


# ---------------------------------------------------------------------------------- calibration and loss
# Gauss-Newton steps of the rotation stage. With a graph they all run (each contracts the error of the
# unrolled derivative ~100x on these rigs), so 5 give the implicit-function derivative to ~1e-10.
GN_ITERATIONS = 5

@dataclass
class Estimate:
    """Calibration of bi: R_br_bi (3, 3), dt_bi_to_br 0-d [s], p_br_bi (3,) [m] (graphs to the correction)."""

    R_br_bi: Tensor
    dt_bi_to_br: Tensor
    p_br_bi: Tensor


def calibrate(rig: Rig, correction: ImuCorrection | None, frozen: bool = True) -> Estimate:
    """The two alignment layers on the (corrected) samples of bi.

    frozen=True (training): the rotation stage starts from ``rig.dt_init`` (no cross-correlation) and the
    inertial layer is the prepared one (quadrature at dt_init), so the result is a smooth function of the
    correction. frozen=False (evaluation): the full initialiser path, cross-correlation and an inertial
    layer rebuilt at the newly estimated offset.
    """
    gyro = rig.gyro_bi if correction is None else correction.gyro(rig.gyro_bi)
    accel = rig.accel_bi if correction is None else correction.accel(rig.accel_bi)
    R, dt, _ = align_imu_rotation(rig.spline, rig.t_bi_ns, gyro, dt_init=rig.dt_init if frozen else None,
                                  ref_t_ns=rig.t_br_ns, ref_gyro=rig.gyro_br, iterations=GN_ITERATIONS)
    layer = rig.inertial if frozen else inertial_layer(rig, float(dt.detach()), rig.spline)
    res = layer(rig.spline, [rig.accel_br, accel], [torch.eye(3, dtype=F64, device=R.device), R])
    return Estimate(R, dt, res.p_br_bi[1])


# loss scales: 0.1 deg, 0.05 ms and 1 mm of error each cost 1
LOSS_SIGMA = {"rotation_rad": math.radians(0.1), "dt_s": 5e-5, "position_m": 1e-3}


def calibration_loss(est: Estimate, rig: Rig) -> Tensor:
    """|Log(R_true^T R)|^2 / s_R^2 + (dt - dt_true)^2 / s_t^2 + |p - p_true|^2 / s_p^2 (0-d, dimensionless)."""
    e_r = so3_log(rig.R_br_bi.T @ est.R_br_bi)
    return (e_r.pow(2).sum() / LOSS_SIGMA["rotation_rad"] ** 2
            + (est.dt_bi_to_br - rig.dt_bi_to_br).pow(2) / LOSS_SIGMA["dt_s"] ** 2
            + (est.p_br_bi - rig.p_br_bi).pow(2).sum() / LOSS_SIGMA["position_m"] ** 2)


def errors(est: Estimate, rig: Rig) -> dict:
    """Absolute calibration errors of one rig: rotation [deg], time offset [ms], lever arm [mm]."""
    with torch.no_grad():
        return {"rotation_deg": math.degrees(float(so3_log(rig.R_br_bi.T @ est.R_br_bi).norm())),
                "dt_ms": abs(float(est.dt_bi_to_br) - rig.dt_bi_to_br) * 1e3,
                "position_mm": float((est.p_br_bi - rig.p_br_bi).norm()) * 1e3}


def evaluate(rigs: list[Rig], correction: ImuCorrection | None) -> dict:
    """RMS over rigs of each error (full initialiser path, no graph)."""
    with torch.no_grad():
        errs = [errors(calibrate(r, correction, frozen=False), r) for r in rigs]
    return {k: math.sqrt(sum(e[k] ** 2 for e in errs) / len(errs)) for k in errs[0]}


def mean_loss(rigs: list[Rig], correction: ImuCorrection | None) -> float:
    with torch.no_grad():
        return sum(float(calibration_loss(calibrate(r, correction), r)) for r in rigs) / len(rigs)


# ----------------------------------------------------------------------------------------------- training
@dataclass
class Config:
    """Sizes and optimiser settings. Presets: ``Config.full()`` (the printed figures) and ``Config.small()``.

    optimizer: "lbfgs" (default: full-batch L-BFGS with a strong-Wolfe line search, ``steps`` iterations;
    the right tool for 24 parameters and a smooth least-squares loss) or "adam" (``steps`` minibatch steps
    of ``batch`` rigs, cosine learning-rate decay from ``lr``; what a larger network would use).
    """

    train_rigs: int = 16
    test_rigs: int = 8
    duration_s: float = 10.0
    rate_hz: float = 200.0
    optimizer: str = "lbfgs"
    steps: int = 20
    batch: int = 4
    lr: float = 0.1
    seed: int = 0
    device: str = "cpu"

    @classmethod
    def full(cls) -> "Config":
        return cls()

    @classmethod
    def small(cls) -> "Config":
        return cls(train_rigs=5, test_rigs=2, duration_s=4.0, rate_hz=100.0, steps=12)


@dataclass
class Report:
    """Figures of a run. loss_curve: the training loss at every evaluation (L-BFGS: every closure call,
    line-search trials included; Adam: every minibatch); train/test losses (mean over rigs) and RMS errors
    on the held-out rigs before and after training; wall time [s]; the learned correction."""

    loss_curve: list = field(default_factory=list)
    train_loss_before: float = math.nan
    train_loss_after: float = math.nan
    test_loss_before: float = math.nan
    test_loss_after: float = math.nan
    errors_before: dict = field(default_factory=dict)
    errors_after: dict = field(default_factory=dict)
    seconds: float = 0.0
    correction: ImuCorrection | None = None


def make_rigs(cfg: Config) -> tuple[list[Rig], list[Rig]]:
    """Training rigs (seeds seed*1000 + i) and held-out rigs (seeds seed*1000 + 500 + i)."""
    dev = resolve_device(cfg.device, "--device")
    mk = lambda s: prepare(simulate_rig(s, cfg.duration_s, cfg.rate_hz, device=dev))  # noqa: E731
    train_rigs = [mk(cfg.seed * 1000 + i) for i in range(cfg.train_rigs)]
    test_rigs = [mk(cfg.seed * 1000 + 500 + i) for i in range(cfg.test_rigs)]
    return train_rigs, test_rigs


def batch_loss(rigs: list[Rig], correction: ImuCorrection) -> Tensor:
    """Mean calibration loss over rigs (0-d, with the graph to the correction's parameters)."""
    return sum(calibration_loss(calibrate(r, correction), r) for r in rigs) / len(rigs)


def fit(correction: ImuCorrection, rigs: list[Rig], cfg: Config) -> list[float]:
    """Train ``correction`` on ``rigs``; returns the loss curve."""
    curve: list[float] = []
    if cfg.optimizer == "lbfgs":
        opt = torch.optim.LBFGS(correction.parameters(), lr=1.0, max_iter=cfg.steps, history_size=20,
                                line_search_fn="strong_wolfe", tolerance_grad=1e-9, tolerance_change=1e-12)

        def closure():
            opt.zero_grad()
            loss = batch_loss(rigs, correction)
            loss.backward()
            curve.append(float(loss.detach()))
            return loss

        opt.step(closure)
    elif cfg.optimizer == "adam":
        opt = torch.optim.Adam(correction.parameters(), lr=cfg.lr)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=cfg.steps, eta_min=cfg.lr * 0.05)
        order = torch.Generator().manual_seed(cfg.seed)
        for _ in range(cfg.steps):
            pick = torch.randperm(len(rigs), generator=order)[: cfg.batch].tolist()
            opt.zero_grad()
            loss = batch_loss([rigs[i] for i in pick], correction)
            loss.backward()
            opt.step()
            sched.step()
            curve.append(float(loss.detach()))
    else:
        raise ValueError(f"optimizer must be 'lbfgs' or 'adam', got {cfg.optimizer!r}")
    return curve


def train(cfg: Config, verbose: bool = True) -> Report:
    """Simulate, evaluate, train the correction through the layers, evaluate again (and print)."""
    tic = time.perf_counter()
    torch.manual_seed(cfg.seed)
    say = print if verbose else (lambda *a, **k: None)
    train_rigs, test_rigs = make_rigs(cfg)
    say(f"{len(train_rigs)} training rigs, {len(test_rigs)} held-out rigs, {cfg.duration_s:g} s at "
        f"{cfg.rate_hz:g} Hz each ({time.perf_counter() - tic:.1f} s to simulate and prepare)")
    rep = Report()
    rep.errors_before = evaluate(test_rigs, None)
    rep.test_loss_before = mean_loss(test_rigs, None)
    corr = ImuCorrection(device=resolve_device(cfg.device, "--device"))
    t_fit = time.perf_counter()
    rep.loss_curve = fit(corr, train_rigs, cfg)
    t_fit = time.perf_counter() - t_fit
    rep.train_loss_before, rep.train_loss_after = rep.loss_curve[0], mean_loss(train_rigs, corr)
    rep.errors_after = evaluate(test_rigs, corr)
    rep.test_loss_after = mean_loss(test_rigs, corr)
    rep.correction = corr
    rep.seconds = time.perf_counter() - tic
    say(f"loss curve ({cfg.optimizer}, {len(rep.loss_curve)} evaluations, {t_fit:.1f} s):")
    say("  " + " ".join(f"{v:.3g}" for v in rep.loss_curve))
    say(f"training loss {rep.train_loss_before:.3f} -> {rep.train_loss_after:.4f}, "
        f"held-out loss {rep.test_loss_before:.3f} -> {rep.test_loss_after:.4f}")
    say("held-out RMS calibration error     before      after   ratio")
    for k, unit in (("rotation_deg", "deg"), ("dt_ms", "ms"), ("position_mm", "mm")):
        b, a = rep.errors_before[k], rep.errors_after[k]
        say(f"  {k:<28s} {b:9.4f}  {a:9.4f}  {b / max(a, 1e-300):6.1f}x  [{unit}]")
    say(f"learned vs exact inverse of the systematic error: {correction_error(corr):.3g} "
        f"(identity: {correction_error(None):.3g}; relative Frobenius norm of the residual gyro/accel maps)")
    say(f"total {rep.seconds:.1f} s on {cfg.device} (torch threads: {torch.get_num_threads()})")
    return rep


def correction_error(correction: ImuCorrection | None) -> float:
    """|(I + G) M_g R_g_a - I|_F + |(I + A) M_a - I|_F: how far corrected maps are from the identity (0 when
    the correction inverts the systematic maps exactly). Reported only; the loss never sees it."""
    e = systematic_error()
    eye = torch.eye(3, dtype=F64)
    with torch.no_grad():
        g = eye if correction is None else eye + 1e-2 * correction.gyro_matrix.cpu()
        a = eye if correction is None else eye + 1e-2 * correction.accel_matrix.cpu()
        return float((g @ upper_triangular(e.gyro_map) @ e.R_g_a - eye).norm()
                     + (a @ upper_triangular(e.accel_map) - eye).norm())


def main(argv: list[str] | None = None) -> Report:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--size", choices=("full", "small"), default="full")
    p.add_argument("--optimizer", choices=("lbfgs", "adam"))
    p.add_argument("--steps", type=int)
    p.add_argument("--train-rigs", type=int)
    p.add_argument("--test-rigs", type=int)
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
    over = {k: v for k, v in (("steps", a.steps), ("train_rigs", a.train_rigs), ("test_rigs", a.test_rigs),
                              ("seed", a.seed), ("optimizer", a.optimizer)) if v is not None}
    return train(replace(cfg, device=a.device, **over))


if __name__ == "__main__":
    main(sys.argv[1:])
