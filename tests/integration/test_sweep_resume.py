"""Crash-safe resume with the real offline trial (docs/reference-notes.md, 'Resume routine').

* SIGKILL the controller process mid-sweep, rerun the same command: exactly ``run_cap`` COMPLETE
  trials, one FINISHED child run per COMPLETE trial number, the killed trial's run KILLED and the trial
  re-run with identical params.
* A stale RUNNING trial is failed and re-enqueued once with identical params, without spending a retry.
* A changed spec is refused (exit 2, the message says --force) unless --force.

Trials are flora's real offline trial at tiny sizes; bank and ψ0 are cached in one FLORA_CACHE per module.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

optuna = pytest.importorskip("optuna")
pytest.importorskip("mlflow")

from mlflow import MlflowClient  # noqa: E402
from optuna.trial import TrialState  # noqa: E402

from sweeps.cli import main  # noqa: E402
from sweeps.resume import OWNER, make_storage, open_study  # noqa: E402
from sweeps.space import distributions  # noqa: E402
from sweeps.spec import load_spec  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
TINY = {"bank": {"steps": 3000}, "psi0": {"queries": 50}, "query": {"budget": 20, "rounds": 2},
        "eval": {"pairs": 100, "epic_transitions": 100}}


@pytest.fixture
def env(tmp_path, cache, mlflow_template, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("FLORA_CACHE", str(cache))
    shutil.copy(mlflow_template, tmp_path / "mlflow.db")
    return tmp_path


def _spec(tmp: Path, name: str, ranks: list[int], **extra) -> Path:
    data = {"name": name, "method": "grid", "metric": {"name": "pref_acc/target", "goal": "maximize"},
            "parameters": {"adapter.rank": {"values": ranks}}, "base": TINY, "max_retries": 1}
    data.update(extra)
    path = tmp / f"{name}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def _args(tmp: Path, spec: Path) -> list[str]:
    return ["sweep", "run", str(spec), "--inline", "--storage", f"sqlite:///{tmp}/optuna.db",
            "--tracking-uri", f"sqlite:///{tmp}/mlflow.db"]


def _study(tmp: Path, name: str):
    return optuna.load_study(study_name=name, storage=make_storage(f"sqlite:///{tmp}/optuna.db"))


def _children(tmp: Path, name: str):
    client = MlflowClient(f"sqlite:///{tmp}/mlflow.db")
    exp = client.get_experiment_by_name(f"flora/walker-walk/{name}")
    return client, client.search_runs([exp.experiment_id], "tags.`flora.kind` = 'trial'")


def test_sigkill_then_rerun_finishes_with_run_cap_complete(env):
    spec = _spec(env, "killed", [2, 4, 8])
    cmd = [sys.executable, "-m", "flora_cli", *_args(env, spec)]
    proc = subprocess.Popen(cmd, cwd=env, env={**os.environ, "PYTHONPATH": str(ROOT)},
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 300
    victim = None
    while time.monotonic() < deadline and proc.poll() is None and victim is None:
        time.sleep(0.2)
        if not (env / "optuna.db").exists():
            continue
        try:
            trials = _study(env, "killed").get_trials(deepcopy=False)
        except (KeyError, Exception):  # noqa: BLE001 - the study may not exist yet
            continue
        done = [t for t in trials if t.state == TrialState.COMPLETE]
        running = [t for t in trials if t.state == TrialState.RUNNING and "mlflow_run_id" in t.user_attrs]
        if done and running:
            victim = running[0]
    assert victim is not None, f"never saw a COMPLETE and a RUNNING trial; stderr: {proc.stderr.read()[-2000:]!r}"
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert _study(env, "killed").trials[victim.number].state == TrialState.RUNNING

    rerun = subprocess.run(cmd, cwd=env, env={**os.environ, "PYTHONPATH": str(ROOT)}, capture_output=True, text=True,
                           timeout=600)
    assert rerun.returncode == 0, rerun.stderr[-3000:]
    assert "mlflow ui --backend-store-uri sqlite:///" in rerun.stdout

    study = _study(env, "killed")
    complete = [t for t in study.trials if t.state == TrialState.COMPLETE]
    assert len(complete) == 3
    assert sorted(t.params["adapter.rank"] for t in complete) == [2, 4, 8]
    killed = study.trials[victim.number]
    assert killed.state == TrialState.FAIL
    (retry,) = [t for t in study.trials if t.user_attrs.get("retry_of") == victim.number]
    assert retry.params == killed.params and retry.state == TrialState.COMPLETE

    client, runs = _children(env, "killed")
    finished = [r for r in runs if r.info.status == "FINISHED"]
    numbers = [r.data.tags["optuna.trial_number"] for r in finished]
    assert len(numbers) == len(set(numbers)) == 3, "one FINISHED child run per COMPLETE trial"
    assert {int(n) for n in numbers} == {t.number for t in complete}
    by_id = {r.info.run_id: r for r in runs}
    assert by_id[victim.user_attrs["mlflow_run_id"]].info.status == "KILLED"
    assert by_id[retry.user_attrs["mlflow_run_id"]].data.tags["retry_of"] == str(victim.number)
    assert not [r for r in runs if r.info.status == "RUNNING"]
    parent = client.get_run(study.user_attrs["mlflow.parent_run_id"])
    assert parent.info.status == "FINISHED" and parent.data.tags["flora.kind"] == "sweep"


def test_stale_running_trial_is_failed_and_reenqueued_with_identical_params(env):
    spec = _spec(env, "stale", [2, 4], method="random", run_cap=2)
    sweep = load_spec(spec)
    study = open_study(sweep, make_storage(f"sqlite:///{env}/optuna.db"))
    lost = study.ask(distributions(list(sweep.dims)))  # a trial whose controller died on this host
    lost.set_user_attr(OWNER, {"host": os.uname().nodename, "pid": 2 ** 22 + 11, "start": None, "token": "gone"})
    assert main(_args(env, spec)) == 0

    study = _study(env, "stale")
    assert study.trials[lost.number].state == TrialState.FAIL
    retries = [t for t in study.trials if t.user_attrs.get("retry_of") == lost.number]
    assert len(retries) == 1 and retries[0].params == lost.params
    assert retries[0].user_attrs["retry_count"] == 0, "a lost controller is not a failure of the trial"
    assert retries[0].user_attrs["flora.interrupts"] == 1
    assert sum(t.state == TrialState.COMPLETE for t in study.trials) == 2


def test_changed_spec_is_refused_without_force(env, capsys):
    spec = _spec(env, "changed", [2, 4])
    assert main(_args(env, spec)) == 0
    capsys.readouterr()
    assert main(_args(env, spec)) == 0, "rerunning a finished sweep is a no-op"
    assert len(_study(env, "changed").trials) == 2

    spec = _spec(env, "changed", [2, 4], run_cap=3, method="random",
                 base={**TINY, "query": {"budget": 24, "rounds": 2}})  # the same name, another base config
    assert main(_args(env, spec)) == 2
    err = capsys.readouterr().err
    assert "--force" in err and "changed" in err
    assert len(_study(env, "changed").trials) == 2, "a refused run creates no trial"

    assert main(_args(env, spec) + ["--force"]) == 0
    study = _study(env, "changed")
    assert sum(t.state == TrialState.COMPLETE for t in study.trials) == 3  # the old trials count towards run_cap
    assert study.user_attrs["flora.spec_sha"] == load_spec(spec).sha

    # Optuna itself forbids new categorical choices within a study: --force says so, exit 2, nothing asked.
    spec = _spec(env, "changed", [2, 4, 8], run_cap=4, method="random", base={**TINY, "query": {"budget": 24, "rounds": 2}})
    assert main(_args(env, spec) + ["--force"]) == 2
    assert "parameters.adapter.rank" in capsys.readouterr().err
    assert len(_study(env, "changed").trials) == 3
