"""Perspective bias of circle-grid detections: the imaged ellipse centre is not the projected circle centre.

A circle of radius r on a plane tilted against the image images as (nearly) an ellipse whose centre lies
off the projection of the circle centre, by about r^2 * tilt / depth^2 in normalised coordinates (0.05-0.2
px for the default rig's 20 mm circles at 1 m, all pointing the same way within a view). Detectors of
circle grids -- OpenCV's blob centres, eKalibr's event ellipse fits -- report the ellipse centre, while the
calibration models project the circle centre: the mismatch biases every pose along its depth axis
(~0.35 mm at 1 m in the simulator) and from there the lever arms.

:func:`ellipse_centre_offsets` predicts the offset (ellipse centre - projected centre) of every circle for
given board poses, with the camera's full model (distortion included): it projects points of each circle's
boundary and fits a conic, as a detector would. :func:`debias_detections` subtracts it from a camera's
detections, using the PnP pose of each observation; the offset changes slowly with the pose, so the PnP
poses' own errors (0.3 deg, 5 mm here) leave < 1e-3 px of it.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from ekalibr_torch.data import GridDetections
from ekalibr_torch.errors import InvalidValueError

Tensor = torch.Tensor


def conic_centres(uv: Tensor) -> Tensor:
    """(..., 2) centres of the least-squares conics x^2 + Bxy + Cy^2 + Dx + Ey + F = 0 through (..., n, 2) points
    (algebraic distance; points centred and scaled per conic for conditioning)."""
    mu = uv.mean(-2, keepdim=True)
    scale = ((uv - mu) ** 2).sum(-1).mean(-1).sqrt()[..., None, None].clamp_min(1e-12)
    q = (uv - mu) / scale
    x, y = q[..., 0], q[..., 1]
    design = torch.stack([x * y, y * y, x, y, torch.ones_like(x)], dim=-1)
    m = design.transpose(-1, -2) @ design + 1e-12 * torch.eye(5, dtype=uv.dtype, device=uv.device)
    rhs = -(design.transpose(-1, -2) @ (x * x)[..., None])
    b, c, d, e, _ = torch.linalg.solve(m, rhs)[..., 0].unbind(-1)
    det = 4.0 * c - b * b
    det = torch.where(det.abs() < 1e-15, torch.full_like(det, 1e-15), det)
    centre = torch.stack([(b * e - 2.0 * c * d) / det, (b * d - 2.0 * e) / det], dim=-1)
    return centre * scale[..., 0] + mu[..., 0, :]


def ellipse_centre_offsets(camera, R_c_w: Tensor, t_c_w: Tensor, board_points: Tensor, radius: float,
                           n_boundary: int = 8) -> Tensor:
    """(G, P, 2) pixel offset imaged-ellipse centre - projected circle centre.

    Args:
        camera: a sensors.camera model (its ``project``). R_c_w, t_c_w: (G, 3, 3), (G, 3) board poses
            (p_c = R p_w + t). board_points: (P, 3) circle centres in the board frame (z = 0 plane).
        radius: circle radius, metres. n_boundary: boundary samples per circle (>= 5; the image of a circle
            is an exact conic before distortion, so 8 give the same centre as 24 to 1e-12 px here).
    """
    if not radius > 0:
        raise InvalidValueError(f"ellipse_centre_offsets: radius must be > 0 m, got {radius}")
    dt = R_c_w.dtype
    ang = torch.arange(n_boundary, dtype=dt, device=R_c_w.device) * (2 * math.pi / n_boundary)
    ring = torch.stack([torch.cos(ang), torch.sin(ang), torch.zeros_like(ang)], -1) * radius  # (n, 3)
    pts = board_points.to(dt)[:, None, :] + ring[None]  # (P, n, 3)
    with torch.no_grad():
        pc = torch.einsum("gij,pnj->gpni", R_c_w, pts) + t_c_w[:, None, None, :]
        cc = torch.einsum("gij,pj->gpi", R_c_w, board_points.to(dt)) + t_c_w[:, None, :]
        uv_b = camera.project(pc.reshape(-1, 3))[0].reshape(pc.shape[:-1] + (2,))
        uv_c = camera.project(cc.reshape(-1, 3))[0].reshape(cc.shape[:-1] + (2,))
        return conic_centres(uv_b) - uv_c


def debias_detections(det: GridDetections, camera, radius: float, poses) -> tuple[GridDetections, dict]:
    """Detections with the ellipse-centre offset removed where a board pose is known.

    Args:
        det: one camera's detections (circle centres). camera: its model. radius: circle radius [m].
        poses: :class:`ekalibr_torch.align.CameraPoses` of (a subset of) these observations, matched by stamp.
    Returns:
        (corrected GridDetections (observations without a pose unchanged), {"corrected": G', "rms_px": offset
        RMS, "max_px": largest offset}).
    """
    t_obs = np.asarray(det.t_ns)
    t_pose = poses.t_ns.cpu().numpy()
    idx = np.searchsorted(t_obs, t_pose)
    ok = (idx < len(t_obs)) & (t_obs[np.clip(idx, 0, len(t_obs) - 1)] == t_pose)
    if not ok.any():
        return det, {"corrected": 0, "rms_px": 0.0, "max_px": 0.0}
    g = idx[ok]
    cdev = camera.intrinsics.device  # computed where the camera model is (the poses may be elsewhere)
    sel = torch.as_tensor(ok, device=poses.R_w_c.device)
    R_w_c = poses.R_w_c[sel].to(device=cdev, dtype=torch.float64)
    p_w_c = poses.p_w_c[sel].to(device=cdev, dtype=torch.float64)
    R_c_w = R_w_c.transpose(-1, -2)
    t_c_w = -(R_c_w @ p_w_c[..., None])[..., 0]
    off = ellipse_centre_offsets(camera, R_c_w, t_c_w, torch.as_tensor(det.board_points, device=cdev),
                                 radius).cpu().numpy()
    pixels = det.pixels.copy()
    valid = det.valid[g]
    sub = pixels[g]
    sub[valid] -= off[valid]
    pixels[g] = sub
    mag = np.linalg.norm(off[valid], axis=-1)
    out = GridDetections(det.t_ns, pixels, det.valid, det.board_points, det.width, det.height, det.name,
                         det.complete, det.center_velocity, det.span_ns)
    return out, {"corrected": int(len(g)), "rms_px": float(np.sqrt((mag ** 2).mean())) if mag.size else 0.0,
                 "max_px": float(mag.max()) if mag.size else 0.0}
