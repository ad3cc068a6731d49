"""The online trial on Ray: the same config and seed give the same run under both
executors, with the reward learner, oracle and evaluation worker as real actors."""

from __future__ import annotations

import copy
import json

import pytest

pytestmark = pytest.mark.ray

from tests.conftest import TINY_ONLINE as TINY

# 1000 steps, 2 rounds, 2 evaluations split over 2 env-worker actors
TINY_ONLINE = {**TINY, "seed": 1, "query": {"budget": 4, "rounds": 2, "large_batch": 2},
               "online": {**TINY["online"], "steps": 1000, "seed_steps": 200, "unsup_steps": 200, "eval_episodes": 2},
               # 0.6 CPU in all, so the trial's placement group fits beside other tests' leftovers
               "resources": {"env_workers": 2, "cpus_per_env_worker": 0.1, "learner_cpus": 0.2,
                             "coordinator_cpus": 0.1, "oracle_cpus": 0.1}}


def test_online_trial_is_identical_inline_and_on_ray(ray_local, flora_cache):
    from orchestration.cluster import run_trial

    inline_steps, ray_steps = [], []
    inline = run_trial(copy.deepcopy(TINY_ONLINE), "inline", progress=lambda s, m: inline_steps.append((s, m)))
    on_ray = run_trial(copy.deepcopy(TINY_ONLINE), "ray", progress=lambda s, m: ray_steps.append((s, m)),
                       pg_timeout_s=120.0)
    assert inline["labels_used"] == on_ray["labels_used"] == 4
    assert [c["step"] for c in on_ray["curve"]] == [500, 1000]
    # agent, learner, oracle and both eval workers agree bitwise (compared as JSON so that NaN equals NaN)
    assert json.dumps(inline["curve"]) == json.dumps(on_ray["curve"])
    strip = lambda recs: [(s, {k: v for k, v in m.items() if not k.endswith("_s")}) for s, m in recs]  # noqa: E731
    assert json.dumps(strip(inline_steps)) == json.dumps(strip(ray_steps))
    assert on_ray["orchestration"]["calls"]["env.evaluate"]["n"] == 4  # 2 evaluations x 2 workers
