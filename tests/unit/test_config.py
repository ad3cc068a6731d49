"""TrialConfig: validated at construction, errors name the dotted key, YAML round-trips."""

import pytest

from flora.config import METHODS, TrialConfig, flatten, from_dict, to_dict, trial_config
from flora.errors import ConfigError


def test_defaults_resolve_to_the_paper_method():
    cfg = trial_config()
    assert (cfg.adapter_kind, cfg.scheme_kind) == ("lora", "supervised")
    assert cfg.method_name == "flora"
    assert cfg.style_name == "walker/height"


@pytest.mark.parametrize("method,pair", sorted(METHODS.items()))
def test_methods_are_adapter_scheme_pairs(method, pair):
    cfg = trial_config(method=method)
    assert (cfg.adapter_kind, cfg.scheme_kind) == pair
    assert cfg.method_name == method


def test_explicit_pair_is_accepted():
    cfg = trial_config({"method": "custom", "adapter": {"kind": "lora"}, "scheme": {"kind": "cotrain"}})
    assert cfg.method_name == "lora/cotrain"


@pytest.mark.parametrize("overrides,key", [
    ({"adapter.rank": 0}, "adapter.rank"),
    ({"adapter.rank": -3}, "adapter.rank"),
    ({"adapter.rank": 257}, "adapter.rank"),
    ({"adapter.alpha": 0}, "adapter.alpha"),
    ({"query.budget": 0}, "query.budget"),
    ({"method": "lora-ish"}, "method"),
    ({"env.name": "hopper"}, "env.name"),
    ({"env.style": "walker/speed"}, "env.style"),
    ({"adapter.rankk": 4}, "adapter.rankk"),
    ({"query.selector": "kcenter"}, "query.selector"),
    ({"oracle.eps_mistake": 1.5}, "oracle.eps_mistake"),
    ({"adapter.rank": "eight"}, "adapter.rank"),
    ({"query.rounds": 50, "query.budget": 10}, "query.rounds"),
])
def test_bad_values_name_their_key(overrides, key):
    with pytest.raises(ConfigError) as err:
        trial_config(**overrides)
    assert err.value.key == key
    assert key in str(err.value)


def test_round_trip_and_flatten():
    cfg = trial_config(**{"adapter.rank": 8, "eval.alphas": "0,0.5,1", "env.name": "cheetah"})
    again = from_dict(TrialConfig, to_dict(cfg))
    assert again == cfg
    flat = flatten(to_dict(cfg))
    assert flat["adapter.rank"] == 8 and flat["eval.alphas"] == [0.0, 0.5, 1.0]


def test_old_scheme_keys_name_their_new_place():
    """Scheme options are nested per scheme (scheme.surf.*, scheme.cotrain.*); an old flat key says where it went."""
    with pytest.raises(ConfigError, match=r"scheme\.surf_tau: renamed to scheme\.surf\.tau"):
        trial_config(**{"scheme.surf_tau": 0.9})
    with pytest.raises(ConfigError, match=r"renamed to scheme\.cotrain\.weight"):
        trial_config({"scheme": {"cotrain_weight": 0.5}})
    assert trial_config(**{"scheme.surf.lambda_u": 0.5}).scheme.surf.lambda_u == 0.5


def test_unread_fields_is_the_one_rule_of_what_a_method_ignores():
    full = trial_config(method="finetune").unread_fields()
    assert {"adapter.rank", "adapter.alpha", "adapter.targets", "scheme.surf.tau", "scheme.cotrain.weight"} <= full
    lora_surf = trial_config(method="flora+surf").unread_fields()
    assert "adapter.rank" not in lora_surf and "scheme.surf.tau" not in lora_surf and "scheme.cotrain.weight" in lora_surf
    assert "scheme.cotrain.weight" not in trial_config(method="cotrain").unread_fields()


def test_the_config_names_are_the_registries_names():
    """The config validates names without importing torch; the registries map the same names to classes."""
    from flora import config
    from flora.rewards.adapters import ADAPTERS
    from flora.rewards.schemes import SCHEMES

    assert set(config.ADAPTERS) == set(ADAPTERS) and set(config.SCHEMES) == set(SCHEMES)
    assert all(a in ADAPTERS and s in SCHEMES for a, s in METHODS.values())


def test_every_key_has_a_help_string_and_the_docs_list_them_all():
    """One schema system documents itself: each trial-config and sweep-spec key has a type and a help string, and
    docs/config.md is what `flora config keys --format markdown` prints (regenerate it when a field changes)."""
    from pathlib import Path

    from flora_cli.keys import markdown, sweep_docs, trial_docs

    docs = trial_docs() + sweep_docs()
    assert {"adapter.rank", "scheme.surf.tau", "online.query_episodes", "metric.goal", "early_terminate.metric"} <= \
        {d.key for d in docs}
    missing = [d.key for d in docs if not d.help.strip()]
    assert not missing, f"keys without a help string: {missing}"
    assert {d.key for d in trial_docs() if d.type != "section"} == set(flatten(to_dict(trial_config())))
    doc = Path(__file__).resolve().parents[2] / "docs" / "config.md"
    assert doc.read_text() == markdown(), "docs/config.md is stale: flora config keys --format markdown > docs/config.md"


def test_declared_ranges_show_in_the_help():
    from flora_cli.keys import trial_docs

    by_key = {d.key: d for d in trial_docs()}
    assert by_key["oracle.gamma"].type == "float in (0.0, 1.0]" and by_key["adapter.rank"].type == "int > 0"
    assert by_key["query.selector"].type == "'uniform' | 'disagreement' | 'entropy'"


@pytest.mark.parametrize("overrides,key,words", [
    ({"adapter.rank": True}, "adapter.rank", "expected an integer, got True"),  # YAML's `yes` is not 1
    ({"reward.lr": False}, "reward.lr", "expected a number, got False"),
    ({"reward.lr": float("nan")}, "reward.lr", "must be a finite number"),
    ({"query.selector": "kcenter"}, "query.selector", "must be 'uniform', 'disagreement' or 'entropy'"),
    ({"oracle.gamma": 0}, "oracle.gamma", "must be > 0.0, got 0"),
    ({"adapter": 3}, "adapter", "expected a mapping, got 3"),
    ({"adapter.rankk": 4}, "adapter.rankk", "valid keys here are ['alpha', 'kind', 'rank', 'targets']"),
    ({"scheme.surf.tauu": 1}, "scheme.surf.tauu", "valid keys here are ['crop', 'iter_factor', 'lambda_u'"),
])
def test_schema_errors_are_one_line_in_flora_words(overrides, key, words):
    with pytest.raises(ConfigError) as err:
        trial_config(**overrides)
    assert err.value.key == key and words in str(err.value) and "\n" not in str(err.value)


def test_yaml_and_shell_forms_coerce_as_before():
    cfg = trial_config(**{"reward.bf16": "false", "adapter.rank": 4.0, "adapter.alpha": 8, "env.name": "cheetah",
                          "eval.alphas": "0.5, 1"})
    assert cfg.reward.bf16 is False and cfg.adapter.rank == 4 and isinstance(cfg.adapter.rank, int)
    assert cfg.adapter.alpha == 8.0 and isinstance(cfg.adapter.alpha, float) and cfg.eval.alphas == (0.5, 1.0)


def test_an_offline_trial_reads_no_agent_or_online_field():
    off = trial_config().unread_fields()
    assert {"agent.hidden", "online.steps", "psi0.online_steps"} <= off and "psi0.queries" not in off
    on = trial_config(mode="online").unread_fields()
    assert not {"agent.hidden", "online.steps", "psi0.online_steps"} & on
