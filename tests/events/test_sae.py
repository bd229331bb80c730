"""SAE refractory rule and trigger schedule (pipeline.md §2.1-2.2)."""
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from ekalibr_torch.events import SurfaceOfActiveEvents, refractory_mask, trigger_indices
from ekalibr_torch.events._sae import NO_EVENT, refractory_mask_reference


@settings(max_examples=150, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 80), st.integers(1, 12))
def test_refractory_matches_sequential_reference(seed, n, refr):
    """The vectorised rule equals a per-event loop transcription, ties in time included."""
    rng = np.random.default_rng(seed)
    w, h = 3, 2
    x, y = rng.integers(0, w, n), rng.integers(0, h, n)
    t = np.sort(rng.integers(0, 40, n)).astype(np.int64)
    p = rng.random(n) < 0.5
    np.testing.assert_array_equal(refractory_mask(x, y, t, p, w, refr),
                                  refractory_mask_reference(x, y, t, p, w, h, refr))


def test_refractory_hand_cases():
    # pixel 0: +, + (too soon), - (opposite: accept), + (opposite fired more recently: accept),
    #          + (too soon after the last raw +, even though that one was accepted), + (late enough)
    t = np.array([0, 5, 6, 7, 12, 30], np.int64)
    p = np.array([1, 1, 0, 1, 1, 1], bool)
    x = np.zeros(6, int)
    acc = refractory_mask(x, x, t, p, 4, 10)
    np.testing.assert_array_equal(acc, [True, False, True, True, False, True])


def test_refractory_burst_keeps_first_event():
    # a same-polarity burst refreshes latest[p] with every raw event: only the first one is accepted
    t = np.arange(0, 100, 8, dtype=np.int64)
    z = np.zeros(t.shape[0], int)
    acc = refractory_mask(z, z, t, np.ones(t.shape[0], bool), 1, 10)
    assert acc.sum() == 1 and acc[0]


def test_triggers_every_decay_after_start_delay():
    t = np.arange(0, 1_000_000_000, 1_000_000, dtype=np.int64)  # 1 kHz for 1 s
    idx = trigger_indices(t, 50_000_000, 20_000_000)
    np.testing.assert_array_equal(t[idx], np.arange(50_000_000, 1_000_000_000, 20_000_000))
    assert trigger_indices(t[:10], 50_000_000, 20_000_000).shape == (0,)
    assert trigger_indices(np.zeros(0, np.int64), 1, 1).shape == (0,)


def test_sae_keeps_latest_per_polarity():
    sae = SurfaceOfActiveEvents(4, 3)
    x = np.array([1, 1, 1, 2])
    y = np.array([0, 0, 0, 2])
    t = np.array([10, 30, 20, 5], np.int64)
    p = np.array([True, True, False, False])
    sae.update(x, y, t, p)
    T, pol = sae.time_surface()
    assert T[0, 1] == 30 and pol[0, 1]
    assert T[2, 2] == 5 and not pol[2, 2]
    assert T[1, 1] == NO_EVENT
