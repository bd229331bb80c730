"""Divergence and gross misfit of the camera-IMU batch solve are reported as warnings."""

def test_batch_health_warnings():
    """Divergence and gross misfit of the batch solve are reported (never passed silently)."""
    from types import SimpleNamespace

    from ekalibr_torch.calib.camera_imu import _health_warnings

    ok = SimpleNamespace(success=True, termination="function_tolerance", message="", initial_cost=10.0, final_cost=1.0)
    bad = SimpleNamespace(success=False, termination="max_iterations", message="50 iterations", initial_cost=1.0,
                          final_cost=0.9)
    up = SimpleNamespace(success=True, termination="parameter_tolerance", message="", initial_cost=1.0, final_cost=2.0)
    st = {"gyro imu0": SimpleNamespace(rms=1.1), "reprojection cam0": SimpleNamespace(rms=4e8),
          "so3 regularisation": SimpleNamespace(rms=1e9)}
    sig = {"gyro imu0": 1.0, "reprojection cam0": 0.8}
    assert _health_warnings([ok], {"gyro imu0": SimpleNamespace(rms=1.1)}, sig) == []
    w = _health_warnings([ok, bad, up], st, sig)
    assert len(w) == 3
    assert "stage 1 did not converge" in w[0] and "max_iterations" in w[0]
    assert "stage 2 ended above" in w[1]
    assert "reprojection cam0" in w[2] and "diverged" in w[2]


def test_camera_without_observations_is_named_unobservable(small_camera_imu):
    """A camera whose detections leave nothing for the batch (here: no valid point) is refused with an
    UnobservableError naming it, instead of an extrinsic solved from no data (or a crash in the solver)."""
    import dataclasses

    import numpy as np
    import pytest

    from ekalibr_torch.calib.camera_imu import batch_optimize
    from ekalibr_torch.errors import UnobservableError

    rig, cams, cfg, init = small_camera_imu
    blind = sorted(rig.detections)[-1]
    d = rig.detections[blind]
    dets = dict(rig.detections)
    dets[blind] = dataclasses.replace(d, valid=np.zeros_like(d.valid))
    with pytest.raises(UnobservableError, match=f"camera '{blind}' has no board observation") as exc:
        batch_optimize(dataclasses.replace(rig, detections=dets), cams, init, cfg)
    assert exc.value.diagnostics["camera"] == blind
