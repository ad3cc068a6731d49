"""Conditional search spaces: a trial holds only the params its method reads.

A full fine-tune never reads the LoRA shape (``TrialConfig.unread_fields``), so ``adapter.rank`` and
``adapter.alpha`` must not exist on its Optuna trial or its MLflow run: otherwise parameter importance and the
dashboards' plots credit values that changed nothing. The trials are a small stand-in function (as in
test_sweep_controller.py): the point is what the controller asks and records, not what flora computes.
"""

from __future__ import annotations

import math
import shutil

import pytest

pytest.importorskip("optuna")
pytest.importorskip("mlflow")

import optuna  # noqa: E402
from mlflow import MlflowClient  # noqa: E402
from optuna.trial import TrialState  # noqa: E402

from orchestration.executors import InlineExecutor  # noqa: E402
from sweeps.controller import SweepController  # noqa: E402
from sweeps.resume import make_storage  # noqa: E402
from sweeps.spec import parse_spec  # noqa: E402

LORA = {"adapter.rank", "adapter.alpha"}
MO = [{"name": "pref_acc/target", "goal": "maximize"}, {"name": "retention", "goal": "maximize"}]


def make_stub(calls: list, fail_first_full: bool = False):
    """Deterministic metrics from (adapter, rank, alpha); a full fine-tune's first call fails when asked to
    (its retry must come back with the same, adapter-free params)."""
    from flora.config import trial_config

    def run(config: dict, sink=None) -> dict:
        cfg = trial_config(config)
        calls.append(cfg)
        full = cfg.adapter_kind == "full"
        if fail_first_full and full and sum(c.adapter_kind == "full" for c in calls) == 1:
            raise RuntimeError("stub: transient failure")
        rank, alpha = (0, 0.0) if full else (cfg.adapter.rank, cfg.adapter.alpha)
        target = 0.6 + 0.02 * rank + 0.01 * math.log1p(alpha) + (0.3 if full else 0.0)
        retention = 0.95 - 0.03 * rank - 0.004 * alpha - (0.5 if full else 0.0)
        metrics = {"pref_acc/original": 0.8, "pref_acc/target": target, "epic/original": 0.1, "epic/target": 0.2,
                   "epic/style": 0.3, "retention": retention}
        return {"metrics": metrics, "psi0": {"metrics": {"pref_acc/target": 0.5}}, "trainable_params": 10 + rank,
                "labels_used": cfg.query.budget, "wall_s": 0.0, "rounds": [], "alpha_dial": []}

    return run


@pytest.fixture
def stores(tmp_path, mlflow_template, monkeypatch):
    monkeypatch.chdir(tmp_path)
    shutil.copy(mlflow_template, tmp_path / "mlflow.db")
    return f"sqlite:///{tmp_path}/optuna.db", f"sqlite:///{tmp_path}/mlflow.db"


def _run(spec: dict, stores, run):
    storage, tracking = stores
    sweep = parse_spec(spec)
    result = SweepController(sweep, storage, tracking, InlineExecutor(run=run), progress=False).run()
    # read back as optuna-dashboard does: a fresh study object on the storage
    return result, optuna.load_study(study_name=sweep.name, storage=make_storage(storage)), MlflowClient(tracking)


def _runs(client: MlflowClient, result) -> dict[int, object]:
    runs = client.search_runs([result.experiment_id], f"tags.`mlflow.parentRunId` = '{result.parent_run_id}'")
    return {int(r.data.tags["optuna.trial_number"]): r for r in runs}


@pytest.mark.parametrize("method", ["grid", "random", "bruteforce"])
def test_full_finetune_trials_hold_no_lora_params(stores, method):
    calls: list = []
    spec = {"name": f"cond-{method}", "metric": {"name": "pref_acc/target", "goal": "maximize"}, "method": method,
            "seed": 3, "max_retries": 1,
            "parameters": {"method": {"values": ["finetune", "flora"]}, "adapter.rank": {"values": [2, 4]},
                           "adapter.alpha": {"values": [1.0, 8.0]}}}
    if method == "random":
        spec["run_cap"] = 8
    result, study, client = _run(spec, stores, make_stub(calls, fail_first_full=True))

    assert result.complete == 8 and result.missing == 0
    runs = _runs(client, result)
    kinds = set()
    for t in study.trials:
        names = set(t.params)
        if t.params["method"] == "finetune":
            kinds.add("full")
            assert not names & LORA, f"trial {t.number} (finetune) holds {sorted(names & LORA)}"
            assert not set(t.distributions) & LORA
        else:
            kinds.add("lora")
            assert LORA <= names, f"trial {t.number} (flora) lacks {sorted(LORA - names)}"
        if t.user_attrs.get("mlflow_run_id"):
            logged = runs[t.number].data.params
            assert (LORA <= set(logged)) == (t.params["method"] == "flora"), (t.number, sorted(logged))
            for name in LORA & names:
                assert logged[name] == str(t.params[name])
    assert kinds == {"full", "lora"}

    # the failed full fine-tune came back with exactly its params (an enqueued GridSampler trial must not
    # be asked for a param it was not given)
    (failed,) = [t for t in study.trials if t.state == TrialState.FAIL]
    (retry,) = [t for t in study.trials if t.user_attrs.get("retry_of") == failed.number]
    assert retry.params == failed.params == {"method": "finetune"} and retry.state == TrialState.COMPLETE

    if method in ("grid", "bruteforce"):
        # every LoRA point ran once; the four finetune points are one computation (one failure, one real
        # run, the rest reused), so no point was lost and none computed twice
        lora = sorted((c.adapter.rank, c.adapter.alpha) for c in calls if c.adapter_kind == "lora")
        assert lora == [(2, 1.0), (2, 8.0), (4, 1.0), (4, 8.0)]
        assert sum(c.adapter_kind == "full" for c in calls) == 2 and result.reused == 3


def test_lora_sweep_importance_and_pareto_see_rank_and_alpha(stores, capsys):
    from sweeps.cli import main

    calls: list = []
    spec = {"name": "rank-alpha", "metrics": MO, "method": "random", "seed": 1, "run_cap": 10,
            "parameters": {"method": {"value": "flora"}, "adapter.rank": {"min": 1, "max": 16},
                           "adapter.alpha": {"distribution": "log_uniform_values", "min": 0.5, "max": 16.0}}}
    result, study, _ = _run(spec, stores, make_stub(calls))
    done = study.get_trials(states=(TrialState.COMPLETE,))
    assert len(done) == 10 and all(set(t.params) == LORA for t in done)

    for i in range(len(study.directions)):  # per objective, as optuna-dashboard computes it; both are maximised
        imp = optuna.importance.get_param_importances(study, target=lambda t, i=i: -t.values[i])
        assert set(imp) == LORA, imp
        assert all(math.isfinite(v) and v >= 0 for v in imp.values()) and math.isclose(sum(imp.values()), 1.0)

    pareto = study.best_trials
    assert pareto and all(LORA <= set(t.params) for t in pareto)
    capsys.readouterr()
    assert main(["sweep", "pareto", "rank-alpha", "--csv", "--storage", stores[0]]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    head = lines[0].split(",")
    assert {"params.adapter.rank", "params.adapter.alpha"} <= set(head) and "params.method" not in head
    rows = [dict(zip(head, line.split(","))) for line in lines[1:]]
    assert sorted(int(r["number"]) for r in rows) == sorted(t.number for t in pareto)
    assert all(r["params.adapter.rank"] and r["params.adapter.alpha"] for r in rows)
