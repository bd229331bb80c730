"""simulate(): scenario -> RigData (what the sensors recorded) + GroundTruth (what really happened)."""
from __future__ import annotations

import time
import zlib
from dataclasses import dataclass, field

import numpy as np
import torch

from ekalibr_torch._threads import torch_threads as _torch_threads
from ekalibr_torch.data.board import CalibrationBoard
from ekalibr_torch.data.detections import GridDetections
from ekalibr_torch.data.rig import RigData
from ekalibr_torch.errors import ConfigError
from ekalibr_torch.sim._cameras import CameraRig, simulate_events, simulate_frames, true_detections
from ekalibr_torch.sim._config import Scenario, validate_scenario
from ekalibr_torch.sim._geometry import circle_boundary, make_camera_model, quat_wxyz_to_matrix_np
from ekalibr_torch.sim._imu import imu_stamps, synthesize_imu
from ekalibr_torch.sim._render import BoardScene
from ekalibr_torch.sim._trajectory import TrajectoryDesign, build_splines, evaluate_pose


@dataclass
class CameraTruth:
    """Ground truth of one camera: kind, library camera model (intrinsics), extrinsics, time offset."""

    kind: str
    model: torch.nn.Module
    R_br_cj: np.ndarray
    p_br_cj: np.ndarray
    dt_cj_to_br: float


@dataclass
class GroundTruth:
    """Everything a calibration should recover, plus the trajectory itself.

    Attributes:
        so3_spline: SO3Spline of R_w_br(t) on the br clock (seconds or int64 ns); w is the board frame.
        pos_spline: RnSpline of p_w_br(t) on the br clock.
        gravity_w: (3,) gravity in w, m/s^2.
        board: the CalibrationBoard; board_margin_m its white border.
        reference_imu: name of the IMU defining frame br (None without IMU).
        imus: name -> ImuTruth (extrinsics, offset, intrinsics with initial biases, bias trajectories).
        cameras: name -> CameraTruth (model = PinholeRadtan / KannalaBrandt4 with the true intrinsics).
        detections: name -> GridDetections of the *true imaged-ellipse centres* (centre of the conic fitted to
            the projected, distorted circle boundary) at every 1/detection_rate_hz on the camera clock;
            corners for a chessboard. Invalid entries (circle not completely in the image) are -1.
        projected_centers: name -> (G, P, 2) projections of the circle centres themselves at the same times.
        t_begin_ns, t_end_ns: recording interval on every sensor's own clock.
        stats: trajectory excitation (RMS angular rate / acceleration), visibility fractions.
    """

    so3_spline: torch.nn.Module
    pos_spline: torch.nn.Module
    gravity_w: np.ndarray
    board: CalibrationBoard
    board_margin_m: float
    reference_imu: str | None
    imus: dict = field(default_factory=dict)
    cameras: dict = field(default_factory=dict)
    detections: dict = field(default_factory=dict)
    projected_centers: dict = field(default_factory=dict)
    t_begin_ns: int = 0
    t_end_ns: int = 0
    stats: dict = field(default_factory=dict)

    def pose_w_br(self, t) -> tuple[np.ndarray, np.ndarray]:
        """(R_w_br (N, 3, 3), p_w_br (N, 3)) at br-clock times: int64 ns array or float seconds."""
        t = np.asarray(t)
        t_s = t * 1e-9 if t.dtype.kind in "iu" else t.astype(np.float64)
        return evaluate_pose(self.so3_spline, self.pos_spline, np.atleast_1d(t_s))

    def extrinsics(self, name: str) -> tuple[np.ndarray, np.ndarray, float]:
        """(R_br_sensor, p_br_sensor, dt_sensor_to_br) of a sensor."""
        if name in self.imus:
            s = self.imus[name]
            return s.R_br_bi, s.p_br_bi, s.dt_bi_to_br
        if name in self.cameras:
            c = self.cameras[name]
            return c.R_br_cj, c.p_br_cj, c.dt_cj_to_br
        raise ConfigError(f"GroundTruth: unknown sensor {name!r}; sensors are {sorted(self.imus) + sorted(self.cameras)}")

    def sensor_pose(self, name: str, t) -> tuple[np.ndarray, np.ndarray]:
        """(R_w_s, p_w_s) of sensor ``name`` at times on *its own* clock (int64 ns or float seconds)."""
        R_br_sensor, p_br_sensor, dt = self.extrinsics(name)
        t = np.asarray(t)
        t_s = (t * 1e-9 if t.dtype.kind in "iu" else t.astype(np.float64)) + dt
        R, p = evaluate_pose(self.so3_spline, self.pos_spline, np.atleast_1d(t_s))
        return R @ R_br_sensor, p + R @ p_br_sensor


@dataclass
class SimResult:
    """Output of :func:`simulate`: ``rig`` (the recording), ``truth`` (GroundTruth), and run statistics."""

    rig: RigData
    truth: GroundTruth
    scenario: Scenario
    seed: int
    stats: dict = field(default_factory=dict)


def _rng(seed: int, tag: str) -> np.random.Generator:
    """Independent generator per (seed, stream name): adding a sensor never changes another's data."""
    return np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, zlib.crc32(tag.encode())]))


def prepare(scenario: Scenario, seed: int = 0):
    """Validate, design the trajectory, build the splines and camera rigs, and check board visibility.

    Returns (splines (so3, pos), camera rigs dict, trajectory stats). Raises ConfigError before any sensor
    data is generated.
    """
    validate_scenario(scenario)
    sc = scenario
    tr_seed = sc.trajectory.seed if sc.trajectory.seed is not None else seed
    design = TrajectoryDesign(sc, _rng(tr_seed, "trajectory"))
    if sc.cameras:
        c0 = sc.cameras[0]
        R_br_c0 = quat_wxyz_to_matrix_np(c0.q_br_cj_wxyz)
        R_v_br = R_br_c0.T
        p_v_br = -R_br_c0.T @ np.asarray(c0.p_br_cj, dtype=np.float64)
    else:
        R_v_br, p_v_br = np.eye(3), np.zeros(3)
    t_end = float(sc.duration_s) + 2.0 * float(sc.start_s)
    so3, pos = build_splines(design, t_end, float(sc.trajectory.knot_dt_s), R_v_br, p_v_br)
    scene = BoardScene(sc.board, float(sc.board_margin_m), float(sc.board_white), float(sc.board_black),
                       float(sc.background))
    cams = {c.name: CameraRig(c, make_camera_model(c), so3, pos, scene) for c in sc.cameras}
    stats = {"trajectory": design.stats(), "visible_fraction": {}}
    t = float(sc.start_s) + np.linspace(0.0, float(sc.duration_s), max(2, int(sc.duration_s * 10) + 1))
    ring = circle_boundary(sc.board, 8)  # (P, 8, 3)
    for j, (name, cam) in enumerate(cams.items()):
        if sc.scene == "texture":  # the texture at infinity fills every view
            continue
        uv, ok = cam.project_world(t, ring.reshape(-1, 3))
        inside = ok & (uv[..., 0] >= -0.5) & (uv[..., 0] < cam.W - 0.5) & (uv[..., 1] >= -0.5) & \
            (uv[..., 1] < cam.H - 0.5)
        circ = inside.reshape(len(t), ring.shape[0], ring.shape[1]).all(axis=2)  # (T, P)
        complete = float(circ.all(axis=1).mean())
        stats["visible_fraction"][name] = complete
        if not circ.any():
            raise ConfigError(f"cameras[{j}] ({name!r}): the board is never visible over the recording; check "
                              "trajectory (distance_m, view, amplitudes) and q_br_cj_wxyz / p_br_cj")
        if complete < float(sc.min_visible_fraction):
            raise ConfigError(f"cameras[{j}] ({name!r}): the whole board is visible in {complete:.1%} of the "
                              f"recording, below min_visible_fraction = {sc.min_visible_fraction}")
    return (so3, pos), cams, stats


def _camera_outputs(sc: Scenario, seed: int, cam: CameraRig, render: bool = True):
    """(stream or frames, true detections, projected centres, stats) of one camera (own generator)."""
    spec = cam.spec
    tc = time.perf_counter()
    rng = _rng(seed, "camera/" + spec.name)
    if sc.scene == "texture":  # no board: events of the texture at infinity, no detections
        from ekalibr_torch.sim._texture import SphereTexture, simulate_texture_events

        data, st = None, {}
        if render:
            data, st = simulate_texture_events(cam, sc, SphereTexture(sc.texture, _rng(seed, "texture")), rng)
            st["events_per_second"] = st["events"] / float(sc.duration_s)
        st["seconds"] = time.perf_counter() - tc
        return data, None, None, st
    if not render:
        data, st = None, {}
    elif spec.kind == "event":
        data, st = simulate_events(cam, sc, rng)
        st["events_per_second"] = st["events"] / float(sc.duration_s)
    else:
        data = simulate_frames(cam, sc, rng)
        st = {"frames": len(data)}
    det, proj = true_detections(cam, sc, with_velocity=spec.kind == "event")
    st["seconds"] = time.perf_counter() - tc
    return data, det, proj, st


def _camera_job(sc: Scenario, seed: int, name: str, num_threads: int | None, render: bool = True):
    """Worker-process entry: rebuild the (deterministic) splines and simulate one camera."""
    with _torch_threads(1 if num_threads is None else num_threads):
        _, cams, _ = prepare(sc, seed)
        return _camera_outputs(sc, seed, cams[name], render)


def simulate(scenario: Scenario, seed: int = 0, *, num_threads: int | None = 1, workers: int = 1,
             render: bool = True, parallel: str = "threads") -> SimResult:
    """Simulate a scenario: IMU samples, event streams, frames and ground-truth detections.

    Args:
        scenario: the rig, board and trajectory (validated first; ConfigError names a bad field).
        seed: random seed; the same seed gives bit-identical output, every stream has its own generator.
        num_threads: torch threads during rendering (1 is fastest on a shared 2-core machine; None keeps
            the current setting).
        workers: cameras simulated in parallel. The output does not depend on it.
        parallel: how: ``"threads"`` (default: the compiled kernels release the GIL) or ``"processes"``
            (forked on Linux, else spawned; each rebuilds the same splines).
        render: False skips rendering events and frames (the rig then has IMUs and detections only, the
            same ones as with rendering): for calibrating from the simulator's detections.

    Returns:
        SimResult with ``rig`` (imus, events, frames, detections = true ellipse centres + N(0,
        detection_noise_px) noise) and ``truth`` (GroundTruth).
    """
    sc = scenario
    if parallel not in ("threads", "processes"):
        raise ConfigError(f"simulate: parallel must be 'threads' or 'processes', got {parallel!r}")
    t_start = time.perf_counter()
    with _torch_threads(num_threads):
        (so3, pos), cams, stats = prepare(sc, seed)
        t0 = float(sc.start_s)
        gravity = np.asarray(sc.gravity_w, dtype=np.float64)
        truth = GroundTruth(so3, pos, gravity, sc.board, float(sc.board_margin_m), sc.reference_imu_name,
                            t_begin_ns=int(round(t0 * 1e9)), t_end_ns=int(round((t0 + sc.duration_s) * 1e9)),
                            stats=stats)
        imus = {}
        for spec in sc.imus:
            t_ns = imu_stamps(spec, t0, float(sc.duration_s))
            samples, itruth = synthesize_imu(spec, so3, pos, gravity, t_ns, _rng(seed, "imu/" + spec.name))
            imus[spec.name] = samples
            truth.imus[spec.name] = itruth
        events, frames, dets = {}, {}, {}
        per_cam = {}
        names = [c.name for c in sc.cameras]
        if int(workers) > 1 and len(names) > 1 and parallel == "threads":
            from concurrent.futures import ThreadPoolExecutor

            # the compiled band kernels, numpy and torch release the GIL: threads share the prepared rigs
            # (no second prepare, no transfer of the streams between processes)
            with ThreadPoolExecutor(min(int(workers), len(names))) as pool:
                futures = {n: pool.submit(_camera_outputs, sc, seed, cams[n], render) for n in names}
                outputs = {n: f.result() for n, f in futures.items()}
        elif int(workers) > 1 and len(names) > 1:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor

            # fork (Linux) starts workers without re-importing torch (seconds each on a small machine); the
            # workers run torch single-threaded like DataLoader workers. Elsewhere spawn.
            method = "fork" if "fork" in mp.get_all_start_methods() else "spawn"
            with ProcessPoolExecutor(max_workers=min(int(workers), len(names)),
                                     mp_context=mp.get_context(method)) as pool:
                futures = {n: pool.submit(_camera_job, sc, seed, n, num_threads, render) for n in names}
                outputs = {n: f.result() for n, f in futures.items()}
        else:
            outputs = {n: _camera_outputs(sc, seed, cams[n], render) for n in names}
        for spec in sc.cameras:
            cam = cams[spec.name]
            truth.cameras[spec.name] = CameraTruth(spec.kind, cam.model, cam.R_br_c, cam.p_br_c, cam.dt)
            data, det, proj, st = outputs[spec.name]
            if data is not None:
                (events if spec.kind == "event" else frames)[spec.name] = data
            if det is not None:  # the texture scene has no board, hence no detections
                truth.detections[spec.name] = det
                truth.projected_centers[spec.name] = proj
                dets[spec.name] = _noisy(det, float(sc.detection_noise_px), _rng(seed, "detections/" + spec.name))
            per_cam[spec.name] = st
        rig = RigData(imus=imus, events=events, frames=frames, detections=dets,
                      reference_imu=sc.reference_imu_name, time_origin_ns=0)
    stats["cameras"] = per_cam
    stats["seconds"] = time.perf_counter() - t_start
    stats["events_total"] = int(sum(len(e) for e in events.values()))
    stats["imu_samples_total"] = int(sum(len(m) for m in imus.values()))
    return SimResult(rig, truth, sc, int(seed), stats)


def _noisy(det: GridDetections, sigma: float, rng: np.random.Generator) -> GridDetections:
    noise = rng.standard_normal(det.pixels.shape) * sigma
    px = np.where(det.valid[..., None], det.pixels + noise, -1.0)
    return GridDetections(det.t_ns, px, det.valid, det.board_points, det.width, det.height, det.name,
                          det.complete, det.center_velocity, det.span_ns)

