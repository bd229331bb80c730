"""Shared fixtures: where the recorded data live, deterministic RNG, one torch thread."""
from pathlib import Path

import pytest
import torch

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED = REPO_ROOT.parent / "shared"


@pytest.fixture
def shared_dir() -> Path:
    return SHARED


@pytest.fixture(scope="session")
def shared_subdir():
    """``get(name)``: the folder ``../shared/data/<name>``; the calling test skips, naming it, when it is absent."""

    def get(name: str) -> Path:
        d = SHARED / "data" / name
        if not d.exists():
            pytest.skip(f"shared data folder {d} is absent")
        return d

    return get


@pytest.fixture
def bench_dir() -> Path:
    d = SHARED / "bench"
    if not (d / "spline_fit_problem.npz").exists():
        pytest.skip(f"benchmark problem not found under {d} (../shared/bench is absent)")
    return d


@pytest.fixture
def gen() -> torch.Generator:
    return torch.Generator().manual_seed(1234)


@pytest.fixture(autouse=True, scope="session")
def _one_thread():
    """One torch intra-op thread for the whole run (module and session fixtures included).

    The tests are many small batched ops on a shared 2-core machine, where torch's thread pool costs more than
    it gains (1 thread was several times faster than 2 in the simulator, the front end and the small BAs)."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)
