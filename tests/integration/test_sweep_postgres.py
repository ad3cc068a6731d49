"""Two controllers, one Postgres study: they share the work.

A fresh pair of databases (Optuna, MLflow) is created on 127.0.0.1:5432 for the test and dropped after
(the ``databases`` fixture of conftest.py). Both controllers run ``flora sweep run`` on the same grid spec
at the same time, with the real offline trial at tiny sizes. Afterwards: unique trial numbers, exactly
``run_cap`` COMPLETE trials covering the grid once, no FAIL or WAITING leftovers, one FINISHED child run
per COMPLETE trial (no lost results), one parent run, and both controllers ran trials. Both start on empty
databases, so they also race to create the Optuna and MLflow schemas. Skipped when Postgres is not
reachable. (test_sweep_concurrency.py runs the same on sqlite and Postgres with a stand-in trial.)
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

pytest.importorskip("psycopg2")
optuna = pytest.importorskip("optuna")
pytest.importorskip("mlflow")

from mlflow import MlflowClient  # noqa: E402
from optuna.trial import TrialState  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
TINY = {"bank": {"steps": 3000}, "psi0": {"queries": 50}, "query": {"budget": 20, "rounds": 2},
        "eval": {"pairs": 100, "epic_transitions": 100}}


def test_two_controllers_share_one_study(databases, tmp_path, tmp_path_factory):
    storage, tracking = databases
    ranks = [1, 2, 4, 8, 16, 32]
    spec = tmp_path / "two-controllers.yaml"
    spec.write_text(yaml.safe_dump({
        "name": "two-controllers", "method": "grid", "metric": {"name": "pref_acc/target", "goal": "maximize"},
        "parameters": {"adapter.rank": {"values": ranks}}, "base": TINY, "max_retries": 1}))
    cache = tmp_path_factory.getbasetemp() / "flora-sweep-cache"  # shared with the other sweep test modules
    cache.mkdir(exist_ok=True)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "FLORA_CACHE": str(cache)}
    # Warm the bank/ψ0 cache first so both controllers spend their time on trials, not on one shared build.
    warm = subprocess.run([sys.executable, "-c", "from flora.config import trial_config; from flora.trial import "
                           f"run_offline_trial; run_offline_trial(trial_config({TINY!r}))"],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert warm.returncode == 0, warm.stderr[-2000:]
    cmd = [sys.executable, "-m", "flora_cli", "sweep", "run", str(spec), "--inline", "--storage", storage,
           "--tracking-uri", tracking]
    procs = [subprocess.Popen(cmd, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    outs = [p.communicate(timeout=600) for p in procs]
    for p, (out, err) in zip(procs, outs):
        assert p.returncode == 0, err[-8000:]

    study = optuna.load_study(study_name="two-controllers", storage=storage)
    numbers = [t.number for t in study.trials]
    assert len(numbers) == len(set(numbers)), "no duplicate trial numbers"
    complete = [t for t in study.trials if t.state == TrialState.COMPLETE]
    assert len(complete) == len(ranks), [(t.number, t.state.name, t.user_attrs) for t in study.trials]
    assert sorted(t.params["adapter.rank"] for t in complete) == ranks, "each grid point exactly once"
    assert all(t.value is not None for t in complete)
    owners = {t.user_attrs["flora.owner"]["token"] for t in complete}
    assert len(owners) == 2, "both controllers ran trials"
    leftovers = [(t.number, t.state.name) for t in study.trials if t.state != TrialState.COMPLETE]
    assert not leftovers, "no withdrawn FAIL, WAITING or RUNNING trial is left behind"

    client = MlflowClient(tracking)
    exp = client.get_experiment_by_name("flora/walker-walk/two-controllers")
    runs = client.search_runs([exp.experiment_id], "tags.`flora.kind` = 'trial' and attributes.status = 'FINISHED'")
    assert sorted(int(r.data.tags["optuna.trial_number"]) for r in runs) == sorted(t.number for t in complete)
    assert {r.info.run_id for r in runs} == {t.user_attrs["mlflow_run_id"] for t in complete}
    assert all("final/pref_acc/target" in r.data.metrics for r in runs), "no lost results"
    parents = client.search_runs([exp.experiment_id], "tags.`flora.kind` = 'sweep'")
    assert len(parents) == 1 and parents[0].info.run_id == study.user_attrs["mlflow.parent_run_id"]
