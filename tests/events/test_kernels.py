"""The compiled front-end kernels (numba) against the vectorised numpy forms they replaced
(``frontend_numpy_reference.py``), on small inputs and on the windows of a short synthetic stream."""
import numpy as np
import pytest
from frontend_numpy_reference import (cluster_flows_np, estimate_normal_flows_np, gather_pair_events_np,
                                      match_clusters_np, select_seeds_np)

from ekalibr_torch.events import FrontEndConfig, extract_grids
from ekalibr_torch.events._clusters import Clusters, cluster_flows, gather_pair_events, match_clusters
from ekalibr_torch.events._frontend import _tile_period
from ekalibr_torch.events._normal_flow import (active_mask, estimate_normal_flows, ransac_uniforms, ransac_uniforms_at,
                                              select_seeds)
from ekalibr_torch.events._sae import (NO_EVENT, RefractoryFilter, SurfaceOfActiveEvents, refractory_mask,
                                       stack_time_surfaces, trigger_indices)
from ekalibr_torch.sim import generate_sequence


@pytest.fixture(scope="module")
def stream():
    seq = generate_sequence(duration_s=0.3, seed=2)
    return seq


def _stacked_windows(ev, config, nk=4, first=2):
    """Stacked trigger-relative surfaces of windows [first, first + nk) of ``ev``, as the front end builds them."""
    acc = refractory_mask(ev.x, ev.y, ev.t_ns, ev.polarity, ev.width, int(round(config.refractory_s * 1e9)))
    trig = trigger_indices(ev.t_ns, int(round(config.start_delay_s * 1e9)), config.decay_ns)
    period = _tile_period(ev.height, config)
    sae = SurfaceOfActiveEvents(ev.width, ev.height)
    ks = slice(first, first + nk)
    # windows before ``first`` only feed the SAE
    stack_time_surfaces(sae, ev.x, ev.y, ev.t_ns, ev.polarity, acc, 0, trig[:first] + 1, ev.t_ns[trig[:first]],
                        period, config.decay_ns)
    T, pol, act = stack_time_surfaces(sae, ev.x, ev.y, ev.t_ns, ev.polarity, acc, int(trig[first - 1]) + 1,
                                      trig[ks] + 1, ev.t_ns[trig[ks]], period, config.decay_ns)
    return T, pol, act, period, acc, trig


def test_stacked_surfaces_match_the_sae(stream):
    """The stacking kernel equals SurfaceOfActiveEvents.update + time_surface + active_mask, window by window."""
    ev, config = stream.events, FrontEndConfig()
    T, pol, act, period, acc, trig = _stacked_windows(ev, config, nk=3, first=2)
    H = ev.height
    for j, k in enumerate(range(2, 5)):
        sel = np.nonzero(acc[:trig[k] + 1])[0]  # window k sees the accepted events up to its trigger event
        sae = SurfaceOfActiveEvents(ev.width, ev.height)
        sae.update(ev.x[sel], ev.y[sel], ev.t_ns[sel], ev.polarity[sel])
        Tk, pk = sae.time_surface()
        t_now = int(ev.t_ns[trig[k]])
        rel = np.where(Tk != NO_EVENT, Tk - t_now, NO_EVENT)
        np.testing.assert_array_equal(T[j * period:j * period + H], rel)
        np.testing.assert_array_equal(pol[j * period:j * period + H], pk)
        np.testing.assert_array_equal(act[j * period:j * period + H], active_mask(Tk, t_now, config.decay_ns))
        assert (T[j * period + H:(j + 1) * period] == NO_EVENT).all() and not act[j * period + H:(j + 1) * period].any()


def test_refractory_rule_inside_the_stacking(stream):
    """A RefractoryFilter applying the rule while the windows are stacked (in pieces) gives the surfaces of the
    precomputed mask, and the same accepted-event count."""
    ev, config = stream.events, FrontEndConfig()
    refr = int(round(config.refractory_s * 1e9))
    acc = refractory_mask(ev.x, ev.y, ev.t_ns, ev.polarity, ev.width, refr)
    trig = trigger_indices(ev.t_ns, int(round(config.start_delay_s * 1e9)), config.decay_ns)
    period = _tile_period(ev.height, config)
    sae_a, sae_b = SurfaceOfActiveEvents(ev.width, ev.height), SurfaceOfActiveEvents(ev.width, ev.height)
    rf = RefractoryFilter(ev.width, ev.height, refr)
    e0 = 0
    for ks in (slice(0, 3), slice(3, 4), slice(4, 9)):
        a = stack_time_surfaces(sae_a, ev.x, ev.y, ev.t_ns, ev.polarity, acc, e0, trig[ks] + 1, ev.t_ns[trig[ks]],
                                period, config.decay_ns)
        b = stack_time_surfaces(sae_b, ev.x, ev.y, ev.t_ns, ev.polarity, rf, e0, trig[ks] + 1, ev.t_ns[trig[ks]],
                                period, config.decay_ns)
        for u, v in zip(a, b):
            np.testing.assert_array_equal(u, v)
        e0 = int(trig[ks][-1]) + 1
    tail = rf.mask(ev.x[e0:], ev.y[e0:], ev.t_ns[e0:], ev.polarity[e0:])
    np.testing.assert_array_equal(tail, acc[e0:])
    assert rf.num_accepted == int(acc.sum())


@pytest.mark.parametrize("win,tiled", [(1, False), (1, True), (2, False), (2, True)])
def test_seeds_match_numpy(win, tiled):
    rng = np.random.default_rng(win + 2 * tiled)
    active = rng.random((96, 70)) < 0.55
    tp, th = (24, 20) if tiled else (None, None)
    if tiled:
        active[(np.arange(96) % 24) >= 20] = False
    for mc in (3, 5, 8):
        np.testing.assert_array_equal(select_seeds(active, win, mc, tp, th), select_seeds_np(active, win, mc, tp, th))


def _assert_flows_equal(a, b, rtol=1e-12):
    np.testing.assert_array_equal(a.xy, b.xy)
    np.testing.assert_array_equal(a.inliers, b.inliers)
    np.testing.assert_array_equal(a.win_x, b.win_x)
    np.testing.assert_array_equal(a.win_t, b.win_t)
    np.testing.assert_allclose(a.nf, b.nf, rtol=rtol, atol=0)
    assert a.num_seeds == b.num_seeds


def test_normal_flows_match_numpy(stream):
    """Same seeds, draws, inliers and flows (to rounding of the LS sums) on stacked windows of a stream."""
    ev, config = stream.events, FrontEndConfig()
    T, pol, act, period, _, _ = _stacked_windows(ev, config)
    args = (T, 0, config.decay_ns, 1, config.ransac_max_iterations, config.ransac_inlier_ratio_thd,
            config.event_to_plane_time_dist_thd_s, config.max_normal_flow_px_s)
    a = estimate_normal_flows(*args, rng=np.random.default_rng(5), tile_period=period, tile_height=ev.height)
    b = estimate_normal_flows_np(*args, rng=np.random.default_rng(5), tile_period=period, tile_height=ev.height)
    assert len(a) > 200
    _assert_flows_equal(a, b)


def test_normal_flows_large_window_match_numpy():
    """5x5 windows (random-key draws, not the triple table): the same flows on a planar surface (the minimal
    samples are the same pixels, taken in another order: equal to rounding)."""
    yy, xx = np.mgrid[0:60, 0:80].astype(np.float64)
    t_now = 1_000_000_000
    T = t_now - np.rint((0.3 * xx + 0.5 * yy) * 1e6).astype(np.int64)  # a plane, ~1700 px/s normal flow
    T[::7, ::5] = NO_EVENT
    a = estimate_normal_flows(T, t_now, 20_000_000, win=2, inlier_ratio=0.6, rng=np.random.default_rng(1))
    b = estimate_normal_flows_np(T, t_now, 20_000_000, win=2, inlier_ratio=0.6, rng=np.random.default_rng(1))
    assert len(a) > 50
    _assert_flows_equal(a, b, rtol=1e-9)


def _window_clusters(stream):
    ev, config = stream.events, FrontEndConfig()
    T, pol, act, period, _, _ = _stacked_windows(ev, config)
    flows = estimate_normal_flows(T, 0, config.decay_ns, 1, config.ransac_max_iterations,
                                  config.ransac_inlier_ratio_thd, config.event_to_plane_time_dist_thd_s,
                                  config.max_normal_flow_px_s, np.random.default_rng(0), active=act,
                                  tile_period=period, tile_height=ev.height)
    return flows, pol, config


def test_clusters_match_numpy(stream):
    flows, pol, config = _window_clusters(stream)
    a = cluster_flows(flows, pol, config.cluster_dilate_size, config.valid_cluster_area_thd, label_image=True)
    b = cluster_flows_np(flows, pol, config.cluster_dilate_size, config.valid_cluster_area_thd, label_image=True)
    assert len(a) > 20
    for f in ("flow_cluster", "center", "direction", "polarity", "kind", "label_image"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)


def test_pairs_and_pair_events_match_numpy(stream):
    flows, pol, config = _window_clusters(stream)
    cl = cluster_flows(flows, pol, config.cluster_dilate_size, config.valid_cluster_area_thd, label_image=False)
    pairs = match_clusters(cl, config.circle_cluster_pair_dir_thd_deg)
    np.testing.assert_array_equal(pairs, match_clusters_np(cl, config.circle_cluster_pair_dir_thd_deg))
    assert pairs.shape[0] > 10
    a = gather_pair_events(flows, cl, pairs, stream.events.width)
    b = gather_pair_events_np(flows, cl, pairs, stream.events.width)
    for u, v in zip(a, b):
        np.testing.assert_array_equal(u, v)


@pytest.mark.parametrize("seed", range(6))
def test_matching_random_clusters(seed):
    """Random cluster layouts (all kinds, close centres: many blocked candidates) pair as the numpy form does."""
    rng = np.random.default_rng(seed)
    K = int(rng.integers(2, 40))
    ang = rng.normal(0.3, 0.3, K)  # mostly aligned directions: many candidates pass the direction tests
    cl = Clusters(np.zeros(0, np.int64), rng.random((K, 2)) * 60, np.stack([np.cos(ang), np.sin(ang)], 1),
                  rng.random(K) < 0.5, rng.integers(0, 3, K).astype(np.int8), np.zeros((0, 0), np.int32))
    np.testing.assert_array_equal(match_clusters(cl, 40.0), match_clusters_np(cl, 40.0))


@pytest.mark.parametrize("win", [1, 2])
def test_batch_draws_continue_one_generator(win):
    """Each batch's uniforms, drawn at its offset on any thread, are the ones of one generator drawing batch after
    batch (what the front end did on one thread)."""
    rng = np.random.default_rng(11)
    sizes, off = [5, 0, 17, 3], 0
    for S in sizes:
        u = ransac_uniforms_at(11, off, S, win, 2)
        np.testing.assert_array_equal(u, ransac_uniforms(rng, S, win, 2))
        off += u.size


def test_results_do_not_depend_on_the_thread_count(stream):
    """Window batches on 1 or 2 threads (and the fits' chunks): the same detections, bit for bit."""
    ev = stream.events
    d1, g1 = extract_grids(ev, stream.board, FrontEndConfig(threads=1, window_batch=4))
    d2, g2 = extract_grids(ev, stream.board, FrontEndConfig(threads=2, window_batch=4))
    assert len(d1) > 5
    np.testing.assert_array_equal(d1.t_ns, d2.t_ns)
    np.testing.assert_array_equal(d1.valid, d2.valid)
    np.testing.assert_array_equal(d1.pixels, d2.pixels)
    np.testing.assert_array_equal(g1.num_flows, g2.num_flows)
    np.testing.assert_array_equal(g1.num_pairs, g2.num_pairs)
