"""Figures of report.html / report.pdf (matplotlib, Agg): per camera the reprojection-error scatter and
histogram and the detections' coverage of the image; per IMU the gyro and accelerometer residuals over time;
the IMU biases. Every function returns a matplotlib Figure (the caller saves / embeds and closes it).

The point clouds (tens of thousands of residuals) are rasterized: in the PDF each is one image instead of one
vector marker per point, which made writing the PDF slower than everything else in the outputs."""
from __future__ import annotations

import numpy as np


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def camera_figure(name: str, residual_px: np.ndarray | None, pixels: np.ndarray | None, width: int, height: int,
                  sigma_px: float | None = None, grid: int = 3):
    """Reprojection scatter (du, dv px), error-norm histogram and detection coverage (u, v px) of one camera."""
    plt = _plt()
    fig, ax = plt.subplots(1, 3, figsize=(12, 3.8))
    if residual_px is not None and len(residual_px):
        r = np.asarray(residual_px, dtype=float).reshape(-1, 2)
        ax[0].plot(r[:, 0], r[:, 1], ".", ms=1.5, alpha=0.5, rasterized=True)
        lim = max(float(np.percentile(np.abs(r), 99.5)), 1e-3) * 1.2
        ax[0].set_xlim(-lim, lim)
        ax[0].set_ylim(-lim, lim)
        if sigma_px:
            t = np.linspace(0, 2 * np.pi, 100)
            ax[0].plot(3 * sigma_px * np.cos(t), 3 * sigma_px * np.sin(t), "k--", lw=0.7, label="3 sigma")
            ax[0].legend(fontsize=7)
        ax[0].set_aspect("equal")
        ax[1].hist(np.linalg.norm(r, axis=1), bins=60, color="tab:gray")
    ax[0].set_title(f"{name}: reprojection error [px]", fontsize=9)
    ax[0].set_xlabel("du [px]")
    ax[0].set_ylabel("dv [px]")
    ax[1].set_title("error norm histogram", fontsize=9)
    ax[1].set_xlabel("|e| [px]")
    if pixels is not None and len(pixels):
        p = np.asarray(pixels, dtype=float).reshape(-1, 2)
        ax[2].plot(p[:, 0], p[:, 1], ".", ms=0.8, alpha=0.3, rasterized=True)
    for k in range(1, grid):
        ax[2].axvline(width * k / grid, color="k", lw=0.5, ls=":")
        ax[2].axhline(height * k / grid, color="k", lw=0.5, ls=":")
    ax[2].set_xlim(0, width)
    ax[2].set_ylim(height, 0)
    ax[2].set_aspect("equal")
    ax[2].set_title(f"detections' coverage ({width}x{height})", fontsize=9)
    fig.tight_layout()
    return fig


def imu_figure(name: str, gyro: tuple | None, accel: tuple | None, sigmas: dict | None = None):
    """Gyro (rad/s) and accelerometer (m/s^2) residuals of one IMU over time; (t_ns, values (M, 3)) each."""
    plt = _plt()
    fig, ax = plt.subplots(2, 1, figsize=(12, 5), sharex=True)
    for a, series, label, key in ((ax[0], gyro, "gyro residual [rad/s]", f"gyro {name}"),
                                  (ax[1], accel, "accel residual [m/s^2]", f"accel {name}")):
        if series is not None:
            t, v = series
            t = (np.asarray(t) - np.asarray(t)[0]) * 1e-9 if np.asarray(t).dtype.kind in "iu" else np.asarray(t)
            v = np.asarray(v).reshape(len(t), -1)
            for k in range(v.shape[1]):
                a.plot(t, v[:, k], ".", ms=1.0, label="xyz"[k] if v.shape[1] == 3 else None, rasterized=True)
            sig = (sigmas or {}).get(key)
            if sig:
                a.axhline(3 * sig, color="k", lw=0.6, ls="--")
                a.axhline(-3 * sig, color="k", lw=0.6, ls="--")
            a.legend(loc="upper right", fontsize=7, markerscale=5)
        a.set_ylabel(label, fontsize=8)
    ax[0].set_title(f"{name}: residuals over time (dashed: 3 sigma)", fontsize=9)
    ax[1].set_xlabel("t [s]")
    fig.tight_layout()
    return fig


def bias_figure(imus: dict):
    """Gyro and accelerometer biases of every IMU (bars per axis)."""
    plt = _plt()
    fig, ax = plt.subplots(1, 2, figsize=(10, 3))
    names = list(imus)
    w = 0.8 / max(1, len(names))
    for i, n in enumerate(names):
        x = np.arange(3) + i * w
        ax[0].bar(x, imus[n].gyro_bias, w, label=n)
        ax[1].bar(x, imus[n].accel_bias, w, label=n)
    for a, unit in ((ax[0], "gyro bias [rad/s]"), (ax[1], "accel bias [m/s^2]")):
        a.set_xticks(np.arange(3) + w * (len(names) - 1) / 2, ["x", "y", "z"])
        a.set_title(unit, fontsize=9)
        a.axhline(0, color="k", lw=0.5)
        a.legend(fontsize=7)
    fig.tight_layout()
    return fig
