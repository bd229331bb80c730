"""PnP camera-centre covariances (CameraPoses.p_cov) are honest: the simulator's true position errors have
a Mahalanobis distance consistent with a 3-D Gaussian of that covariance."""
import numpy as np

from ekalibr_torch.align import board_poses
from ekalibr_torch.sim import default_scenario, simulate


def test_pnp_position_covariance_matches_true_errors():
    sc = default_scenario(4.0)
    sc.detection_noise_px = 0.3
    sim = simulate(sc, seed=3, render=False)
    name = sorted(sim.rig.detections)[0]
    poses = board_poses(sim.rig.detections[name], sim.truth.cameras[name].model)
    assert poses.p_cov is not None and poses.p_cov.shape == (len(poses), 3, 3)
    _, p_true = sim.truth.sensor_pose(name, poses.t_ns.numpy())
    e = poses.p_w_c.numpy() - p_true
    cov = poses.p_cov.numpy()
    d2 = np.einsum("ni,nij,nj->n", e, np.linalg.inv(cov), e)
    # chi-square with 3 dof: mean 3 (the simulator's ellipse-centre bias adds a little)
    assert 2.2 < d2.mean() < 4.5, d2.mean()
    # the covariance is strongly anisotropic (depth / tilt ambiguity of a small planar board)
    ev = np.linalg.eigvalsh(cov)
    assert np.median(ev[:, 2] / ev[:, 0]) > 5.0
    # and its scale follows the noise: selected 1-sigma along the worst axis is mm-level at 0.3 px
    assert 0.5e-3 < np.median(np.sqrt(ev[:, 2])) < 20e-3
