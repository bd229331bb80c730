"""A small simulated camera-IMU rig with its initial state, shared by the calib tests (simulated once)."""
import pytest

from ekalibr_torch.calib.camera_imu import CameraImuConfig, initialize
from ekalibr_torch.sim import default_scenario, simulate


@pytest.fixture(scope="session")
def small_camera_imu():
    """(rig, cameras, config, initial state) of 4 s of the default scenario (no events rendered), 1 batch stage
    of at most 2 iterations. Treat as read-only (tests replace parts with dataclasses.replace)."""
    sc = default_scenario(4.0)
    sc.detection_noise_px = 0.2
    res = simulate(sc, seed=3, render=False)
    cams = {n: c.model for n, c in res.truth.cameras.items()}
    cfg = CameraImuConfig(batch_stages=1, camera_sigma_px=0.2, circle_radius_m=sc.board.spacing / sc.board.radius_rate,
                          max_iterations=2)
    return res.rig, cams, cfg, initialize(res.rig, cams, cfg)
