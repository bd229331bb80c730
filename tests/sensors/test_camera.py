"""Camera models against independent references: OpenCV (cv2.projectPoints / cv2.fisheye), numpy roots,
central differences and torch.autograd.gradcheck."""
import math

import cv2
import numpy as np
import pytest
import torch
from torch.func import jacrev, vmap

from ekalibr_torch.errors import ConvergenceError, InvalidValueError, ShapeError
from ekalibr_torch.sensors.camera import (
    CameraModel,
    KannalaBrandt4,
    PinholeRadtan,
    distort_radtan,
    in_image,
    project_kb4,
    project_radtan,
    undistort_kb4,
    undistort_radtan,
)
from ekalibr_torch.testing import central_difference

F64 = torch.float64
RADTAN = (-0.28, 0.07, 1.2e-3, -2.1e-3, -0.012)  # k1, k2, p1, p2, k3 (strong barrel, like a wide DAVIS lens)
KB4 = (0.05, -0.012, 0.003, -0.0005)
INTR = (400.0, 410.0, 321.3, 238.7)


def _radtan_cam(dtype=F64):
    return PinholeRadtan(640, 480, *INTR, dist=RADTAN, dtype=dtype)


def _kb_cam(dtype=F64):
    return KannalaBrandt4(640, 480, *INTR, dist=KB4, dtype=dtype)


def _fold_s(k1, k2, k3):
    """Smallest positive r^2 where d r_d / d r = 0 (numpy reference for the radtan validity rule)."""
    roots = np.roots([7 * k3, 5 * k2, 3 * k1, 1.0])
    pos = [r.real for r in roots if abs(r.imag) < 1e-12 and r.real > 0]
    return min(pos) if pos else math.inf


def _points_in_cone(n, max_r, seed, z_range=(0.3, 5.0)):
    """Camera-frame points whose normalised radius is below max_r (uniform in the disc), random depth."""
    g = torch.Generator().manual_seed(seed)
    r = max_r * torch.rand(n, generator=g, dtype=F64).sqrt()
    phi = 2 * math.pi * torch.rand(n, generator=g, dtype=F64)
    z = z_range[0] + (z_range[1] - z_range[0]) * torch.rand(n, generator=g, dtype=F64)
    return torch.stack([r * phi.cos() * z, r * phi.sin() * z, z], dim=-1)


RADTAN_MAX_R = 0.95 * math.sqrt(_fold_s(RADTAN[0], RADTAN[1], RADTAN[4]))
KB_MAX_R = math.tan(math.radians(80.0))


# ---------------------------------------------------------------------------------- OpenCV references
def test_radtan_project_matches_cv2():
    cam = _radtan_cam()
    p = _points_in_cone(3000, RADTAN_MAX_R, seed=1)
    uv, valid = cam.project(p)
    K, dist = cam.to_opencv()
    ref, _ = cv2.projectPoints(p.numpy(), np.zeros(3), np.zeros(3), K, dist)
    assert valid.all()
    np.testing.assert_allclose(uv.detach().numpy(), ref[:, 0], rtol=0, atol=1e-9)


def test_kb4_project_matches_cv2_fisheye():
    cam = _kb_cam()
    p = _points_in_cone(3000, KB_MAX_R, seed=2)
    uv, valid = cam.project(p)
    K, dist = cam.to_opencv()
    ref, _ = cv2.fisheye.projectPoints(p.numpy()[:, None], np.zeros(3), np.zeros(3), K, dist)
    assert valid.all()
    np.testing.assert_allclose(uv.detach().numpy(), ref[:, 0], rtol=0, atol=1e-9)


def test_radtan_round_trip_and_cv2_undistort():
    cam = _radtan_cam()
    p = _points_in_cone(2000, RADTAN_MAX_R, seed=3)
    xy = p[:, :2] / p[:, 2:]
    uv, _ = cam.project(p)
    xy_hat = cam.undistort(uv.detach())
    np.testing.assert_allclose(xy_hat.detach().numpy(), xy.numpy(), rtol=0, atol=1e-9)
    K, dist = cam.to_opencv()
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    ref = cv2.undistortPoints(uv.detach().numpy()[:, None], K, dist, criteria=crit)[:, 0]
    np.testing.assert_allclose(xy_hat.detach().numpy(), ref, rtol=0, atol=1e-6)


def test_kb4_round_trip_and_cv2_fisheye_undistort():
    cam = _kb_cam()
    p = _points_in_cone(2000, KB_MAX_R, seed=4)
    p = torch.cat([p, torch.tensor([[0.0, 0.0, 2.0], [1e-9, -1e-9, 1.0]], dtype=F64)])  # principal point
    xy = p[:, :2] / p[:, 2:]
    uv, _ = cam.project(p)
    xy_hat = cam.undistort(uv.detach())
    np.testing.assert_allclose(xy_hat.detach().numpy(), xy.numpy(), rtol=1e-12, atol=1e-9)
    K, dist = cam.to_opencv()
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-14)
    ref = cv2.fisheye.undistortPoints(uv.detach().numpy()[:, None], K, dist, criteria=crit)[:, 0]
    rays = cam.unproject(uv.detach())
    rays_ref = np.concatenate([ref, np.ones_like(ref[:, :1])], 1)
    rays_ref /= np.linalg.norm(rays_ref, axis=1, keepdims=True)
    np.testing.assert_allclose(rays.detach().numpy(), rays_ref, rtol=0, atol=1e-6)
    np.testing.assert_allclose(torch.linalg.vector_norm(rays, dim=-1).detach().numpy(), 1.0, atol=1e-14)


def test_distort_radtan_formula():
    xy = torch.tensor([[0.3, -0.2], [0.0, 0.0], [-0.5, 0.4]], dtype=F64)
    k1, k2, p1, p2, k3 = RADTAN
    x, y = xy.unbind(-1)
    r2 = x * x + y * y
    rad = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    ref = torch.stack([x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x), y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y], -1)
    torch.testing.assert_close(distort_radtan(xy, torch.tensor(RADTAN, dtype=F64)), ref, rtol=0, atol=1e-15)


# ---------------------------------------------------------------------------------- validity rule
def test_radtan_valid_region_matches_numpy_fold_radius():
    rng = np.random.default_rng(5)
    # (-0.5, 0.1, 0): d r_d / d r = 1 - 1.5 s + 0.5 s^2 is negative on (1, 2) and positive again beyond 2
    cases = [(-0.5, 0.1, 0.0), (0.0, -0.1, 0.02), (0.1, 0.0, 0.0), *rng.uniform(-0.3, 0.3, (20, 3))]
    for k1, k2, k3 in cases:
        s_fold = _fold_s(k1, k2, k3)
        s = np.linspace(0.0, 4.0, 401)[1:]
        s = s[np.abs(s - s_fold) > 1e-6]
        p = torch.tensor(np.stack([np.sqrt(s), np.zeros_like(s), np.ones_like(s)], -1))
        _, valid = project_radtan(p, torch.tensor(INTR, dtype=F64), torch.tensor([k1, k2, 0.0, 0.0, k3], dtype=F64))
        np.testing.assert_array_equal(valid.numpy(), s < s_fold)


def test_kb4_valid_region_excludes_fold():
    cam = KannalaBrandt4(640, 480, *INTR, dist=(-0.5, 0.0, 0.0, 0.0))  # slope 1 - 1.5 theta^2 -> 0 at 0.8165 rad
    theta = torch.tensor([0.1, 0.8, 0.83, 1.2], dtype=F64)
    p = torch.stack([theta.tan(), torch.zeros_like(theta), torch.ones_like(theta)], -1)
    _, valid = cam.project(p)
    assert valid.tolist() == [True, True, False, False]


@pytest.mark.parametrize("make", [_radtan_cam, _kb_cam])
def test_behind_camera_masked_finite_with_finite_gradients(make):
    cam = make()
    p = torch.tensor(
        [[0.1, 0.2, -1.0], [0.3, -0.1, 0.0], [0.0, 0.0, 0.0], [1.0, 1.0, 1e-300], [5.0, 5.0, 1e-3],
         [float("nan"), 0.0, 1.0], [0.0, 0.0, -1.0], [0.1, 0.1, 1.0]],
        dtype=F64, requires_grad=True,
    )
    uv, valid = cam.project(p)
    expect = [False] * 7 + [True] if isinstance(cam, PinholeRadtan) else [False] * 4 + [True, False, False, True]
    assert valid.tolist() == expect
    assert torch.isfinite(uv).all()
    uv.sum().backward()
    assert torch.isfinite(p.grad).all() and torch.isfinite(cam.intrinsic_params.grad).all()
    assert torch.isfinite(cam.distortion_params.grad).all()
    assert (p.grad[~valid] == 0).all()
    # the valid point's gradient is the true one (central differences of its own projection)
    with torch.no_grad():
        fd = central_difference(lambda q: cam.project(q[None])[0].sum(), p[-1], 1e-6)
    torch.testing.assert_close(p.grad[-1], fd, rtol=1e-6, atol=1e-6)


def test_in_image():
    uv = torch.tensor([[-0.5, 0.0], [-0.51, 0.0], [639.49, 479.49], [639.5, 0.0], [float("nan"), 1.0]], dtype=F64)
    assert in_image(uv, 640, 480).tolist() == [True, False, True, False, False]
    assert _radtan_cam().in_image(uv, margin=1.0).tolist() == [False, False, False, False, False]


# ---------------------------------------------------------------------------------- gradients
@pytest.mark.parametrize("fn,dist", [(project_radtan, RADTAN), (project_kb4, KB4)])
def test_gradcheck_project(fn, dist):
    p = _points_in_cone(6, 0.6, seed=6)
    p[0, :2] = 0.0  # the principal point (KB4's singular radius)
    p.requires_grad_()
    intr = torch.tensor(INTR, dtype=F64, requires_grad=True)
    d = torch.tensor(dist, dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, b, c: fn(a, b, c)[0], (p, intr, d))


@pytest.mark.slow
@pytest.mark.parametrize("fn,dist", [(undistort_radtan, RADTAN), (undistort_kb4, KB4)])
def test_gradcheck_undistort(fn, dist):
    g = torch.Generator().manual_seed(7)
    uv = torch.tensor([[321.3, 238.7]], dtype=F64) + 250 * (torch.rand(5, 2, generator=g, dtype=F64) - 0.5)
    uv = torch.cat([uv, torch.tensor([[321.3, 238.7]], dtype=F64)]).requires_grad_()
    intr = torch.tensor(INTR, dtype=F64, requires_grad=True)
    d = torch.tensor(dist, dtype=F64, requires_grad=True)
    assert fn(uv, intr, d)[1].all()
    assert torch.autograd.gradcheck(lambda a, b, c: fn(a, b, c)[0], (uv, intr, d))


@pytest.mark.parametrize("fn,dist", [(project_radtan, RADTAN), (project_kb4, KB4)])
def test_vmap_jacrev_matches_central_differences(fn, dist):
    p = _points_in_cone(8, 0.6, seed=8)
    intr = torch.tensor(INTR, dtype=F64)
    d = torch.tensor(dist, dtype=F64)

    def uv_of(pt, k, dd):
        uv, valid = fn(pt, k, dd)
        return uv, valid

    j_p, valid = vmap(jacrev(uv_of, argnums=0, has_aux=True), in_dims=(0, None, None))(p, intr, d)
    j_k, _ = vmap(jacrev(uv_of, argnums=1, has_aux=True), in_dims=(0, None, None))(p, intr, d)
    j_d, _ = vmap(jacrev(uv_of, argnums=2, has_aux=True), in_dims=(0, None, None))(p, intr, d)
    assert valid.shape == (8,) and valid.all()
    torch.testing.assert_close(j_p, central_difference(lambda x: fn(x, intr, d)[0], p, rowwise=True),
                               rtol=1e-6, atol=1e-5)
    torch.testing.assert_close(j_k, central_difference(lambda x: fn(p, x, d)[0], intr.expand(8, 4), rowwise=True),
                               rtol=1e-6, atol=1e-5)
    torch.testing.assert_close(j_d, central_difference(lambda x: fn(p, intr, x)[0], d.expand(8, len(dist)),
                                                       rowwise=True), rtol=1e-6, atol=1e-5)


@pytest.mark.parametrize("make,undistort", [(_radtan_cam, undistort_radtan), (_kb_cam, undistort_kb4)])
def test_vmap_undistort_and_module_functional_call(make, undistort):
    cam = make()
    uv = torch.tensor([[100.0, 50.0], [400.0, 300.0], [321.3, 238.7]], dtype=F64)
    xy_v, ok_v = vmap(undistort, in_dims=(0, None, None))(uv, cam.intrinsics.detach(), cam.distortion.detach())
    xy, ok = undistort(uv, cam.intrinsics.detach(), cam.distortion.detach())
    torch.testing.assert_close(xy_v, xy, rtol=0, atol=1e-15)
    assert ok_v.all() and ok.all()
    params = {k: v.detach() for k, v in cam.named_parameters()}
    pts = _points_in_cone(5, 0.5, seed=10)

    def uv_of(prm, pt):
        return torch.func.functional_call(cam, prm, (pt,))[0]

    jac = vmap(jacrev(uv_of), in_dims=(None, 0))(params, pts)
    intr, dist = params["intrinsic_params"], params["distortion_params"]
    ref_k = central_difference(lambda k: cam._project_fn(pts, k, dist)[0], intr.expand(5, 4), rowwise=True)
    ref_d = central_difference(lambda d: cam._project_fn(pts, intr, d)[0], dist.expand(5, cam.NUM_DIST), rowwise=True)
    torch.testing.assert_close(jac["intrinsic_params"], ref_k, rtol=1e-6, atol=1e-5)
    torch.testing.assert_close(jac["distortion_params"], ref_d, rtol=1e-6, atol=1e-5)


def test_broadcasting_and_float32():
    cam = _radtan_cam(torch.float32)
    assert cam.intrinsic_params.dtype == torch.float32
    p = torch.tensor([0.1, 0.2, 1.0])
    uv, valid = cam.project(p.expand(3, 1, 2, 3))
    assert uv.shape == (3, 1, 2, 2) and valid.shape == (3, 1, 2) and uv.dtype == torch.float32 and valid.all()
    K, dist = cam.to_opencv()
    ref, _ = cv2.projectPoints(p.double().numpy()[None], np.zeros(3), np.zeros(3), K.astype(np.float64),
                               dist.astype(np.float64))
    np.testing.assert_allclose(uv.detach().reshape(-1, 2).numpy(), np.repeat(ref[:, 0], 6, axis=0), rtol=0, atol=1e-3)
    torch.testing.assert_close(cam.undistort(uv), torch.tensor([0.1, 0.2]).expand(3, 1, 2, 2), rtol=0, atol=1e-5)
    # per-camera parameters (B, 1, .) against (N, 3) points -> (B, N, 2): row b is camera b's own projection
    scale = torch.tensor([[1.0], [0.9], [1.1], [1.2]], dtype=F64)
    intr = (torch.tensor(INTR, dtype=F64) * scale)[:, None]
    dist = (torch.tensor(KB4, dtype=F64) * torch.tensor([[1.0], [0.5], [-1.0], [2.0]], dtype=F64))[:, None]
    pts = _points_in_cone(7, 0.5, seed=9)
    uv, valid = project_kb4(pts, intr, dist)
    assert uv.shape == (4, 7, 2) and valid.shape == (4, 7) and valid.all()
    for b in range(4):
        fx, fy, cx, cy = intr[b, 0].tolist()
        K_b = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        ref, _ = cv2.fisheye.projectPoints(pts.numpy()[:, None], np.zeros(3), np.zeros(3), K_b, dist[b, 0].numpy())
        np.testing.assert_allclose(uv[b].numpy(), ref[:, 0], rtol=0, atol=1e-9)


# ---------------------------------------------------------------------------------- errors and I/O
def test_bad_inputs_raise_typed_errors():
    intr, d5, d4 = torch.tensor(INTR, dtype=F64), torch.zeros(5, dtype=F64), torch.zeros(4, dtype=F64)
    with pytest.raises(ShapeError, match=r"p_c.*\(\.\.\., 3\)"):
        project_radtan(torch.zeros(4, 2, dtype=F64), intr, d5)
    with pytest.raises(ShapeError, match=r"dist.*\(\.\.\., 5\)"):
        project_radtan(torch.zeros(4, 3, dtype=F64), intr, d4)
    with pytest.raises(ShapeError, match=r"dist.*\(\.\.\., 4\)"):
        project_kb4(torch.zeros(4, 3, dtype=F64), intr, d5)
    with pytest.raises(ShapeError, match=r"intrinsics.*\(\.\.\., 4\)"):
        project_kb4(torch.zeros(4, 3, dtype=F64), intr[:3], d4)
    with pytest.raises(ShapeError, match=r"uv.*\(\.\.\., 2\)"):
        _radtan_cam().undistort(torch.zeros(3, dtype=F64))
    with pytest.raises(ShapeError, match="xy"):
        distort_radtan(torch.zeros(3, 3, dtype=F64), d5)
    with pytest.raises(InvalidValueError, match="floating"):
        project_radtan(torch.zeros(4, 3, dtype=torch.int64), intr, d5)
    with pytest.raises(ShapeError, match=r"dist must have shape \(5,\)"):
        PinholeRadtan(640, 480, *INTR, dist=(0.1, 0.2))
    with pytest.raises(ShapeError, match=r"dist must have shape \(4,\)"):
        KannalaBrandt4(640, 480, *INTR, dist=(0.0,) * 5)
    for bad in (0.0, -3.0, float("nan"), float("inf")):
        with pytest.raises(InvalidValueError, match="fx"):
            PinholeRadtan(640, 480, bad, 400.0, 320.0, 240.0)
        with pytest.raises(InvalidValueError, match="fy"):
            KannalaBrandt4(640, 480, 400.0, bad, 320.0, 240.0)
    with pytest.raises(InvalidValueError, match="cx"):
        PinholeRadtan(640, 480, 400.0, 400.0, float("nan"), 240.0)
    for w, h, name in ((0, 480, "width"), (640, -1, "height"), (640.5, 480, "width")):
        with pytest.raises(InvalidValueError, match=name):
            PinholeRadtan(w, h, *INTR)
    with pytest.raises(InvalidValueError, match="dist must be finite"):
        PinholeRadtan(640, 480, *INTR, dist=(float("nan"), 0, 0, 0, 0))
    with pytest.raises(ShapeError, match=r"K must have shape \(3, 3\)"):
        PinholeRadtan.from_opencv(np.eye(2), np.zeros(5), 640, 480)
    with pytest.raises(InvalidValueError, match="skew"):
        PinholeRadtan.from_opencv(np.array([[400.0, 1.0, 320.0], [0, 400, 240], [0, 0, 1]]), np.zeros(5), 640, 480)
    with pytest.raises(InvalidValueError, match="must be zero"):
        PinholeRadtan.from_opencv(np.eye(3), np.ones(8), 640, 480)
    with pytest.raises(ShapeError, match="4 elements"):
        KannalaBrandt4.from_opencv(np.eye(3), np.zeros(5), 640, 480)


@pytest.mark.parametrize("make", [_radtan_cam, _kb_cam])
def test_undistort_raises_convergence_error(make):
    cam = make()
    uv = torch.tensor([[300.0, 200.0], [1e5, 1e5], [-2e5, 3e4]], dtype=F64)
    with pytest.raises(ConvergenceError, match=r"2 of 3 pixels .*residual"):
        cam.undistort(uv)
    with pytest.raises(ConvergenceError):
        cam.unproject(uv)


@pytest.mark.parametrize("make", [_radtan_cam, _kb_cam])
def test_opencv_round_trip_and_copy(make):
    cam = make()
    assert isinstance(cam, CameraModel)
    K, dist = cam.to_opencv()
    assert K.shape == (3, 3) and K.dtype == np.float64 and dist.shape == (cam.NUM_DIST,)
    np.testing.assert_array_equal(K, [[INTR[0], 0, INTR[2]], [0, INTR[1], INTR[3]], [0, 0, 1]])
    back = type(cam).from_opencv(K, dist.reshape(1, -1), cam.width, cam.height)
    assert (back.width, back.height) == (640, 480)
    torch.testing.assert_close(back.intrinsics, cam.intrinsics, rtol=0, atol=0)
    torch.testing.assert_close(back.distortion, cam.distortion, rtol=0, atol=0)
    twin = cam.copy()
    with torch.no_grad():
        twin.intrinsic_params[0] += 1.0
    assert cam.intrinsics[0].item() == INTR[0] and twin.intrinsics[0].item() == INTR[0] + 1.0
    torch.testing.assert_close(cam.K, torch.tensor(K))


def test_from_opencv_accepts_4_and_8_coefficients():
    K = np.array([[400.0, 0, 320], [0, 410, 240], [0, 0, 1]])
    cam = PinholeRadtan.from_opencv(K, [0.1, 0.01, 1e-3, 2e-3], 640, 480)
    assert cam.distortion.tolist() == [0.1, 0.01, 1e-3, 2e-3, 0.0]
    cam = PinholeRadtan.from_opencv(K, [0.1, 0.01, 1e-3, 2e-3, 0.5, 0, 0, 0], 640, 480, dtype=torch.float32)
    assert cam.distortion.dtype == torch.float32 and cam.distortion.shape == (5,)
