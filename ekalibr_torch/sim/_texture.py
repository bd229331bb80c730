"""Textured scene at infinity for targetless event simulation (scene kind "texture").

The scene is an environment map: a random smooth texture painted on the sphere of directions of the world
frame w. A pixel's intensity depends only on the direction of its ray in w, ``d_w = R_w_c(t) d_c``, so the
images (and the events) depend on the camera *rotation* only -- translation has no effect, exactly like a
very distant scene. Contrast maximisation with a pure-rotation warp is then exact.

Texture: white noise on a longitude/latitude grid (longitude ``atan2(d_x, d_z)``, latitude ``asin(d_y)``;
the poles are on the w y axis, up/down for an upright board, far from where the cameras look), smoothed by a
Gaussian of ``feature_deg`` (wrapping in longitude) and normalised to unit variance: a field F. The renderer
samples F bilinearly at each ray and maps it to ``low + (high - low) * sigmoid(sharpness * F)``: blobs with
soft, continuous edges (the event generator needs intensity continuous in the pose). The longitude
stretch of the grid away from the equator makes the blobs slightly anisotropic, which does not matter.

Events are generated with the same ESIM level-crossing model as the board (:class:`EventGenerator`); the
adaptive render step bounds the image motion of every pixel ray (rotation angle between steps times the
largest ``d uv / d angle`` of the camera) by ``0.9 max_pixel_motion``.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from ekalibr_torch.data.events import EventStream
from ekalibr_torch.sim._config import Scenario, TextureSpec
from ekalibr_torch.sim._events import EventGenerator, assemble_stream, noise_events

_GRID_S = 2e-3  # spacing of the grid on which the rotation rate is measured for the render steps
_LAT_MAX_DEG = 85.0


class SphereTexture:
    """Random smooth texture on the sphere of directions (see the module docstring).

    Args:
        spec: feature size, grid resolution, sharpness, intensities.
        rng: numpy generator (the white noise is drawn from it).
    """

    def __init__(self, spec: TextureSpec, rng: np.random.Generator):
        from scipy.ndimage import gaussian_filter

        self.spec = spec
        res = float(spec.resolution_deg)
        n_lon = int(math.ceil(360.0 / res))
        n_lat = int(math.ceil(2 * _LAT_MAX_DEG / res)) + 1
        self.lat_max = math.radians(_LAT_MAX_DEG)
        noise = rng.standard_normal((n_lat, n_lon))
        sig = float(spec.feature_deg) / (360.0 / n_lon)
        F = gaussian_filter(noise, sigma=sig, mode=("reflect", "wrap"), truncate=3.0)
        F = (F - F.mean()) / max(F.std(), 1e-12)
        F = np.concatenate([F, F[:, :1]], axis=1)  # column n_lon == column 0 (longitude wraps)
        self.field = torch.as_tensor(F, dtype=torch.float32)[None, None]  # (1, 1, n_lat, n_lon + 1)

    def intensity(self, d_w: torch.Tensor) -> torch.Tensor:
        """Intensity in [0, 1] of directions d_w (..., 3) (any norm > 0), float32."""
        d = d_w.to(torch.float32)
        n = torch.linalg.vector_norm(d, dim=-1).clamp_min(1e-12)
        lon = torch.atan2(d[..., 0], d[..., 2])
        lat = torch.asin((d[..., 1] / n).clamp(-1.0, 1.0))
        shape = lon.shape
        grid = torch.stack([lon.reshape(-1) / math.pi, lat.reshape(-1) / self.lat_max], dim=-1)[None, None]
        F = torch.nn.functional.grid_sample(self.field, grid, mode="bilinear", padding_mode="border",
                                            align_corners=True).reshape(shape)
        s = self.spec
        return float(s.low) + (float(s.high) - float(s.low)) * torch.sigmoid(float(s.sharpness) * F)


def _rays_c(cam) -> tuple[torch.Tensor, torch.Tensor]:
    xy, ok = cam.rays  # float32 (N, 2), bool (N,)
    d = torch.cat([xy, torch.ones_like(xy[:, :1])], dim=1)
    return d, ok


def _max_px_per_rad(cam) -> float:
    """Upper bound of the image motion (pixels) per radian of camera rotation, over the valid pixels."""
    xy, ok = cam.rays
    r2 = (xy[ok] ** 2).sum(1)
    r2max = float(r2.max()) if r2.numel() else 0.0
    f = max(float(cam.spec.fx), float(cam.spec.fy))
    # |d x / d theta| <= 1 + r^2 for a normalised pinhole point; distortion stretches by a bounded factor
    return 1.25 * f * (1.0 + r2max)


def texture_render_steps(cam, t0: float, t1: float, max_px: float, max_step_s: float) -> np.ndarray:
    """Render times on [t0, t1] such that no pixel moves more than 0.9 max_px between two steps."""
    n = max(2, int(math.ceil((t1 - t0) / _GRID_S)) + 1)
    tg = np.linspace(t0, t1, n)
    R, _ = cam.pose(tg)
    rel = np.einsum("kji,kjl->kil", R[:-1], R[1:])
    cos = np.clip((np.trace(rel, axis1=1, axis2=2) - 1.0) * 0.5, -1.0, 1.0)
    ang = np.arccos(cos)
    motion = ang * _max_px_per_rad(cam)
    per_step = 0.9 * float(max_px)
    sub = np.maximum(np.ceil(motion / per_step), np.ceil((tg[1:] - tg[:-1]) / float(max_step_s))).astype(np.int64)
    sub = np.maximum(sub, 1)
    parts = [np.array([t0])]
    for k in range(len(sub)):
        parts.append(tg[k] + (tg[k + 1] - tg[k]) * np.arange(1, sub[k] + 1) / sub[k])
    return np.concatenate(parts)


def simulate_texture_events(cam, sc: Scenario, texture: SphereTexture, rng: np.random.Generator,
                            t_offset_ns: int = 0, chunk_steps: int = 48) -> tuple[EventStream, dict]:
    """Event stream of one event camera watching the texture at infinity over [start_s, start_s + duration_s]."""
    spec = cam.spec.events
    t0 = float(sc.start_s)
    t1 = t0 + float(sc.duration_s)
    times = texture_render_steps(cam, t0, t1, float(spec.max_pixel_motion), float(spec.max_step_s))
    eps = float(spec.log_eps)
    d_c, ok = _rays_c(cam)
    bg = math.log(0.5 * (float(sc.texture.low) + float(sc.texture.high)) + eps)

    def log_image(tk: np.ndarray) -> np.ndarray:
        R, _ = cam.pose(tk)
        d_w = torch.matmul(torch.as_tensor(R, dtype=torch.float32)[:, None], d_c[None, :, :, None])[..., 0]
        L = torch.log(texture.intensity(d_w) + eps)
        return torch.where(ok[None], L, torch.full_like(L, bg)).numpy()

    gen = EventGenerator(cam.W, cam.H, spec, rng, log_image(times[:1])[0], t0)
    pix = np.arange(cam.W * cam.H)
    for i in range(1, len(times), chunk_steps):
        tk = times[i:i + chunk_steps]
        gen.feed(tk, pix, log_image(tk))
    parts = [gen.result(), noise_events(cam.W, cam.H, spec, t0, t1, rng)]
    stream = assemble_stream(parts, cam.W, cam.H, cam.spec.name, t_offset_ns)
    return stream, {"render_steps": int(len(times) - 1), "pixel_renders": int((len(times) - 1) * pix.size),
                    "events": int(len(stream)), "signal_events": int(len(parts[0][0]))}


def texture_scenario(duration_s: float = 3.0, width: int = 240, height: int = 180, fx: float = 200.0,
                     angular_rate_rms: float = 1.0, rotation_amplitude_deg: float = 6.0,
                     dist: tuple = (-0.1, 0.02, 0.0, 0.0, 0.0)) -> Scenario:
    """A textured-scene rig (scene "texture"): one event camera (DAVIS240-like) and one noisy IMU.

    The camera has a rotation of about 1.5 deg and a time offset of +7 ms to the IMU; the motion is
    rotation-dominated hand-held motion (the scene is at infinity, translation has no effect on the events).
    """
    from ekalibr_torch.sim._config import CameraSpec, EventSpec, ImuSpec, TrajectorySpec, _q_from_rotvec_deg

    cam = CameraSpec(name="cam0", width=int(width), height=int(height), fx=float(fx), fy=float(fx) * 0.998,
                     cx=0.5 * (width - 1) + 1.3, cy=0.5 * (height - 1) - 0.8, dist=tuple(dist),
                     q_br_cj_wxyz=_q_from_rotvec_deg(0.9, -1.0, 0.6), p_br_cj=(0.003, -0.005, 0.01),
                     dt_cj_to_br=0.007, events=EventSpec(threshold_pos=0.25, threshold_neg=0.25, max_pixel_motion=0.35))
    imu = ImuSpec(name="imu0", gyro_bias=(1e-3, -1e-3, 5e-4))
    tr = TrajectorySpec(angular_rate_rms=float(angular_rate_rms), rotation_amplitude_deg=float(rotation_amplitude_deg))
    return Scenario(name="texture_rig", duration_s=float(duration_s), imus=[imu], cameras=[cam], trajectory=tr,
                    scene="texture")


__all__ = ["SphereTexture", "simulate_texture_events", "texture_render_steps", "texture_scenario"]
