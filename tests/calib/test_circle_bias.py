"""The imaged-ellipse-centre correction: on noise-free simulated detections (the simulator reports the centre
of the conic fitted to each circle's projected, distorted boundary) it removes the systematic PnP depth
bias that the centre offset causes; the conic-centre fit is exact for exact ellipses."""
import math

import numpy as np
import torch

from ekalibr_torch.align import board_poses
from ekalibr_torch.calib.circle_bias import conic_centres, debias_detections
from ekalibr_torch.sim import default_scenario, simulate


def test_conic_centre_of_an_exact_ellipse():
    a = torch.linspace(0, 2 * math.pi, 17, dtype=torch.float64)[:-1]
    rot = torch.tensor([[math.cos(0.4), -math.sin(0.4)], [math.sin(0.4), math.cos(0.4)]], dtype=torch.float64)
    pts = torch.stack([7.0 * torch.cos(a), 3.0 * torch.sin(a)], -1) @ rot.T + torch.tensor([120.5, -40.25],
                                                                                          dtype=torch.float64)
    np.testing.assert_allclose(conic_centres(pts).numpy(), [120.5, -40.25], atol=1e-9)


def test_debiasing_removes_the_pnp_depth_bias():
    sc = default_scenario(3.0)
    sc.detection_noise_px = 0.0
    sim = simulate(sc, seed=0, render=False)
    name = sorted(sim.rig.detections)[0]
    det, cam = sim.rig.detections[name], sim.truth.cameras[name].model
    radius = sc.board.spacing / sc.board.radius_rate

    def depth_bias_mm(d):
        poses = board_poses(d, cam)
        R, p = sim.truth.sensor_pose(name, poses.t_ns.numpy())
        e = np.einsum("nji,nj->ni", R, poses.p_w_c.numpy() - p) * 1e3  # camera frame
        return np.abs(e.mean(0)).max(), e.std(0).max()

    before = depth_bias_mm(det)
    fixed, info = debias_detections(det, cam, radius, board_poses(det, cam))
    after = depth_bias_mm(fixed)
    assert info["corrected"] == len(det.t_ns) and 0.005 < info["rms_px"] < 0.2
    assert before[0] > 0.2 and after[0] < 0.01, (before, after)
    assert after[1] < 0.01 < before[1]
