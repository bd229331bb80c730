"""Data sources of the pipeline: the simulator (default), a raw recording (any input of ``ekalibr_torch.io.read_any``)
or a folder of detections + IMU CSV.

Each source returns a :class:`LoadedData`: the recording as RigData (IMUs + per-camera GridDetections),
the starting camera models, and, for the simulator, the ground truth as a CalibrationResult.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from ekalibr_torch.data.result import CalibrationResult, CameraCalibration, Extrinsic, ImuCalibration
from ekalibr_torch._threads import available_cores
from ekalibr_torch.data import RigData
from ekalibr_torch.errors import ConfigError, DataFormatError, EkalibrError
from ekalibr_torch.sensors import PinholeRadtan
from ekalibr_torch.sensors.models import canonical_name, make_camera, model_name
from ekalibr_torch.pipeline.board_config import board_from_config
from ekalibr_torch.pipeline.config_tree import config_dir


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
        model = model_name(m)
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


def _load_blinking_sim(d: dict, path, seed: int) -> LoadedData:
    """A simulated blinking-board recording (``kind: blinking`` scenario, ekalibr_torch.sim._blinking): one
    still event camera, no IMU; the truth holds its intrinsics."""
    from ekalibr_torch.sim._blinking import blinking_from_dict, simulate_blinking

    sc = blinking_from_dict(d)
    res = simulate_blinking(sc, seed)
    name = sc.camera.name
    m = res.camera
    truth = CalibrationResult(name, {name: Extrinsic()}, {name: CameraCalibration(
        int(m.width), int(m.height), m.intrinsics.detach().numpy(), m.distortion.detach().numpy(), "pinhole-radtan",
        is_event_camera=True)}, {}, np.zeros(3))
    rig = RigData(events={name: res.events})
    where = f" ({path})" if isinstance(path, (str, Path)) else ""
    return LoadedData(rig, {name: None}, False, truth, res, f"simulated blinking board {sc.name!r}{where}, "
                      f"{sc.views} views, seed {seed}", board=sc.board)


def _blinking_scenario(scenario) -> dict | None:
    """The mapping of ``data.scenario`` when it is a blinking-board scenario (``kind: blinking``), else None."""
    if scenario in (None, "default"):
        return None
    if hasattr(scenario, "keys"):
        from omegaconf import OmegaConf

        d = OmegaConf.to_container(scenario, resolve=True) if OmegaConf.is_config(scenario) else dict(scenario)
    else:
        path = Path(str(scenario))
        if not path.exists():
            root = config_dir()
            path = root / "sim" / f"{scenario}.yaml" if root is not None else path
        if not path.is_file():
            return None
        d = yaml.safe_load(path.read_text())
    return d if isinstance(d, dict) and d.get("kind") == "blinking" else None


def resolve_scenario(scenario, duration_s: float):
    """The simulated Scenario of ``data.scenario``: "default" / None, a mapping (the ``sim=NAME`` config group),
    a scenario name of the package's configs/sim/ (e.g. "degenerate_pure_rotation") or a YAML path."""
    from ekalibr_torch.sim import default_scenario, load_scenario, scenario_from_dict

    if scenario in (None, "default"):
        return default_scenario(duration_s)
    if hasattr(scenario, "keys"):
        from omegaconf import OmegaConf

        # the sim takes plain containers: a DictConfig (the sim=NAME group) is converted here
        plain = OmegaConf.to_container(scenario, resolve=True) if OmegaConf.is_config(scenario) else scenario
        scen = scenario_from_dict(plain)
    else:
        from ekalibr_torch.pipeline.validate_config import resolve_scenario as find_scenario

        # relative to the working directory, a name of configs/sim/, or relative to the checkout (ConfigError else)
        path = Path(find_scenario(scenario))
        scen = load_scenario(path)
    scen.duration_s = float(duration_s)
    return scen


def load_sim(cfg, seed: int) -> LoadedData:
    from ekalibr_torch.sim import simulate

    blinking = _blinking_scenario(cfg.get("scenario"))
    if blinking is not None:
        return _load_blinking_sim(blinking, cfg.get("scenario"), seed)
    scen = resolve_scenario(cfg.get("scenario"), float(cfg.duration_s))
    scen.detection_noise_px = float(cfg.detection_noise_px)
    if not cfg.get("imus", True):  # a camera-only rig (multi-camera calibration without IMU)
        scen.imus, scen.reference_imu = [], None
    if not cfg.get("cameras", True):  # an IMU-only rig (calib.multi_imu)
        scen.cameras = []
    if cfg.detections not in ("events", "truth"):
        raise ConfigError(f"data.detections: expected 'events' or 'truth', got {cfg.detections!r}")
    use_events = cfg.detections == "events"
    # the cameras on parallel threads (the output does not depend on it): rendering the events is most of the run
    workers = max(1, min(len(scen.cameras), available_cores())) if use_events else 1
    res = simulate(scen, seed=seed, workers=workers, **({} if use_events else _no_render_kwargs()))
    rig = res.rig
    if use_events:  # the frontend stage extracts the grids from the simulated events
        rig = RigData(imus=rig.imus, events=rig.events, frames=rig.frames, detections={},
                      reference_imu=rig.reference_imu, time_origin_ns=rig.time_origin_ns)
    fixed = cfg.intrinsics == "truth"
    cams = {n: (c.model.copy() if fixed else None) for n, c in res.truth.cameras.items()}
    return LoadedData(rig, cams, fixed, truth_to_result(res.truth), res,
                      f"simulated scenario {scen.name!r}, {scen.duration_s:.0f} s, seed {seed}", board=res.truth.board,
                      extra={"gravity_norm": float(np.linalg.norm(scen.gravity_w))})


def _camera_from_sensor_yaml(path: Path) -> PinholeRadtan:
    try:
        text = path.read_text()
        d = yaml.safe_load(text.replace("%YAML:1.0", ""))
        fx, fy, cx, cy = (float(v) for v in d["intrinsics"])
        dist = [float(v) for v in d["distortion_coefficients"]]
        w, h = (int(v) for v in d["resolution"])
        equi = str(d.get("distortion_model", "radial-tangential")).lower() in ("equidistant", "equi", "fisheye")
    except (OSError, KeyError, TypeError, ValueError, yaml.YAMLError) as exc:
        raise DataFormatError(f"{path}: expected a EuRoC sensor.yaml with resolution, intrinsics and "
                              f"distortion_coefficients ({type(exc).__name__}: {exc})") from None
    try:
        if equi:
            return make_camera("pinhole-equi", w, h, (fx, fy, cx, cy), dist, f"{path}")
        return PinholeRadtan(w, h, fx, fy, cx, cy, (dist + [0.0])[:5])
    except (EkalibrError, ValueError, TypeError) as exc:  # e.g. a negative focal length, a zero resolution
        msg = str(exc).split(": ", 1)[-1]
        raise DataFormatError(f"{path} (camera {path.stem.removesuffix('_sensor')}): {msg}") from None


def _imu_list(v, where: str) -> list:
    """``data.imus``: a list of IMU names, or false for a camera-only (IMU-less) calibration."""
    if v is False or v is None:
        return []
    if isinstance(v, str) or not hasattr(v, "__iter__"):
        raise ConfigError(f"{where}: expected a list of IMU names or false (no IMU), got {v!r}")
    return [str(x) for x in v]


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
    imus, log = {}, {}
    from ekalibr_torch.io._common import DropCounts

    for imu in _imu_list(cfg.get("imus"), "data.imus"):
        p = root / f"{imu}.csv"
        if not p.exists():
            raise ConfigError(f"data.imus: no {imu}.csv in {root}")
        log[imu] = DropCounts()
        imus[imu] = read_imu_csv(p, imu, noise=(float(cfg.gyro_noise_density), float(cfg.accel_noise_density)),
                                 imu_type=cfg.get("imu_units") or "SENSOR_IMU", dc=log[imu],
                                 max_drop_fraction=float(cfg.get("max_drop_fraction", 0.05)))
    rig = RigData(imus=imus, detections=dets, reference_imu=cfg.reference_imu if imus else None)
    begin, dur = float(cfg.get("begin_s") or 0), float(cfg.get("duration_s") or 0)
    if begin > 0 or dur > 0:  # e.g. calibrating parts of one recording to check repeatability
        rig = rig.window(begin, dur)
    rig = rig.rebased()
    where = f"detections folder {root}" + (f", window {begin:g} s + {dur:g} s" if begin > 0 or dur > 0 else "")
    return LoadedData(rig, cams, cfg.intrinsics == "file", None, None, where, extra={"load_log": log})


def _match_names(truth_names, rig_names, where: str) -> dict:
    """truth sensor name -> recording sensor name (a bag names sensors by topic: '/cam_left' for 'cam_left')."""
    out = {}
    for n in truth_names:
        hit = [r for r in rig_names if r in (n, "/" + n.lstrip("/")) or r.strip("/").replace("/", "_") == n]
        if len(hit) != 1:
            raise ConfigError(f"{where}: ground-truth sensor {n!r} matches {len(hit)} sensors of the recording "
                              f"{sorted(rig_names)}")
        out[n] = hit[0]
    return out


def read_truth_yaml(path, rig_names) -> CalibrationResult:
    """The ground truth of a simulated recording (``ground_truth.yaml`` of ``python -m ekalibr_torch.sim``) as a
    CalibrationResult whose sensor names are those of the recording (``rig_names``)."""
    p = Path(path)
    try:
        d = yaml.safe_load(p.read_text())
        names = _match_names(list(d["imus"]) + list(d["cameras"]), rig_names, f"data.truth ({p})")
        ex, cams, imus = {}, {}, {}
        for n, s in d["imus"].items():
            ex[names[n]] = Extrinsic(np.array(s["R_br_bi"]), np.array(s["p_br_bi"]), float(s["dt_bi_to_br"]))
            imus[names[n]] = ImuCalibration(gyro_bias=np.array(s["gyro_bias_initial"]),
                                            accel_bias=np.array(s["accel_bias_initial"]),
                                            gyro_map=np.array(s["gyro_map"]), accel_map=np.array(s["accel_map"]),
                                            R_g_a=np.array(s["R_g_a"]))
        for n, c in d["cameras"].items():
            ex[names[n]] = Extrinsic(np.array(c["R_br_cj"]), np.array(c["p_br_cj"]), float(c["dt_cj_to_br"]))
            model = canonical_name(c["model"], f"data.truth ({p})")
            cams[names[n]] = CameraCalibration(int(c["width"]), int(c["height"]), np.array(c["intrinsics_fx_fy_cx_cy"]),
                                               np.array(c["dist"]), model, is_event_camera=(c["kind"] == "event"))
        ref = names[d["reference_imu"]] if d.get("reference_imu") else next(iter(ex))
        return CalibrationResult(ref, ex, cams, imus, np.asarray(d["gravity_w"], dtype=np.float64))
    except ConfigError:
        raise
    except (OSError, KeyError, TypeError, ValueError, AttributeError, yaml.YAMLError) as exc:
        raise DataFormatError(f"{p}: expected a ground_truth.yaml written by ekalibr_torch.sim "
                              f"({type(exc).__name__}: {exc})") from None


EVENT_FILE_SUFFIXES = (".aedat",)


def event_file_series(path: Path) -> list[Path]:
    """The event files of a folder holding one recording per file (e.g. one blinking-board view per jAER
    AEDAT 2.0 file), in natural order (``x_2`` before ``x_10``); [] when ``path`` is not such a folder."""
    import re

    if not path.is_dir():
        return []
    files = [f for f in path.iterdir() if f.suffix.lower() in EVENT_FILE_SUFFIXES and f.is_file()]
    key = lambda f: [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", f.name)]  # noqa: E731
    return sorted(files, key=key)


def concat_event_files(files: list[Path], gap_ns: int = 1_000_000_000) -> RigData:
    """One camera's events from several files, each shifted to start ``gap_ns`` after the previous one ends
    (the gap separates their still segments). Every file must hold one event camera of one resolution."""
    from ekalibr_torch.data import EventStream
    from ekalibr_torch.io import read_any

    parts, t_next = [], 0
    for f in files:
        rig = read_any(f)
        if len(rig.events) != 1 or rig.imus:
            raise ConfigError(f"data.path: {f} holds {len(rig.events)} event cameras and {len(rig.imus)} IMUs; a "
                              "folder of event files must hold one event camera per file and no IMU")
        ev = next(iter(rig.events.values()))
        if parts and (ev.width, ev.height) != (parts[0].width, parts[0].height):
            raise ConfigError(f"data.path: {f} is {ev.width}x{ev.height}, {files[0]} is "
                              f"{parts[0].width}x{parts[0].height}: one camera per folder")
        if len(ev) == 0:
            continue
        ev = ev.shifted(t_next - int(ev.t_ns[0]))
        parts.append(ev)
        t_next = int(ev.t_ns[-1]) + gap_ns
    if not parts:
        raise ConfigError(f"data.path: the event files {[f.name for f in files]} hold no events")
    e0 = parts[0]
    cat = lambda a: np.concatenate([getattr(e, a) for e in parts])  # noqa: E731
    ev = EventStream(cat("x"), cat("y"), cat("t_ns"), cat("polarity"), e0.width, e0.height, "cam0")
    return RigData(events={"cam0": ev})


def load_recording(cfg) -> LoadedData:
    """A raw recording (ROS1/ROS2 bag, AEDAT 2/3.1/4, Prophesee RAW, HDF5 events, npz, EuRoC / ECD / image folder)
    read by ``ekalibr_torch.io.read_any``;
    the frontend stage then extracts the board from each camera's events or frames."""
    from dataclasses import replace

    from ekalibr_torch.io import detect_format, read_any

    if not cfg.get("path"):
        raise ConfigError("data.path: give the recording (a ROS bag, AEDAT / Prophesee RAW / HDF5 file, npz, or a "
                          "EuRoC / ECD / image folder)")
    path = Path(cfg.path)
    files = event_file_series(path)
    fmt = f"{len(files)} event files" if files else detect_format(path)
    topics = dict(cfg.get("topics") or {})
    kwargs: dict = {}
    if fmt in ("rosbag1", "rosbag2"):
        if not topics:
            from ekalibr_torch.io import list_topics

            raise ConfigError(f"data.topics: a bag needs {{topic: eKalibr type}} (e.g. {{/dvs/events: DVS_EVENT, "
                              f"/dvs/imu: SENSOR_IMU}}); {path} has {list_topics(path)}")
        if cfg.get("reference_imu"):
            kwargs["reference_imu"] = cfg.reference_imu
    elif topics:
        raise ConfigError(f"data.topics: only bags have topics; {path} is {fmt}")
    res = cfg.get("resolution")
    if res:
        if fmt not in ("hdf5", "prophesee_raw", "aedat3"):
            raise ConfigError(f"data.resolution: only HDF5 events, Prophesee RAW and AEDAT 3.1 inputs take a "
                              f"resolution; {path} is {fmt}")
        if len(res) != 2 or int(res[0]) <= 0 or int(res[1]) <= 0:
            raise ConfigError(f"data.resolution: expected [width, height] in pixels, got {list(res)}")
        kwargs.update(width=int(res[0]), height=int(res[1]))
    begin, dur = float(cfg.get("begin_s") or 0), float(cfg.get("duration_s") or 0)
    is_bag = fmt in ("rosbag1", "rosbag2")
    if fmt != "npz":  # npz holds validated containers: nothing is dropped while reading it
        kwargs["max_drop_fraction"] = float(cfg.get("max_drop_fraction", 0.05))
    units = cfg.get("imu_units")
    typed = ("aedat4", "aedat3", "image_folder")  # readers that take the unit convention themselves
    if units and fmt in typed:
        kwargs["imu_type"] = units
    rig = concat_event_files(files) if files else read_any(
        path, topics=topics or None, begin=begin if is_bag else 0.0, duration=dur if is_bag else 0.0, **kwargs)
    load_log = dict(getattr(rig, "load_log", None) or {})
    if units and fmt not in typed + ("rosbag1", "rosbag2"):  # bags: the type in data.topics
        from ekalibr_torch.io._common import imu_factors

        gf, af = imu_factors(units)
        rig = RigData(imus={n: replace(s, gyro=s.gyro * gf, accel=s.accel * af) for n, s in rig.imus.items()},
                      events=rig.events, frames=rig.frames, detections=rig.detections,
                      reference_imu=rig.reference_imu, time_origin_ns=rig.time_origin_ns)
    if not is_bag and (begin > 0 or dur > 0):  # bags are cut while reading; everything else here
        rig = rig.window(begin, dur).rebased()
    imus = dict(rig.imus)
    want_imus = cfg.get("imus")
    if want_imus is False:  # camera-only calibration of a recording that has IMUs
        want_imus = []
    elif want_imus is not None:
        want_imus = _imu_list(want_imus, "data.imus")
    if want_imus is not None:
        unknown = [n for n in want_imus if n not in imus]
        if unknown:
            raise ConfigError(f"data.imus: {unknown} not in {path} (its IMUs: {sorted(imus)})")
        imus = {n: imus[n] for n in want_imus}
    noise = dict(cfg.get("imu_noise") or {})
    for n in noise:
        if n not in imus:
            raise ConfigError(f"data.imu_noise: {n!r} is not an IMU of the recording (IMUs: {sorted(imus)})")
    for n, s in imus.items():
        g, a = noise.get(n, (cfg.get("gyro_noise_density"), cfg.get("accel_noise_density")))
        if g is not None or a is not None:
            imus[n] = replace(s, gyro_noise_density=float(g if g is not None else s.gyro_noise_density),
                              accel_noise_density=float(a if a is not None else s.accel_noise_density))
    cameras = sorted(set(rig.events) | set(rig.frames) | set(rig.detections))
    want = cfg.get("cameras")
    if want is not None:
        unknown = [c for c in want if c not in cameras]
        if unknown:
            raise ConfigError(f"data.cameras: {unknown} not in {path} (its cameras: {cameras})")
        cameras = list(want)
    use_recorded = bool(cfg.get("use_recorded_detections", False))
    dets = {c: rig.detections[c] for c in cameras if use_recorded and c in rig.detections}
    ref = cfg.get("reference_imu") or rig.reference_imu
    if imus and ref not in imus:
        raise ConfigError(f"data.reference_imu: {ref!r} is not one of the IMUs {sorted(imus)}")
    rig = RigData(imus=imus, events={c: rig.events[c] for c in cameras if c in rig.events and c not in dets},
                  frames={c: rig.frames[c] for c in cameras if c in rig.frames and c not in dets}, detections=dets,
                  reference_imu=ref if imus else None, time_origin_ns=rig.time_origin_ns).rebased()
    mode = cfg.get("intrinsics", "estimate")
    files = dict(cfg.get("intrinsics_files") or {})
    if mode not in ("estimate", "file"):
        raise ConfigError(f"data.intrinsics: expected 'estimate' or 'file', got {mode!r}")
    cams = {}
    for c in cameras:
        if mode == "file":
            if c not in files:
                raise ConfigError(f"data.intrinsics=file but data.intrinsics_files has no entry for camera {c!r}")
            cams[c] = _camera_from_sensor_yaml(Path(files[c]))
        else:
            cams[c] = None
    truth = read_truth_yaml(cfg.truth, list(imus) + cameras) if cfg.get("truth") else None
    return LoadedData(rig, cams, mode == "file", truth, None, f"recording {path} ({fmt})",
                      board=board_from_config(cfg.get("board")), extra={"load_log": load_log})


def load_data(cfg, seed: int) -> LoadedData:
    """The configured source, then the Kalibr input files of ``data.kalibr`` (pipeline.kalibr_inputs); the lines
    saying what those files set are in ``extra["messages"]``."""
    from ekalibr_torch.pipeline.kalibr_inputs import apply_kalibr_inputs

    if cfg.source == "sim":
        data = load_sim(cfg, seed)
    elif cfg.source == "detections":
        data = load_detections(cfg)
    elif cfg.source == "recording":
        data = load_recording(cfg)
    else:
        raise ConfigError(f"data.source: unknown source {cfg.source!r}; expected 'sim', 'detections' or 'recording'")
    data.extra.setdefault("messages", []).extend(apply_kalibr_inputs(cfg.get("kalibr"), data))
    return data
