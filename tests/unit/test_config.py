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
