"""Which parameters a trial draws, and in which order (sweeps.conditional.Plan); grid coverage over them."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from sweeps.conditional import grid_classes, params_key, plan, suggest
from sweeps.space import grid, grid_size, parse_space

LORA = {"adapter.rank", "adapter.alpha"}


def _space(**params):
    return parse_space({k.replace("__", "."): v for k, v in params.items()})


def _values(values: dict):
    """A ``pick`` that answers from a fixed point and records what was asked, in order."""
    asked: list[str] = []

    def pick(d):
        asked.append(d.name)
        return values[d.name]

    return pick, asked


def test_deciding_parameters_come_first_and_lora_shape_is_conditional():
    dims = _space(adapter__rank={"values": [2, 4]}, query__budget={"values": [20, 40]},
                  method={"values": ["finetune", "flora"]}, adapter__alpha={"min": 0.5, "max": 8.0})
    p = plan({}, dims)
    assert p.conditional == LORA
    assert [d.name for d in p.order] == ["query.budget", "method", "adapter.rank", "adapter.alpha"]


@pytest.mark.parametrize("method, drawn", [("finetune", ["query.budget", "method"]),
                                           ("flora", ["query.budget", "method", "adapter.rank", "adapter.alpha"])])
def test_a_full_finetune_is_never_asked_for_the_lora_shape(method, drawn):
    dims = _space(adapter__rank={"values": [2, 4]}, query__budget={"values": [20, 40]},
                  method={"values": ["finetune", "flora"]}, adapter__alpha={"min": 0.5, "max": 8.0})
    pick, asked = _values({"method": method, "query.budget": 20, "adapter.rank": 4, "adapter.alpha": 2.0})
    params = plan({}, dims).draw(pick)
    assert asked == drawn and list(params) == drawn


def test_an_explicit_adapter_kind_decides_as_the_method_does():
    dims = _space(adapter__kind={"values": ["lora", "full"]}, adapter__rank={"values": [2, 4]})
    p = plan({"method": "flora"}, dims)
    assert p.conditional == {"adapter.rank"}
    assert p.draw(_values({"adapter.kind": "full", "adapter.rank": 2})[0]) == {"adapter.kind": "full"}
    assert p.draw(_values({"adapter.kind": "lora", "adapter.rank": 2})[0]) == {"adapter.kind": "lora",
                                                                                "adapter.rank": 2}


def test_the_base_decides_when_no_parameter_does():
    """A sweep of the rank of a full fine-tune asks for nothing: every trial is the same computation."""
    dims = _space(method={"value": "finetune"}, adapter__rank={"values": [2, 4, 8]})
    p = plan({}, dims)
    pick, asked = _values({"adapter.rank": 2})
    assert p.conditional == {"adapter.rank"} and p.draw(pick) == {} and asked == []
    assert grid_classes(p, grid(dims)) == {(): 3}


def test_a_decider_unread_for_one_of_its_own_values_is_always_drawn():
    """A scripted oracle reads no ``oracle.kind``, but its value decides whether ``oracle.timeout_s`` is read."""
    dims = _space(oracle__timeout_s={"values": [10.0, 60.0]}, oracle__kind={"values": ["scripted", "human"]})
    p = plan({}, dims)
    assert p.conditional == {"oracle.timeout_s"} and [d.name for d in p.order] == ["oracle.kind", "oracle.timeout_s"]
    assert p.draw(_values({"oracle.kind": "scripted", "oracle.timeout_s": 10.0})[0]) == {"oracle.kind": "scripted"}
    assert p.draw(_values({"oracle.kind": "human", "oracle.timeout_s": 10.0})[0]) == {"oracle.kind": "human",
                                                                                       "oracle.timeout_s": 10.0}


def test_grid_classes_count_every_point_once():
    dims = _space(method={"values": ["finetune", "flora"]}, adapter__rank={"values": [2, 4]},
                  adapter__alpha={"values": [1.0, 8.0]})
    classes = grid_classes(plan({}, dims), grid(dims))
    assert sum(classes.values()) == grid_size(dims) == 8
    assert classes[params_key({"method": "finetune"})] == 4
    assert classes[params_key({"method": "flora", "adapter.rank": 2, "adapter.alpha": 8.0})] == 1 and len(classes) == 5


def test_grid_coverage_counts_first_tries_of_conditional_points():
    from optuna.trial import TrialState

    from sweeps.recovery import can_ask, given_up
    from sweeps.spec import parse_spec

    sweep = parse_spec({"name": "cov", "metric": {"name": "pref_acc/target", "goal": "maximize"}, "method": "grid",
                        "parameters": {"method": {"values": ["finetune", "flora"]},
                                       "adapter.rank": {"values": [2, 4]}}})

    def t(params, state=TrialState.COMPLETE, **attrs):
        return SimpleNamespace(params=params, state=state, user_attrs=attrs, system_attrs={})

    flora = [t({"method": "flora", "adapter.rank": r}) for r in (2, 4)]
    failed = t({"method": "finetune"}, TrialState.FAIL, **{"flora.fail": "failed"})
    retry = t({"method": "finetune"}, retry_of=2)
    assert can_ask(sweep, flora + [failed, retry]), "a retry reruns its point; the second finetune point is owed"
    assert not can_ask(sweep, flora + [failed, retry, t({"method": "finetune"})])
    assert given_up(sweep, flora + [failed]) == [{"params": {"method": "finetune"}, "failed": 1, "interrupted": 0}]


def test_suggest_uses_the_dimension_distribution():
    import optuna

    dims = _space(method={"values": ["finetune", "flora"]}, adapter__rank={"min": 1, "max": 16},
                  adapter__alpha={"distribution": "log_uniform_values", "min": 0.5, "max": 16.0},
                  query__budget={"distribution": "q_uniform", "min": 20, "max": 60, "q": 20},
                  reward__lr={"min": 1e-4, "max": 1e-3})
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    trial = study.ask()
    for d in dims:
        suggest(trial, d)
    frozen = study.trials[0]
    assert frozen.distributions == {d.name: d.distribution() for d in dims}
