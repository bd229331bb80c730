"""torch.func.vmap over the alignment layers: batched results equal a loop over the same layer."""
import pytest
import torch
from torch.func import vmap

from ekalibr_torch.align import VisualInertialAlignment, align_imu_rotation
from ekalibr_torch.errors import InvalidValueError

F64 = torch.float64


def _noisy_copies(x: torch.Tensor, b: int, sigma: float, seed: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return torch.stack([x + sigma * torch.randn(x.shape, generator=gen, dtype=x.dtype) for _ in range(b)])


def test_visual_inertial_alignment_under_vmap_equals_the_loop(rig_short_noisy):
    """B noise realisations of accelerometers and camera positions: vmap == loop (values and gradients)."""
    sim = rig_short_noisy
    names, cams = ("imu0", "imu1"), ("cam0", "cam1")
    imus = [sim.rig.imus[n] for n in names]
    via = VisualInertialAlignment([torch.as_tensor(i.t_ns) for i in imus], [sim.dt_bi_to_br[n] for n in names],
                                  [torch.as_tensor(sim.poses[c][0]) for c in cams], [sim.dt_cj_to_br[c] for c in cams],
                                  (sim.so3.t_min_ns * 1e-9, sim.so3.t_max_ns * 1e-9), estimate_accel_bias=True)
    Rs = [sim.R_br_bi[n] for n in names]
    acc = [_noisy_copies(torch.as_tensor(i.accel), 3, 1e-2, 1 + k) for k, i in enumerate(imus)]
    pw = [_noisy_copies(torch.as_tensor(sim.poses[c][2]), 3, 2e-3, 5 + k) for k, c in enumerate(cams)]
    acc[0].requires_grad_(True)

    def one(a0, a1, p0, p1):
        r = via(sim.so3, [a0, a1], Rs, [p0, p1])
        return torch.cat([r.p_br_cj.reshape(-1), r.p_br_bi.reshape(-1), r.gravity, r.accel_bias.reshape(-1)])

    batched = vmap(one)(*acc, *pw)
    (g_b,) = torch.autograd.grad(batched[:, :6].sum(), acc[0])
    looped = torch.stack([one(acc[0][b], acc[1][b], pw[0][b], pw[1][b]) for b in range(3)])
    (g_l,) = torch.autograd.grad(looped[:, :6].sum(), acc[0])
    assert float((batched - looped).detach().abs().max()) < 1e-10
    assert float((g_b - g_l).norm() / g_l.norm()) < 1e-9
    # and the estimate is the real one: camera lever arms within 5 mm of the truth on every copy
    p_true = torch.stack([torch.as_tensor(sim.p_br_cj[c]) for c in cams]).reshape(-1)
    assert float((batched[:, :6].detach() - p_true).abs().max()) < 5e-3


def test_align_imu_rotation_under_vmap_over_offsets(rig_short_noisy):
    """Per-problem starting offsets (a batched dt_init: the sample window becomes 0/1 weights) == loop."""
    sim = rig_short_noisy
    imu = sim.rig.imus["imu1"]
    t_ns, gyro = torch.as_tensor(imu.t_ns), torch.as_tensor(imu.gyro)
    dt_true = sim.dt_bi_to_br["imu1"]
    starts = torch.tensor([dt_true - 0.004, dt_true, dt_true + 0.003], dtype=F64)
    with torch.no_grad():
        R_b, dt_b = vmap(lambda d: align_imu_rotation(sim.so3, t_ns, gyro, dt_init=d)[:2])(starts)
    for k in range(3):
        with torch.no_grad():
            R_l, dt_l, _ = align_imu_rotation(sim.so3, t_ns, gyro, dt_init=float(starts[k]))
        assert float((R_b[k] - R_l).abs().max()) < 1e-10 and abs(float(dt_b[k] - dt_l)) < 1e-12
    assert float((dt_b - dt_true).abs().max()) < 1e-3
    with pytest.raises(InvalidValueError, match="dt_init"):
        vmap(lambda g: align_imu_rotation(sim.so3, t_ns, g)[0])(gyro[None].expand(2, -1, -1))
