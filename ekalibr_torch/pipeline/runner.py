"""Stage orchestration of the `ekalibr-torch` app (plain Python below the Hydra layer).

Stages, in order: ``frontend`` (board observations from each camera's raw events or frames, the extraction
cache of eKalibr §2.0), ``intrinsics`` (per camera, from its detections), ``init`` (gyro spline, rotation
extrinsics, time offsets, inertial and visual-inertial alignment), ``batch`` (continuous-time batch
optimisation). A stage that is not run but needed is loaded from ``resume_from`` (a previous run
directory). Every stage's result is written to ``<run>/stages/<stage>/ekalibr_param.yaml`` as soon as it
exists, so a failure later keeps what was computed so far.

A rig without an IMU (eKalibr's branch, pipeline.md §0): one camera gets its intrinsics only; two or more run
the multi-camera calibration (``calib.multi_camera``, eKalibr-Stereo): ``init`` = reference camera, splines,
hand-eye and spline refit; ``batch`` = the bundle adjustment. Extrinsics are then relative to the
reference camera, and the simulator's truth is re-expressed relative to it for the error tables.
"""
from __future__ import annotations

import dataclasses
import gzip
import io as _io
import json
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch
import yaml

from ekalibr_torch._atomic import atomic_write_bytes, atomic_write_text, file_stem
from ekalibr_torch._device import resolve_device
from ekalibr_torch._threads import available_cores
from ekalibr_torch.calib import camera_imu, multi_imu
from ekalibr_torch.calib.intrinsics import IntrinsicsConfig, calibrate_intrinsics
from ekalibr_torch.calib.multi_camera import MultiCameraConfig, calibrate_multi_camera, relative_to
from ekalibr_torch.calib.priors import check_priors, read_spat_temp_priori
from ekalibr_torch.calib.report import format_parameter_table, parameter_errors, write_report
from ekalibr_torch.data import RigData
from ekalibr_torch.data.board import BoardType
from ekalibr_torch.data.result import CalibrationResult
from ekalibr_torch.errors import ConfigError, EkalibrError, UnobservableError
from ekalibr_torch.events import FrontEndConfig
from ekalibr_torch.frames import detect_grids
from ekalibr_torch.io import read_npz, write_npz
from ekalibr_torch.io.calib_files import (read_ekalibr_param, write_ekalibr_param, write_kalibr_camchain,
                                          write_kalibr_imu)
from ekalibr_torch.io.export import export
from ekalibr_torch.pipeline.data_sources import LoadedData, load_data
from ekalibr_torch.pipeline.frontend_modes import run_event_frontend, split_frontend_config, write_view_images
from ekalibr_torch.pipeline.input_checks import check_before_init, check_loaded, stage_error
from ekalibr_torch.pipeline.progress import BatchProgress, WindowProgress, bar, set_quiet
from ekalibr_torch.pipeline.validate_config import check_config
from ekalibr_torch.sensors.models import from_calibration, models_per_camera


def _say(msg: str) -> None:
    # stdout only: Hydra's console log handler would print every line twice
    print(msg, flush=True)


def _load_stage(resume_from, stage: str) -> CalibrationResult:
    if not resume_from:
        raise ConfigError(f"stage {stage!r} is needed but not in stages.run, and resume_from is not set "
                          f"(give a previous run directory holding stages/{stage}/ekalibr_param.yaml)")
    p = Path(resume_from) / "stages" / stage / "ekalibr_param.yaml"
    if not p.exists():
        raise ConfigError(f"resume_from: {p} does not exist (did that run finish stage {stage!r}?)")
    return read_ekalibr_param(p)


def run_pipeline(cfg, out_dir: Path) -> dict:
    """Run the configured stages and write every output into ``out_dir``. Returns a summary dict.

    The stages, each a function below: :func:`_load_data_stage`, :func:`_frontend_stage`,
    :func:`_intrinsics_stage`, then without an IMU :func:`_run_without_imu`, else :func:`_camera_imu_config`,
    :func:`_init_stage`, :func:`_batch_stage` and :func:`_finish` (outputs, tables, run summary).
    """
    check_config(cfg)  # unknown keys, types, ranges, paths: before any work
    run = list(cfg.stages.run)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(int(cfg.seed))
    device = resolve_device(cfg.device, "device")
    dtype = getattr(torch, cfg.dtype)
    set_quiet(bool(cfg.get("quiet", False)))
    timings: dict = {}
    data = _load_data_stage(cfg, timings)
    _frontend_stage(cfg, out_dir, data, run, timings)
    if set(run) <= {"frontend"}:
        _say(f"stages.run={run}: stopping after the front end; its detections are in {out_dir / 'stages' / 'frontend'}")
        return {"out_dir": str(out_dir), "timings": timings}
    cameras, intr_std = _intrinsics_stage(cfg, out_dir, data, run, timings)
    sigma = _camera_sigma(cfg)
    if not data.rig.imus:
        return _run_without_imu(cfg, out_dir, data, cameras, run, sigma, timings, intr_std)
    if not data.rig.detections and "init" not in run and "batch" not in run:  # (no camera stage to stop after)
        raise ConfigError(f"stages.run={run}: the rig has IMUs {sorted(data.rig.imus)} and no camera; an IMU-only rig "
                          "is calibrated by the init and batch stages")
    if "init" not in run and "batch" not in run:  # front end and/or intrinsics only
        names = sorted(data.rig.detections)
        final = CalibrationResult(names[0], cameras={n: camera_imu.camera_calibration(cameras[n]) for n in names})
        _attach_intrinsics_std(final, intr_std)
        _say(f"stages.run={run}: no init/batch stage, so no extrinsics; stopping after the camera stages")
        return _finish(cfg, out_dir, final, data, {}, timings, None)
    imu_only = not data.rig.detections  # two or more IMUs and no camera: calib.multi_imu
    if imu_only:
        multi_imu.check_imu_only_rig(data.rig)
        _say(f"no camera: IMU-only calibration of {sorted(data.rig.imus)} (reference {data.rig.reference_imu!r}); "
             f"{multi_imu.GRAVITY_NOTE}")
        if data.truth is not None:  # the truth's gravity is in the board frame, the estimate's in br at t0
            data.truth = dataclasses.replace(data.truth, gravity_w=None)
    if "init" in run:  # units, board scale, knot spacing: refused here rather than as a wrong result
        data.extra.setdefault("input_check", {}).update(check_before_init(cfg, data, cameras, data.board, _say))
    ccfg = _camera_imu_config(cfg, data, sigma, imu_only)
    init = _init_stage(cfg, out_dir, data, cameras, ccfg, run, imu_only, device, dtype, timings)
    final, extras = init.result, {}
    if "batch" in run:
        final, extras = _batch_stage(out_dir, data, cameras, init, ccfg, imu_only, device, dtype, timings)
    _attach_intrinsics_std(final, intr_std)  # the intrinsics stage's std devs travel to the final outputs
    return _finish(cfg, out_dir, final, data, extras, timings, data.truth)


def _load_data_stage(cfg, timings: dict) -> LoadedData:
    """Load (or simulate) the recording, print what it holds, check it (``check_loaded``) and refuse a board
    that cannot serve a camera-IMU calibration. Sets ``timings["load_s"]``."""
    t_start = time.perf_counter()
    _say(f"data: loading ({cfg.data.source}: {'simulating' if cfg.data.source == 'sim' else cfg.data.get('path')}) ...")
    data = load_data(cfg.data, int(cfg.seed))
    r = data.rig
    cams = sorted(set(r.detections) | set(r.events) | set(r.frames))
    _say(f"data: {data.description}; IMUs {sorted(r.imus)}, cameras {cams} ({time.perf_counter() - t_start:.1f} s)")
    for m in data.extra.get("messages", []):
        _say(m)
    timings["load_s"] = time.perf_counter() - t_start
    t_check = time.perf_counter()
    data.extra["input_check"] = check_loaded(data, cfg.data.source, dict(cfg.data.get("topics") or {}),
                                             float(cfg.data.get("max_drop_fraction") or 0.05), _say)
    timings["input_check_s"] = time.perf_counter() - t_check
    board = data.board
    if board is not None and board.type == BoardType.SYMMETRIC_GRID and r.imus and cams:
        raise ConfigError(
            "data.board: a symmetric circle grid cannot be used for a camera-IMU calibration: its point order is "
            "ambiguous under a 180 deg rotation of the board, so the board frame can flip between observations "
            "(eKalibr refuses it too); record with an asymmetric circle grid (intrinsics alone: drop the IMUs)")
    return data


def _circle_centre_correction(cfg) -> bool:
    """``stages.batch.circle_centre_correction`` (default true; also when the batch stage has no config)."""
    return cfg.stages.batch.get("circle_centre_correction", True) if cfg.stages.get("batch") else True


def _camera_sigma(cfg):
    """Reprojection sigma [px]: ``stages.batch.camera_sigma_px``, else the simulator's ``data.detection_noise_px``
    (it knows its detection noise), else None (the library default)."""
    sigma = cfg.stages.batch.get("camera_sigma_px") if cfg.stages.get("batch") else None
    if sigma is None and cfg.data.get("detection_noise_px"):
        sigma = float(cfg.data.detection_noise_px)
    return sigma


def _intrinsics_stage(cfg, out_dir: Path, data, run: list, timings: dict) -> tuple[dict, dict]:
    """Camera models: estimated from each camera's detections (``intrinsics`` in stages.run, unless
    the data fixes them), or loaded from ``resume_from`` for the cameras still without one.

    Returns (cameras {name: camera model}, intr_std {name: (std of fx fy cx cy, std of the distortion)}).
    Writes stages/intrinsics/ and intrinsics/<camera>_sensor.yaml; sets ``timings["intrinsics_s"]``."""
    cameras = dict(data.cameras)
    intr_std: dict = {}
    if "intrinsics" in run and not data.fixed_intrinsics:
        t0 = time.perf_counter()
        estimated = []
        board = data.board
        icfg = None
        if board is not None and board.is_circle_grid and _circle_centre_correction(cfg):
            # imaged-ellipse centres -> circle centres after the BA: removes the fx/fy/k1 bias (docs/intrinsics.md)
            icfg = IntrinsicsConfig(circle_radius_m=float(board.spacing) / float(board.radius_rate))
        models = models_per_camera(cfg.data.get("camera_models"), list(data.rig.detections))
        device = resolve_device(cfg.device, "device")  # the bundle adjustments run on the run's device
        ibar = bar("intrinsics", len(data.rig.detections), "camera")
        for name, det in data.rig.detections.items():
            ibar.set_postfix_str(name)
            res = calibrate_intrinsics(det, model=models[name], config=icfg, device=device)
            ibar.update(1)
            cameras[name] = res.camera
            estimated.append(name)
            intr_std[name] = (np.asarray(res.std_intrinsics, dtype=float), np.asarray(res.std_distortion, dtype=float))
            _say(f"intrinsics {name} ({models[name]}): fx fy cx cy = {np.round(res.camera.intrinsics.detach().numpy(), 3).tolist()} "
                 f"(1 sigma {np.round(intr_std[name][0], 3).tolist()}), RMS {res.rms_px:.3f} px")
        ibar.close()
        timings["intrinsics_s"] = time.perf_counter() - t0
        _write_intrinsics(out_dir, {n: cameras[n] for n in estimated})
    missing = [n for n, c in cameras.items() if c is None]
    if missing:
        prev = _load_stage(cfg.resume_from, "intrinsics")
        for n in missing:  # each camera keeps the model it was calibrated with
            cameras[n] = from_calibration(prev.cameras[n])
    return cameras, intr_std


def _attach_intrinsics_std(final: CalibrationResult, intr_std: dict) -> None:
    """The intrinsics stage's std devs onto the cameras of ``final`` (the later stages do not estimate them)."""
    for n, (si, sd) in intr_std.items():
        if n in final.cameras:
            final.cameras[n].std_intrinsics, final.cameras[n].std_distortion = si, sd


def _camera_imu_config(cfg, data, sigma, imu_only: bool) -> camera_imu.CameraImuConfig:
    """CameraImuConfig of the init and batch stages: ``stages.*``, gravity norm, reprojection sigma, the
    circle-centre correction and the spatiotemporal priors (``stages.batch.priors_path``, Kalibr camchain)."""
    ccfg = camera_imu.CameraImuConfig.from_mapping(cfg.stages)
    ccfg.gravity_norm = _gravity_norm(cfg.data, data)
    if sigma is not None:
        ccfg.camera_sigma_px = float(sigma)
    board = data.board
    if _circle_centre_correction(cfg) and board is not None and board.is_circle_grid and not imu_only:
        ccfg.circle_radius_m = float(board.spacing) / float(board.radius_rate)
        _say(f"detections: imaged-ellipse centres corrected to circle centres (radius {ccfg.circle_radius_m * 1e3:.1f} mm)")
    sensors = list(data.rig.imus) + list(data.rig.detections)
    priors_path = cfg.stages.batch.get("priors_path") if cfg.stages.get("batch") else None
    if priors_path:
        ccfg.priors = tuple(read_spat_temp_priori(priors_path))
        check_priors(ccfg.priors, sensors, data.rig.reference_imu)
        _say(f"priors: {len(ccfg.priors)} spatiotemporal priors from {priors_path}")
    if data.extra.get("priors"):  # data.kalibr.camchain_priors
        ccfg.priors = tuple(ccfg.priors or ()) + tuple(data.extra["priors"])
        check_priors(ccfg.priors, sensors, data.rig.reference_imu)
    return ccfg


def _init_stage(cfg, out_dir: Path, data, cameras: dict, ccfg, run: list, imu_only: bool, device, dtype,
                timings: dict):
    """The initial state (gyro spline, rotation extrinsics, time offsets, inertial and visual-inertial
    alignment; calib.multi_imu for an IMU-only rig), or a previous run's (``resume_from``) when ``init`` is not
    in stages.run. Writes stages/init/; sets ``timings["init_s"]``."""
    if "init" not in run:
        return camera_imu.InitialState.from_result(_load_stage(cfg.resume_from, "init"), data.rig, cameras, ccfg,
                                                   Path(cfg.resume_from) / "stages" / "init")
    t0 = time.perf_counter()
    try:
        init = (multi_imu.initialize_multi_imu(data.rig, ccfg) if imu_only else
                camera_imu.initialize(data.rig, cameras, ccfg, device=device, dtype=dtype,
                                      poses=data.extra.get("pnp_poses")))  # (the scale check's PnP)
    except EkalibrError as exc:  # name the stage and sensors, not the library function
        raise stage_error(exc, "init", data.rig) from None
    timings["init_s"] = time.perf_counter() - t0
    write_ekalibr_param(init.result, out_dir / "stages" / "init" / "ekalibr_param.yaml")
    camera_imu.save_initial_state(init, out_dir / "stages" / "init")
    _say(f"init: done in {timings['init_s']:.2f} s")
    if data.truth is not None:
        _say(format_parameter_table(init.result, data.truth))
    return init


def _batch_stage(out_dir: Path, data, cameras: dict, init, ccfg, imu_only: bool, device, dtype,
                 timings: dict) -> tuple[CalibrationResult, dict]:
    """The continuous-time batch optimisation from ``init`` (calib.multi_imu for an IMU-only rig).
    Returns (result, extras: residuals, sigmas, splines for the outputs). Writes stages/batch/; sets
    ``timings["batch_s"]``."""
    t0 = time.perf_counter()
    bprog = BatchProgress(_say)
    try:
        out = (multi_imu.batch_multi_imu(data.rig, init, ccfg, progress=bprog) if imu_only else
               camera_imu.batch_optimize(data.rig, cameras, init, ccfg, device=device, dtype=dtype,
                                         progress=bprog))
    except EkalibrError as exc:  # name the stage and sensors, not the library function
        raise stage_error(exc, "batch", data.rig) from None
    finally:
        bprog.close()
    timings["batch_s"] = time.perf_counter() - t0
    write_ekalibr_param(out.result, out_dir / "stages" / "batch" / "ekalibr_param.yaml")
    return out.result, out.extras


def _gravity_norm(dcfg, data) -> float:
    """``data.gravity_norm`` (m/s^2; null: the simulated scenario's |g|, else 9.81)."""
    g = dcfg.get("gravity_norm")
    if g is None:
        g = data.extra.get("gravity_norm", 9.81)
    g = float(g)
    if not (9.7 < g < 9.9):
        raise ConfigError(f"data.gravity_norm: {g} m/s^2 is not a gravity magnitude on Earth (9.78..9.83)")
    return g


def _frontend_config(cfg, keep_images: bool):
    """FrontEndConfig from ``stages.frontend`` (any FrontEndConfig field; unknown keys are refused)."""
    _, given, _ = split_frontend_config(cfg.stages.get("frontend") or {})
    fields = {f.name for f in dataclasses.fields(FrontEndConfig)}
    unknown = sorted(set(given) - fields)
    if unknown:
        raise ConfigError(f"stages.frontend: unknown key(s) {unknown}; FrontEndConfig fields are {sorted(fields)}")
    if given.get("device") is None and cfg.get("device") not in (None, "cpu"):
        given["device"] = str(resolve_device(cfg.device, "device"))  # the run's device, unless the stage sets its own
    if keep_images and "keep_images" not in given:
        given["keep_images"] = True
        if "keep_images_every" in fields and "keep_images_every" not in given:
            given["keep_images_every"] = int(cfg.output.get("frontend_image_every", 75))
    return FrontEndConfig(**given)


def _frontend_stage(cfg, out_dir: Path, data, run: list, timings: dict) -> None:
    """Board observations for every camera that has raw events or frames but no detections yet: run the event /
    frame front end (``frontend`` in stages.run) or load a previous run's (``resume_from``). Writes
    ``stages/frontend/<camera>_detections.npz`` (lossless, the cache) and ``.csv.gz`` (t_ns,point_id,u,v) plus
    ``board_points.csv`` and ``summary.yaml``. Replaces ``data.rig``; the front end's intermediate images (for the
    rerun recording) go to ``data.extra["frontend_images"]`` = {camera: [WindowImages]}. The cameras run
    concurrently (one thread each); ``timings``: frontend_s (wall) and frontend_cpu_s (every thread's CPU)."""
    rig = data.rig
    todo = [n for n in sorted(set(rig.events) | set(rig.frames)) if n not in rig.detections]
    if not todo:
        return
    board = getattr(data, "board", None)
    dets, images, summary = dict(rig.detections), {}, {}
    stage_dir = out_dir / "stages" / "frontend"
    if "frontend" not in run:
        if not cfg.resume_from:
            raise ConfigError(f"cameras {todo} have raw events/frames but no detections: add 'frontend' to "
                              "stages.run, or set resume_from to a run directory holding stages/frontend/")
        for n in todo:
            p = Path(cfg.resume_from) / "stages" / "frontend" / f"{file_stem(n)}_detections.npz"
            if not p.exists():
                raise ConfigError(f"resume_from: {p} does not exist (did that run finish stage 'frontend'?)")
            got = read_npz(p).detections
            if n not in got:
                raise ConfigError(f"resume_from: {p} holds detections of {sorted(got)}, not of camera {n!r}")
            dets[n] = got[n]
            _say(f"frontend {n}: {len(dets[n])} observations loaded from {p}")
    else:
        if board is None:
            raise ConfigError(f"cameras {todo} need the calibration board to extract it from their events/frames "
                              "(data.board: type, cols, rows, spacing, radius_rate)")
        fcfg = _frontend_config(cfg, bool(cfg.output.get("rerun")) or cfg.output.get("viz") == "rerun")
        t0, c0 = time.perf_counter(), time.process_time()
        mode, _, own = split_frontend_config(cfg.stages.get("frontend") or {})
        imu = rig.imus.get(rig.reference_imu) or next(iter(rig.imus.values()), None)

        # the cameras' front ends are independent: one thread each (the front end's kernels and torch release
        # the GIL), the output does not depend on it; the console lines come in camera order
        workers = min(len(todo), available_cores())
        if workers > 1:
            if fcfg.threads is None:  # share the cores between the cameras rather than oversubscribe them
                fcfg = dataclasses.replace(fcfg, threads=max(1, available_cores() // workers))
            with ThreadPoolExecutor(workers) as pool:
                futures = [pool.submit(_camera_frontend, rig, n, k, board, mode, own, fcfg, imu)
                           for k, n in enumerate(todo)]
                outs = [f.result() for f in futures]
        else:
            outs = [_camera_frontend(rig, n, 0, board, mode, own, fcfg, imu) for n in todo]
        for n, (det, summ, imgs, lines) in zip(todo, outs):
            summary[n] = summ
            if imgs and n in rig.events and mode == "circles":
                images[n] = imgs
            elif imgs:
                write_view_images(stage_dir / f"{file_stem(n)}_views", imgs, det, summ.get("found"))
            for line in lines:
                _say(line)
            dets[n] = det
            _write_frontend_outputs(stage_dir, n, det)
        timings["frontend_cpu_s"] = time.process_time() - c0  # (every thread's CPU: the cameras overlap)
        timings["frontend_s"] = time.perf_counter() - t0
        atomic_write_text(stage_dir / "summary.yaml", yaml.safe_dump(summary, sort_keys=False))
    empty = [n for n in todo if len(dets[n]) == 0]
    if empty:
        why = "; ".join(m for n in empty for m in summary.get(n, {}).get("messages", []))
        raise UnobservableError(f"the front end found no board observation for camera(s) {empty}"
                                + (f": {why}" if why else "") + f" (board: {board})")
    data.rig = RigData(imus=rig.imus, events=rig.events, frames=rig.frames, detections=dets,
                       reference_imu=rig.reference_imu, time_origin_ns=rig.time_origin_ns)
    data.extra["frontend_images"] = images


def _camera_frontend(rig, n: str, k: int, board, mode: str, own: dict, fcfg, imu):
    """(detections, summary, images, console lines) of camera n: its event front end (progress bar in row k) or
    the frame detector."""
    tic = time.perf_counter()
    if n not in rig.events:
        det = detect_grids(rig.frames[n], board)
        return det, {"kind": "frames", "frames": int(len(rig.frames[n].t_ns)), "complete": int(len(det))}, [], \
            [f"frontend {n}: board found in {len(det)} of {len(rig.frames[n].t_ns)} frames "
             f"({time.perf_counter() - tic:.1f} s)"]
    bar_ = WindowProgress(n, position=k) if mode == "circles" else None
    try:
        det, summ, imgs, msgs = run_event_frontend(mode, own, rig.events[n], board, fcfg, progress=bar_, imu=imu)
    finally:
        if bar_ is not None:
            bar_.close()
    return det, summ, imgs, [f"frontend {n} ({mode}): {msgs[0]} ({time.perf_counter() - tic:.1f} s)"] + \
        [f"frontend {n}: {m}" for m in msgs[1:]]


def _write_frontend_outputs(stage_dir: Path, name: str, det) -> None:
    stage_dir.mkdir(parents=True, exist_ok=True)
    stem = file_stem(name)
    tmp = stage_dir / f".{stem}_detections.npz.part"
    tmp.unlink(missing_ok=True)
    write_npz(RigData(detections={name: det}), tmp)
    tmp.replace(stage_dir / f"{stem}_detections.npz")
    g, i = np.nonzero(det.valid)
    buf = _io.StringIO()
    buf.write("t_ns,point_id,u,v\n")
    for t, pid, (u, v) in zip(det.t_ns[g], i, det.pixels[g, i]):
        buf.write(f"{int(t)},{int(pid)},{u:.6f},{v:.6f}\n")
    atomic_write_bytes(stage_dir / f"{stem}_detections.csv.gz", gzip.compress(buf.getvalue().encode(), mtime=0))
    pts = det.board_points
    if not (stage_dir / "board_points.csv").exists():  # one board for every camera
        atomic_write_text(stage_dir / "board_points.csv", "point_id,x,y,z\n" + "".join(
            f"{k},{x:.9g},{y:.9g},{z:.9g}\n" for k, (x, y, z) in enumerate(pts)))


def _finish(cfg, out_dir: Path, final: CalibrationResult, data, extras: dict, timings: dict, truth) -> dict:
    final.diagnostics.setdefault("timings_s", {k: round(v, 3) for k, v in timings.items()})
    if data.extra.get("input_check"):
        final.diagnostics.setdefault("input", data.extra["input_check"])  # validation table + dropped counts
    t0 = time.perf_counter()
    _write_outputs(cfg, out_dir, final, data, extras, truth)
    timings["outputs_s"] = time.perf_counter() - t0
    if cfg.print_table:
        _say("\n" + format_parameter_table(final, truth))
    _say(f"outputs written to {out_dir}")
    summary = {"out_dir": str(out_dir), "timings": timings}
    if truth is not None:
        summary["errors"] = parameter_errors(final, truth)
    _write_run_summary(out_dir, summary)
    return summary


def _write_run_summary(out_dir: Path, summary: dict) -> None:
    """run_summary.json: stage timings [s] and (simulations) errors against the truth, for fleet summaries
    (scripts/summarise_runs.py) that compare many run directories."""
    def plain(x):
        if isinstance(x, dict):
            return {str(k): plain(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [plain(v) for v in x]
        if isinstance(x, (np.floating, np.integer)):
            return x.item()
        return x

    atomic_write_text(out_dir / "run_summary.json",
                      json.dumps(plain({k: v for k, v in summary.items() if k != "out_dir"}), indent=1),
                      overwrite=True)


def _run_without_imu(cfg, out_dir: Path, data, cameras: dict, run: list, sigma, timings: dict,
                     intr_std: dict | None = None) -> dict:
    """No IMU: intrinsics only (one camera) or the multi-camera calibration (>= 2 cameras, eKalibr-Stereo)."""
    names = sorted(data.rig.detections)
    if not names:
        raise ConfigError("the recording has neither an IMU nor camera detections: nothing to calibrate")
    if len(names) == 1:
        _say(f"no IMU and one camera ({names[0]!r}): intrinsics only")
        final = CalibrationResult(names[0], cameras={names[0]: camera_imu.camera_calibration(cameras[names[0]])})
        if intr_std and names[0] in intr_std:  # the intrinsics stage's std devs reach the outputs
            final.cameras[names[0]].std_intrinsics, final.cameras[names[0]].std_distortion = intr_std[names[0]]
        truth = relative_to(data.truth, names[0]) if data.truth is not None else None
        return _finish(cfg, out_dir, final, data, {}, timings, truth)
    mcfg = MultiCameraConfig.from_mapping(cfg.stages)
    if sigma is not None and (cfg.stages.get("multi_camera") or {}).get("camera_sigma_px") is None:
        mcfg.camera_sigma_px = float(sigma)
    initial = None
    if "init" not in run:
        if "batch" not in run:  # intrinsics only
            final = CalibrationResult(names[0], cameras={n: camera_imu.camera_calibration(cameras[n]) for n in names})
            return _finish(cfg, out_dir, final, data, {}, timings, None)
        initial = _load_stage(cfg.resume_from, "init")
    mcfg.bundle_adjustment = "batch" in run
    _say(f"no IMU and {len(names)} cameras: multi-camera calibration (eKalibr-Stereo)")
    t0 = time.perf_counter()
    out = calibrate_multi_camera(data.rig, cameras, mcfg, progress=_say, initial=initial)
    timings["multi_camera_s"] = time.perf_counter() - t0
    truth = relative_to(data.truth, out.reference) if data.truth is not None else None
    if out.initial is not None and initial is None:
        write_ekalibr_param(out.initial, out_dir / "stages" / "init" / "ekalibr_param.yaml")
        if truth is not None:
            _say(format_parameter_table(out.initial, truth))
    if mcfg.bundle_adjustment:
        write_ekalibr_param(out, out_dir / "stages" / "batch" / "ekalibr_param.yaml")
    return _finish(cfg, out_dir, out, data, out.extras, timings, truth)


def _write_intrinsics(out_dir: Path, cameras: dict) -> None:
    """The intrinsics stage's outputs: stages/intrinsics/ekalibr_param.yaml (for resume_from) and one
    <camera>_sensor.yaml per camera in the EuRoC sensor.yaml layout (readable by data.intrinsics=file)."""
    if not cameras:
        return
    cams = {n: camera_imu.camera_calibration(m) for n, m in cameras.items()}
    write_ekalibr_param(CalibrationResult(next(iter(cams)), cameras=cams), out_dir / "stages" / "intrinsics" /
                        "ekalibr_param.yaml")
    def fmt(v) -> str:
        return "[" + ", ".join(f"{float(x):.10g}" for x in v) + "]"

    for n, c in cams.items():
        text = (f"# {n}: intrinsics estimated by ekalibr_torch ({c.model})\nsensor_type: camera\n"
                f"camera_model: pinhole\nresolution: [{c.width}, {c.height}]\nintrinsics: {fmt(c.intrinsics)}\n"
                f"distortion_model: {'radial-tangential' if c.model == 'pinhole-radtan' else 'equidistant'}\n"
                f"distortion_coefficients: {fmt(c.distortion)}\n")
        atomic_write_text(out_dir / "intrinsics" / f"{file_stem(n)}_sensor.yaml", text)


def _write_outputs(cfg, out_dir: Path, result: CalibrationResult, data, extras: dict, truth=None) -> None:
    o = cfg.output
    if o.ekalibr_param:
        fmt = str(o.get("format", "yaml")).lower()
        write_ekalibr_param(result, out_dir / f"ekalibr_param.{'json' if fmt == 'json' else 'yaml'}", fmt=fmt)
    if o.kalibr and result.cameras:
        write_kalibr_camchain(result, out_dir / ("camchain-imucam.yaml" if result.imus else "camchain.yaml"))
    if o.kalibr and result.imus:
        write_kalibr_imu(result, out_dir / "imu.yaml")
    if o.report:
        write_report(result, out_dir / "report.txt", truth)
    # viz (matplotlib, rerun) is imported only for the outputs that are asked for: seconds of start-up otherwise
    if o.get("report_html", True) or o.get("report_pdf", True):
        from ekalibr_torch.viz.report_doc import write_reports

        # one build of the figures for both documents
        write_reports(out_dir / "report.html" if o.get("report_html", True) else None,
                      out_dir / "report.pdf" if o.get("report_pdf", True) else None, result, truth, extras,
                      data.rig.detections)
    for to in o.get("exports") or []:  # VIO configs (io.export) into export/<consumer>/
        export(result, out_dir / "export" / str(to), str(to))
    residuals = extras.get("residuals") or {}
    if o.plots and residuals:
        from ekalibr_torch.viz import plot_residuals

        plot_residuals(out_dir / "residuals.png", residuals, extras.get("sigmas"))
    if o.get("detection_images", True) and data.rig.events and data.rig.detections:
        from ekalibr_torch.viz.detection_images import write_detection_images

        for name, det in data.rig.detections.items():
            if name in data.rig.events:
                write_detection_images(out_dir / "detections", data.rig.events[name], det,
                                       every=int(o.get("detection_image_every", 50)))
    if o.rerun or o.viz == "rerun":
        from ekalibr_torch.viz import log_calibration

        board = next(iter(data.rig.detections.values())).board_points if data.rig.detections else None
        fe = data.extra.get("frontend_images")
        kw = {"frontend": fe} if fe else {}
        log_calibration(out_dir / "calibration.rrd", result, extras.get("so3_spline"), extras.get("pos_spline"),
                        board, data.rig.detections, residuals, spawn=(o.viz == "rerun"), **kw)
