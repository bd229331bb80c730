"""How far a sensor group's residuals are from white noise: the HAC / white variance ratio (docs/solver.md,
"Noise re-estimation").

The noise re-estimation of the camera-IMU batch rescales each group's sigma to its residual RMS. That is the
right weight only when the residuals are independent: the event front end's centre errors are correlated
within a grid and over ~0.2 s, so a group's residuals can be several times smaller per sample than the error
they carry into the estimate (the information of N correlated residuals is that of N / kappa white ones).
``kappa`` below measures that: the Newey-West (Bartlett-kernel) long-run variance of the group's residual sum
over the plain sum of squares, with the bandwidth from Andrews' rule — the same estimator the intrinsics stage
uses for its HAC standard deviations (:func:`ekalibr_torch.calib._intrinsics_ba.bartlett_meat`,
:func:`ekalibr_torch.calib.intrinsics.andrews_bandwidth_lags`). kappa ~ 1 for white residuals (independent
over time and over the points of one observation), >> 1 for residuals that share an error over many samples.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ekalibr_torch.calib._intrinsics_ba import bartlett_meat
from ekalibr_torch.calib.intrinsics import andrews_bandwidth_lags

MAX_BLOCKS = 2000  # residual sums per time block: the Bartlett kernel matrix is MAX_BLOCKS^2


@dataclass(frozen=True)
class Whiteness:
    """``kappa``: HAC / white variance ratio of a residual group (1 = white); ``bandwidth_s``: Bartlett
    bandwidth used; ``blocks``: number of time blocks the residuals were summed into."""

    kappa: float
    bandwidth_s: float
    blocks: int


def residual_whiteness(t_s: np.ndarray, residuals: np.ndarray, max_blocks: int = MAX_BLOCKS) -> Whiteness:
    """HAC / white variance ratio of residuals stamped ``t_s``.

    Args:
        t_s: (N,) stamps, seconds (any origin; several residuals may share a stamp, e.g. the points of a grid).
        residuals: (N, m) residuals (any unit: the ratio is scale-free), robust weights applied by the caller.
        max_blocks: residuals are summed per stamp, or per time block of span / max_blocks when there are
            more stamps (cross terms inside a block then get kernel weight 1: conservative, kappa a little high).

    Returns:
        :class:`Whiteness`. kappa = tr(Omega) / sum |r|^2 with Omega = sum_ij k(|t_i - t_j| / b) g_i g_j^T
        over the block sums g (Bartlett kernel k, b by Andrews' rule); kappa = 1 (white) with fewer than 10
        blocks or an all-zero residual.
    """
    t = np.asarray(t_s, dtype=np.float64).reshape(-1)
    r = np.asarray(residuals, dtype=np.float64).reshape(t.shape[0], -1)
    sq = float((r * r).sum())
    if t.shape[0] == 0 or not np.isfinite(sq) or sq <= 0:
        return Whiteness(1.0, 0.0, 0)
    t = t - t.min()
    stamps = np.unique(t)
    if stamps.shape[0] > max_blocks:
        width = (stamps[-1] + 1e-12) / max_blocks
        blk = np.minimum((t / width).astype(np.int64), max_blocks - 1)
    else:
        blk = np.searchsorted(stamps, t)
    n_blk = int(blk.max()) + 1
    g = np.stack([np.bincount(blk, r[:, j], n_blk) for j in range(r.shape[1])], 1)
    cnt = np.bincount(blk, minlength=n_blk)
    tb = np.bincount(blk, t, n_blk) / np.maximum(cnt, 1)
    keep = cnt > 0
    g, tb = g[keep], tb[keep]
    V = g.shape[0]
    if V < 10:
        return Whiteness(1.0, 0.0, V)
    G = torch.as_tensor(g)
    T = torch.as_tensor(tb)
    spacing = float(np.median(np.diff(tb)))
    bw = andrews_bandwidth_lags(G) * spacing
    omega = bartlett_meat(G, T, bw)
    kappa = float(torch.trace(omega)) / sq
    return Whiteness(kappa if np.isfinite(kappa) else 1.0, bw, V)


def group_whiteness(solution, names) -> dict:
    """{group name: :class:`Whiteness`} of the cost groups ``names`` of a solved problem (costs with stamps
    ``t``; residuals weighted by the square root of their robust-loss weight)."""
    from ekalibr_torch.optim._robust import irls_weights

    out = {}
    with torch.no_grad():
        for c in solution.problem.costs:
            if c.name not in names or getattr(c, "t", None) is None:
                continue
            r = c.residual(solution.values)
            t = torch.as_tensor(c.t)
            if t.ndim != 1 or t.shape[0] != r.shape[0]:
                continue
            _, sw = irls_weights(c.loss, r)
            t_s = t.double() * 1e-9 if t.dtype == torch.int64 else t.double()
            out[c.name] = residual_whiteness(t_s.cpu().numpy(), (r * sw[:, None]).cpu().numpy())
    return out
