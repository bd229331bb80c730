"""Repeatability statistics over several calibration results (as eKalibr's evaluation script reports them).

Rotations are averaged by the eigenvector method (the dominant eigenvector of sum q q^T, sign-free); the
spread is the RMS angle of the rotation vectors of R_mean^T R_k (degrees). Translations in cm, offsets in
ms, intrinsics in pixels.
"""
from __future__ import annotations

import numpy as np
import torch

from ekalibr_torch.data.result import CalibrationResult
from ekalibr_torch.errors import InvalidValueError
from ekalibr_torch.lie import matrix_to_quat, quat_to_matrix, so3_log


def mean_rotation(rs: np.ndarray) -> np.ndarray:
    """Eigenvector (Markley) mean of (K, 3, 3) rotations."""
    q = matrix_to_quat(torch.as_tensor(rs, dtype=torch.float64)).numpy()
    w, v = np.linalg.eigh(q.T @ q)
    return quat_to_matrix(torch.as_tensor(v[:, -1])).numpy()


def repeatability(results: list[CalibrationResult]) -> dict:
    """Per sensor: mean/std of rotation (deg), translation (cm), time offset (ms); per camera: intrinsics."""
    if len(results) < 2:
        raise InvalidValueError(f"repeatability: needs at least 2 results, got {len(results)}")
    out: dict = {"runs": len(results), "extrinsics": {}, "cameras": {}}
    names = set(results[0].extrinsics)
    for r in results[1:]:
        names &= set(r.extrinsics)
    for n in sorted(names):
        rs = np.stack([r.extrinsics[n].R_br_sensor for r in results])
        ps = np.stack([r.extrinsics[n].p_br_sensor for r in results]) * 100.0
        ts = np.array([r.extrinsics[n].dt_sensor_to_br for r in results]) * 1e3
        rm = mean_rotation(rs)
        dev = so3_log(torch.as_tensor(np.einsum("ji,kjl->kil", rm, rs))).numpy() * 180 / np.pi
        rv_mean = so3_log(torch.as_tensor(rm)).numpy() * 180 / np.pi
        out["extrinsics"][n] = {
            "rot_mean_deg": rv_mean.tolist(), "rot_std_deg": float(np.sqrt((dev ** 2).sum(1).mean())),
            "p_mean_cm": ps.mean(0).tolist(), "p_std_cm": ps.std(0, ddof=1).tolist(),
            "dt_mean_ms": float(ts.mean()), "dt_std_ms": float(ts.std(ddof=1)),
        }
    cams = set(results[0].cameras)
    for r in results[1:]:
        cams &= set(r.cameras)
    for n in sorted(cams):
        k = np.stack([r.cameras[n].intrinsics for r in results])
        d = np.stack([r.cameras[n].distortion for r in results])
        out["cameras"][n] = {"intrinsics_mean": k.mean(0).tolist(), "intrinsics_std": k.std(0, ddof=1).tolist(),
                             "distortion_mean": d.mean(0).tolist(), "distortion_std": d.std(0, ddof=1).tolist()}
    return out


def format_repeatability(stats: dict) -> str:
    lines = [f"repeatability over {stats['runs']} runs"]
    for n, e in stats["extrinsics"].items():
        lines.append(f"  {n}: rotation {np.round(e['rot_mean_deg'], 4).tolist()} deg (spread {e['rot_std_deg']:.4f} deg), "
                     f"p {np.round(e['p_mean_cm'], 3).tolist()} cm ± {np.round(e['p_std_cm'], 3).tolist()}, "
                     f"dt {e['dt_mean_ms']:.3f} ± {e['dt_std_ms']:.3f} ms")
    for n, c in stats["cameras"].items():
        lines.append(f"  {n}: fx fy cx cy {np.round(c['intrinsics_mean'], 3).tolist()} ± "
                     f"{np.round(c['intrinsics_std'], 3).tolist()} px")
    return "\n".join(lines)
