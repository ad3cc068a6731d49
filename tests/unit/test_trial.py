"""The offline trial end to end (inline): real bank, real oracle, real learner, real evaluation."""

import json

import numpy as np
import pytest

from flora.config import trial_config
from flora.metrics import MemorySink
from flora.trial import round_sizes, run_offline_trial


def test_round_sizes_split_the_budget_exactly():
    assert round_sizes(10, 3) == [4, 3, 3]
    assert sum(round_sizes(97, 5)) == 97


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("cache")


@pytest.fixture
def run(cache, monkeypatch, tiny_trial):
    monkeypatch.setenv("FLORA_CACHE", str(cache))

    def _run(**overrides):
        sink = MemorySink()
        return run_offline_trial(trial_config(tiny_trial, **overrides), sink=sink), sink

    return _run


@pytest.mark.e2e
@pytest.mark.parametrize("method", ["flora", "finetune", "surf", "flora+surf", "cotrain"])
def test_every_method_runs_and_spends_exactly_its_budget(run, method, tmp_path):
    result, sink = run(method=method)
    assert result["labels_used"] == 20  # every oracle label counts; SURF's unlabelled pairs never reach it
    assert result["method"] == method
    for k in ("pref_acc/original", "pref_acc/target", "epic/original", "epic/target", "retention"):
        assert np.isfinite(result["metrics"][k]), k
    assert 0.0 <= result["metrics"]["epic/target"] <= 1.0
    steps = [s for s, _ in sink.records]
    assert steps == sorted(steps) and steps[-1] == 20
    from flora.trial import save_adapted_reward, split_reward_state

    record, state = split_reward_state(result)
    json.dumps(record)  # the record is JSON-able as written by `flora adapt --json`; the weights are numpy
    assert state and all(isinstance(v, np.ndarray) for v in state.values())
    # the adapted reward, saved as a checkpoint, scores the probe as the trial's own model did (the stored probe
    # inputs are rounded to 5 decimals, hence the tolerance)
    from flora.rewards.checkpoint import load_psi0, read_manifest

    ckpt = save_adapted_reward(tmp_path / "adapted", result)
    probe = result["probe"]
    scores = load_psi0(ckpt).predict(np.asarray(probe["inputs"], np.float32))
    np.testing.assert_allclose(scores, probe["adapted"], atol=1e-3)
    assert not np.allclose(scores, probe["psi0"], atol=1e-6), "the checkpoint must be the adapted reward, not ψ0"
    prov = read_manifest(ckpt)["provenance"]
    assert prov["method"] == method and len(prov["psi0_sha256"]) == 64
    # what a sweep's early_terminate.metric may name is what trials log per round
    from sweeps.spec import OFFLINE_METRICS, OFFLINE_ROUND_METRICS

    logged = {k for _, m in sink.records for k in m if not k.startswith("final/")}
    assert logged and logged <= set(OFFLINE_ROUND_METRICS), logged - set(OFFLINE_ROUND_METRICS)
    assert {k.removeprefix("final/") for _, m in sink.records for k in m if k.startswith("final/")} <= \
        set(OFFLINE_METRICS) | {"psi0/" + k for k in OFFLINE_METRICS} | {"pref/labels_used"}


@pytest.mark.e2e
def test_lora_trains_a_fraction_of_full(run):
    lora, _ = run(method="flora", **{"adapter.rank": 16})
    full, _ = run(method="finetune")
    assert lora["trainable_params"] == 20960  # walker r=16: the reference's count
    assert full["trainable_params"] == 139777


@pytest.mark.e2e
def test_two_runs_same_seed_are_identical_and_seeds_differ(run):
    a, _ = run(seed=3)
    b, _ = run(seed=3)
    c, _ = run(seed=4)
    assert a["metrics"] == b["metrics"]
    assert a["rounds"] == b["rounds"]
    assert a["metrics"] != c["metrics"]


@pytest.mark.e2e
def test_alpha_dial_zero_is_psi0(run):
    result, _ = run(**{"eval.alphas": "0,1"})
    zero, one = result["alpha_dial"]
    for k in ("pref_acc/original", "pref_acc/target", "epic/original"):
        assert zero[k] == pytest.approx(result["psi0"]["metrics"][k], abs=1e-6)
        assert one[k] == pytest.approx(result["metrics"][k], abs=1e-6)


@pytest.mark.e2e
def test_psi0s_canonical_reward_is_cached_with_its_metrics_and_checked_on_read(run, cache, monkeypatch):
    """ψ0's EPIC canon is every trial's reference for epic/psi0: computed once per (ψ0, eval config), and a cached
    copy that is not the right number of finite float64 values is refused, naming the file."""
    import numpy as np

    from flora import cache as flora_cache
    from flora.errors import DataError
    from flora.trial import TrialCoordinator

    from pathlib import Path

    first, _ = run(seed=5)
    # the entry this trial used (the module's other trials share the cache, some with other eval configs)
    key = TrialCoordinator(trial_config(first["config"]))._psi0_eval_key("psi0-canon", Path(first["psi0"]["path"]))
    newest = cache / "psi0-canon" / key
    (npy,) = newest.glob("*.npy")
    canon = np.load(npy, allow_pickle=False)
    assert canon.dtype == np.float64 and canon.ndim == 1 and np.all(np.isfinite(canon))

    def recomputed(*args, **kwargs):
        raise AssertionError("ψ0's canon was computed again")

    with monkeypatch.context() as m:
        m.setattr(TrialCoordinator, "canon", recomputed)
        again, _ = run(seed=5)
    assert again["metrics"]["epic/psi0"] == first["metrics"]["epic/psi0"]
    np.save(npy, canon[:-1], allow_pickle=False)
    flora_cache.write_sums(newest)  # even with matching sums, a short array is refused
    with pytest.raises(DataError, match=r"psi0-canon.*expected \d+ finite float64 values"):
        run(seed=5)
    np.save(npy, np.where(np.arange(canon.size) == 0, np.nan, canon), allow_pickle=False)
    flora_cache.write_sums(newest)
    with pytest.raises(DataError, match="finite"):
        run(seed=5)
    np.save(npy, canon, allow_pickle=False)
    flora_cache.write_sums(newest)
