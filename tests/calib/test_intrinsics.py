"""Intrinsic calibration (ekalibr_torch.calib.intrinsics): synthetic truth recovery, std-dev consistency,
agreement with OpenCV, real chessboard photos, degenerate input, fixed intrinsics, incomplete grids."""
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from scipy.optimize import least_squares

from ekalibr_torch.calib._intrinsics_ba import project_with_jacobians
from ekalibr_torch.calib.intrinsics import IntrinsicsConfig, IntrinsicsResult, calibrate_intrinsics
from ekalibr_torch.data.result import CameraCalibration
from ekalibr_torch.data import CalibrationBoard, GridDetections
from ekalibr_torch.errors import ConfigError, UnobservableError
from ekalibr_torch.lie import so3_exp, so3_log
from ekalibr_torch.sensors.camera import KannalaBrandt4, PinholeRadtan, project_kb4, project_radtan

SHARED_DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"
CHESS_DIR = SHARED_DATA / "opencv-samples-chessboard"

# Fast settings for the synthetic cases (the defaults run 50 OpenCV calibrations, ~0.1-1 s each).
FAST = IntrinsicsConfig(init_attempts=2, grids_per_attempt=10)
NOISE_PX = 0.2
N_VIEWS = 60


def radtan_camera() -> PinholeRadtan:
    # DAVIS346-like: 346 x 260, f ~ 300 px, barrel distortion
    return PinholeRadtan(346, 260, 301.5, 300.8, 174.2, 128.9, (-0.28, 0.08, 5e-4, -3e-4, -0.01))


def kb4_camera() -> KannalaBrandt4:
    # fisheye-like: ~125 deg diagonal field of view on the same sensor
    return KannalaBrandt4(346, 260, 165.3, 164.8, 172.1, 131.4, (0.04, -0.012, 0.003, -0.0005))


# ----------------------------------------------------------------------------------------------- synthetic data
def _look_at(cam_pos: np.ndarray, target: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """(N,3,3) R_w_c of cameras at cam_pos looking at target (z forward), rolled about z."""
    z = target - cam_pos
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    x = np.cross(np.array([0.0, 1.0, 0.0]), z)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=2)
    c, s = np.cos(roll), np.sin(roll)
    Rz = np.zeros((len(roll), 3, 3))
    Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = c, -s, s, c, 1.0
    return R @ Rz


def synthetic_views(camera, n_views: int, noise_px: float, seed: int, depth: tuple[float, float],
                    max_tilt_deg: float = 60.0):
    """Board views at varied tilts (0..max_tilt), whole board inside the image (3 px margin), pixel noise.

    Returns (GridDetections, R_c_w (G,3,3), p_c_w (G,3)) with the true poses.
    """
    rng = np.random.default_rng(seed)
    P = CalibrationBoard().points()  # 4 x 11 asymmetric circle grid, 50 mm
    ctr = P.mean(0)
    Rs, ts, pix = [], [], []
    while len(pix) < n_views:
        n = 400
        tilt = np.radians(rng.uniform(0.0, max_tilt_deg, n))
        az = rng.uniform(0.0, 2 * np.pi, n)
        d = rng.uniform(*depth, n)
        dirn = np.stack([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), -np.cos(tilt)], 1)
        cam_pos = ctr + d[:, None] * dirn
        target = ctr + np.concatenate([rng.uniform(-0.25, 0.25, (n, 2)), np.zeros((n, 1))], 1)
        R_w_c = _look_at(cam_pos, target, rng.uniform(-0.5, 0.5, n))
        R_c_w = R_w_c.transpose(0, 2, 1)
        p_c_w = -np.einsum("nij,nj->ni", R_c_w, cam_pos)
        p_c = np.einsum("nij,pj->npi", R_c_w, P) + p_c_w[:, None]
        with torch.no_grad():
            uv, valid = camera.project(torch.as_tensor(p_c))
            ok = (valid & camera.in_image(uv, margin=3.0)).all(1).numpy()
        for k in np.nonzero(ok)[0][: n_views - len(pix)]:
            Rs.append(R_c_w[k])
            ts.append(p_c_w[k])
            pix.append(uv[k].numpy() + rng.normal(0.0, noise_px, (len(P), 2)))
    G = n_views
    det = GridDetections(np.arange(G, dtype=np.int64) * 50_000_000, np.stack(pix), np.ones((G, len(P)), bool), P,
                         camera.width, camera.height, "cam0")
    return det, np.stack(Rs), np.stack(ts)


CASES = {
    "pinhole-radtan": (radtan_camera, (0.45, 0.9)),
    "pinhole-equi": (kb4_camera, (0.3, 0.6)),
}
SEEDS = {"pinhole-radtan": (0, 1, 2), "pinhole-equi": (0, 1)}


@pytest.fixture(scope="module")
def synthetic_runs():
    """model -> list of (true camera, detections, true R_c_w, true p_c_w, result) over SEEDS."""
    out = {}
    for model, (make, depth) in CASES.items():
        runs = []
        for seed in SEEDS[model]:
            cam = make()
            det, R, p = synthetic_views(cam, N_VIEWS, NOISE_PX, seed, depth)
            runs.append((cam, det, R, p, calibrate_intrinsics(det, model=model, config=FAST)))
        out[model] = runs
    return out


def covered_pixels(det: GridDetections, cell: float = 10.0) -> torch.Tensor:
    """Centres of the cell x cell px squares that contain at least one detection (the observed image area)."""
    cells = np.unique(np.floor(det.pixels[det.valid] / cell).astype(np.int64), axis=0)
    return torch.as_tensor((cells + 0.5) * cell, dtype=torch.float64)


def distortion_difference(true_cam, est_cam, uv: torch.Tensor) -> torch.Tensor:
    """|pixel difference| (N,) of the rays through ``uv`` (true model), projected with the true intrinsics and
    the estimated distortion vs the true distortion: the error that the distortion estimate alone makes."""
    with torch.no_grad():
        rays = true_cam.unproject(uv)
        mixed = type(true_cam)(true_cam.width, true_cam.height, *true_cam.intrinsics.tolist(),
                               est_cam.distortion.detach())
        return (mixed.project(rays)[0] - uv).norm(dim=-1)


def model_difference(true_cam, est_cam, uv: torch.Tensor) -> torch.Tensor:
    """|pixel difference| (N,) between the true and estimated models for the rays through ``uv``, after the
    best camera rotation (which a principal-point error trades against in the BA)."""
    with torch.no_grad():
        rays = true_cam.unproject(uv)

        def f(phi):
            return (est_cam.project(rays @ so3_exp(torch.as_tensor(phi)).T)[0] - uv).numpy().ravel()

        sol = least_squares(f, np.zeros(3))
    return torch.as_tensor(np.linalg.norm(sol.fun.reshape(-1, 2), axis=1))


# ---------------------------------------------------------------------------------------------- unit pieces
@pytest.mark.parametrize("model", ["pinhole-radtan", "pinhole-equi"])
def test_projection_jacobians_match_autograd(model):
    """The analytic BA Jacobians equal autograd through the library's projection cores (near the axis too)."""
    gen = torch.Generator().manual_seed(3)
    p = torch.randn(300, 3, generator=gen, dtype=torch.float64) * 0.6
    p[:, 2] = 0.5 + p[:, 2].abs()
    p[0, :2], p[1, :2], p[2, :2] = 0.0, 2e-4, 5e-3  # on / near the optical axis (KB4 Taylor branch)
    cam = radtan_camera() if model == "pinhole-radtan" else kb4_camera()
    core = project_radtan if model == "pinhole-radtan" else project_kb4
    intr, dist = cam.intrinsics.detach(), cam.distortion.detach()
    uv, valid, j_pc, j_th = project_with_jacobians(model, p, intr, dist)
    M = p.shape[0]
    P_ = p.clone().requires_grad_(True)
    I_ = intr.expand(M, 4).clone().requires_grad_(True)
    D_ = dist.expand(M, dist.numel()).clone().requires_grad_(True)
    uv_ref, _ = core(P_, I_, D_)
    rows = [torch.cat(torch.autograd.grad(uv_ref[:, k].sum(), [P_, I_, D_], retain_graph=True), -1) for k in (0, 1)]
    J_ref = torch.stack(rows, 1)
    J = torch.cat([j_pc, j_th], -1)
    assert valid.sum() > 250
    torch.testing.assert_close(uv[valid], uv_ref.detach()[valid], rtol=0, atol=1e-9)
    # 1e-7: the KB4 Taylor branch below r = 1e-3 is exact to O(r^2) relative
    torch.testing.assert_close(J[valid], J_ref[valid], rtol=1e-9, atol=1e-7)


def test_config_defaults_are_ekalibrs():
    c = IntrinsicsConfig()
    assert (c.init_attempts, c.grids_per_attempt, c.init_max_iter, c.init_eps) == (50, 20, 30, 1e-6)
    assert c.init_use_qr and c.huber_px == 3.0 and c.max_iterations == 50
    assert (c.function_tolerance, c.parameter_tolerance) == (1e-6, 1e-8)
    with pytest.raises(ConfigError, match="min_pnp_points"):
        IntrinsicsConfig(min_pnp_points=4)


# ------------------------------------------------------------------------------------------ synthetic truth
@pytest.mark.parametrize("model", ["pinhole-radtan", "pinhole-equi"])
def test_synthetic_recovers_truth(synthetic_runs, model):
    for cam, det, R_true, p_true, res in synthetic_runs[model]:
        assert isinstance(res, IntrinsicsResult) and type(res.camera) is type(cam)
        assert bool(res.used.all()) and res.summary.termination in ("function_tolerance", "parameter_tolerance")
        est, true = res.camera.intrinsics.detach(), cam.intrinsics.detach()
        assert ((est[:2] - true[:2]).abs() / true[:2]).max() < 3e-3, (est, true)  # fx, fy within 0.3 %
        assert (est[2:] - true[2:]).abs().max() < 1.0, (est, true)  # cx, cy within 1 px
        uv = covered_pixels(det)
        d_dist = distortion_difference(cam, res.camera, uv)
        d_model = model_difference(cam, res.camera, uv)
        # observed (8 seeds): distortion-only mean 0.014-0.036 px, max 0.05-0.27 px (image corners, few points);
        # whole model mean 0.02-0.18 px (it includes the focal-length error), max 0.09-0.46 px
        assert d_dist.mean() < 0.1 and d_dist.max() < 0.5, (float(d_dist.mean()), float(d_dist.max()))
        assert d_model.mean() < 0.25 and d_model.max() < 0.7, (float(d_model.mean()), float(d_model.max()))
        # RMS ~ sqrt(2) * noise (OpenCV's definition: per point, both coordinates)
        assert abs(res.rms_px / (np.sqrt(2) * NOISE_PX) - 1) < 0.1
        assert res.per_view_rms_px.shape == (len(det),) and bool(torch.isfinite(res.per_view_rms_px).all())
        # poses: T_c_w
        dR = so3_log(res.R_c_w.transpose(-1, -2) @ torch.as_tensor(R_true)).norm(dim=-1)
        assert float(dR.max()) < np.radians(1.0)
        assert float((res.p_c_w - torch.as_tensor(p_true)).norm(dim=-1).max()) < 5e-3


@pytest.mark.parametrize("model", ["pinhole-radtan", "pinhole-equi"])
def test_std_devs_consistent_with_errors(synthetic_runs, model):
    """Errors in fx, fy, cx, cy are within 4 sigma each, and the sigmas are not inflated (RMS z-score > 0.25)."""
    z = []
    for cam, _, _, _, res in synthetic_runs[model]:
        err = res.camera.intrinsics.detach() - cam.intrinsics.detach()
        assert bool((res.std_intrinsics > 0).all()) and bool((res.std_distortion > 0).all())
        z.append(err / res.std_intrinsics)
        # the std of the distortion enters the covariance too: it is the tail of the diagonal
        torch.testing.assert_close(res.covariance.diagonal().sqrt(), torch.cat([res.std_intrinsics,
                                                                                 res.std_distortion]))
    z = torch.cat(z)
    assert float(z.abs().max()) < 4.0, z
    assert float(z.square().mean().sqrt()) > 0.25, z


def test_agrees_with_opencv(synthetic_runs):
    """With Huber inactive (0.2 px noise) the BA is plain least squares: cv2.calibrateCamera's optimum."""
    _, det, _, _, res = synthetic_runs["pinhole-radtan"][0]
    obj = [det.board_points.astype(np.float32)] * len(det)
    img = [q.reshape(-1, 1, 2).astype(np.float32) for q in det.pixels]
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    rms, K, D, _, _ = cv2.calibrateCamera(obj, img, (det.width, det.height), None, None, criteria=crit)
    fx, fy = res.camera.intrinsics.detach()[:2].tolist()
    assert abs(fx / K[0, 0] - 1) < 1e-4 and abs(fy / K[1, 1] - 1) < 1e-4, (fx, fy, K)
    assert abs(res.rms_px - rms) < 1e-4 * rms


def test_to_calibration(synthetic_runs):
    res = synthetic_runs["pinhole-equi"][0][4]
    cal = res.to_calibration(is_event_camera=True)
    assert isinstance(cal, CameraCalibration) and cal.model == "pinhole-equi"
    np.testing.assert_allclose(cal.intrinsics, res.camera.intrinsics.detach().numpy())
    np.testing.assert_allclose(cal.distortion, res.camera.distortion.detach().numpy())
    np.testing.assert_allclose(cal.std_intrinsics, res.std_intrinsics.numpy())
    np.testing.assert_allclose(cal.std_distortion, res.std_distortion.numpy())
    assert (cal.width, cal.height) == (346, 260)


def test_incomplete_grids_outliers_and_failed_views():
    """Tracked-incomplete grids enter with their valid points, < 6 points are dropped, Huber absorbs outliers."""
    cam = radtan_camera()
    det, R_true, p_true = synthetic_views(cam, 40, NOISE_PX, seed=7, depth=(0.45, 0.9))
    rng = np.random.default_rng(7)
    valid, complete, pix = det.valid.copy(), det.complete.copy(), det.pixels.copy()
    for g in (3, 11, 25):  # tracked partial grids
        valid[g, rng.choice(44, 20, replace=False)] = False
        complete[g] = False
    valid[30, 5:] = False  # 5 points: PnP is not attempted
    complete[30] = False
    pix[~valid] = -1.0
    out = (rng.random(valid.shape) < 0.01) & valid  # 1 % gross outliers, 15-25 px
    n_out = int(out.sum())
    pix[out] += rng.choice([-1, 1], (n_out, 2)) * rng.uniform(15, 25, (n_out, 2))
    det2 = GridDetections(det.t_ns, pix, valid, det.board_points, det.width, det.height, det.name, complete)
    res = calibrate_intrinsics(det2, config=FAST)
    used = res.used.numpy()
    assert not used[30] and used.sum() == 39 and used[[3, 11, 25]].all()
    assert bool(torch.isnan(res.per_view_rms_px[30])) and bool(torch.isnan(res.R_c_w[30]).all())
    est, true = res.camera.intrinsics.detach(), cam.intrinsics.detach()
    assert ((est[:2] - true[:2]).abs() / true[:2]).max() < 3e-3
    assert (est[2:] - true[2:]).abs().max() < 1.0
    for g in (3, 11, 25):
        assert float((res.p_c_w[g] - torch.as_tensor(p_true[g])).norm()) < 5e-3


# ----------------------------------------------------------------------------------------------- real data
def test_real_chessboard_matches_opencv():
    if not CHESS_DIR.exists():
        pytest.skip(f"shared data not found: {CHESS_DIR}")
    files = sorted(CHESS_DIR.glob("left*.jpg"))
    if len(files) < 10:
        pytest.skip(f"expected the 13 left*.jpg of opencv-samples-chessboard in {CHESS_DIR}, found {len(files)}")
    board = CalibrationBoard(type="chessboard", cols=9, rows=6, spacing=0.025)
    images = np.stack([cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) for f in files])
    try:
        from ekalibr_torch.data import Frames
        from ekalibr_torch.frames import detect_grids

        det = detect_grids(Frames(np.arange(len(files), dtype=np.int64) * 10**8, images, "left"), board,
                           use_sb_fallback=False)
    except ImportError:  # front end not available: OpenCV directly
        crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 1e-3)
        pix = []
        for img in images:
            found, c = cv2.findChessboardCorners(img, (9, 6))
            assert found
            pix.append(cv2.cornerSubPix(img, c, (11, 11), (-1, -1), crit).reshape(-1, 2))
        G = len(pix)
        det = GridDetections(np.arange(G, dtype=np.int64), np.stack(pix).astype(np.float64), np.ones((G, 54), bool),
                             board.points(), 640, 480, "left")
    assert len(det) >= 12
    res = calibrate_intrinsics(det)
    obj = [det.board_points.astype(np.float32)] * len(det)
    img = [q.reshape(-1, 1, 2).astype(np.float32) for q in det.pixels]
    rms, K, _, _, _ = cv2.calibrateCamera(obj, img, (640, 480), None, None)
    fs = cv2.FileStorage(str(CHESS_DIR / "left_intrinsics.yml"), cv2.FILE_STORAGE_READ)
    K_pub = fs.getNode("camera_matrix").mat()
    fs.release()
    fx, fy, cx, cy = res.camera.intrinsics.detach().tolist()
    for ref in (K, K_pub):
        assert abs(fx / ref[0, 0] - 1) < 0.01 and abs(fy / ref[1, 1] - 1) < 0.01, (fx, fy, ref)
    assert abs(cx - K[0, 2]) < 2.0 and abs(cy - K[1, 2]) < 2.0
    assert res.rms_px < 1.0 and bool(res.used.all())
    assert float(res.std_intrinsics[0]) < 0.01 * fx


# ------------------------------------------------------------------------------------ degenerate / fixed
def test_too_few_complete_grids_raises():
    det, _, _ = synthetic_views(radtan_camera(), 6, NOISE_PX, seed=3, depth=(0.45, 0.9))
    complete = np.zeros(6, bool)
    complete[[1, 4]] = True
    valid = det.valid.copy()
    valid[~complete, :3] = False  # the others are tracked partial grids
    pix = det.pixels.copy()
    pix[~valid] = -1
    det2 = GridDetections(det.t_ns, pix, valid, det.board_points, det.width, det.height, det.name, complete)
    with pytest.raises(UnobservableError, match=r"need >= 3 complete board views at different tilts; got 2"):
        calibrate_intrinsics(det2, config=FAST)


def test_fronto_parallel_views_raise():
    cam = radtan_camera()
    P = CalibrationBoard().points()
    rng = np.random.default_rng(0)
    pix = []
    while len(pix) < 15:
        a = rng.uniform(-0.4, 0.4)
        R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])
        t = -R @ P.mean(0) + np.r_[rng.uniform(-0.15, 0.15, 2), rng.uniform(0.6, 1.0)]
        with torch.no_grad():
            uv, v = cam.project(torch.as_tensor(P @ R.T + t))
        if bool((v & cam.in_image(uv, 3.0)).all()):
            pix.append(uv.numpy() + rng.normal(0, NOISE_PX, uv.shape))
    det = GridDetections(np.arange(15), np.stack(pix), np.ones((15, 44), bool), P, 346, 260)
    with pytest.raises(UnobservableError, match="different tilts") as info:
        calibrate_intrinsics(det, config=FAST)
    assert info.value.diagnostics["tilt_range_deg"] < 5.0
    # without the tilt pre-check, the post-BA observability check catches it
    with pytest.raises(UnobservableError, match="focal length unobservable"):
        calibrate_intrinsics(det, config=IntrinsicsConfig(init_attempts=1, min_tilt_range_deg=0.0))


@pytest.mark.parametrize("model", ["pinhole-radtan", "pinhole-equi"])
def test_fixed_intrinsics_are_honoured(model):
    make, depth = CASES[model]
    true = make()
    det, R_true, p_true = synthetic_views(true, 2, NOISE_PX, seed=5, depth=depth)  # 2 views: fine when fixed
    fixed = make()
    before = [t.detach().clone() for t in (fixed.intrinsics, fixed.distortion)]
    res = calibrate_intrinsics(det, model=model, fixed=fixed)
    torch.testing.assert_close(fixed.intrinsics.detach(), before[0], rtol=0, atol=0)
    torch.testing.assert_close(fixed.distortion.detach(), before[1], rtol=0, atol=0)
    torch.testing.assert_close(res.camera.intrinsics.detach(), before[0], rtol=0, atol=0)
    torch.testing.assert_close(res.camera.distortion.detach(), before[1], rtol=0, atol=0)
    assert res.camera is not fixed and res.intrinsics_fixed and res.covariance is None
    assert float((res.p_c_w - torch.as_tensor(p_true)).norm(dim=-1).max()) < 5e-3
    cal = res.to_calibration()
    assert cal.std_intrinsics is None and cal.std_distortion is None
    with pytest.raises(ConfigError, match="fixed camera"):
        calibrate_intrinsics(det, model="pinhole-equi" if model == "pinhole-radtan" else "pinhole-radtan",
                             fixed=fixed)


def test_initial_guess_is_deterministic_and_thread_independent():
    det, _, _ = synthetic_views(radtan_camera(), 24, NOISE_PX, seed=11, depth=(0.45, 0.9))
    a = calibrate_intrinsics(det, config=IntrinsicsConfig(init_attempts=3, grids_per_attempt=8, init_threads=1))
    b = calibrate_intrinsics(det, config=IntrinsicsConfig(init_attempts=3, grids_per_attempt=8, init_threads=3))
    assert a.init_rms_px == b.init_rms_px
    torch.testing.assert_close(a.camera.intrinsics, b.camera.intrinsics, rtol=0, atol=0)
    c = calibrate_intrinsics(det, config=IntrinsicsConfig(init_attempts=3, grids_per_attempt=8, seed=1))
    assert c.init_rms_px != a.init_rms_px  # another seed draws other subsets


# ------------------------------------------------------------------------------ std devs vs Monte Carlo truth
def smooth_track(camera, n_key: int, steps: int, seed: int):
    """Board views along a smooth path (``steps`` views between consecutive random key poses, whole board in the
    image): consecutive views see nearly the same geometry, as the 20 ms windows of an event camera do.
    Returns the exact pixels (G, P, 2) and the board points (P, 3)."""
    det, R, p = synthetic_views(camera, n_key, 0.0, seed, (0.45, 0.9))
    Rs, ps = [], []
    for k in range(n_key - 1):
        dR = so3_log(torch.as_tensor(R[k + 1] @ R[k].T))
        for s in np.arange(steps) / steps:
            Rs.append((so3_exp(dR * s) @ torch.as_tensor(R[k])).numpy())
            ps.append((1 - s) * p[k] + s * p[k + 1])
    Rs, ps = np.stack(Rs), np.stack(ps)
    with torch.no_grad():
        uv, valid = camera.project(torch.as_tensor(np.einsum("nij,pj->npi", Rs, det.board_points) + ps[:, None]))
        ok = (valid & camera.in_image(uv, margin=3.0)).all(1).numpy()
    return uv.numpy()[ok], det.board_points


def _z_over_noise_draws(rho: float, draws: int, seed: int):
    """z = (estimate - truth) / std for the reported (HAC) and the white-noise std, over noise draws on one
    smooth track; the pixel noise of every point is AR(1) over the views (correlation rho per 20 ms)."""
    cam = radtan_camera()
    uv, P = smooth_track(cam, 23, 10, seed)
    G = len(uv)
    true = np.concatenate([cam.intrinsics.detach().numpy(), cam.distortion.detach().numpy()])
    cfg = IntrinsicsConfig(init_attempts=1, grids_per_attempt=12)
    rng = np.random.default_rng(seed)
    z, z_white, bw = [], [], []
    for _ in range(draws):
        e = np.empty_like(uv)
        e[0] = rng.normal(0.0, NOISE_PX, uv[0].shape)
        for v in range(1, G):
            e[v] = rho * e[v - 1] + np.sqrt(1 - rho**2) * rng.normal(0.0, NOISE_PX, uv[0].shape)
        det = GridDetections(np.arange(G, dtype=np.int64) * 20_000_000, uv + e, np.ones((G, len(P)), bool), P,
                             cam.width, cam.height)
        res = calibrate_intrinsics(det, config=cfg)
        est = np.concatenate([res.camera.intrinsics.detach().numpy(), res.camera.distortion.detach().numpy()])
        std = np.concatenate([res.std_intrinsics.numpy(), res.std_distortion.numpy()])
        assert res.diagnostics["covariance"] == "hac"
        z.append((est - true) / std)
        z_white.append((est - true) / np.asarray(res.diagnostics["std_white"]))
        bw.append(res.diagnostics["hac_bandwidth_s"])
    rms = lambda a: float(np.sqrt(np.mean(np.square(a))))  # noqa: E731
    return rms(z), rms(z_white), float(np.median(bw)), G


@pytest.mark.slow
def test_std_matches_monte_carlo_iid_noise():
    """I.i.d. Gaussian pixel noise: over 12 noise draws on 215 views, RMS of (error / reported std) over the 9
    parameters is ~1 for both the reported (HAC) std and the white-noise std (observed 1.00 / 0.97), and
    Andrews' rule picks a bandwidth of about 2 views (0.04 s; there is no correlation to cover)."""
    z, z_white, bw, G = _z_over_noise_draws(0.0, 12, seed=0)
    assert G > 200
    assert 0.7 < z < 1.3 and 0.7 < z_white < 1.3, (z, z_white)
    assert bw < 0.08, bw


@pytest.mark.slow
def test_std_matches_monte_carlo_correlated_noise():
    """Noise correlated over consecutive views (AR(1), rho = 0.6 per 20 ms: the variance of a sum of many views
    x4, as the event windows' centre errors): the white-noise std is too small (observed RMS z 1.71), the
    reported HAC std is consistent (1.13, bandwidth 0.22 s; the Bartlett kernel with Andrews' bandwidth keeps
    a known ~10 % downward bias at this length of track)."""
    z, z_white, bw, _ = _z_over_noise_draws(0.6, 12, seed=0)
    assert z_white > 1.5, z_white
    assert 0.75 < z < 1.4, z
    assert 0.1 < bw < 0.5, bw


def test_bartlett_meat_and_covariance_options():
    from ekalibr_torch.calib._intrinsics_ba import bartlett_meat

    gen = torch.Generator().manual_seed(0)
    g = torch.randn(50, 4, generator=gen, dtype=torch.float64)
    t = torch.cumsum(torch.rand(50, generator=gen, dtype=torch.float64) * 0.05, 0)  # irregular stamps
    torch.testing.assert_close(bartlett_meat(g, t, 0.0), g.T @ g)
    for bw in (0.01, 0.1, 1.0):
        assert float(torch.linalg.eigvalsh(bartlett_meat(g, t, bw))[0]) > -1e-9  # PSD
    with pytest.raises(ConfigError, match="covariance"):
        IntrinsicsConfig(covariance="robust")
    with pytest.raises(ConfigError, match="hac_bandwidth_s"):
        IntrinsicsConfig(hac_bandwidth_s=-1.0)
    # the option changes the std only, never the estimate; bandwidth 0 = one cluster per view
    det, _, _ = synthetic_views(radtan_camera(), 40, NOISE_PX, seed=4, depth=(0.45, 0.9))
    a = calibrate_intrinsics(det, config=FAST)
    b = calibrate_intrinsics(det, config=IntrinsicsConfig(init_attempts=2, grids_per_attempt=10, covariance="white"))
    c = calibrate_intrinsics(det, config=IntrinsicsConfig(init_attempts=2, grids_per_attempt=10, hac_bandwidth_s=0))
    torch.testing.assert_close(a.camera.intrinsics, b.camera.intrinsics, rtol=0, atol=0)
    torch.testing.assert_close(a.camera.distortion, c.camera.distortion, rtol=0, atol=0)
    assert b.diagnostics["covariance"] == "white" and a.diagnostics["covariance"] == "hac"
    torch.testing.assert_close(b.std_intrinsics, torch.as_tensor(a.diagnostics["std_white"][:4], dtype=torch.float64))
    # independent views, white noise: the robust std agrees with the white one to the estimation noise
    ratio = torch.as_tensor(c.diagnostics["std_inflation"], dtype=torch.float64)
    assert float((ratio - 1).abs().max()) < 0.35, ratio


def test_circle_centre_correction_removes_ellipse_bias():
    """Detections at the imaged-ellipse centres (the perspective offset of 20 mm circles, no noise) bias the
    intrinsics; ``circle_radius_m`` corrects them to the projected circle centres and recovers the truth."""
    from ekalibr_torch.calib.circle_bias import ellipse_centre_offsets

    cam = radtan_camera()
    det, R, p = synthetic_views(cam, 40, 0.0, seed=6, depth=(0.3, 0.6))
    radius = 0.02
    off = ellipse_centre_offsets(cam, torch.as_tensor(R), torch.as_tensor(p), torch.as_tensor(det.board_points),
                                 radius).numpy()
    det_e = GridDetections(det.t_ns, det.pixels + off, det.valid, det.board_points, det.width, det.height)
    plain = calibrate_intrinsics(det_e, config=FAST)
    fixed = calibrate_intrinsics(det_e, config=IntrinsicsConfig(init_attempts=2, grids_per_attempt=10,
                                                                circle_radius_m=radius))
    true = cam.intrinsics.detach()
    err_plain = float((plain.camera.intrinsics.detach() - true).abs().max())
    err_fixed = float((fixed.camera.intrinsics.detach() - true).abs().max())
    assert fixed.diagnostics["circle_correction"]["rms_px"] > 0.02
    # one correction pass (offsets from the biased first solution) leaves ~3 % of the bias (observed 0.18 -> 0.005 px)
    assert err_fixed < 0.06 * err_plain, (err_plain, err_fixed)


# ---------------------------------------------------------------------------------------------- device
_INTRINSICS_MODULES = ("ekalibr_torch/calib/intrinsics.py", "ekalibr_torch/calib/_intrinsics_ba.py",
                       "ekalibr_torch/calib/circle_bias.py", "ekalibr_torch/optim/_sandwich.py",
                       "ekalibr_torch/sensors/camera.py", "ekalibr_torch/lie/")


def test_device_reaches_every_tensor_of_the_bundle_adjustment():
    """``device`` is threaded through: with an explicit device the BA, the circle-centre correction and the HAC
    covariance create no tensor without ``device=`` (each would stay on the CPU beside CUDA inputs), the result
    equals the default one bit for bit and lives on the host; a missing or unknown device is a ConfigError."""
    from ekalibr_torch.testing.device import UndevicedFactories

    det, _, _ = synthetic_views(radtan_camera(), 32, NOISE_PX, seed=4, depth=(0.45, 0.9))
    cfg = IntrinsicsConfig(init_attempts=2, grids_per_attempt=10, circle_radius_m=0.02, hac_min_views=30)
    with UndevicedFactories(_INTRINSICS_MODULES) as rec:
        on = calibrate_intrinsics(det, config=cfg, device="cpu")
    assert not rec.calls, f"tensors created without device= in the intrinsics path: {sorted(set(rec.calls))}"
    assert on.diagnostics["covariance"] == "hac" and "circle_correction" in on.diagnostics
    ref = calibrate_intrinsics(det, config=cfg)
    for name in ("std_intrinsics", "std_distortion", "covariance", "R_c_w", "p_c_w", "per_view_rms_px"):
        a, b = getattr(on, name), getattr(ref, name)
        assert a.device.type == "cpu"
        torch.testing.assert_close(a, b, rtol=0, atol=0, equal_nan=True)
    assert on.camera.intrinsics.device.type == "cpu"
    with pytest.raises(ConfigError, match="not a torch device"):
        calibrate_intrinsics(det, config=cfg, device="gpu0")
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match=r"calibrate_intrinsics\[cam0\].*no usable CUDA"):
            calibrate_intrinsics(det, config=cfg, device="cuda")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA (no GPU on this machine)")
def test_intrinsics_on_cuda_equal_cpu():
    det, _, _ = synthetic_views(radtan_camera(), 32, NOISE_PX, seed=4, depth=(0.45, 0.9))
    cfg = IntrinsicsConfig(init_attempts=2, grids_per_attempt=10, circle_radius_m=0.02)
    a = calibrate_intrinsics(det, config=cfg, device="cpu")
    b = calibrate_intrinsics(det, config=cfg, device="cuda")
    assert b.std_intrinsics.device.type == "cpu"
    torch.testing.assert_close(b.camera.intrinsics, a.camera.intrinsics, rtol=0, atol=1e-7)
    torch.testing.assert_close(b.std_intrinsics, a.std_intrinsics, rtol=1e-6, atol=0)
    assert abs(a.rms_px - b.rms_px) < 1e-9
