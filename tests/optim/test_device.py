"""Device-agnostic solve: a tiny problem on CUDA gives the CPU result (skipped without CUDA)."""
import pytest
import torch

from ekalibr_torch import optim
from ekalibr_torch.lie import quat_exp

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")


def _solve(device):
    g = torch.Generator().manual_seed(7)
    q = quat_exp(torch.randn(9, 3, generator=g, dtype=torch.float64) * 0.5)
    so3 = optim.SO3Knots(q.to(device), 0, 100_000_000)
    t = torch.linspace(0.0, 0.55, 60, dtype=torch.float64)
    gyro = torch.randn(60, 3, generator=g, dtype=torch.float64)
    bias = optim.VectorVar(torch.zeros(3, dtype=torch.float64, device=device))
    reg = optim.KnotRegularization(so3, 1.0)
    cost = optim.GyroCost(t.to(device), gyro.to(device), so3, weight=10.0, bias=bias)
    sol = optim.solve(optim.Problem([cost, reg]))
    return sol[so3].cpu(), sol[bias].cpu(), sol.summary.final_cost


def test_cuda_matches_cpu():
    a = _solve("cpu")
    b = _solve("cuda")
    torch.testing.assert_close(a[0], b[0], atol=1e-9, rtol=0)
    torch.testing.assert_close(a[1], b[1], atol=1e-9, rtol=0)
    assert abs(a[2] - b[2]) < 1e-9 * a[2]
