"""Sandwich (HAC) covariance of the batch's calibration parameters: uncertainty that holds when residuals are
correlated in time or the model is not exact.

The plain covariance S^-1 (S: the Schur complement of the knots in the Gauss-Newton Hessian, ``_covariance``)
assumes independent residuals whose spread is the configured sigma. On a real rig neither holds: the spline
does not follow every vibration, detections of one grid share its pose error, an IMU's model error follows
the motion. The estimate error of the border parameters theta is, to first order,

    d_theta = S^-1 sum_n s_n,       s_n = (J_b,n - J_k,n A^-1 B)^T W_n r_n   (knots eliminated)

where J_b,n / J_k,n are residual n's (IRLS-weighted) Jacobian rows on the border and on the knots, A^-1 B
the knots' response to the border, W_n the robust weight. The reduced rows are orthogonal to every knot
direction, so noise that the knots absorb does not enter. Summing the scores s_n over time bins and
estimating Cov(sum s) by Newey-West (Bartlett kernel over the bins' centres) gives

    Sigma_HAC = S^-1 Omega S^-1,    Omega = sum_ij k(|t_i - t_j| / b) g_i g_j^T   (g_i: bin i's score)

(the estimator the intrinsics stage uses over views), floored at S^-1 in the Loewner order (never more
precise than the inverse Hessian in any direction: see :func:`_floored_sandwich`). It is S^-1 for white,
correctly weighted residuals, does not depend on the noise sigmas' overall scale, and grows with positively correlated or
under-weighted residuals. Costs without a time (priors, bias random walks) enter Omega with their model
information J^T J (they are not data whose spread can be measured); the knot regularisation is left out.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from ekalibr_torch.errors import ConfigError, UnobservableError
from ekalibr_torch.optim._covariance import Covariance
from ekalibr_torch.optim._linear import Factorization
from ekalibr_torch.optim._robust import irls_weights

Tensor = torch.Tensor

COVARIANCE_METHODS = ("hac", "hessian")


def bartlett_meat(scores: Tensor, t_s: Tensor, bandwidth_s: float) -> Tensor:
    """Omega = sum_ij k(|t_i - t_j| / bandwidth) g_i g_j^T with the Bartlett (triangle) kernel k(x) = max(0, 1 - x).

    The Newey-West heteroscedasticity-and-autocorrelation-consistent estimate of Cov(sum_v g_v) when the scores
    (V, n) of stamps ``t_s`` (V,) [s] closer than ``bandwidth_s`` are correlated. The triangle is a
    positive-definite function (its Fourier transform is a squared sinc), so Omega is positive semi-definite
    for any, also irregular, stamps; bandwidth 0 leaves sum_v g_v g_v^T (one independent cluster per score).
    """
    g = scores
    if bandwidth_s <= 0:
        return g.T @ g
    dt = (t_s[:, None] - t_s[None, :]).abs() / bandwidth_s
    K = (1.0 - dt).clamp_min(0.0).to(g.dtype)
    return g.T @ K @ g


def andrews_bandwidth_lags(scores: Tensor) -> float:
    """Bartlett-kernel bandwidth [lags] by Andrews' (1991) AR(1) plug-in rule, 1.1447 (alpha V)^(1/3), from the
    (V, n) scores in time order: each component's lag-1 autocorrelation rho_a (clamped to +-0.97),
    alpha = sum 4 rho^2 / ((1 - rho)^6 (1 + rho)^2) / sum 1 / (1 - rho)^4 (components weighted scale-free)."""
    V = int(scores.shape[0])
    if V < 3:
        return 0.0
    x = scores - scores.mean(0)
    rho = ((x[1:] * x[:-1]).sum(0) / (x[:-1] * x[:-1]).sum(0).clamp_min(1e-300)).clamp(-0.97, 0.97)
    alpha = (4.0 * rho**2 / ((1.0 - rho) ** 6 * (1.0 + rho) ** 2)).sum() / (1.0 / (1.0 - rho) ** 4).sum()
    return float(1.1447 * (float(alpha) * V) ** (1.0 / 3.0))


@dataclass
class BatchCovariance:
    """Both covariances of a batch solution and how they were made.

    reported: the one the result carries (``method``). hessian: the plain inverse-Hessian S^-1 (always).
    method: "hac" or "hessian". bin_s / bandwidth_s: the HAC time bins and Bartlett width [s] (None for
    "hessian"). n_bins: bins with residuals. ratio: {variable name: (dof,) std_reported / std_hessian}.
    """

    reported: Covariance
    hessian: Covariance
    method: str
    bin_s: float | None = None
    bandwidth_s: float | None = None
    n_bins: int = 0
    ratio: dict = field(default_factory=dict)

    def differing(self, factor: float = 2.0) -> dict:
        """{variable name: largest std ratio} of the variables whose two std devs differ by more than ``factor``."""
        out = {}
        for k, r in self.ratio.items():
            m = float(np.max(r)) if np.size(r) else 1.0
            lo = float(np.min(r)) if np.size(r) else 1.0
            worst = m if m >= 1.0 / max(lo, 1e-300) else lo
            if worst > factor or worst < 1.0 / factor:
                out[k] = worst
        return out

    def summary(self, factor: float = 2.0) -> str:
        """One log line: the method and the variables whose two std devs differ by more than ``factor``."""
        if self.method == "hessian":
            return "covariance: inverse Gauss-Newton Hessian"
        head = (f"covariance: HAC sandwich ({self.n_bins} bins of {self.bin_s:g} s, Bartlett width "
                f"{self.bandwidth_s:.3g} s)")
        d = self.differing(factor)
        if not d:
            return head + f"; within {factor:g}x of the inverse Hessian for every parameter"
        return head + f"; differs from the inverse Hessian by more than {factor:g}x: " + ", ".join(
            f"{k} x{v:.3g}" for k, v in sorted(d.items(), key=lambda kv: -kv[1]))

    def as_dict(self) -> dict:
        return {"method": self.method, "bin_s": self.bin_s,
                "bandwidth_s": None if self.bandwidth_s is None else round(float(self.bandwidth_s), 4),
                "n_bins": self.n_bins,
                "std_ratio_to_hessian": {k: np.round(np.asarray(v), 3).tolist() for k, v in self.ratio.items()}}


def _seconds(t: Tensor) -> np.ndarray:
    t = t.detach().cpu()
    return (t.double() * 1e-9).numpy() if t.dtype == torch.int64 else t.double().numpy()


def _reduced_scores(problem, values, fac: Factorization, bin_s: float, factored: bool = True,
                    lins: dict | None = None):
    """(bin scores (n_bins, nb), bin centres [s] (n_bins,), model information of untimed costs (nb, nb)).
    ``factored``: take the knot gradients of costs that offer them per group (``KnotFactor``: one camera frame
    per group) rather than per residual (the same sums, grouped). ``lins``: {cost: Linearization} at ``values``
    from ``problem.linearize(values, keep=...)`` (else every cost is linearised again)."""
    import scipy.sparse as sp

    from ekalibr_torch.optim._generic_costs import KnotRegularization

    nb, nk = problem.nb, problem.nk
    Y = fac.Y if nk and nb else np.zeros((nk, nb))
    t_all = [_seconds(c.t) for c in problem.costs if getattr(c, "t", None) is not None and c.num_residuals]
    if not t_all:
        raise UnobservableError("sandwich covariance: no residual group has time stamps to bin")
    t_min = min(float(t.min()) for t in t_all)
    t_max = max(float(t.max()) for t in t_all)
    n_bins = int(np.floor((t_max - t_min) / bin_s)) + 1
    gb = np.zeros((n_bins, nb))
    rows, cols, vals = [], [], []
    info = np.zeros((nb, nb))
    with torch.no_grad():
        for c in problem.costs:
            if isinstance(c, KnotRegularization) or not c.num_residuals:
                continue
            lin = lins[c] if lins is not None else c.linearize(values, cache={"factored": factored})
            r = lin.residual
            _, sw = irls_weights(c.loss, r)
            w2 = (sw * sw)[:, None]  # score = J^T rho' r
            jb, bcols = problem._border_jacobian(c, lin)
            t = getattr(c, "t", None)
            if t is None:
                # a prior or random-walk factor: its information, not a measured spread
                if jb is not None:
                    jf = (jb * sw[:, None, None]).reshape(-1, jb.shape[-1]).cpu().numpy()
                    bc = bcols.cpu().numpy()
                    info[np.ix_(bc, bc)] += jf.T @ jf
                continue
            b = np.clip(((_seconds(t) - t_min) / bin_s).astype(np.int64), 0, n_bins - 1)
            if jb is not None:
                s_b = torch.einsum("nmd,nm->nd", jb, r * w2).cpu().numpy()  # (N, nb_c)
                local = np.zeros((n_bins, s_b.shape[1]))
                np.add.at(local, b, s_b)
                gb[:, bcols.cpu().numpy()] += local
            if not nb:
                continue
            kf = lin.knot_factor
            if kf is not None:
                # factored knot Jacobians (KnotFactor): a group's residuals share one stamp, hence one bin; its knot
                # gradient is M_g^T sum_n K_n^T (rho' r)_n
                kv = sorted((v for v in c.knot_vars() if not v.fixed), key=lambda v: problem.knot_offset[v])
                base = problem._knot_base(c, kv)
                grp = kf.slots // kf.group_size
                m_g = torch.cat([kf.M[v] for v in kv], dim=3).flatten(2)  # (G, q, L)
                kr = torch.zeros(m_g.shape[0], kf.K.shape[-1], dtype=r.dtype, device=r.device)
                kr.index_add_(0, grp, torch.einsum("nmq,nm->nq", kf.K, r * w2))
                gk = torch.einsum("gql,gq->gl", m_g, kr).cpu().numpy()
                b_g = np.zeros(m_g.shape[0], dtype=np.int64)
                b_g[grp.cpu().numpy()] = b
                col = kf.first_knot.cpu().numpy()[:, None] * problem.P + base.cpu().numpy()[None, :]
                rows.append(np.repeat(b_g, base.shape[0]))
                cols.append(col.reshape(-1))
                vals.append(gk.reshape(-1))
                continue
            jk, base = problem._knot_jacobian(c, lin)
            if jk is None:
                continue
            m, pc, win, n = jk.shape
            # per-residual knot gradient (N, W, P_c), w-major like ``base``
            gk = torch.einsum("mpwn,nm->nwp", jk, r * w2).reshape(n, win * pc).cpu().numpy()
            col = (lin.first_knot.cpu().numpy()[:, None] * problem.P + base.cpu().numpy()[None, :])
            rows.append(np.repeat(b, win * pc))
            cols.append(col.reshape(-1))
            vals.append(gk.reshape(-1))
    if rows and nk:
        G = sp.coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                          shape=(n_bins, nk)).tocsr()
        gb = gb - G @ Y
    centres = t_min + (np.arange(n_bins) + 0.5) * bin_s
    used = np.abs(gb).sum(1) > 0
    return gb[used], centres[used], info


def _floored_sandwich(S_inv: np.ndarray, omega: np.ndarray) -> np.ndarray:
    """S^-1 Omega' S^-1 with Omega' the smallest matrix >= both Omega and S (Loewner order).

    In the whitened frame W = S^-1/2 Omega S^-1/2 (= I for white, correctly weighted residuals) the
    eigenvalues are floored at 1: the sandwich never claims more precision than the inverse Hessian in any
    direction. The Newey-West estimate is biased low over a finite number of bins (on the simulator, with
    white noise, its std devs come out 10-20 % below the exact S^-1/2); only the inflation is taken from it.
    """
    w, V = np.linalg.eigh(0.5 * (S_inv + S_inv.T))
    w = np.clip(w, w.max() * 1e-15, None)
    half = (V * np.sqrt(w)) @ V.T  # S^-1/2
    W = half @ omega @ half
    lam, U = np.linalg.eigh(0.5 * (W + W.T))
    Wf = (U * np.maximum(lam, 1.0)) @ U.T
    return half @ Wf @ half


@torch.no_grad()
def batch_covariance(solution, method: str = "hac", bin_s: float = 0.1,
                     bandwidth_s: float | None = None, floor: bool = True) -> BatchCovariance:
    """Covariance of every free border (calibration) variable at a batch solution.

    Args:
        solution: a :class:`Solution` of :func:`solve` (weights 1/sigma).
        method: "hac" (sandwich S^-1 Omega S^-1 with Newey-West over time bins) or "hessian" (S^-1 only).
        bin_s: width of the time bins the residual scores are summed over [s] (> 0).
        bandwidth_s: Bartlett kernel width [s]; None: Andrews' AR(1) rule on the bin scores, times ``bin_s``,
            never below 2 bins.
        floor: floor the sandwich at S^-1 (Loewner order); False returns the plain Newey-West sandwich.
    Returns:
        :class:`BatchCovariance` (``reported`` is the sandwich for "hac", S^-1 for "hessian").
    Raises:
        ConfigError: unknown ``method`` or bin width <= 0.
        UnobservableError: the Hessian is not positive definite.
    """
    if method not in COVARIANCE_METHODS:
        raise ConfigError(f"batch covariance: method must be one of {COVARIANCE_METHODS}, got {method!r}")
    if not (bin_s > 0):
        raise ConfigError(f"batch covariance: bin_s must be > 0 s, got {bin_s}")
    problem = solution.problem
    lins: dict = {}
    ne, _, _ = problem.linearize(solution.values, keep=lins)
    try:
        fac = Factorization(ne)
    except np.linalg.LinAlgError as exc:
        raise UnobservableError(
            "batch covariance: the Gauss-Newton Hessian is not positive definite "
            f"({exc}); a gauge freedom or an unobservable calibration parameter.", {}) from None
    s_inv = fac.border_covariance()
    variables, offsets = list(problem.border_vars), dict(problem.border_offset)
    hess = Covariance(s_inv, variables, offsets)
    if method == "hessian" or problem.nd or not problem.nb:
        # nuisance blocks would need their own elimination in the scores: plain covariance then
        return BatchCovariance(hess, hess, "hessian")
    g, t_c, info = _reduced_scores(problem, solution.values, fac, bin_s, lins=lins)
    del lins
    # the binned scores are host numpy arrays (the factorisation is scipy's): the HAC meat is computed on the host
    g_t, t_t = torch.as_tensor(g, device="cpu"), torch.as_tensor(t_c, device="cpu")
    if bandwidth_s is None:
        bw = max(2.0, andrews_bandwidth_lags(g_t)) * bin_s
    else:
        bw = float(bandwidth_s)
    V = g.shape[0]
    omega = bartlett_meat(g_t, t_t, bw).numpy() * (V / max(V - 1, 1)) + info
    S = s_inv.cpu().numpy()
    cov = _floored_sandwich(S, omega) if floor else S @ omega @ S
    cov = torch.as_tensor(0.5 * (cov + cov.T), dtype=s_inv.dtype, device=s_inv.device)
    rep = Covariance(cov, variables, offsets)
    sh = torch.sqrt(torch.diagonal(s_inv).clamp_min(1e-300)).cpu().numpy()
    sr = torch.sqrt(torch.diagonal(cov).clamp_min(0.0)).cpu().numpy()
    ratio = {v.name: sr[offsets[v]: offsets[v] + v.dof] / sh[offsets[v]: offsets[v] + v.dof] for v in variables}
    return BatchCovariance(rep, hess, "hac", bin_s, bw, V, ratio)
