"""Gradients of the optimum w.r.t. the costs' inputs (measurements, weights) by implicit differentiation.

At the optimum x* the gradient G(x*, theta) = sum_n rho'_n J_n^T r_n vanishes, so
d x*/d theta = -H^-1 dG/d theta (tangent coordinates at x*, right perturbations). For an upstream
gradient v = dL/dx*, backward solves w = H^-1 v with the factorised normal matrix (one extra solve) and
returns dL/d theta = -d/d theta [G(x*, theta) . w], computed by autograd through the analytic
linearisation (w^T G = sum rho' r . (J w)).

``hessian="gauss_newton"`` uses H = J^T J (exact for residuals linear in the unknowns and for zero
residuals); ``hessian="exact"`` solves with the full Hessian by conjugate gradients preconditioned with
the factorised H_GN; its products are central differences of the analytic gradient (2 linearisations
per CG iteration; a few iterations for small residuals).
Variables at an active box bound (time offsets) are treated as constants.
"""
from __future__ import annotations

import torch

from ekalibr_torch.errors import InvalidValueError
from ekalibr_torch.optim._linear import Factorization
from ekalibr_torch.optim._robust import irls_weights
from ekalibr_torch.optim._variables import Values

Tensor = torch.Tensor


def _free_vars(problem):
    return list(problem.knot_vars) + list(problem.border_vars) + list(problem.nuisance_vars)


def _tangent_gradient(var, value: Tensor, grad: Tensor) -> Tensor:
    """(d value(x (+) delta) / d delta)^T grad at delta = 0."""
    from torch.func import vjp

    zero = torch.zeros(var.dof, dtype=value.dtype, device=value.device)
    _, pull = vjp(lambda d: var.retract(value, d), zero)
    return pull(grad)[0]


def _global_vector(problem, per_var: dict) -> Tensor:
    v = torch.zeros(problem.num_parameters, dtype=problem.dtype, device=problem.device)
    if problem.nk:
        vk = v[: problem.nk].view(problem.n_knots, problem.P)
        for var in problem.knot_vars:
            if var in per_var:
                o = problem.knot_offset[var]
                vk[:, o: o + var.dof_per_knot] = per_var[var].reshape(problem.n_knots, var.dof_per_knot)
    for var in problem.border_vars:
        if var in per_var:
            o = problem.nk + problem.border_offset[var]
            v[o: o + var.dof] = per_var[var]
    for var in problem.nuisance_vars:
        if var in per_var:
            o = problem.nuisance_offset[var]
            v[o: o + var.dof] = per_var[var].reshape(-1)
    return v


def _directional_gradient(problem, costs, values: Values, w: Tensor) -> Tensor:
    """sum_groups sum_n rho'_n r_n . (J_n w) (= G . w), differentiable w.r.t. the costs' inputs."""
    total = 0.0
    wk = w[: problem.nk].view(problem.n_knots, problem.P) if problem.nk else None
    for c in costs:
        lin = c.linearize(values)
        jw = torch.zeros_like(lin.residual)
        for var, j in lin.knot_jac.items():
            if var.fixed:
                continue
            win = j.shape[2]
            o = problem.knot_offset[var]
            idx = lin.first_knot[:, None] + torch.arange(win, device=w.device)
            wl = wk[idx][..., o: o + var.dof_per_knot]  # (N, W, p)
            jw = jw + (j * wl[:, None]).sum((2, 3))
        for var, j in lin.border_jac.items():
            if var.fixed:
                continue
            o = problem.nk + problem.border_offset[var]
            jw = jw + (j * w[o: o + var.dof]).sum(-1)
        for var, j in lin.block_jac.items():
            if var.fixed:
                continue
            o = problem.nuisance_offset[var]
            wd = w[o: o + var.dof].view(var.num_blocks, var.block_dof)[lin.block_index[var]]
            jw = jw + (j * wd[:, None, :]).sum(-1)
        _, sw = irls_weights(c.loss, lin.residual)
        total = total + (sw[:, None] ** 2 * lin.residual * jw).sum()
    return total


def _exact_solve(problem, values: Values, fac: Factorization, v: Tensor, iters: int = 60,
                 rtol: float = 1e-11) -> Tensor:
    """Solve H_true w = v by conjugate gradients preconditioned with H_GN^-1; the Hessian-vector products
    are central differences of the analytic gradient (exact Hessian of f o retract at a stationary point)."""

    def grad_at(x):
        ne, _, _ = problem.linearize(x)
        return ne.gradient()

    def hvp(p):
        npn = float(torch.linalg.vector_norm(p))
        if npn == 0:
            return torch.zeros_like(p)
        h = 1e-5 / npn
        return (grad_at(problem.retract(values, h * p)) - grad_at(problem.retract(values, -h * p))) / (2 * h)

    vn = float(torch.linalg.vector_norm(v))
    w = torch.zeros_like(v)
    if vn == 0:
        return w
    r = v.clone()
    z = fac.solve(r)
    p = z.clone()
    rz = float(r @ z)
    for _ in range(iters):
        hp = hvp(p)
        php = float(p @ hp)
        if php <= 0:  # not positive definite along p (saddle / gauge): keep the current iterate
            break
        alpha = rz / php
        w = w + alpha * p
        r = r - alpha * hp
        if float(torch.linalg.vector_norm(r)) <= rtol * vn:
            break
        z = fac.solve(r)
        rz_new = float(r @ z)
        p = z + (rz_new / rz) * p
        rz = rz_new
    return w


class _ImplicitSolve(torch.autograd.Function):
    @staticmethod
    def forward(ctx, state, *inputs):
        ctx.state = state
        ctx.n_inputs = len(inputs)
        sol = state["solution"]
        return tuple(sol.values[v].detach().clone() for v in state["vars"])

    @staticmethod
    def backward(ctx, *grads):
        st = ctx.state
        problem, sol = st["problem"], st["solution"]
        values = sol.values.detach()
        per_var = {}
        for var, g in zip(st["vars"], grads):
            if g is None:
                continue
            per_var[var] = _tangent_gradient(var, values[var], g)
        v = _global_vector(problem, per_var)
        with torch.no_grad():
            ne, _, _ = problem.linearize(values)
            g_now = ne.gradient()
            active = problem.bound_mask(values, g_now)
            if bool(active.any()):
                # clamp active-bound variables: zero their rows/columns by a huge diagonal
                big = torch.zeros_like(g_now)
                big[active] = 1e30
                fac = Factorization(ne, big)
                v = torch.where(active, torch.zeros_like(v), v)
            else:
                fac = Factorization(ne)
            if st["hessian"] == "exact":
                w = _exact_solve(problem, values, fac, v)
            else:
                w = fac.solve(v)
        leaves = []
        costs = []
        k = 0
        for c, names in st["cost_inputs"]:
            new = {}
            for name in names:
                leaf = st["inputs"][k].detach().requires_grad_(True)
                leaves.append(leaf)
                new[name] = leaf
                k += 1
            costs.append(c.with_inputs(**new) if new else c)
        with torch.enable_grad():
            phi = _directional_gradient(problem, costs, values, w)
            gin = torch.autograd.grad(phi, leaves, allow_unused=True) if leaves else ()
        out = [None if g is None else -g for g in gin]
        return (None, *out)


def attach_implicit_gradients(solution, hessian: str = "gauss_newton"):
    """Make ``solution.values`` differentiable w.r.t. every cost input tensor that requires grad.

    Returns the solution with its free variables' values replaced by tensors carrying a grad_fn
    (an :class:`torch.autograd.Function` whose backward is the implicit-function solve).
    """
    if hessian not in ("gauss_newton", "exact"):
        raise InvalidValueError(f"implicit gradients: hessian must be 'gauss_newton' or 'exact', got {hessian!r}")
    problem = solution.problem
    inputs, cost_inputs = [], []
    for c in problem.costs:
        names = []
        for name, t in c.inputs().items():
            if t.requires_grad:
                names.append(name)
                inputs.append(t)
        cost_inputs.append((c, names))
    if not inputs:
        return solution
    vars_ = _free_vars(problem)
    state = {"problem": problem, "solution": solution, "vars": vars_, "inputs": inputs,
             "cost_inputs": cost_inputs, "hessian": hessian}
    outs = _ImplicitSolve.apply(state, *inputs)
    new_values = Values(solution.values)
    for var, o in zip(vars_, outs):
        new_values[var] = o
    state["solution"] = type(solution)(solution.values.detach(), solution.summary, problem)
    solution.values = new_values
    return solution
