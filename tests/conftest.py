"""Shared fixtures. Nothing here imports ray, mlflow or optuna (unit tests must run without them)."""

from __future__ import annotations

import os

import numpy as np
import pytest


def pytest_configure(config):
    # One intra-op thread: reproducible reductions and no oversubscription on the 2-core CI machine.
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover
        pass


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)


@pytest.fixture
def flora_cache(tmp_path, monkeypatch):
    """A private bank/ψ0 cache for the test."""
    path = tmp_path / "cache"
    monkeypatch.setenv("FLORA_CACHE", str(path))
    return path


# Tiny offline trial: seconds on 2 cores, still the real bank, oracle, learner and evaluation.
TINY_TRIAL = {
    "env": {"name": "walker-walk"},
    "bank": {"steps": 3000, "seed": 0},
    "psi0": {"queries": 60},
    "query": {"budget": 20, "rounds": 2},
    "eval": {"pairs": 200, "epic_transitions": 200, "epic_action_samples": 4},
}


@pytest.fixture
def tiny_trial() -> dict:
    import copy

    return copy.deepcopy(TINY_TRIAL)
