"""Shared fixtures: where the recorded data live, deterministic RNG."""
from pathlib import Path

import pytest
import torch

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED = REPO_ROOT.parent / "shared"


@pytest.fixture
def shared_dir() -> Path:
    return SHARED


@pytest.fixture
def bench_dir() -> Path:
    d = SHARED / "bench"
    if not (d / "spline_fit_problem.npz").exists():
        pytest.skip(f"benchmark problem not found under {d} (../shared/bench is absent)")
    return d


@pytest.fixture
def gen() -> torch.Generator:
    return torch.Generator().manual_seed(1234)
