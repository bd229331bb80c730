"""Trajectory design: excitation targets, degenerate motions, view modes."""
import numpy as np
import pytest
import torch

from ekalibr_torch.sim import default_scenario, prepare


def _motion(mode, view="full", duration=10.0, **tr):
    sc = default_scenario(duration)
    sc.trajectory.mode = mode
    sc.trajectory.view = view
    for k, v in tr.items():
        setattr(sc.trajectory, k, v)
    (so3, pos), _, stats = prepare(sc, seed=2)
    t = torch.linspace(sc.start_s, sc.start_s + duration, 2000, dtype=torch.float64)
    with torch.no_grad():
        ev = so3.evaluate(t, derivatives=1)
        v = pos.evaluate(t, derivative=1).numpy()
        a = pos.evaluate(t, derivative=2).numpy()
    return ev.omega_b.numpy(), v, a, stats


def test_handheld_excitation_reaches_the_configured_levels():
    # 12 deg wobble: at 0.7 rad/s the position amplitudes (<= the configured maxima) can reach 1.2 m/s^2
    w, _, a, stats = _motion("handheld", angular_rate_rms=0.7, acceleration_rms=1.2, rotation_amplitude_deg=12.0)
    assert np.sqrt((w ** 2).sum(1).mean()) == pytest.approx(0.7, rel=0.1)
    assert np.sqrt((a ** 2).sum(1).mean()) == pytest.approx(1.2, rel=0.15)
    # the default scenario's own targets (1 rad/s, 1 m/s^2) are met
    w, _, a, _ = _motion("handheld")
    assert np.sqrt((w ** 2).sum(1).mean()) == pytest.approx(1.0, rel=0.1)
    assert np.sqrt((a ** 2).sum(1).mean()) == pytest.approx(1.0, rel=0.15)
    assert all(v > 0.95 for v in stats["visible_fraction"].values())
    assert np.abs(w).max(0).min() > 0.1  # all three axes are excited


def test_degenerate_motions():
    w, v, a, _ = _motion("pure_rotation")
    assert np.abs(v).max() < 1e-9 and np.abs(a).max() < 1e-9 and np.linalg.norm(w, axis=1).max() > 0.3
    w, v, _, _ = _motion("single_axis", axis_v=(0.0, 1.0, 0.0))
    n = np.linalg.norm(w, axis=1)
    axis = w[np.argmax(n)] / n.max()
    assert np.abs(np.cross(w, axis)).max() < 1e-9 * max(1.0, n.max()) + 1e-12 and np.abs(v).max() < 1e-9
    w, v, a, _ = _motion("constant_velocity")
    assert np.abs(w).max() < 1e-12 and np.abs(a).max() < 1e-9
    assert np.allclose(v, v[0], atol=1e-9) and np.linalg.norm(v[0]) > 1e-3
    w, v, _, _ = _motion("near_static")
    assert 0 < np.linalg.norm(w, axis=1).max() < 1e-2 and np.abs(v).max() < 1e-3
    w, v, a, _ = _motion("static")
    assert np.abs(w).max() == 0.0 and np.abs(v).max() < 1e-12


def test_view_modes_take_the_board_partly_or_completely_out_of_view():
    # a 12 deg wobble (the TrajectorySpec default) keeps the board whole in "full" view; the default
    # scenario's 20 deg lets it leave the image partly for 15-25 % of the time
    *_, full = _motion("handheld", "full", duration=20.0, rotation_amplitude_deg=12.0)
    *_, part = _motion("handheld", "partial", duration=20.0, rotation_amplitude_deg=12.0)
    *_, leave = _motion("handheld", "leave", duration=20.0, rotation_amplitude_deg=12.0)
    for name in full["visible_fraction"]:
        assert full["visible_fraction"][name] > 0.95
        assert 0.2 < part["visible_fraction"][name] < 0.9
        assert 0.5 < leave["visible_fraction"][name] < 0.9
