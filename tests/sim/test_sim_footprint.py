"""The renderer's pixel footprint includes the lens distortion (issue 14): a pixel's board footprint is the
square root of the board area its four corners enclose (undistorted with the library's inverse of the
projection, then mapped through the plane homography), at the image centre and at the border of a strongly
barrel-distorted lens. With the pinhole footprint the border pixels' edges came out 0.8 px wide instead of
1 px, which changed the DVS edge offset over the image and biased the event front end's centres along the
motion by up to 0.04 px."""
import numpy as np
import torch

from ekalibr_torch.sensors import PinholeRadtan
from ekalibr_torch.sensors.camera import undistort_radtan
from ekalibr_torch.sim._geometry import pixel_areas, pixel_rays
from ekalibr_torch.sim._render import _board_coords, homography_inv


def _corner_footprint(cam, u, v, A):
    """sqrt of the board area of pixel (u, v)'s square [u - 1/2, u + 1/2] x [v - 1/2, v + 1/2] (shoelace)."""
    c = torch.tensor([[u - .5, v - .5], [u + .5, v - .5], [u + .5, v + .5], [u - .5, v + .5]], dtype=torch.float64)
    with torch.no_grad():
        xy, ok = undistort_radtan(c, cam.intrinsics, cam.distortion, max_iter=50)
    assert bool(ok.all())
    P = np.concatenate([xy.numpy(), np.ones((4, 1))], 1) @ A[0].T
    X = P[:, :2] / P[:, 2:]
    x, y = X[:, 0], X[:, 1]
    return float(np.sqrt(0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))))


def test_footprint_follows_the_lens_distortion():
    W, H, fx, fy = 346, 260, 300.0, 300.0
    cam = PinholeRadtan(W, H, fx, fy, 173.0, 130.0, [-0.3, 0.1, 0.0, 0.0, 0.0], dtype=torch.float64)
    xy, ok = pixel_rays(cam)
    area = pixel_areas(xy, ok, W, H, fx, fy)
    # board 0.5 m in front of the camera, tilted 0.3 rad about x
    a = 0.3
    R_w_c = np.array([[[1.0, 0.0, 0.0], [0.0, np.cos(a), -np.sin(a)], [0.0, np.sin(a), np.cos(a)]]])
    p_w_c = np.array([[0.05, -0.02, -0.5]]) @ R_w_c[0].T
    A = homography_inv(R_w_c, p_w_c)
    rays = torch.as_tensor(xy, dtype=torch.float32)
    oks = torch.as_tensor(ok)
    _, _, inv_fp, front = _board_coords(rays, oks, A, fx, fy, torch.as_tensor(area))
    _, _, inv_pin, _ = _board_coords(rays, oks, A, fx, fy)
    for u, v in ((173, 130), (340, 130), (8, 8), (300, 250)):
        k = v * W + u
        assert bool(front[0, k])
        ref = _corner_footprint(cam, u, v, A)
        assert abs(1.0 / float(inv_fp[0, k]) / ref - 1) < 0.01, (u, v, 1.0 / float(inv_fp[0, k]), ref)
        if (u, v) != (173, 130):  # the pinhole footprint is 15-30 % too small at the border
            assert 1.0 / float(inv_pin[0, k]) / ref < 0.9, (u, v)
