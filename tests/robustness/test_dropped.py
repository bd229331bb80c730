"""Every sample a reader drops is counted and reported (log and report); past data.max_drop_fraction the run
stops (issue 17: NaN rows and out-of-order IMU rows were dropped without a message)."""
import numpy as np
import pytest

from ekalibr_torch.errors import DataFormatError

from .conftest import compose


def _nan_rows(frac):
    def f(t, w, a):
        a = a.copy()
        idx = np.random.default_rng(1).choice(len(a), int(frac * len(a)), replace=False)
        a[idx, 1] = np.nan
        return t, w, a
    return f


def _swap_rows(n):
    def f(t, w, a):
        t = t.copy()
        for i in range(10, 10 + 40 * n, 40):  # n adjacent pairs out of order
            t[i], t[i + 1] = t[i + 1], t[i]
        return t, w, a
    return f


def _load(f, *extra):
    from ekalibr_torch.pipeline.data_sources import load_data

    return load_data(compose(*f.args(*extra)).data, 0)


@pytest.mark.slow
def test_nan_and_out_of_order_rows_are_counted_and_reported(make_folder):
    from ekalibr_torch.pipeline.input_checks import check_loaded

    f = make_folder(imu_rows=lambda t, w, a: _swap_rows(5)(*_nan_rows(0.02)(t, w, a)))
    n = len(np.loadtxt(f.path / "imu0.csv", delimiter=",", comments="#"))
    data = _load(f)
    said = []
    summary = check_loaded(data, "detections", None, 0.05, said.append)
    d = summary["dropped"]["imu0"]
    assert d["non_finite"] == int(0.02 * n) and d["total"] == n
    assert d["non_increasing"] == 5  # the second row of each swapped pair is older than the first
    assert len(data.rig.imus["imu0"]) == n - d["non_finite"] - d["non_increasing"]
    log = "\n".join(said)
    assert f"imu0: 5 non-increasing, {d['non_finite']} non-finite of {n}" in log
    assert "NaN/Inf samples dropped" in log  # the validation table's issue list


def test_too_many_dropped_rows_stop_the_run_at_the_configured_fraction(make_folder):
    from ekalibr_torch.pipeline.input_checks import check_loaded

    f = make_folder(imu_rows=_nan_rows(0.2))
    with pytest.raises(DataFormatError, match=r"imu0\.csv: \d+ of \d+ IMU samples with NaN/Inf dropped \(20\.0% > 5\.0%"):
        _load(f)
    data = _load(f, "data.max_drop_fraction=0.3")  # a user who accepts it raises the threshold
    check_loaded(data, "detections", None, 0.3, lambda m: None)
    with pytest.raises(DataFormatError, match=r"sensor imu0: \d+ of \d+ items dropped .*data\.max_drop_fraction=0\.1"):
        check_loaded(data, "detections", None, 0.1, lambda m: None)


def test_dropped_events_of_a_bag_are_reported():
    """The readers' DropCounts (events outside the resolution, re-sorted arrays) reach the summary; re-sorted
    events are repaired, not lost, so they do not count towards the threshold."""
    from ekalibr_torch.io._common import DropCounts
    from ekalibr_torch.pipeline.input_checks import check_dropped

    log = {"/dvs": DropCounts(out_of_bounds=30, reordered=500, total=1000), "/imu": DropCounts(total=10)}
    assert check_dropped(log, 0.05, "bag") == {"/dvs": {"out_of_bounds": 30, "reordered": 500, "total": 1000}}
    with pytest.raises(DataFormatError, match=r"bag, sensor /dvs: 30 of 1000 items dropped while reading \(30 out-of-bounds"):
        check_dropped(log, 0.01, "bag")
