"""RayExecutor against the Executor contract.

Same trial and seed on both executors gives bitwise-identical results; errors come back as the
trial's own message; pruning stops a trial; no placement group outlives its trial.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytestmark = pytest.mark.ray


def same(a: Any, b: Any) -> bool:
    """Bitwise-equal metric dicts, NaN included (``retention`` is NaN where ψ0 is at chance, and NaN != NaN):
    ``repr`` of a float round-trips exactly, so equal JSON is equal bits."""
    return json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


class _ListSink:
    def __init__(self):
        self.items = []

    def log(self, metrics, step):
        self.items.append((int(step), dict(metrics)))

    def close(self):
        return None


def test_inline_and_ray_give_bitwise_identical_results(ray_local, flora_cache, tmp_path, monkeypatch, tiny_config,
                                                       wait_outcome, live_flora_pgs):
    from flora.config import trial_config
    from flora.trial import run_offline_trial
    from orchestration.executors import TrialRequest
    from orchestration.ray_executor import RayExecutor

    sink = _ListSink()
    inline = run_offline_trial(trial_config(tiny_config), sink=sink)  # fills the session cache
    # The Ray trial gets an empty cache: it collects the bank and pretrains ψ0 on its own actors.
    monkeypatch.setenv("FLORA_CACHE", str(tmp_path / "ray-cache"))
    reports = []
    ex = RayExecutor(1)
    try:
        assert ex.free_slots() == 1
        ex.submit(TrialRequest("same-seed", tiny_config), lambda key, step, m: reports.append((key, step, m)))
        assert ex.free_slots() == 0
        out = wait_outcome(ex, 120)
        assert ex.free_slots() == 1
    finally:
        ex.shutdown()

    assert out.ok, out.error
    ray_result = out.result
    # Same bank content: the ψ0 cache key hashes the bank's contents, so equal names mean equal banks.
    assert Path(ray_result["psi0"]["path"]).name == Path(inline["psi0"]["path"]).name
    assert same(ray_result["psi0"]["metrics"], inline["psi0"]["metrics"])  # exact float equality
    assert same(ray_result["metrics"], inline["metrics"])
    assert ray_result["rounds"] == inline["rounds"]
    for key in ("labels_used", "trainable_params", "alpha_dial", "method", "config"):
        assert ray_result[key] == inline[key], key
    # the adapted reward itself, weight by weight
    assert ray_result["reward_state"].keys() == inline["reward_state"].keys()
    for k, w in inline["reward_state"].items():
        np.testing.assert_array_equal(ray_result["reward_state"][k], w, err_msg=k)
    # Progress arrives in order, all of it before the outcome, and equals what the inline sink saw; the Ray
    # trial's empty cache also made it report its two builds, first to last, on the same channel.
    from orchestration.executors import split_work

    split = [(s, *split_work(m)) for _, s, m in reports]
    assert same([(s, m) for s, _, m in split if m], sink.items)
    builds: dict[str, list] = {}
    for _, work, _ in split:
        for stage, (done, total) in work.items():
            builds.setdefault(stage.split()[0], []).append((done, total))
    assert sorted(builds) == ["collect", "pretrain"]
    for stage, seen in builds.items():
        total = seen[0][1]
        assert seen[0] == (0, total) and seen[-1] == (total, total), (stage, seen)
        assert [d for d, _ in seen] == sorted(d for d, _ in seen), (stage, seen)
    assert {k for k, _, _ in reports} == {"same-seed"}
    assert set(ray_result["orchestration"]) >= {"start", "calls", "pg_wait_s"}
    assert live_flora_pgs() == []


def test_a_warm_host_runs_a_trial_bitwise_as_a_fresh_host(ray_local, flora_cache, tiny_config, wait_outcome,
                                                           live_flora_pgs):
    """Warm hosts (Tune's reuse_actors): the same trial on a fresh host and on a host that has just run another
    trial (another method and seed) gives bitwise the same metrics and the same adapted reward."""
    import copy

    from orchestration.executors import TrialRequest
    from orchestration.ray_executor import RayExecutor

    other = {**copy.deepcopy(tiny_config), "method": "finetune", "seed": 3}
    ex = RayExecutor(1, reuse_hosts=True)
    outs = []
    try:
        for key, cfg in (("a", tiny_config), ("b", other), ("a-again", tiny_config)):
            ex.submit(TrialRequest(key, copy.deepcopy(cfg)))
            outs.append(wait_outcome(ex, 180))
            assert outs[-1].ok, outs[-1].error
        assert live_flora_pgs() != [], "the host is parked, not torn down, between trials"
    finally:
        ex.shutdown()
    first, between, again = (o.result for o in outs)
    assert "reused_host" not in first["orchestration"] and first["orchestration"]["host_trial"] == 1
    assert again["orchestration"]["reused_host"] == 1.0 and again["orchestration"]["host_trial"] == 3
    assert again["orchestration"]["reused"].get("learner", 0) >= 1 and again["orchestration"]["reused"]["oracle"] >= 1
    assert not same(between["metrics"], first["metrics"])  # the trial in between really was another one
    assert same(again["metrics"], first["metrics"]) and same(again["psi0"]["metrics"], first["psi0"]["metrics"])
    assert again["rounds"] == first["rounds"] and again["labels_used"] == first["labels_used"]
    for k, w in first["reward_state"].items():
        np.testing.assert_array_equal(again["reward_state"][k], w, err_msg=k)
    assert live_flora_pgs() == [], "shutdown tears the warm hosts down"


def test_a_failed_trials_host_is_never_reused(ray_local, flora_cache, tiny_config, wait_outcome, live_flora_pgs):
    import copy

    from orchestration.executors import TrialRequest
    from orchestration.ray_executor import RayExecutor

    bad = copy.deepcopy(tiny_config)
    bad["bank"] = {**bad.get("bank", {}), "path": "/nonexistent/bank.npz"}
    ex = RayExecutor(1, reuse_hosts=True)
    try:
        ex.submit(TrialRequest("bad", bad))
        assert not wait_outcome(ex, 120).ok
        ex.submit(TrialRequest("good", copy.deepcopy(tiny_config)))
        good = wait_outcome(ex, 180)
        assert good.ok, good.error
        assert "reused_host" not in good.result["orchestration"], "a failed trial's host is torn down"
    finally:
        ex.shutdown()
    assert live_flora_pgs() == []


def test_role_start_errors_are_the_roles_own_message(ray_local):
    from ray.util.placement_group import placement_group, remove_placement_group

    from flora.config import trial_config
    from flora.errors import DataError
    from flora.roles import LearnerSpec, WorkerSpec, build_learner, build_worker
    from orchestration.ray_roles import RayRoles, RoleFailed, trial_bundles

    cfg = trial_config({})
    pg = placement_group(trial_bundles(cfg.resources), strategy="PACK", name="flora-test-start-errors")
    try:
        ray_local.get(pg.ready(), timeout=60)
        roles = RayRoles(pg, cfg.resources, "flora-test-start-errors", start_timeout_s=60, call_timeout_s=60)

        with pytest.raises(KeyError) as inline_err:
            build_worker(WorkerSpec("no-such-env", 0, 0))
        (worker,) = roles.env_workers([WorkerSpec("no-such-env", 0, 0)])
        with pytest.raises(RoleFailed) as ray_err:
            len(worker.collect(10, "noisy", 0))  # collect's result is lazy: the error comes on first use
        msg = str(ray_err.value)
        assert msg.startswith("env worker 0 failed to start")
        assert inline_err.value.args[0] in msg
        assert "Traceback" not in msg and "RayTaskError" not in msg and "\n" not in msg

        spec = LearnerSpec("/no/such/psi0", 30, "lora", "supervised", cfg.reward, cfg.adapter, cfg.scheme, 50, seed=0)
        with pytest.raises(DataError) as inline_data:
            build_learner(spec)
        learner = roles.learner(spec)
        with pytest.raises(DataError) as ray_data:  # a FloraError keeps its type and text
            learner.trainable_params()
        assert str(ray_data.value) == str(inline_data.value)
    finally:
        remove_placement_group(pg)


def test_trial_errors_come_back_as_the_trials_message(ray_local, flora_cache, tiny_config, wait_outcome,
                                                      live_flora_pgs):
    from flora.config import trial_config
    from flora.errors import DataError
    from flora.trial import run_offline_trial
    from orchestration.executors import TrialRequest
    from orchestration.ray_executor import RayExecutor

    bad_bank = {**tiny_config, "bank": {"path": "/no/such/bank.npz"}}
    with pytest.raises(DataError) as inline_err:
        run_offline_trial(trial_config(bad_bank))
    with RayExecutor(1) as ex:
        ex.submit(TrialRequest("bad-bank", bad_bank))
        out = wait_outcome(ex, 60)
        assert (out.key, out.ok, out.error) == ("bad-bank", False, str(inline_err.value))

        ex.submit(TrialRequest("bad-config", {"method": "nope"}))  # never reaches Ray
        out = wait_outcome(ex, 5)
        assert not out.ok and out.error.startswith("method: unknown method 'nope'")
    assert live_flora_pgs() == []


def test_pruning_stops_the_trial_and_releases_it(ray_local, flora_cache, tiny_config, wait_outcome, live_flora_pgs):
    from orchestration.executors import TrialRequest
    from orchestration.ray_executor import RayExecutor

    seen = []
    with RayExecutor(1) as ex:
        ex.submit(TrialRequest("prune-me", tiny_config), lambda key, step, m: seen.append(step) or True)
        out = wait_outcome(ex, 90)
    assert out.pruned and not out.ok and out.result == {}
    assert seen[0] == 10  # the first round's report (budget 20 over 2 rounds)
    assert live_flora_pgs() == []


def test_run_trial_on_both_executors(ray_local, flora_cache, tiny_config):
    from flora.errors import ConfigError
    from orchestration.cluster import run_trial

    with pytest.raises(ConfigError, match="executor"):
        run_trial(tiny_config, "slurm")
    with pytest.raises(ConfigError, match="query.budget"):
        run_trial({**tiny_config, "query": {"budget": 0}}, "ray")  # validated before any Ray work
    steps = []
    on_ray = run_trial(tiny_config, "ray", progress=lambda step, m: steps.append(step))
    inline = run_trial(tiny_config, "inline")
    assert same(on_ray["metrics"], inline["metrics"])
    assert steps == [10, 20, 20]


def test_two_trials_in_flight_respect_max_concurrency(ray_local, flora_cache, tiny_config, wait_outcome,
                                                      live_flora_pgs):
    from orchestration.executors import TrialRequest
    from orchestration.ray_executor import RayExecutor

    # 0.1 + 0.1 + 0.5 + 0.3 = 1 CPU per trial, so two fit the 2-CPU test cluster side by side.
    small = {**tiny_config, "resources": {"learner_cpus": 0.5, "cpus_per_env_worker": 0.3}}
    outcomes = []
    with RayExecutor(2) as ex:
        assert ex.free_slots() == 2
        ex.submit(TrialRequest("a", small))
        assert ex.free_slots() == 0  # until its bundles are placed
        t0 = time.monotonic()
        while ex.free_slots() == 0 and time.monotonic() - t0 < 30:
            outcomes += ex.poll(5.0)  # returns as soon as the slot opens, not after 5 s
        assert ex.free_slots() == 1 and not outcomes
        ex.submit(TrialRequest("b", small))
        outcomes.append(wait_outcome(ex, 90))
        outcomes.append(wait_outcome(ex, 90))
        assert ex.free_slots() == 2
    assert sorted(o.key for o in outcomes) == ["a", "b"] and all(o.ok for o in outcomes), outcomes
    assert same(outcomes[0].result["metrics"], outcomes[1].result["metrics"])  # same config and seed
    assert live_flora_pgs() == []
