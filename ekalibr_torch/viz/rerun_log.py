"""A rerun recording of a calibration: trajectory, sensor frames, board, detections, residuals, gravity.

Entity tree (frame names follow docs/conventions.md):
    world/board                      board points (static)
    world/gravity                    gravity arrow at the board origin (static, scaled to 0.1 m per g)
    world/trajectory                 the reference-body path p_w_br(t) (static line strip)
    world/br                         T_w_br(t) on the ``time`` timeline
    world/br/<sensor>                each sensor's extrinsic T_br_sensor (static); cameras carry a pinhole
    cams/<camera>/detections         observed board points per observation time (2-D)
    cams/<camera>/frontend/...       with ``frontend``: the event front end's intermediate images per kept window,
                                     in the same 2-D space as the detections (``viz.frontend_log``):
        time_surface                 decayed time surface coloured by polarity (rr.Image)
        clusters                     cluster type per pixel: RUN / CHASE / OTHER (rr.SegmentationImage)
        normal_flow                  normal flows as arrows, nf * 0.01 s (rr.Arrows2D)
        circles                      fitted circles, green when the grid was found (rr.Ellipses2D)
        grid/points, grid/rows       the observation at the window time and its board rows
    residuals/<group>                residual norms over time (scalars)

2-D positions (OpenCV pixels, centre of the top-left pixel at (0, 0)) are logged +0.5 px so that they land on
the pixel centres of rerun's images. The ``time`` timeline is the stamps' int64 ns as a duration.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ekalibr_torch._atomic import file_stem
from ekalibr_torch.data.result import CalibrationResult
from ekalibr_torch.lie import matrix_to_quat, quat_wxyz_to_xyzw


def _xyzw(r: np.ndarray) -> np.ndarray:
    return quat_wxyz_to_xyzw(matrix_to_quat(torch.as_tensor(r, dtype=torch.float64))).numpy()


def log_calibration(path, result: CalibrationResult, so3_spline=None, pos_spline=None, board_points=None,
                    detections: dict | None = None, residuals: dict | None = None, rate_hz: float = 20.0,
                    spawn: bool = False, frontend: dict | None = None) -> Path | None:
    """Write (or, with ``spawn``, show) a rerun recording of a calibration.

    Args:
        path: output .rrd file (ignored when spawn is True).
        result: the CalibrationResult.
        so3_spline, pos_spline: T_w_br(t) splines (optional).
        board_points: (P, 3) board points in w.
        detections: camera name -> GridDetections.
        residuals: group name -> (t_ns (M,), values (M, k)); the norm of each row is logged.
        rate_hz: pose logging rate along the trajectory.
        spawn: show the recording in a spawned viewer instead of writing ``path``.
        frontend: event camera name -> its kept ``WindowImages`` (``FrontEndDiagnostics.images`` of
            ``extract_grids`` with ``FrontEndConfig(keep_images=True, keep_images_every=N)``); logged with
            ``log_frontend`` under ``cams/<camera>/frontend`` together with ``detections[camera]``.
    """
    import rerun as rr

    rec = rr.RecordingStream(application_id="ekalibr_torch")
    if spawn:
        rec.spawn()
    else:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        rec.save(str(path))
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    if board_points is not None:
        rec.log("world/board", rr.Points3D(np.asarray(board_points), radii=0.005, colors=[230, 230, 230]), static=True)
    if result.gravity_w is not None:
        g = np.asarray(result.gravity_w) / 9.81 * 0.1
        rec.log("world/gravity", rr.Arrows3D(origins=[[0, 0, 0]], vectors=[g], colors=[255, 200, 0]), static=True)
    for name, ex in result.extrinsics.items():
        ent = f"world/br/{file_stem(name)}"
        rec.log(ent, rr.Transform3D(translation=ex.p_br_sensor, quaternion=_xyzw(ex.R_br_sensor)), static=True)
        rec.log(ent, rr.TransformAxes3D(0.03) if hasattr(rr, "TransformAxes3D") else rr.Points3D([[0, 0, 0]]), static=True)
        cam = result.cameras.get(name)
        if cam is not None:
            fx, fy, cx, cy = cam.intrinsics
            rec.log(ent + "/image", rr.Pinhole(focal_length=[fx, fy], principal_point=[cx + 0.5, cy + 0.5],  # rerun: pixel centres at +0.5
                                                width=cam.width, height=cam.height, image_plane_distance=0.05),
                    static=True)
    if so3_spline is not None and pos_spline is not None:
        t0 = max(so3_spline.t_min_ns, pos_spline.t_min_ns)
        t1 = min(so3_spline.t_max_ns, pos_spline.t_max_ns) - 1
        ts = torch.arange(t0, t1, int(1e9 / rate_hz))
        with torch.no_grad():
            r = so3_spline.rotation(ts).cpu().numpy()
            p = pos_spline.evaluate(ts).cpu().numpy()
        rec.log("world/trajectory", rr.LineStrips3D([p], radii=0.002, colors=[80, 160, 255]), static=True)
        rec.send_columns("world/br", indexes=[rr.TimeColumn("time", duration=ts.numpy() * 1e-9)],
                         columns=rr.Transform3D.columns(translation=p, quaternion=_xyzw(r)))
    for name, det in (detections or {}).items():
        ent = f"cams/{file_stem(name)}/detections"
        for g in range(len(det)):
            rec.set_time("time", duration=np.timedelta64(int(det.t_ns[g]), "ns"))  # exact ns
            rec.log(ent, rr.Points2D(det.pixels[g][det.valid[g]] + 0.5, radii=1.5))
    if frontend:
        from ekalibr_torch.viz.frontend_log import log_frontend

        for name, images in frontend.items():
            log_frontend(rec, name, images or [], (detections or {}).get(name))
    rec.reset_time()
    for group, (t_ns, vals) in (residuals or {}).items():
        vals = np.asarray(vals).reshape(len(t_ns), -1)
        rec.send_columns(f"residuals/{file_stem(group)}", indexes=[rr.TimeColumn("time", duration=np.asarray(t_ns) * 1e-9)],
                         columns=rr.Scalars.columns(scalars=np.linalg.norm(vals, axis=1)))
    rec.flush()
    if not spawn:
        rec.disconnect()
        return path
    return None
