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
