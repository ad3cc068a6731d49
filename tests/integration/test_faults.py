"""Faults on Ray never hang a trial.

A killed env worker restarts and its ``collect`` calls are replayed (same bank as an undisturbed run);
a killed learner or coordinator, a role that cannot start in time and a trial that cannot be placed
all end the trial within a bound with a one-line reason, and release its placement group.
"""

from __future__ import annotations

import time

import pytest

pytestmark = pytest.mark.ray


def _submit_and_find(ex, key, config, part, bound_s=60.0):
    """Submit a trial and poll it until a child actor whose name contains ``part`` exists."""
    import ray

    from orchestration.executors import TrialRequest

    ex.submit(TrialRequest(key, config))
    deadline = time.monotonic() + bound_s
    while time.monotonic() < deadline:
        assert ex.poll(0.02) == [], f"trial {key} ended before {part!r} appeared"
        names = [n for n in ray.util.list_named_actors() if n.startswith(f"flora-{key}-") and part in n]
        if names:
            return ray.get_actor(names[0])
    pytest.fail(f"no {part!r} actor within {bound_s} s")


def test_killed_env_worker_restarts_and_replays_its_episodes(ray_local, fresh_cache, tiny_config, wait_outcome,
                                                          live_flora_pgs):
    from flora.envs.worker import EnvWorker
    from flora.preferences.bank import SegmentBank, collect_bank
    from orchestration.ray_executor import RayExecutor

    config = {**tiny_config, "bank": {"steps": 6000}}  # ~2 s of collection: room to kill it mid-way
    t0 = time.monotonic()
    with RayExecutor(1) as ex:
        worker = _submit_and_find(ex, "kill-env", config, "/env0.")
        time.sleep(1.0)  # past process start; the collect call is queued or running
        ray_local.kill(worker, no_restart=False)
        out = wait_outcome(ex, 120)
    assert time.monotonic() - t0 < 150
    assert out.ok, f"trial failed after an env-worker restart: {out.error}"
    # The restarted worker replayed its episodes exactly: the bank equals an undisturbed local collection.
    (bank_file,) = (fresh_cache / "banks").glob("*/*.npz")  # one entry directory: the bank and its SHA256SUMS
    expected = collect_bank("walker-walk", 6000, "agents", 0, workers=[EnvWorker("walker-walk", 0, 0)], progress=False)
    assert SegmentBank.load(bank_file).content_hash() == expected.content_hash()
    assert live_flora_pgs() == []


def test_killed_learner_fails_the_trial_with_a_reason(ray_local, flora_cache, tiny_config, wait_outcome,
                                                      live_flora_pgs):
    from orchestration.ray_executor import RayExecutor

    t0 = time.monotonic()
    with RayExecutor(1) as ex:
        learner = _submit_and_find(ex, "kill-learner", tiny_config, "/learner.")
        time.sleep(0.5)
        ray_local.kill(learner, no_restart=True)
        out = wait_outcome(ex, 60)
    assert time.monotonic() - t0 < 90
    assert not out.ok and not out.pruned
    assert out.error.startswith("reward learner") and ("died" in out.error or "failed to start" in out.error), out.error
    assert "Traceback" not in out.error
    assert live_flora_pgs() == []


def test_killed_coordinator_fails_the_trial_with_a_reason(ray_local, flora_cache, tiny_config, wait_outcome,
                                                          live_flora_pgs):
    from orchestration.ray_executor import RayExecutor

    with RayExecutor(1) as ex:
        coordinator = _submit_and_find(ex, "kill-coord", tiny_config, "/coordinator")
        ray_local.kill(coordinator, no_restart=True)
        out = wait_outcome(ex, 30)
    assert not out.ok and out.error.startswith("trial coordinator died"), out.error
    assert live_flora_pgs() == []


def test_bounded_waits_start_timeout_and_unplaceable_trial(ray_local, flora_cache, tiny_config, wait_outcome,
                                                           live_flora_pgs):
    from orchestration.executors import TrialRequest
    from orchestration.ray_executor import RayExecutor

    with RayExecutor(1, start_timeout_s=0.01) as ex:  # no actor process starts in 10 ms
        ex.submit(TrialRequest("slow-start", tiny_config))
        out = wait_outcome(ex, 30)
    assert not out.ok and "did not start within 0.01 s" in out.error, out.error

    too_big = {**tiny_config, "resources": {"env_workers": 8}}  # 8 x 0.5 CPU > the 2-CPU test cluster
    with RayExecutor(2, pg_timeout_s=1.0) as ex:
        ex.submit(TrialRequest("too-big", too_big))
        assert ex.free_slots() == 0  # a trial waiting for bundles blocks new ones
        t0 = time.monotonic()
        out = wait_outcome(ex, 10)
        assert time.monotonic() - t0 < 5
        assert ex.free_slots() == 2
    assert not out.ok and out.error.startswith("placement group not ready after 1 s"), out.error
    assert live_flora_pgs() == []
