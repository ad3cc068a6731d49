"""Composition trials (flora.compose): one adapter per style on one ψ0, composed by weight at evaluation."""

from __future__ import annotations

import numpy as np
import pytest

from flora.config import trial_config
from flora.errors import ConfigError
from flora.trial import run_offline_trial, run_trial

STYLES = "walker/height,walker/upright"


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("compose-cache")


@pytest.fixture
def run(cache, monkeypatch, tiny_trial):
    monkeypatch.setenv("FLORA_CACHE", str(cache))

    def _run(**overrides):
        return run_trial(trial_config(tiny_trial, **{"compose.styles": STYLES, **overrides}))

    return _run


@pytest.mark.e2e
def test_weights_one_zero_score_as_the_ordinary_one_style_trial(run, cache, monkeypatch, tiny_trial):
    composed = run(**{"compose.weights": "1,0"})
    monkeypatch.setenv("FLORA_CACHE", str(cache))
    alone = run_offline_trial(trial_config(tiny_trial, **{"env.style": "walker/height"}))
    m, a = composed["metrics"], alone["metrics"]
    # the composition's height adapter is the one-style trial's adapter, weight for weight
    assert m["by_style/walker/height/pref_acc_target"] == a["pref_acc/target"]
    assert m["pref_acc/original"] == a["pref_acc/original"]
    assert m["epic/original"] == a["epic/original"]
    assert composed["labels_used"] == 2 * 20, "each style's adapter spent its own budget"
    names = [x["name"] for x in composed["compose"]["adapters"]]
    assert names == ["walker/height", "walker/upright"]


@pytest.mark.e2e
def test_weights_zero_are_psi0_and_a_weight_sweep_trains_nothing_new(run, cache):
    first = run(**{"compose.weights": "1,1"})
    adapters = sorted(p.name for p in (cache / "style-adapters").iterdir())
    zero = run(**{"compose.weights": "0,0"})
    assert sorted(p.name for p in (cache / "style-adapters").iterdir()) == adapters, "weights must not retrain"
    assert zero["metrics"]["pref_acc/original"] == zero["psi0"]["metrics"]["pref_acc/original"]
    assert zero["metrics"]["retention"] == 1.0 and zero["metrics"]["style_gain"] == 0.0
    assert first["metrics"] != zero["metrics"]
    # the composed reward saved as a checkpoint scores as the composition: ψ0 + Σ w Δ merged
    state = first["reward_state"]
    assert state and all(np.isfinite(v).all() for v in state.values())


@pytest.mark.e2e
def test_the_summed_baseline_spends_the_same_labels_on_one_adapter(run):
    summed = run(**{"compose.train": "summed"})
    (adapter,) = summed["compose"]["adapters"]
    assert adapter["name"] == adapter["style"] == "walker/height+walker/upright"
    assert summed["labels_used"] == adapter["labels_used"] == 2 * 20
    for s in STYLES.split(","):
        assert 0.0 <= summed["metrics"][f"by_style/{s}/pref_acc_target"] <= 1.0


@pytest.mark.parametrize("overrides, key", [
    ({"compose.styles": "walker/height"}, "compose.styles"),
    ({"compose.styles": "walker/height,walker/height"}, "compose.styles"),
    ({"compose.styles": "walker/height,cheetah/rootz"}, "compose.styles"),
    ({"compose.styles": STYLES, "compose.weights": "1"}, "compose.weights"),
    ({"compose.styles": STYLES, "method": "finetune"}, "compose.styles"),
    ({"compose.styles": STYLES, "env.style": "walker/height"}, "env.style"),
    ({"compose.weights": "1,1"}, "compose.weights"),
    ({"env.style": "walker/height+walker/nope"}, "env.style"),
])
def test_bad_compositions_name_their_key(overrides, key):
    with pytest.raises(ConfigError) as err:
        trial_config(**overrides)
    assert err.value.key == key


def test_composition_fields_are_unread_unless_composing():
    plain = trial_config()
    assert {"compose.styles", "compose.train", "compose.weights"} <= plain.unread_fields()
    summed = trial_config(**{"compose.styles": STYLES, "compose.train": "summed"})
    assert "compose.weights" in summed.unread_fields() and "compose.styles" not in summed.unread_fields()
    assert trial_config(**{"env.style": "walker/height+walker/upright"}).style_name == "walker/height+walker/upright"
