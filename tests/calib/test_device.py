"""Device handling of the camera-IMU init and batch: every tensor they create follows the device (checked on
the CPU by recording factory calls made without a device), CUDA == CPU where a GPU exists, and a clear
ConfigError for a device that is not there."""
import linecache

import numpy as np
import pytest
import torch

from ekalibr_torch._device import resolve_device
from ekalibr_torch.calib.camera_imu import batch_optimize, initialize
from ekalibr_torch.errors import ConfigError
from ekalibr_torch.testing.device import UndevicedFactories

_SOLVER_MODULES = ("ekalibr_torch/optim/", "ekalibr_torch/spline/", "ekalibr_torch/lie/",
                   "ekalibr_torch/calib/camera_imu.py")


@pytest.fixture(scope="module")
def small(small_camera_imu):
    return small_camera_imu


def _moved_explicitly(path: str, line: int) -> bool:
    """A host-side construction that the same line moves to a device (e.g. numpy -> torch -> .to(dev))."""
    import ekalibr_torch

    root = ekalibr_torch.__file__.rsplit("ekalibr_torch/", 1)[0]
    return ".to(" in linecache.getline(root + "ekalibr_torch/" + path, line)


@pytest.mark.slow
def test_batch_creates_no_tensor_off_the_problem_device(small):
    rig, cams, cfg, init = small
    with UndevicedFactories(_SOLVER_MODULES) as rec:
        out = batch_optimize(rig, cams, init, cfg, device="cpu")
    stray = sorted({c for c in rec.calls if not _moved_explicitly(c[0], c[1])})
    assert not stray, f"tensors created without device= (they would stay on the CPU next to CUDA inputs): {stray}"
    assert out.extras["so3_spline"].q_ref.device.type == "cpu"
    # the recorder does see such calls (so the check above can fail)
    with UndevicedFactories(("tests/calib/",)) as rec2:
        torch.zeros(3)
    assert rec2.calls and rec2.calls[0][2] == "zeros"


_INIT_MODULES = ("ekalibr_torch/align/", "ekalibr_torch/spline/", "ekalibr_torch/lie/", "ekalibr_torch/sensors/",
                 "ekalibr_torch/calib/camera_imu.py")


def test_init_creates_no_tensor_off_the_device(small):
    """The initialiser (gyro spline, hand-eye, alignments, PnP refinement) follows ``device``: no factory call
    without ``device=`` on its path, the estimate's tensors on the device, and the same numbers as the default."""
    rig, cams, cfg, init = small
    with UndevicedFactories(_INIT_MODULES) as rec:
        out = initialize(rig, cams, cfg, device="cpu")
    stray = sorted({c for c in rec.calls if not _moved_explicitly(c[0], c[1])})
    assert not stray, f"tensors created without device= in the initialiser: {stray}"
    est = out.estimate
    for t in [est.spline.q_ref, est.gravity_w] + list(est.p_br_cj.values()) + [p.R_w_c for p in est.poses.values()]:
        assert t.device.type == "cpu"
    for s in init.result.extrinsics:
        np.testing.assert_array_equal(out.result.extrinsics[s].p_br_sensor, init.result.extrinsics[s].p_br_sensor)
        np.testing.assert_array_equal(out.result.extrinsics[s].R_br_sensor, init.result.extrinsics[s].R_br_sensor)


def test_unavailable_or_unknown_device_is_a_config_error(small):
    rig, cams, cfg, init = small
    with pytest.raises(ConfigError, match="not a torch device"):
        resolve_device("gpu0")
    with pytest.raises(ConfigError, match="float64 only"):  # not an index_add_ dtype error from deep inside
        batch_optimize(rig, cams, init, cfg, dtype=torch.float32)
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="no usable CUDA"):
            batch_optimize(rig, cams, init, cfg, device="cuda")
        with pytest.raises(ConfigError, match="no usable CUDA"):
            initialize(rig, cams, cfg, device="cuda")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA (no GPU on this machine)")
def test_init_on_cuda_equals_cpu(small):
    rig, cams, cfg, init = small
    b = initialize(rig, cams, cfg, device="cuda")
    assert b.estimate.spline.q_ref.device.type == "cuda"
    for s in init.result.extrinsics:
        np.testing.assert_allclose(b.result.extrinsics[s].p_br_sensor, init.result.extrinsics[s].p_br_sensor, atol=1e-9)
        np.testing.assert_allclose(b.result.extrinsics[s].R_br_sensor, init.result.extrinsics[s].R_br_sensor, atol=1e-10)
        assert abs(b.result.extrinsics[s].dt_sensor_to_br - init.result.extrinsics[s].dt_sensor_to_br) < 1e-12


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA (no GPU on this machine)")
def test_batch_on_cuda_equals_cpu(small):
    rig, cams, cfg, init = small
    a = batch_optimize(rig, cams, init, cfg, device="cpu").result
    b = batch_optimize(rig, cams, init, cfg, device="cuda").result
    for s in a.extrinsics:
        np.testing.assert_allclose(b.extrinsics[s].p_br_sensor, a.extrinsics[s].p_br_sensor, atol=1e-9)
        np.testing.assert_allclose(b.extrinsics[s].R_br_sensor, a.extrinsics[s].R_br_sensor, atol=1e-10)
