"""Data sources of the pipeline: the simulator (default) or a folder of detections + IMU CSV.

Each source returns a :class:`LoadedData`: the recording as RigData (IMUs + per-camera GridDetections),
the starting camera models, and, for the simulator, the ground truth as a CalibrationResult.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from ekalibr_torch.calib.result import CalibrationResult, CameraCalibration, Extrinsic, ImuCalibration
from ekalibr_torch.data import RigData
from ekalibr_torch.errors import ConfigError, DataFormatError
from ekalibr_torch.sensors import PinholeRadtan


@dataclass
class LoadedData:
    rig: RigData
    cameras: dict  # camera name -> CameraModel (initial intrinsics) or None (to be estimated)
    fixed_intrinsics: bool
    truth: CalibrationResult | None = None
    sim: object | None = None
    description: str = ""
    extra: dict = field(default_factory=dict)
    board: object | None = None  # CalibrationBoard when known (circle grids get the ellipse-centre correction)


def truth_to_result(truth) -> CalibrationResult:
    """The simulator's GroundTruth as a CalibrationResult (for error tables)."""
    ex, cams, imus = {}, {}, {}
    for name, s in truth.imus.items():
        ex[name] = Extrinsic(s.R_br_bi, s.p_br_bi, s.dt_bi_to_br)
        intr = s.intrinsics
        imus[name] = ImuCalibration(gyro_bias=intr.gyro_bias.detach().numpy(), accel_bias=intr.accel_bias.detach().numpy(),
                                    gyro_map=intr.gyro_map.detach().numpy(), accel_map=intr.accel_map.detach().numpy(),
                                    R_g_a=intr.R_g_a.detach().numpy())
    for name, c in truth.cameras.items():
        ex[name] = Extrinsic(c.R_br_cj, c.p_br_cj, c.dt_cj_to_br)
        m = c.model
        model = "pinhole-radtan" if isinstance(m, PinholeRadtan) else "pinhole-equi"
        cams[name] = CameraCalibration(int(m.width), int(m.height), m.intrinsics.detach().numpy(),
                                       m.distortion.detach().numpy(), model, is_event_camera=(c.kind == "event"))
    # without an IMU the truth's frame br is the simulator's virtual body frame; name the first camera as the
    # reference (consumers re-express it relative to the sensor they need: calib.multi_camera.relative_to)
    ref = truth.reference_imu if truth.reference_imu is not None else next(iter(truth.cameras))
    return CalibrationResult(ref, ex, cams, imus, np.asarray(truth.gravity_w, dtype=np.float64))


def _no_render_kwargs() -> dict:
    """Skip rendering events/frames when the simulator's own detections are used (much faster)."""
    import inspect

    from ekalibr_torch.sim import simulate

    return {"render": False} if "render" in inspect.signature(simulate).parameters else {}


def load_sim(cfg, seed: int) -> LoadedData:
    from ekalibr_torch.sim import default_scenario, load_scenario, simulate

    scen = default_scenario(float(cfg.duration_s)) if cfg.scenario in (None, "default") else load_scenario(cfg.scenario)
    if cfg.scenario not in (None, "default"):
        scen.duration_s = float(cfg.duration_s)
    scen.detection_noise_px = float(cfg.detection_noise_px)
    if not cfg.get("imus", True):  # a camera-only rig (multi-camera calibration without IMU)
        scen.imus, scen.reference_imu = [], None
    use_events = cfg.detections == "events"
    res = simulate(scen, seed=seed, **({} if use_events else _no_render_kwargs()))
    rig = res.rig
    if use_events:
        from ekalibr_torch.events import extract_grids

        dets = {}
        for name, ev in rig.events.items():
            dets[name], _ = extract_grids(ev, res.truth.board)
        rig = RigData(imus=rig.imus, events=rig.events, frames=rig.frames, detections=dets,
                      reference_imu=rig.reference_imu, time_origin_ns=rig.time_origin_ns)
    fixed = cfg.intrinsics == "truth"
    cams = {n: (c.model.copy() if fixed else None) for n, c in res.truth.cameras.items()}
    return LoadedData(rig, cams, fixed, truth_to_result(res.truth), res,
                      f"simulated scenario {scen.name!r}, {scen.duration_s:.0f} s, seed {seed}", board=res.truth.board)


def _camera_from_sensor_yaml(path: Path) -> PinholeRadtan:
    try:
        text = path.read_text()
        d = yaml.safe_load(text.replace("%YAML:1.0", ""))
        fx, fy, cx, cy = (float(v) for v in d["intrinsics"])
        dist = [float(v) for v in d["distortion_coefficients"]] + [0.0]
        w, h = (int(v) for v in d["resolution"])
    except (OSError, KeyError, TypeError, ValueError, yaml.YAMLError) as exc:
        raise DataFormatError(f"{path}: expected a EuRoC sensor.yaml with resolution, intrinsics and "
                              f"distortion_coefficients ({type(exc).__name__}: {exc})") from None
    return PinholeRadtan(w, h, fx, fy, cx, cy, dist[:5])


def load_detections(cfg) -> LoadedData:
    from ekalibr_torch.io import read_detections_csv, read_imu_csv

    root = Path(cfg.path)
    if not root.is_dir():
        raise ConfigError(f"data.path: {root} is not a folder (expected detections CSV + board_points.csv + IMU CSV)")
    board = root / "board_points.csv"
    dets, cams = {}, {}
    for cam in cfg.cameras:
        det_path = next((p for p in (root / f"{cam}_detections.csv.gz", root / f"{cam}_detections.csv") if p.exists()), None)
        if det_path is None:
            raise ConfigError(f"data.cameras: no {cam}_detections.csv[.gz] in {root}")
        yaml_path = root / f"{cam}_sensor.yaml"
        model = _camera_from_sensor_yaml(yaml_path) if yaml_path.exists() else None
        if model is None and cfg.intrinsics == "file":
            raise ConfigError(f"data.intrinsics=file but {yaml_path} does not exist")
        w, h = (model.width, model.height) if model is not None else (0, 0)
        dets[cam] = read_detections_csv(det_path, board, cam, w, h)
        cams[cam] = model if cfg.intrinsics == "file" else None
    imus = {}
    for imu in cfg.imus:
        p = root / f"{imu}.csv"
        if not p.exists():
            raise ConfigError(f"data.imus: no {imu}.csv in {root}")
        imus[imu] = read_imu_csv(p, imu, noise=(float(cfg.gyro_noise_density), float(cfg.accel_noise_density)))
    rig = RigData(imus=imus, detections=dets, reference_imu=cfg.reference_imu).rebased()
    return LoadedData(rig, cams, cfg.intrinsics == "file", None, None, f"detections folder {root}")


def load_data(cfg, seed: int) -> LoadedData:
    if cfg.source == "sim":
        return load_sim(cfg, seed)
    if cfg.source == "detections":
        return load_detections(cfg)
    raise ConfigError(f"data.source: unknown source {cfg.source!r}; expected 'sim' or 'detections'")
