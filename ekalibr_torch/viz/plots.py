"""Residual plots for the calibration report (matplotlib, Agg backend: no display needed)."""
from __future__ import annotations

from pathlib import Path

import numpy as np


def plot_residuals(path, residuals: dict, sigmas: dict | None = None, title: str = "residuals") -> Path:
    """One panel per residual group: components over time and a histogram of normalised values.

    Args:
        path: PNG to write. residuals: group -> (t_ns (M,), values (M, k)).
        sigmas: group -> noise sigma (same unit as the values) to draw ±3 sigma bands and normalise.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = list(residuals)
    fig, axes = plt.subplots(max(1, len(groups)), 2, figsize=(11, 2.6 * max(1, len(groups))), squeeze=False,
                             gridspec_kw={"width_ratios": [3, 1]})
    for row, g in enumerate(groups):
        t, v = residuals[g]
        t = np.asarray(t) * 1e-9
        v = np.asarray(v).reshape(len(t), -1)
        ax, axh = axes[row]
        for k in range(v.shape[1]):
            ax.plot(t, v[:, k], ".", ms=1.5, label="xyz"[k] if v.shape[1] <= 3 else None)
        sig = (sigmas or {}).get(g)
        if sig:
            ax.axhline(3 * sig, color="k", lw=0.6, ls="--")
            ax.axhline(-3 * sig, color="k", lw=0.6, ls="--")
        ax.set_title(g, fontsize=9)
        ax.set_xlabel("t [s]")
        if v.shape[1] <= 3:
            ax.legend(loc="upper right", fontsize=7, markerscale=4)
        z = v.reshape(-1) / (sig if sig else max(float(np.std(v)), 1e-300))
        axh.hist(z, bins=60, range=(-5, 5), color="tab:gray")
        axh.set_xlabel("normalised" if sig else "standardised")
    fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def plot_runs(path, labels: list, series: dict, title: str = "runs") -> Path:
    """One panel per quantity, its value in every run (a fleet / multirun summary).

    Args:
        path: PNG to write. labels: (R,) run labels (x axis). series: quantity name -> (R, k) values (NaN where
            a run lacks it), e.g. "imu_right p_br [mm]" -> (R, 3).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(series)
    n = max(1, len(names))
    fig, axes = plt.subplots(n, 1, figsize=(max(6.0, 0.35 * len(labels) + 3), 2.2 * n), squeeze=False, sharex=True)
    x = np.arange(len(labels))
    for ax, name in zip(axes[:, 0], names):
        v = np.asarray(series[name], dtype=float).reshape(len(labels), -1)
        for k in range(v.shape[1]):
            ax.plot(x, v[:, k], "o-", ms=3, lw=0.8, label="xyz"[k] if v.shape[1] == 3 else None)
        ax.set_title(name, fontsize=9)
        if v.shape[1] == 3:
            ax.legend(loc="upper right", fontsize=7)
    axes[-1, 0].set_xticks(x)
    axes[-1, 0].set_xticklabels(labels, rotation=60, ha="right", fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
