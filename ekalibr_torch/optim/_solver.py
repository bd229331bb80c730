"""Trust-region solver (dogleg or Levenberg-Marquardt) on the sparse normal equations (Ceres rules).

Dogleg (default, eKalibr's setting): Ceres' traditional dogleg in the Jacobi-scaled space (Gauss-Newton
point, Cauchy point, radius x3 / x0.5). Levenberg-Marquardt: (H + D / mu) dx = -g with H = J^T J
(IRLS-weighted), D = diag(H) clamped to [1e-6, 1e32] and mu the
trust-region radius (Ceres' LEVENBERG_MARQUARDT strategy: mu <- mu / max(1/3, 1 - (2 rho - 1)^3) on
success, mu <- mu / v, v <- 2 v on failure). Stopping rules as Ceres: |dcost| <= ftol * cost after an
accepted step, |g|_inf <= gtol (box-projected), |dx| <= ptol (|x| + ptol), max iterations; in addition a
dogleg Gauss-Newton point whose predicted decrease is below ftol * cost ends the solve (reported as
"function_tolerance"): cost differences there are round-off, and waiting for an "accepted" step would
only shrink the radius.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from ekalibr_torch.errors import InvalidValueError
from ekalibr_torch.optim._linear import Factorization, NormalEquations
from ekalibr_torch.optim._problem import Problem
from ekalibr_torch.optim._variables import TimeOffsetVar, Values

Tensor = torch.Tensor


@dataclass(frozen=True)
class SolverConfig:
    """Trust-region settings (defaults = Ceres defaults; strategy = eKalibr's DOGLEG).

    strategy: "dogleg" (Ceres TRADITIONAL_DOGLEG) or "levenberg_marquardt".
    max_iterations: iterations (accepted or not). function_tolerance: relative cost change that stops.
    gradient_tolerance: max-norm of the (box-projected) gradient that stops. parameter_tolerance:
    relative step norm that stops. initial/max/min_trust_region_radius: mu of the damping D / mu.
    min_relative_decrease: a step is accepted if actual/predicted decrease > this.
    max_consecutive_invalid_steps: non-finite or failed trial steps tolerated in a row.
    check_finite: raise InvalidValueError (naming the residual group) for non-finite initial residuals.
    verbose: print one line per iteration.
    callback: optional ``f(iteration, cost, accepted, seconds)`` called after every iteration (progress
        displays; an exception raised in it stops the solve and propagates).
    """

    strategy: str = "dogleg"
    max_iterations: int = 50
    function_tolerance: float = 1e-6
    gradient_tolerance: float = 1e-10
    parameter_tolerance: float = 1e-8
    initial_trust_region_radius: float = 1e4
    max_trust_region_radius: float = 1e16
    min_trust_region_radius: float = 1e-32
    min_relative_decrease: float = 1e-3
    min_diagonal: float = 1e-6
    max_diagonal: float = 1e32
    max_consecutive_invalid_steps: int = 5
    check_finite: bool = True
    verbose: bool = False
    callback: object = None


@dataclass
class SolveSummary:
    """What happened in a solve.

    termination: "function_tolerance" | "gradient_tolerance" | "parameter_tolerance" | "max_iterations" |
    "trust_region_collapsed" | "invalid_steps" (the last three with success False when the tolerances
    were not met). cost_history[i]: cost after iteration i (cost_history[0] = initial cost).
    iteration_times: seconds per iteration. group_costs: final 0.5 sum rho per residual group.
    """

    termination: str
    success: bool
    iterations: int
    initial_cost: float
    final_cost: float
    cost_history: list[float] = field(default_factory=list)
    iteration_times: list[float] = field(default_factory=list)
    step_accepted: list[bool] = field(default_factory=list)
    total_time: float = 0.0
    num_residuals: int = 0
    num_parameters: int = 0
    group_costs: dict = field(default_factory=dict)
    message: str = ""

    def brief(self) -> str:
        return (f"LM: {self.termination} after {self.iterations} iterations, cost {self.initial_cost:.6g} -> "
                f"{self.final_cost:.10g}, {self.total_time:.3f} s ({self.num_residuals} residuals, "
                f"{self.num_parameters} parameters)")


@dataclass
class Solution:
    """Result of :func:`solve`: ``values`` (Values), ``summary``, and the problem (for covariance)."""

    values: Values
    summary: SolveSummary
    problem: Problem

    def __getitem__(self, var):
        return self.values[var]


def _damping(ne: NormalEquations, mu: float, cfg: SolverConfig) -> Tensor:
    return ne.diagonal().clamp(cfg.min_diagonal, cfg.max_diagonal) / mu


def _gradient_norm(problem: Problem, values: Values, g: Tensor) -> float:
    if g.numel() == 0:
        return 0.0
    gg = g.clone()
    for v in problem.border_vars:
        if isinstance(v, TimeOffsetVar):
            i = problem.nk + problem.border_offset[v]
            x = float(values[v])
            lo, hi = v.bounds
            # Ceres: |x - Plus(x, -g)| with the box projection
            gg[i] = x - min(max(x - float(g[i]), lo), hi)
    return float(gg.abs().max())


def _clamp_step(problem: Problem, values: Values, dx: Tensor) -> Tensor:
    for v in problem.border_vars:
        if isinstance(v, TimeOffsetVar):
            i = problem.nk + problem.border_offset[v]
            x = float(values[v])
            lo, hi = v.bounds
            dx[i] = min(max(x + float(dx[i]), lo), hi) - x
    return dx


class _LevenbergMarquardt:
    """Ceres LEVENBERG_MARQUARDT: (H + diag(H)/mu) dx = -g; mu is the trust-region radius."""

    def __init__(self, cfg: SolverConfig):
        self.cfg, self.mu, self.v = cfg, cfg.initial_trust_region_radius, 2.0

    @property
    def radius(self) -> float:
        return self.mu

    def step(self, ne: NormalEquations, g: Tensor) -> Tensor:
        fac = Factorization(ne, _damping(ne, self.mu, self.cfg))
        return fac.solve(-g)

    def accepted(self, rho: float, step_norm_scaled: float) -> None:
        self.mu = min(self.mu / max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3), self.cfg.max_trust_region_radius)
        self.v = 2.0

    def rejected(self) -> None:
        self.mu /= self.v
        self.v *= 2.0


class _Dogleg:
    """Ceres TRADITIONAL_DOGLEG in the Jacobi-scaled space z = D x, D = sqrt(clamped diag(H)).

    The Gauss-Newton point solves (H + mu_gn D^2) x = -g with a tiny regulariser mu_gn (raised by 10x
    when the factorisation fails: gauge freedoms make H singular).
    """

    def __init__(self, cfg: SolverConfig):
        self.cfg, self.delta, self.mu_gn = cfg, cfg.initial_trust_region_radius, 1e-8
        self.last_norm = 0.0
        self.is_gauss_newton = False

    @property
    def radius(self) -> float:
        return self.delta

    def step(self, ne: NormalEquations, g: Tensor) -> Tensor:
        diag = ne.diagonal().clamp(self.cfg.min_diagonal, self.cfg.max_diagonal)
        dsc = torch.sqrt(diag)
        for _ in range(12):
            try:
                x_gn = Factorization(ne, self.mu_gn * diag).solve(-g)
                if bool(torch.isfinite(x_gn).all()):
                    break
            except np.linalg.LinAlgError:
                pass
            self.mu_gn *= 10.0
        else:
            raise np.linalg.LinAlgError("dogleg: Gauss-Newton system not positive definite")
        self.mu_gn = max(1e-8, self.mu_gn / 5.0)
        gn_norm = float(torch.linalg.vector_norm(dsc * x_gn))
        self.is_gauss_newton = gn_norm <= self.delta
        if self.is_gauss_newton:
            self.last_norm = gn_norm
            return x_gn
        gz = g / dsc
        gz2 = float(gz @ gz)
        y = g / diag  # D^-2 g
        curv = float(y @ ne.matvec(y))
        alpha = gz2 / curv if curv > 0 else self.delta / math.sqrt(gz2)
        pc = -alpha * gz  # scaled Cauchy point
        pc_norm = alpha * math.sqrt(gz2)
        if pc_norm >= self.delta:
            self.last_norm = self.delta
            return (-(self.delta / math.sqrt(gz2)) * gz) / dsc
        pgn = dsc * x_gn
        dlt = pgn - pc
        # |pc + beta dlt| = delta, beta in [0, 1]
        a = float(dlt @ dlt)
        b = 2.0 * float(pc @ dlt)
        c = pc_norm ** 2 - self.delta ** 2
        beta = (-b + math.sqrt(max(b * b - 4 * a * c, 0.0))) / (2 * a)
        self.last_norm = self.delta
        return (pc + beta * dlt) / dsc

    def accepted(self, rho: float, step_norm_scaled: float) -> None:
        if rho > 0.75:
            self.delta = min(max(self.delta, 3.0 * self.last_norm), self.cfg.max_trust_region_radius)
        elif rho < 0.25:
            self.delta *= 0.5

    def rejected(self) -> None:
        self.delta *= 0.5


def solve(problem: Problem, initial: Values | None = None, config: SolverConfig | None = None,
          differentiable: bool = False, implicit_hessian: str = "gauss_newton") -> Solution:
    """Minimise 0.5 sum rho(|r|^2) by a trust-region method on the sparse normal equations.

    Args:
        problem: the :class:`Problem`. initial: starting values (default: every variable's ``init``).
        config: :class:`SolverConfig` (``strategy``: "dogleg" (eKalibr's setting) or "levenberg_marquardt").
        differentiable: make ``solution.values`` differentiable w.r.t. every cost input (measurements,
            weights) that requires grad, by implicit differentiation at the optimum (see ``_implicit``).
        implicit_hessian: "gauss_newton" (one extra solve) or "exact" (refined against the full Hessian).
    Returns:
        :class:`Solution` (values at the last accepted point and a :class:`SolveSummary`). A solve that stops
        without meeting a tolerance is reported (``summary.success = False``), never raised.
    Raises:
        InvalidValueError: non-finite residuals at the initial values (the message names the group).
    """
    cfg = config or SolverConfig()
    if cfg.strategy == "levenberg_marquardt":
        strat = _LevenbergMarquardt(cfg)
    elif cfg.strategy == "dogleg":
        strat = _Dogleg(cfg)
    else:
        raise InvalidValueError(f"SolverConfig.strategy must be 'dogleg' or 'levenberg_marquardt', "
                                f"got {cfg.strategy!r}")
    t_start = time.perf_counter()
    values = problem.initial_values() if initial is None else Values(initial)
    with torch.no_grad():
        ne, cost, per = problem.linearize(values, check=cfg.check_finite)
        if not math.isfinite(cost):
            raise InvalidValueError(f"solve: the initial cost is not finite ({cost}); groups: {per}")
        summary = SolveSummary("max_iterations", False, 0, cost, cost, [cost], num_residuals=problem.num_residuals,
                               num_parameters=problem.num_parameters)
        invalid = 0
        x_norm = problem.parameter_norm(values)
        g = ne.gradient()
        if _gradient_norm(problem, values, g) <= cfg.gradient_tolerance:
            summary.termination, summary.success = "gradient_tolerance", True
        else:
            for it in range(cfg.max_iterations):
                t_it = time.perf_counter()
                summary.iterations = it + 1
                accepted, stop, ok = False, None, True
                try:
                    dx = strat.step(ne, g)
                    ok = bool(torch.isfinite(dx).all())
                except np.linalg.LinAlgError:
                    ok = False
                if ok:
                    dx = _clamp_step(problem, values, dx)
                    step_norm = float(torch.linalg.vector_norm(dx))
                    if step_norm <= cfg.parameter_tolerance * (x_norm + cfg.parameter_tolerance):
                        stop = "parameter_tolerance"
                    else:
                        new_values = problem.retract(values, dx)
                        new_cost, new_per = problem.evaluate(new_values)
                        model = -(float(g @ dx) + 0.5 * float(dx @ ne.matvec(dx)))
                        if not math.isfinite(new_cost):
                            ok, rho = False, -1.0
                        elif model <= 0:
                            rho = -1.0
                        else:
                            rho = (cost - new_cost) / model
                        # the (regularised) Gauss-Newton point predicts less than ftol: no further progress
                        tiny_model = (getattr(strat, "is_gauss_newton", False) and ok
                                      and abs(model) <= cfg.function_tolerance * cost)
                        if tiny_model and new_cost <= cost:
                            rho = max(rho, 1.0)
                        if ok and rho > cfg.min_relative_decrease:
                            accepted = True
                            change = cost - new_cost
                            values = new_values
                            strat.accepted(rho, step_norm)
                            if abs(change) <= cfg.function_tolerance * cost:
                                # converged: the cost is known from the trial, a linearisation would go unused
                                cost, per = new_cost, new_per
                                stop = "function_tolerance"
                            else:
                                ne, cost, per = problem.linearize(values)
                                g = ne.gradient()
                                x_norm = problem.parameter_norm(values)
                                if _gradient_norm(problem, values, g) <= cfg.gradient_tolerance:
                                    stop = "gradient_tolerance"
                        if tiny_model and stop is None:
                            stop = "function_tolerance"
                invalid = 0 if ok else invalid + 1
                if not accepted and stop is None:
                    strat.rejected()
                summary.step_accepted.append(accepted)
                summary.cost_history.append(cost)
                summary.iteration_times.append(time.perf_counter() - t_it)
                if cfg.verbose:
                    print(f"  it {it + 1:3d}  cost {cost:.10g}  radius {strat.radius:.3g}  "
                          f"{'ok' if accepted else 'rejected'}  {summary.iteration_times[-1] * 1e3:.1f} ms")
                if cfg.callback is not None:
                    cfg.callback(it + 1, cost, accepted, summary.iteration_times[-1])
                if stop is not None:
                    summary.termination, summary.success = stop, True
                    break
                if strat.radius < cfg.min_trust_region_radius:
                    summary.termination, summary.success = "trust_region_collapsed", False
                    summary.message = "the trust region shrank below min_trust_region_radius (no decrease found)"
                    break
                if invalid >= cfg.max_consecutive_invalid_steps:
                    summary.termination, summary.success = "invalid_steps", False
                    summary.message = (f"{invalid} consecutive trial steps were non-finite or not positive definite "
                                       "(diverging or degenerate problem)")
                    break
            else:
                summary.termination, summary.success = "max_iterations", False
                summary.message = f"reached max_iterations = {cfg.max_iterations}"
    summary.final_cost = cost
    summary.group_costs = per
    summary.total_time = time.perf_counter() - t_start
    sol = Solution(values, summary, problem)
    if differentiable:
        from ekalibr_torch.optim._implicit import attach_implicit_gradients

        sol = attach_implicit_gradients(sol, implicit_hessian)
    return sol
