"""Pure controller logic: retries, seed means, Pareto bookkeeping, pruning, staleness.

The trials here are a small stand-in function of this file (``stub_trial``), NOT flora's offline trial:
these tests check what the controller does with outcomes (failure, pruning, several seeds, several
objectives), which the real trial cannot be made to produce on demand. End-to-end behaviour with the
real trial is covered by test_sweep_resume.py, test_sweep_postgres.py and test_sweep_bundled.py.
"""

from __future__ import annotations

import math
import shutil
import time

import pytest

pytest.importorskip("optuna")
pytest.importorskip("mlflow")

import optuna  # noqa: E402
from mlflow import MlflowClient  # noqa: E402
from optuna.trial import TrialState  # noqa: E402

from orchestration.executors import InlineExecutor  # noqa: E402
from sweeps.controller import SweepController  # noqa: E402
from sweeps.report import hypervolume_history  # noqa: E402
from sweeps.resume import BEAT, OWNER, Owner, is_stale, make_storage  # noqa: E402
from sweeps.spec import parse_spec  # noqa: E402

FAILED_ONCE: set[tuple] = set()


def stub_trial(config: dict, sink=None) -> dict:
    """Stand-in for flora.trial: deterministic metrics from (rank, budget, seed); per-round logs with
    step = labels used. ``adapter.targets == "0,1"`` fails on its first call (to exercise retries)."""
    from flora.config import trial_config

    cfg = trial_config(config)
    key = (cfg.adapter.rank, cfg.query.budget, cfg.seed, cfg.adapter.targets)
    if cfg.adapter.targets == "0,1" and key not in FAILED_ONCE:
        FAILED_ONCE.add(key)
        raise RuntimeError("stub: transient failure")
    target = 0.9 - 0.01 * cfg.adapter.rank + 0.001 * cfg.query.budget + 0.01 * cfg.seed
    retention = 0.5 + 0.01 * cfg.adapter.rank
    used = 0
    for n in [cfg.query.budget // cfg.query.rounds] * cfg.query.rounds:
        used += n
        if sink is not None:
            sink.log({"reward/train_acc": target * used / cfg.query.budget, "pref/labels_used": used}, step=used)
    metrics = {"pref_acc/original": 0.8, "pref_acc/target": target, "epic/original": 0.1, "epic/target": 0.2,
               "epic/style": 0.3, "retention": retention}
    return {"metrics": metrics, "psi0": {"metrics": {"pref_acc/target": 0.5}}, "trainable_params": 10 * cfg.adapter.rank,
            "labels_used": used, "wall_s": 0.0, "rounds": [], "alpha_dial": []}


@pytest.fixture
def stores(tmp_path, mlflow_template, monkeypatch):
    monkeypatch.chdir(tmp_path)
    shutil.copy(mlflow_template, tmp_path / "mlflow.db")
    return f"sqlite:///{tmp_path}/optuna.db", f"sqlite:///{tmp_path}/mlflow.db"


def _run(spec: dict, stores, **kw):
    storage, tracking = stores
    sweep = parse_spec(spec)
    ctl = SweepController(sweep, storage, tracking, InlineExecutor(run=stub_trial), progress=False, **kw)
    result = ctl.run()
    return sweep, result, optuna.load_study(study_name=sweep.name, storage=make_storage(storage)), MlflowClient(tracking)


def _children(client: MlflowClient, result):
    return client.search_runs([result.experiment_id], f"tags.`mlflow.parentRunId` = '{result.parent_run_id}'")


SO = {"metric": {"name": "pref_acc/target", "goal": "maximize"}}


def test_failed_trial_is_retried_with_identical_params_in_a_new_run(stores):
    spec = {"name": "retry", **SO, "method": "grid", "max_retries": 1,
            "parameters": {"adapter.rank": {"values": [2, 4]}, "adapter.targets": {"values": ["hidden", "0,1"]}}}
    _, result, study, client = _run(spec, stores)
    states = [t.state for t in study.trials]
    assert states.count(TrialState.COMPLETE) == 4 and states.count(TrialState.FAIL) == 2
    for failed in (t for t in study.trials if t.state == TrialState.FAIL):
        retry = [t for t in study.trials if t.user_attrs.get("retry_of") == failed.number]
        assert len(retry) == 1 and retry[0].params == failed.params and retry[0].state == TrialState.COMPLETE
        assert retry[0].user_attrs["retry_count"] == 1
        runs = {r.info.run_id: r for r in _children(client, result)}
        assert runs[failed.user_attrs["mlflow_run_id"]].info.status == "FAILED"
        new = runs[retry[0].user_attrs["mlflow_run_id"]]
        assert new.info.status == "FINISHED" and new.data.tags["retry_of"] == str(failed.number)
        assert "transient failure" in runs[failed.user_attrs["mlflow_run_id"]].data.tags["flora.error"]


def test_objective_is_the_mean_over_seeds(stores):
    spec = {"name": "seeds", **SO, "method": "grid", "seeds": [0, 2], "parameters": {"adapter.rank": {"values": [4]}}}
    _, result, study, client = _run(spec, stores)
    (t,) = study.trials
    assert t.value == pytest.approx(0.9 - 0.04 + 0.1 + 0.01 * (0 + 2) / 2)
    (run,) = _children(client, result)
    assert run.data.params["seed"] == "0,2" and run.data.tags["seed"] == "0,2"
    assert run.data.metrics["final/pref_acc/target/std"] == pytest.approx(0.01)
    steps = [m.step for m in client.get_metric_history(run.info.run_id, "reward/train_acc")]
    assert steps == [20, 40, 60, 80, 100], "one mean point per round, step = labels used"


def test_multi_objective_marks_the_pareto_set_and_logs_hypervolume(stores):
    spec = {"name": "mo", "method": "grid", "metrics": [{"name": "pref_acc/target", "goal": "maximize"},
                                                        {"name": "retention", "goal": "maximize"}],
            "parameters": {"adapter.rank": {"values": [2, 8, 16]}, "query.budget": {"values": [50, 100]}}}
    _, result, study, client = _run(spec, stores)
    pareto = {t.number for t in study.best_trials}
    assert pareto == {t.number for t in study.trials if t.params["query.budget"] == 100}
    for run in _children(client, result):
        assert run.data.tags["flora.pareto"] == str(int(run.data.tags["optuna.trial_number"]) in pareto).lower()
    hv = client.get_metric_history(result.parent_run_id, "sweep/hypervolume")
    assert [m.step for m in hv] == list(range(1, 7))
    assert all(a.value <= b.value for a, b in zip(hv, hv[1:]))
    assert {r["number"] for r in result.best} == pareto
    assert study.metric_names == ["pref_acc/target", "retention"]


def test_pruned_trials_end_killed_and_still_count(stores):
    spec = {"name": "prune", **SO, "method": "grid",
            "early_terminate": {"type": "median", "n_startup_trials": 1, "metric": "reward/train_acc"},
            "parameters": {"adapter.rank": {"values": [1, 2, 4, 8, 16, 32, 64, 128]}}}
    _, result, study, client = _run(spec, stores)
    pruned = [t for t in study.trials if t.state == TrialState.PRUNED]
    assert pruned, "a worse-than-median trial must be pruned"
    assert len(study.trials) == 8 and all(t.state in (TrialState.COMPLETE, TrialState.PRUNED) for t in study.trials)
    runs = {r.data.tags["optuna.trial_number"]: r for r in _children(client, result)}
    for t in pruned:
        assert runs[str(t.number)].info.status == "KILLED" and runs[str(t.number)].data.tags["flora.state"] == "PRUNED"
        assert t.intermediate_values


def test_live_trials_of_another_controller_are_not_stale(tmp_path):
    study = optuna.create_study(storage=make_storage(f"sqlite:///{tmp_path}/s.db"))
    me, now = Owner(), time.time()
    other_host = {"host": "elsewhere", "pid": 1, "start": None, "token": "x"}
    dead_here = {"host": me.host, "pid": 2 ** 22 + 7, "start": None, "token": "y"}  # above pid_max: never alive
    cases = [(other_host, now - 5, False), (other_host, now - 500, True), (dead_here, now, True),
             (me.attr(), now - 500, False)]
    for owner, beat, _ in cases:
        t = study.ask()
        t.set_user_attr(OWNER, owner)
        t.set_user_attr(BEAT, beat)
    for t, (_, _, stale) in zip(study.get_trials(), cases):
        assert is_stale(t, me, stale_s=120) is stale


def test_hypervolume_history_2d():
    hv = hypervolume_history([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]], ["maximize", "maximize"])
    assert hv[0] == pytest.approx(1.01 * 0.01)  # ref = worst - 1 % of the span
    assert hv[-1] == pytest.approx(1.01 * 1.01)
    assert math.isclose(hv[1], 1.01 * 0.01 * 2 - 0.01 * 0.01)


def test_identical_computations_are_reused_not_rerun(stores):
    """A full fine-tune ignores adapter.rank: of the grid's two finetune points only one runs."""
    calls: list[dict] = []

    def counting(config, sink=None):
        calls.append(config)
        return stub_trial(config, sink)

    storage, tracking = stores
    sweep = parse_spec({"name": "reuse", **SO, "method": "grid",
                        "parameters": {"method": {"values": ["flora", "finetune"]}, "adapter.rank": {"values": [2, 4]}}})
    result = SweepController(sweep, storage, tracking, InlineExecutor(run=counting), progress=False).run()
    study = optuna.load_study(study_name="reuse", storage=make_storage(storage))
    assert len(calls) == 3 and result.reused == 1 and result.complete == 4
    (reused,) = [t for t in study.trials if "flora.reused_from" in t.user_attrs]
    source = study.trials[reused.user_attrs["flora.reused_from"]]
    assert reused.params["method"] == source.params["method"] == "finetune" and reused.values == source.values
    run = MlflowClient(tracking).get_run(reused.user_attrs["mlflow_run_id"])
    assert run.data.tags["flora.reused_from"] == str(source.number) and "final/pref_acc/target" in run.data.metrics


def test_status_and_pareto_commands(stores, capsys):
    from sweeps.cli import main

    spec = {"name": "cmds", "method": "grid", "metrics": [{"name": "pref_acc/target", "goal": "maximize"},
                                                          {"name": "retention", "goal": "maximize"}],
            "parameters": {"adapter.rank": {"values": [2, 16]}}}
    _, _, study, _ = _run(spec, stores)
    storage = stores[0]
    capsys.readouterr()
    assert main(["sweep", "status", "cmds", "--storage", storage]) == 0
    out = capsys.readouterr().out
    assert "2 COMPLETE" in out and "Pareto set" in out and "pref_acc/target (maximize)" in out
    assert main(["sweep", "pareto", "cmds", "--csv", "--storage", storage]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].startswith("number,pref_acc/target,retention,params.adapter.rank")
    assert len(lines) == 1 + len(study.best_trials)
    assert main(["sweep", "status", "nope", "--storage", storage]) == 2
    assert "studies there: ['cmds']" in capsys.readouterr().err


class TwoSlots:
    """Executor stand-in with two slots: trials finish only when polled, oldest first (as on Ray)."""

    def __init__(self, run):
        self.run, self.pending = run, []

    def submit(self, request, on_progress=None):
        self.pending.append(request)

    def free_slots(self):
        return 2 - len(self.pending)

    def poll(self, timeout):
        from orchestration.executors import TrialOutcome

        if not self.pending or timeout == 0:
            return []
        req = self.pending.pop(0)
        return [TrialOutcome(req.key, True, self.run(req.config))]

    def shutdown(self):
        pass


def test_identical_computation_in_flight_is_waited_for_not_run_twice(stores):
    calls: list[dict] = []

    def counting(config, sink=None):
        calls.append(config)
        return stub_trial(config, sink)

    storage, tracking = stores
    sweep = parse_spec({"name": "twins", **SO, "method": "grid",
                        "parameters": {"method": {"value": "finetune"}, "adapter.rank": {"values": [2, 4, 8]}}})
    result = SweepController(sweep, storage, tracking, TwoSlots(counting), progress=False, poll_s=0.01).run()
    assert len(calls) == 1 and result.reused == 2 and result.complete == 3


def test_a_trial_asked_past_run_cap_by_a_race_is_withdrawn(stores, monkeypatch):
    """Another controller asks at the same moment as this one for the last slot: the later trial number
    gives way (FAIL, flora.withdrawn, no MLflow run), and the sweep ends when the other's trial completes."""
    import threading

    storage, _ = stores
    real_ask, calls = optuna.Study.ask, []

    def racing_ask(self, fixed_distributions=None):
        calls.append(1)
        if len(calls) == 2:  # "the other controller" takes the last slot just before us
            other = optuna.load_study(study_name=self.study_name, storage=make_storage(storage))
            rival = real_ask(other, fixed_distributions)
            rival.set_user_attr(OWNER, {"host": "elsewhere", "pid": 1, "start": None, "token": "rival"})
            rival.set_user_attr(BEAT, time.time())
            threading.Timer(1.0, lambda: other.tell(rival, 0.5)).start()
        return real_ask(self, fixed_distributions)

    monkeypatch.setattr(optuna.Study, "ask", racing_ask)
    spec = {"name": "race", **SO, "method": "random", "run_cap": 2, "parameters": {"adapter.rank": {"values": [2, 4]}}}
    _, result, study, client = _run(spec, stores, poll_s=0.05)
    states = {t.number: t.state for t in study.trials}
    assert states == {0: TrialState.COMPLETE, 1: TrialState.COMPLETE, 2: TrialState.FAIL}
    assert study.trials[2].user_attrs["flora.withdrawn"] is True and "mlflow_run_id" not in study.trials[2].user_attrs
    assert [r.data.tags["optuna.trial_number"] for r in _children(client, result)] == ["0"]


def test_an_undefined_objective_says_why():
    """A chance-normalised objective is NaN when ψ0 is at chance: the FAIL reason names ψ0's score and the fix."""
    from sweeps.controller import _undefined_why

    why = _undefined_why("retention", [{"psi0": {"metrics": {"pref_acc/original": 0.424}}}])
    assert "0.424" in why and "psi0.queries" in why and "bank.steps" in why
    assert "pref_acc/target" in _undefined_why("style_gain", [{"psi0": {"metrics": {"pref_acc/target": 0.5}}}])
    assert _undefined_why("pref_acc/target", [{}]) == ""


def test_a_trials_build_progress_is_shown_never_logged(stores, monkeypatch):
    """A trial's bank/ψ0 builds report on the metric channel (orchestration.executors.work_reporter): the
    controller shows them on its bar and keeps them out of MLflow and the pruner."""
    from flora.progress import work
    from orchestration.executors import work_reporter

    def building_trial(config: dict, sink=None) -> dict:
        with work(work_reporter(sink, every_s=0.0), "collect walker-walk", 3000, unit="step") as meter:
            for _ in range(3):
                meter.update(1000)
        return stub_trial(config, sink)

    shown = []
    original = SweepController._show_work
    monkeypatch.setattr(SweepController, "_show_work",
                        lambda self, number, w: (shown.append((number, dict(w))), original(self, number, w))[-1])
    storage, tracking = stores
    spec = {"name": "builds", **SO, "method": "grid", "parameters": {"adapter.rank": {"values": [4]}},
            "early_terminate": {"type": "hyperband", "min_iter": 20, "metric": "reward/train_acc", "goal": "maximize"}}
    sweep = parse_spec(spec)
    result = SweepController(sweep, storage, tracking, InlineExecutor(run=building_trial), progress=False).run()
    client = MlflowClient(tracking)
    (run,) = _children(client, result)
    assert not [k for k in run.data.metrics if k.startswith("work/")]
    assert "reward/train_acc" in run.data.metrics
    assert [w["collect walker-walk"] for _, w in shown] == [(0, 3000), (1000, 3000), (2000, 3000), (3000, 3000)]
    (t,) = optuna.load_study(study_name=sweep.name, storage=make_storage(storage)).trials
    assert min(t.intermediate_values) == 20, "the pruner heard the rounds, not the build"


def test_the_parent_run_carries_the_sweeps_settings_and_summary(stores):
    spec = {"name": "parent", **SO, "method": "grid", "seeds": [0, 2],
            "parameters": {"adapter.rank": {"values": [4, 8]}, "query.budget": {"value": 100}}}
    _, result, study, client = _run(spec, stores)
    parent = client.get_run(result.parent_run_id).data
    assert parent.params["space.adapter.rank"] == "{4, 8}" and parent.params["space.query.budget"] == "100"
    assert parent.params["sweep.method"] == "grid" and parent.params["sweep.seeds"] == "0,2"
    assert parent.metrics["sweep/trials_complete"] == 2 and parent.metrics["sweep/trials_fail"] == 0
    assert parent.metrics["best/pref_acc/target"] == pytest.approx(study.best_value)
    assert parent.metrics["best_trial/retention"] == pytest.approx(0.5 + 0.01 * 4)  # rank 4 wins (stub_trial)
    assert parent.metrics["sweep/run_cap"] == 2
