"""SO(3) functions against independent references: scipy, group axioms, jacrev, central differences."""
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation as ScipyRotation
from torch.func import jacrev

from ekalibr_torch.errors import ShapeError
from ekalibr_torch.lie import (
    hat,
    matrix_to_quat,
    quat_conjugate,
    quat_exp,
    quat_log,
    quat_multiply,
    quat_rotate,
    quat_to_matrix,
    quat_wxyz_to_xyzw,
    quat_xyzw_to_wxyz,
    so3_exp,
    so3_left_jacobian,
    so3_left_jacobian_inv,
    so3_log,
    so3_right_jacobian,
    so3_right_jacobian_inv,
    vee,
)
from ekalibr_torch.testing import central_difference, sample_rotvecs

SINGULAR = [0.0, 1e-8, 1e-4, np.pi - 1e-6]


def _axes(gen, n=4):
    d = torch.randn(n, 3, dtype=torch.float64, generator=gen)
    return d / d.norm(dim=-1, keepdim=True)


def test_exp_matches_scipy(gen):
    phi = sample_rotvecs(500, generator=gen)
    ref = ScipyRotation.from_rotvec(phi.numpy()).as_matrix()
    np.testing.assert_allclose(so3_exp(phi).numpy(), ref, atol=1e-14)
    ref_q = ScipyRotation.from_rotvec(phi.numpy()).as_quat()  # x, y, z, w
    q = quat_exp(phi)
    q = q * torch.sign(q[:, :1] + 1e-300)
    ref_q = ref_q * np.sign(ref_q[:, 3:] + 1e-300)
    np.testing.assert_allclose(quat_wxyz_to_xyzw(q).numpy(), ref_q, atol=1e-14)


def test_log_matches_scipy_and_round_trips(gen):
    phi = sample_rotvecs(500, generator=gen)[:-1]  # exactly pi has two valid logs; tested separately
    r = so3_exp(phi)
    ref = ScipyRotation.from_matrix(r.numpy()).as_rotvec()
    np.testing.assert_allclose(so3_log(r).numpy(), ref, atol=1e-9)
    np.testing.assert_allclose(so3_log(r).numpy(), phi.numpy(), atol=1e-9)
    np.testing.assert_allclose(so3_exp(so3_log(r)).numpy(), r.numpy(), atol=1e-14)


@pytest.mark.parametrize("angle", SINGULAR + [np.pi - 1e-9, np.pi])
def test_round_trip_at_singular_points(angle, gen):
    axes = _axes(gen, 16)
    phi = axes * angle
    r = so3_exp(phi)
    back = so3_log(r)
    # near pi the log may return -phi (the same rotation); compare rotations and the angle
    np.testing.assert_allclose(back.norm(dim=-1).numpy(), np.full(16, angle), atol=1e-9)
    np.testing.assert_allclose(so3_exp(back).numpy(), r.numpy(), atol=1e-14)
    if angle < np.pi - 1e-7:
        np.testing.assert_allclose(back.numpy(), phi.numpy(), atol=1e-9, rtol=1e-9)


def test_tiny_angles_exact(gen):
    phi = _axes(gen, 8) * 1e-8
    r = so3_exp(phi)
    # first order: R = I + hat(phi) up to 1e-16
    np.testing.assert_allclose(r.numpy(), (torch.eye(3, dtype=torch.float64) + hat(phi)).numpy(), atol=1e-16)
    np.testing.assert_allclose(so3_log(r).numpy(), phi.numpy(), rtol=1e-8, atol=1e-22)


def test_group_axioms(gen):
    a, b, c = (so3_exp(sample_rotvecs(64, generator=gen, include_singular=False)) for _ in range(3))
    eye = torch.eye(3, dtype=torch.float64)
    np.testing.assert_allclose(((a @ b) @ c).numpy(), (a @ (b @ c)).numpy(), atol=1e-14)
    np.testing.assert_allclose((a @ a.transpose(-1, -2)).numpy(), np.broadcast_to(eye, (64, 3, 3)), atol=1e-14)
    np.testing.assert_allclose(torch.linalg.det(a).numpy(), np.ones(64), atol=1e-14)
    qa, qb = matrix_to_quat(a), matrix_to_quat(b)
    np.testing.assert_allclose(quat_to_matrix(quat_multiply(qa, qb)).numpy(), (a @ b).numpy(), atol=1e-14)
    np.testing.assert_allclose(quat_to_matrix(quat_conjugate(qa)).numpy(), a.transpose(-1, -2).numpy(), atol=1e-14)
    v = torch.randn(64, 3, dtype=torch.float64, generator=gen)
    np.testing.assert_allclose(quat_rotate(qa, v).numpy(), (a @ v[..., None])[..., 0].numpy(), atol=1e-14)


def test_hat_vee(gen):
    v = torch.randn(10, 3, dtype=torch.float64, generator=gen)
    w = torch.randn(10, 3, dtype=torch.float64, generator=gen)
    np.testing.assert_allclose((hat(v) @ w[..., None])[..., 0].numpy(), np.cross(v.numpy(), w.numpy()), atol=1e-15)
    np.testing.assert_allclose(vee(hat(v)).numpy(), v.numpy())


def test_quaternion_conversions(gen):
    r = so3_exp(sample_rotvecs(200, generator=gen))
    q = matrix_to_quat(r)
    assert bool((q[:, 0] >= 0).all())
    ref = ScipyRotation.from_matrix(r.numpy()).as_quat()
    ref = ref * np.where(ref[:, 3:] < 0, -1, 1)
    # at exactly pi (w = 0) both signs are valid: compare the rotation instead
    np.testing.assert_allclose(quat_to_matrix(q).numpy(), r.numpy(), atol=1e-14)
    ok = ref[:, 3] > 1e-6
    np.testing.assert_allclose(quat_wxyz_to_xyzw(q).numpy()[ok], ref[ok], atol=1e-14)
    np.testing.assert_allclose(quat_xyzw_to_wxyz(quat_wxyz_to_xyzw(q)).numpy(), q.numpy())
    np.testing.assert_allclose(quat_log(q).numpy()[:-1], so3_log(r).numpy()[:-1], atol=1e-14)


@pytest.mark.parametrize("angle", SINGULAR + [1.0, 2.5])
def test_right_jacobian_definition(angle, gen):
    """Exp(phi + d) = Exp(phi) Exp(J_r d) to first order, and J_l = R J_r."""
    for phi in _axes(gen, 3) * angle:
        num = central_difference(lambda d: so3_log(so3_exp(phi).T @ so3_exp(phi + d)), torch.zeros(3, dtype=torch.float64))
        np.testing.assert_allclose(so3_right_jacobian(phi).numpy(), num.numpy(), atol=2e-8)
        num_l = central_difference(lambda d: so3_log(so3_exp(phi + d) @ so3_exp(phi).T), torch.zeros(3, dtype=torch.float64))
        np.testing.assert_allclose(so3_left_jacobian(phi).numpy(), num_l.numpy(), atol=2e-8)
        eye = np.eye(3)
        np.testing.assert_allclose((so3_right_jacobian(phi) @ so3_right_jacobian_inv(phi)).numpy(), eye, atol=1e-12)
        np.testing.assert_allclose((so3_left_jacobian(phi) @ so3_left_jacobian_inv(phi)).numpy(), eye, atol=1e-12)


@pytest.mark.parametrize("angle", SINGULAR + [1.0])
def test_log_jacobian_is_right_jacobian_inverse(angle, gen):
    """d Log(R Exp(d))/dd at d = 0 equals J_r^-1(Log R); checked with jacrev through our own log."""
    for phi in _axes(gen, 3) * angle:
        r = so3_exp(phi)
        jac = jacrev(lambda d: so3_log(r @ so3_exp(d)))(torch.zeros(3, dtype=torch.float64))
        np.testing.assert_allclose(jac.numpy(), so3_right_jacobian_inv(phi).numpy(), atol=1e-8)


@pytest.mark.parametrize("angle", SINGULAR)
def test_exp_jacobian_jacrev_vs_central_difference(angle, gen):
    phi = _axes(gen, 1)[0] * angle
    jr = jacrev(so3_exp)(phi)
    num = central_difference(so3_exp, phi, eps=1e-7)
    np.testing.assert_allclose(jr.numpy(), num.numpy(), atol=1e-8)


@pytest.mark.parametrize("angle", [0.0, 1e-8, 1e-4, 1.0, np.pi - 1e-6])
def test_gradcheck_exp_log_jacobians(angle, gen):
    phi = (_axes(gen, 2) * angle).requires_grad_(True)
    assert torch.autograd.gradcheck(so3_exp, (phi,), eps=1e-7, atol=1e-6)
    assert torch.autograd.gradcheck(quat_exp, (phi,), eps=1e-7, atol=1e-6)
    assert torch.autograd.gradcheck(so3_right_jacobian, (phi,), eps=1e-7, atol=1e-6)
    assert torch.autograd.gradcheck(so3_right_jacobian_inv, (phi,), eps=1e-7, atol=1e-6)
    # log as a function of a tangent perturbation of a fixed rotation (inputs must stay on the group)
    r = so3_exp(phi.detach())
    d = torch.zeros(2, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda dd: so3_log(r @ so3_exp(dd)), (d,), eps=1e-7, atol=1e-6)


def test_gradients_at_identity_and_pi_are_the_true_ones():
    zero, pi_z = torch.zeros(3, dtype=torch.float64), torch.tensor([0.0, 0.0, np.pi], dtype=torch.float64)
    # log(exp(phi)) = phi away from the cut: gradient of its sum is (1, 1, 1), at 0 and (finite) at pi
    for phi0 in (zero, pi_z):
        phi = phi0.clone().requires_grad_(True)
        so3_log(so3_exp(phi)).sum().backward()
        np.testing.assert_allclose(phi.grad.numpy(), [1.0, 1.0, 1.0], atol=1e-12)
    # J_r^-1: central differences (J_r^-1 = I + hat(phi) / 2 + O(phi^2) sums to a zero gradient at 0)
    for phi0 in (zero, pi_z):
        phi = phi0.clone().requires_grad_(True)
        so3_right_jacobian_inv(phi).sum().backward()
        fd = central_difference(lambda x: so3_right_jacobian_inv(x).sum(), phi0, 1e-6)
        np.testing.assert_allclose(phi.grad.numpy(), fd.numpy(), atol=1e-8)
    # d sum(log R) / dR at R = I is that of the first-order log vee((R - R^T) / 2): +-1/2 off the diagonal
    r = torch.eye(3, dtype=torch.float64, requires_grad=True)
    so3_log(r).sum().backward()
    np.testing.assert_allclose(r.grad.numpy(), [[0, -0.5, 0.5], [0.5, 0, -0.5], [-0.5, 0.5, 0]], atol=1e-12)


def test_float32_supported(gen):
    phi = sample_rotvecs(100, dtype=torch.float32, generator=gen)
    r = so3_exp(phi)
    assert r.dtype == torch.float32
    np.testing.assert_allclose(so3_exp(so3_log(r)).numpy(), r.numpy(), atol=2e-6)


def test_batch_shapes_and_errors():
    phi = torch.zeros(2, 5, 3, dtype=torch.float64)
    assert so3_exp(phi).shape == (2, 5, 3, 3)
    assert so3_log(so3_exp(phi)).shape == (2, 5, 3)
    with pytest.raises(ShapeError, match=r"so3_exp.phi.*\(\.\.\., 3\)"):
        so3_exp(torch.zeros(4, 2))
    with pytest.raises(ShapeError, match="so3_log.r"):
        so3_log(torch.zeros(3, 4))
