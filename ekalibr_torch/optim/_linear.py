"""Sparse normal equations: block-banded knot block A, dense border C, coupling B; banded Cholesky + Schur.

    H = [[A, B], [B^T, C]],  A (nk, nk) banded (lower band storage ab[d, j] = A[j + d, j], LAPACK layout),
    B (nk, nb), C (nb, nb) with nb = tens of calibration parameters.

The knot block is factorised by LAPACK's banded Cholesky (scipy ``cholesky_banded``, O(nk bw^2)); the
border is solved through the Schur complement S = C - B^T A^-1 B (nb banded back-substitutions).
Dense Jacobians are never formed.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.linalg import cho_solve_banded, cholesky_banded

Tensor = torch.Tensor


@dataclass
class NormalEquations:
    """H = J^T J pieces and g = J^T r (whitened, IRLS-weighted) at one linearisation point."""

    ab: Tensor  # (bw, nk) lower band of A
    B: Tensor  # (nk, nb)
    C: Tensor  # (nb, nb)
    g_k: Tensor  # (nk,)
    g_b: Tensor  # (nb,)
    # nuisance blocks (eliminated by Schur complement): per variable (D (M, d, d), g (M, d), E (nb, M, d))
    nuisance: list = None

    def __post_init__(self):
        if self.nuisance is None:
            self.nuisance = []

    @property
    def nd(self) -> int:
        return sum(int(g.numel()) for _, g, _ in self.nuisance)

    @property
    def nk(self) -> int:
        return int(self.ab.shape[1])

    @property
    def nb(self) -> int:
        return int(self.C.shape[0])

    def gradient(self) -> Tensor:
        return torch.cat([self.g_k, self.g_b] + [g.reshape(-1) for _, g, _ in self.nuisance])

    def diagonal(self) -> Tensor:
        return torch.cat([self.ab[0], torch.diagonal(self.C)]
                         + [torch.diagonal(d, dim1=-2, dim2=-1).reshape(-1) for d, _, _ in self.nuisance])

    def _split_nuisance(self, x: Tensor) -> list:
        out, o = [], self.nk + self.nb
        for d, g, _ in self.nuisance:
            out.append(x[o: o + g.numel()].reshape(g.shape))
            o += g.numel()
        return out

    def matvec(self, x: Tensor) -> Tensor:
        """H x without forming H."""
        nk = self.nk
        xa, xb = x[:nk], x[nk:]
        ya = self.ab[0] * xa
        for d in range(1, self.ab.shape[0]):
            band = self.ab[d, : nk - d]
            ya[d:] += band * xa[: nk - d]
            ya[: nk - d] += band * xa[d:]
        xb = x[nk: nk + self.nb]
        if self.nb:
            ya = ya + self.B @ xb
            yb = self.B.T @ xa + self.C @ xb
        else:
            yb = xb
        yd = []
        for (d, _, e), xd in zip(self.nuisance, self._split_nuisance(x)):
            if self.nb:
                yb = yb + torch.einsum("bmd,md->b", e, xd)
            yd.append(((d @ xd[..., None])[..., 0] + torch.einsum("bmd,b->md", e, xb)).reshape(-1))
        return torch.cat([ya, yb] + yd)

    def dense(self) -> Tensor:
        """The full H (for tests and tiny problems only)."""
        nk, nb = self.nk, self.nb
        n = nk + nb + self.nd
        h = torch.zeros(n, n, dtype=self.ab.dtype, device=self.ab.device)
        for d in range(self.ab.shape[0]):
            idx = torch.arange(nk - d, device=h.device)
            h[idx + d, idx] = self.ab[d, : nk - d]
            h[idx, idx + d] = self.ab[d, : nk - d]
        h[:nk, nk:] = self.B
        h[nk:, :nk] = self.B.T
        h[nk:nk + nb, nk:nk + nb] = self.C
        o = nk + nb
        for d, g, e in self.nuisance:
            m, dd = g.shape
            idx = o + torch.arange(m * dd, device=h.device).reshape(m, dd)
            for i in range(dd):
                for j in range(dd):
                    h[idx[:, i], idx[:, j]] = d[:, i, j]
            h[nk:nk + nb, o: o + m * dd] = e.reshape(nb, -1)
            h[o: o + m * dd, nk:nk + nb] = e.reshape(nb, -1).T
            o += m * dd
        return h


class Factorization:
    """Cholesky factor of (H + diag(damping)) for repeated solves (steps, covariance, implicit gradients)."""

    def __init__(self, ne: NormalEquations, damping: Tensor | None = None):
        self.dtype, self.device = ne.ab.dtype, ne.ab.device
        nk, nb = ne.nk, ne.nb
        self.nk, self.nb = nk, nb
        ab = ne.ab.detach().cpu().numpy().copy() if nk else None
        c_t = ne.C.detach().clone()
        if damping is not None:
            c_t = c_t + torch.diag(damping[nk: nk + nb].detach())
        # nuisance blocks: D^-1 per block, C <- C - E D^-1 E^T
        self.nuis = []
        o = nk + nb
        for d, g, e in ne.nuisance:
            dd = d.detach()
            size = g.numel()
            if damping is not None:
                dd = dd + torch.diag_embed(damping[o: o + size].detach().reshape(g.shape))
            o += size
            try:
                dinv = torch.cholesky_inverse(torch.linalg.cholesky(dd))
            except RuntimeError as exc:  # torch.linalg.LinAlgError
                raise np.linalg.LinAlgError(f"nuisance block not positive definite: {exc}") from None
            e = e.detach()
            if nb:
                ed = torch.einsum("bmd,mde->bme", e, dinv)
                c_t = c_t - torch.einsum("bme,cme->bc", ed, e)
            self.nuis.append((g.shape, dinv, e))
        c = c_t.cpu().numpy()
        if damping is not None:
            dmp = damping.detach().cpu().numpy()
            if nk:
                ab[0] += dmp[:nk]
        if nk:
            self.L = cholesky_banded(ab, lower=True, check_finite=False)  # raises LinAlgError if not PD
        self.Bn = ne.B.detach().cpu().numpy()
        if nb:
            if nk:
                self.Y = cho_solve_banded((self.L, True), self.Bn, check_finite=False)  # A^-1 B
                s = c - self.Bn.T @ self.Y
            else:
                self.Y = np.zeros((0, nb))
                s = c
            s = 0.5 * (s + s.T)
            self.S_chol = np.linalg.cholesky(s)  # raises LinAlgError if not PD

    def _solve_s(self, rhs: np.ndarray) -> np.ndarray:
        from scipy.linalg import solve_triangular

        z = solve_triangular(self.S_chol, rhs, lower=True, check_finite=False)
        return solve_triangular(self.S_chol.T, z, lower=False, check_finite=False)

    def solve(self, rhs: Tensor) -> Tensor:
        """H^-1 rhs for rhs (n,)."""
        if self.nuis:
            return self._solve_with_nuisance(rhs)
        return self._solve_reduced(rhs)

    def _solve_with_nuisance(self, rhs: Tensor) -> Tensor:
        nk, nb = self.nk, self.nb
        rb = rhs[nk: nk + nb].detach().clone()
        o = nk + nb
        parts = []
        for shape, dinv, e in self.nuis:
            rd = rhs[o: o + int(np.prod(shape))].detach().reshape(shape)
            o += rd.numel()
            z = (dinv @ rd[..., None])[..., 0]
            if nb:
                rb = rb - torch.einsum("bmd,md->b", e, z)
            parts.append((rd, dinv, e))
        x = self._solve_reduced(torch.cat([rhs[:nk].detach(), rb]))
        xb = x[nk: nk + nb].to(rhs.device)
        xd = []
        for rd, dinv, e in parts:
            t = rd - torch.einsum("bmd,b->md", e, xb) if nb else rd
            xd.append(((dinv @ t[..., None])[..., 0]).reshape(-1))
        return torch.cat([x.to(rhs.device)] + xd)

    def _solve_reduced(self, rhs: Tensor) -> Tensor:
        r = rhs.detach().cpu().numpy()
        ra, rb = r[: self.nk], r[self.nk:]
        za = cho_solve_banded((self.L, True), ra, check_finite=False) if self.nk else ra
        if self.nb:
            xb = self._solve_s(rb - self.Bn.T @ za)
            xa = za - self.Y @ xb if self.nk else za
            x = np.concatenate([xa, xb], axis=0)
        else:
            x = za
        return torch.as_tensor(x, dtype=self.dtype, device=self.device)

    def border_covariance(self) -> Tensor:
        """(H^-1)[border, border] = S^-1 (the marginal covariance of the border block; knots and nuisance
        blocks marginalised)."""
        if not self.nb:
            return torch.zeros(0, 0, dtype=self.dtype, device=self.device)
        inv = self._solve_s(np.eye(self.nb))
        return torch.as_tensor(0.5 * (inv + inv.T), dtype=self.dtype).to(self.device)

    def knot_marginal_variances(self) -> Tensor:
        """diag(H^-1) of the knot block (banded inverse by columns; O(nk^2 bw) -- small problems only)."""
        if not self.nk:
            return torch.zeros(0, dtype=self.dtype, device=self.device)
        eye = np.eye(self.nk)
        ainv = cho_solve_banded((self.L, True), eye, check_finite=False)
        diag = np.diag(ainv).copy()
        if self.nb:
            # (H^-1)_aa = A^-1 + Y S^-1 Y^T
            ys = self._solve_s(self.Y.T)
            diag += np.einsum("ij,ji->i", self.Y, ys)
        return torch.as_tensor(diag, dtype=self.dtype).to(self.device)
