"""Shared fixtures. Nothing here imports ray, mlflow or optuna (unit tests must run without them)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest


def pytest_configure(config):
    # One intra-op thread: reproducible reductions and no oversubscription on the 2-core CI machine.
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    # Offscreen rendering, before anything imports MuJoCo: it picks its GL backend once, at import
    # (https://mujoco.readthedocs.io/en/stable/python.html#rendering), so a test that renders in-process after
    # another test imported MuJoCo without it would get GLFW, which aborts without a display.
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover
        pass


@pytest.fixture(autouse=True)
def _one_thread():
    """Back to one torch thread before every test: a learner built with ``threads=N`` sets it process-wide."""
    try:
        import torch
    except ImportError:  # pragma: no cover
        return
    torch.set_num_threads(1)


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
    # SURF at test size: its authors' iteration factor (1000) is minutes per trial on 2 cores
    "scheme": {"surf": {"iter_factor": 20, "unlabelled_ratio": 2}},
}


@pytest.fixture
def tiny_trial() -> dict:
    import copy

    return copy.deepcopy(TINY_TRIAL)


# Tiny online trial: 1.5k env steps of SAC + PEBBLE on walker with the paper authors' ψ0.
# The paper authors' walker ψ0 ships with flora (flora/data/psi0/authors-walker) and loads by name.
REFERENCE_WALKER = "authors/walker"
TINY_ONLINE = {
    "mode": "online", "method": "flora", "seed": 0,
    "env": {"name": "walker-walk", "style": "walker/upright"},
    "psi0": {"path": REFERENCE_WALKER},
    # the fixed held-out set the learned reward is scored on at every evaluation (reward/* metrics)
    "bank": {"steps": 2000}, "eval": {"pairs": 100, "epic_transitions": 100, "epic_action_samples": 4},
    "agent": {"hidden": 32, "batch": 32},
    "query": {"budget": 6, "rounds": 3, "large_batch": 2},
    "online": {"steps": 1500, "seed_steps": 200, "unsup_steps": 300, "feedback_every": 300, "eval_every": 500,
               "eval_episodes": 1, "query_episodes": 5, "label_every": 50},
}
