"""``resources.learner_threads``: 0 = auto, and a trial's numbers do not depend on the count.

Auto is the default because, offline, the count only changes the wall time: torch splits the reward learner's
matmuls by rows, so a trial on 1 and on 2 threads computes bitwise the same thing. These tests are what that claim
rests on; if a torch or oneDNN release starts splitting those reductions, they fail here before any README number
silently drifts. SAC's reductions do split (a 256-wide online run differs on 1 and 2 threads), so online, auto is
one thread.
"""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from flora.hardware import resolve_threads


def test_a_count_is_taken_as_given(monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "7")
    assert resolve_threads(3) == 3


def test_auto_follows_omp_num_threads_which_ray_sets_per_actor(monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "5")
    assert resolve_threads(0) == 5


def test_auto_without_omp_num_threads_is_every_cpu_the_process_may_use(monkeypatch):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1, 2})
    assert resolve_threads(0) == 3
    monkeypatch.setenv("OMP_NUM_THREADS", "")  # set but empty: not a count
    assert resolve_threads(0) == 3


def test_the_default_is_auto():
    from flora.config import trial_config

    assert trial_config().resources.learner_threads == 0


def _offline(tiny_trial, threads: int, **overrides):
    from flora.config import trial_config
    from flora.trial import run_offline_trial

    r = run_offline_trial(trial_config(tiny_trial, **{"resources.learner_threads": threads, **overrides}))
    weights = {k: np.asarray(v) for k, v in r["reward_state"].items()}
    return json.dumps(r["metrics"], sort_keys=True), json.dumps(r["rounds"], sort_keys=True), weights


@pytest.mark.parametrize("overrides", [{"method": "flora"}, {"method": "finetune", "reward.bf16": False}],
                         ids=["flora-bf16", "finetune-fp32"])
def test_an_offline_trial_is_bitwise_the_same_on_one_and_two_threads(flora_cache, tiny_trial, overrides):
    one = _offline(tiny_trial, 1, **overrides)
    two = _offline(tiny_trial, 2, **overrides)
    assert one[0] == two[0]  # metrics
    assert one[1] == two[1]  # every round's training metrics
    assert one[2].keys() == two[2].keys()
    for k in one[2]:
        assert np.array_equal(one[2][k], two[2][k]), k


def test_an_online_trial_takes_one_thread_unless_told(flora_cache, monkeypatch):
    """SAC's numbers depend on the thread count (its batch reductions split), so auto is one thread online: the
    same run inline and on Ray, on any machine."""
    import copy

    import torch

    from flora.config import trial_config
    from flora.trial import run_trial
    from tests.conftest import TINY_ONLINE

    monkeypatch.setenv("OMP_NUM_THREADS", "2")  # what auto would take offline
    raw = copy.deepcopy(TINY_ONLINE)
    raw["online"]["steps"] = 700
    run_trial(trial_config(raw))
    assert torch.get_num_threads() == 1
    raw["resources"] = {"learner_threads": 2}
    run_trial(trial_config(raw))
    assert torch.get_num_threads() == 2
