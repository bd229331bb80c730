"""The analytic radtan projection Jacobian equals forward-mode AD and central differences (valid and invalid)."""
import torch
from torch.func import jacfwd, vmap

from ekalibr_torch.sensors.camera import project_radtan, project_radtan_with_jacobian
from ekalibr_torch.testing import central_difference

F64 = torch.float64


def test_radtan_jacobian_matches_autodiff_and_central_differences():
    gen = torch.Generator().manual_seed(0)
    p = torch.cat([torch.randn(200, 2, generator=gen, dtype=F64) * 0.4, 0.5 + torch.rand(200, 1, generator=gen, dtype=F64)], 1)
    p[:5, 2] = -0.3  # behind the camera: invalid, zero Jacobian
    p[5:8, :2] = 5.0  # far outside the monotonic region: invalid
    intr = torch.tensor([301.2, 300.4, 175.3, 128.1], dtype=F64)
    dist = torch.tensor([-0.32, 0.0, 4e-4, -3e-4, 0.0], dtype=F64)  # g(r^2) = 1 - 0.96 r^2: invalid beyond r^2 ~ 1
    uv, valid, jac = project_radtan_with_jacobian(p, intr, dist)
    uv0, valid0 = project_radtan(p, intr, dist)
    assert torch.equal(uv, uv0) and torch.equal(valid, valid0) and int((~valid).sum()) >= 8
    j_ad = vmap(jacfwd(lambda q: project_radtan(q, intr, dist)[0]))(p)
    torch.testing.assert_close(jac[valid], j_ad[valid], atol=1e-9, rtol=1e-10)
    assert float(jac[~valid].abs().max()) == 0.0
    fd = central_difference(lambda q: project_radtan(q, intr, dist)[0], p, 1e-6, rowwise=True)
    torch.testing.assert_close(jac[valid], fd[valid], atol=1e-5, rtol=1e-6)
