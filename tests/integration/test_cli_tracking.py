"""`flora adapt` and `flora train` with --tracking-uri: one top-level MLflow run per command, ended FINISHED only
with everything in it (the params the trial reads, its metrics, the adapted reward as ``reward/seed0``), FAILED or
KILLED otherwise; a bad tracking URI is a one-line exit 2 before anything is built."""

from __future__ import annotations

import copy
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import TINY_ONLINE

pytest.importorskip("mlflow")

ROOT = Path(__file__).resolve().parents[2]
# the smallest offline trial the unit tests run (tests/conftest.py TINY_TRIAL), as flags; a full fine-tune, so
# the LoRA shape is a field the trial does not read
TINY_ADAPT = ["--env", "walker-walk", "--method", "finetune", "--budget", "20", "--set", "bank.steps=3000",
              "--set", "psi0.queries=60", "--set", "query.rounds=2", "--set", "eval.pairs=200",
              "--set", "eval.epic_transitions=200", "--set", "eval.epic_action_samples=4"]


def _env(cache: Path, **extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "MLFLOW_TRACKING_URI"}
    # the checkout's code, as in this process, whatever the install's finder maps
    path = os.pathsep.join(x for x in (str(ROOT), env.get("PYTHONPATH", "")) if x)
    return {**env, "FLORA_CACHE": str(cache), "OMP_NUM_THREADS": "1", "PYTHONPATH": path, **extra}


def _flora(*args: str, cwd: Path, env: dict[str, str]) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "flora_cli", *args], capture_output=True, text=True, cwd=cwd,
                          env=env, timeout=300)


def _store(tmp: Path, template: Path) -> str:
    db = tmp / "mlflow.db"
    shutil.copy(template, db)  # an already migrated store: a fresh one costs seconds of alembic
    return f"sqlite:///{db}"


def _runs(uri: str, experiment: str):
    import mlflow

    previous = os.environ.get("MLFLOW_TRACKING_URI")  # set_tracking_uri also sets (and None unsets) the variable
    mlflow.set_tracking_uri(uri)
    try:
        return mlflow.search_runs(experiment_names=[experiment])
    finally:
        mlflow.set_tracking_uri(previous)


def _errors(stderr: str) -> list[str]:
    """stderr less MLflow's own INFO logging (schema messages of a new store)."""
    return [ln for ln in stderr.strip().splitlines() if ln.strip() and " INFO " not in ln]


@pytest.fixture(scope="module")
def adapted(tmp_path_factory, mlflow_template):
    """One tracked `flora adapt` with a local --save-reward and --json copy of the same trial."""
    tmp = tmp_path_factory.mktemp("adapt-tracking")
    uri = _store(tmp, mlflow_template)
    p = _flora("adapt", *TINY_ADAPT, "--tracking-uri", uri, "--save-reward", str(tmp / "local"),
               "--json", str(tmp / "result.json"), cwd=tmp, env=_env(tmp / "cache"))
    assert p.returncode == 0, p.stderr[-3000:]
    return {"tmp": tmp, "uri": uri, "stdout": p.stdout, "result": json.loads((tmp / "result.json").read_text())}


def test_adapt_logs_one_finished_run_with_what_the_trial_reads(adapted):
    from flora.config import flatten, to_dict, trial_config

    runs = _runs(adapted["uri"], "flora/walker-walk/adapt")
    assert len(runs) == 1
    run = runs.iloc[0]
    assert run["status"] == "FINISHED"
    assert run["tags.flora.kind"] == "adapt" and run["tags.method"] == "finetune"
    assert len(run["tags.mlflow.source.git.commit"]) == 40  # provenance: this checkout's commit
    assert "tags.mlflow.parentRunId" not in runs.columns  # a top-level run, not a sweep trial

    params = {c[len("params."):]: v for c, v in run.items() if c.startswith("params.") and v is not None}
    cfg = trial_config(adapted["result"]["config"])
    read = {k for k in flatten(to_dict(cfg)) if k not in cfg.unread_fields()}
    assert set(params) == read
    assert not [k for k in params if k.startswith(("agent.", "online.", "adapter.rank", "adapter.alpha"))]
    assert params["query.budget"] == "20" and params["seed"] == "0" and params["method"] == "finetune"

    m = adapted["result"]["metrics"]
    assert run["metrics.final/retention"] == pytest.approx(m["retention"])
    assert run["metrics.final/pref_acc/target"] == pytest.approx(m["pref_acc/target"])
    assert run["metrics.psi0/pref_acc/original"] == pytest.approx(adapted["result"]["psi0"]["metrics"]["pref_acc/original"])
    assert run["metrics.adapter/trainable_params"] == adapted["result"]["trainable_params"]
    assert not np.isnan(run["metrics.reward/loss"])  # a per-round metric, as a sweep trial logs them

    from mlflow import MlflowClient

    client = MlflowClient(adapted["uri"])
    rid = run["run_id"]
    assert {a.path for a in client.list_artifacts(rid, "results")} == {"results/seed0.json"}
    assert {a.path for a in client.list_artifacts(rid, "reward/seed0")} >= {"reward/seed0/manifest.json"}
    assert f"runs:/{rid}/reward/seed0" in adapted["stdout"]


def test_the_runs_uri_scores_like_the_local_copy(adapted, monkeypatch, capsys):
    from flora_cli.main import main

    tmp = adapted["tmp"]
    rid = _runs(adapted["uri"], "flora/walker-walk/adapt").iloc[0]["run_id"]
    rows = np.random.default_rng(0).normal(size=(64, 24 + 6)).astype(np.float32)  # walker: obs 24 || action 6
    np.save(tmp / "rows.npy", rows)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", adapted["uri"])
    monkeypatch.setenv("FLORA_CACHE", str(tmp / "score-cache"))
    assert main(["reward", "score", "--psi0", f"runs:/{rid}/reward/seed0", "--input", str(tmp / "rows.npy"),
                 "--out", str(tmp / "remote.npy")]) == 0
    assert main(["reward", "score", "--psi0", str(tmp / "local"), "--input", str(tmp / "rows.npy"),
                 "--out", str(tmp / "local.npy")]) == 0
    remote, local = np.load(tmp / "remote.npy"), np.load(tmp / "local.npy")
    assert remote.shape == (64,) and np.array_equal(remote, local)


@pytest.mark.parametrize("kind", ["scheme", "sqlite-under-a-file", "env"])
def test_a_bad_tracking_uri_is_one_line_exit_2_and_builds_nothing(tmp_path, kind):
    (tmp_path / "afile").write_text("x")
    uri = {"scheme": "bogus://nowhere", "sqlite-under-a-file": f"sqlite:///{tmp_path}/afile/mlflow.db",
           "env": "bogus://from-env"}[kind]
    cache = tmp_path / "cache"
    if kind == "env":  # the default comes from $MLFLOW_TRACKING_URI, and the message says so
        p = _flora("adapt", *TINY_ADAPT, cwd=tmp_path, env=_env(cache, MLFLOW_TRACKING_URI=uri))
        source = "$MLFLOW_TRACKING_URI"
    else:
        p = _flora("adapt", *TINY_ADAPT, "--tracking-uri", uri, cwd=tmp_path, env=_env(cache))
        source = "--tracking-uri"
    assert p.returncode == 2, p.stderr[-3000:]
    lines = _errors(p.stderr)
    assert len(lines) == 1 and source in lines[0] and uri in lines[0], p.stderr
    assert "Traceback" not in p.stderr and not cache.exists()


def test_an_interrupted_adapt_ends_its_run_killed(tmp_path, mlflow_template):
    from mlflow import MlflowClient

    uri = _store(tmp_path, mlflow_template)
    proc = subprocess.Popen([sys.executable, "-m", "flora_cli", "adapt", *TINY_ADAPT, "--tracking-uri", uri],
                            cwd=tmp_path, env=_env(tmp_path / "cache"), stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    client = MlflowClient(uri)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not client.search_runs(_ids(client)):
            assert proc.poll() is None, proc.stderr.read()
            time.sleep(0.2)
        proc.send_signal(signal.SIGTERM)  # mid-trial: the bank is still being collected
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    (run,) = client.search_runs(_ids(client))
    assert run.info.status == "KILLED"


def _ids(client) -> list[str]:
    return [e.experiment_id for e in client.search_experiments()]


@pytest.mark.e2e
def test_train_logs_one_finished_run_with_its_reward(tmp_path, mlflow_template):
    import yaml

    cfg = copy.deepcopy(TINY_ONLINE)
    cfg["online"]["steps"] = 600  # as the unit test of `flora train`: two evaluations, one feedback round
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(cfg))
    uri = _store(tmp_path, mlflow_template)
    p = _flora("train", str(tmp_path / "c.yaml"), "--out", str(tmp_path / "run"), "--tracking-uri", uri,
               "--experiment", "mine", cwd=tmp_path, env=_env(tmp_path / "cache"))
    assert p.returncode == 0, p.stderr[-3000:]
    runs = _runs(uri, "mine")
    assert len(runs) == 1
    run = runs.iloc[0]
    assert run["status"] == "FINISHED" and run["tags.flora.kind"] == "train" and run["tags.method"] == "flora"
    params = {c[len("params."):] for c, v in run.items() if c.startswith("params.") and v is not None}
    assert "online.steps" in params and "agent.hidden" in params and "adapter.rank" in params
    assert not [k for k in params if k.startswith(("scheme.surf.", "scheme.cotrain."))]
    result = json.loads((tmp_path / "run" / "result.json").read_text())
    assert run["metrics.final/eval/original_return"] == pytest.approx(result["metrics"]["eval/original_return"])

    from mlflow import MlflowClient

    client = MlflowClient(uri)
    history = client.get_metric_history(run["run_id"], "eval/original_return")
    assert [h.step for h in history] == [500, 600]  # per evaluation, x = env step, as in metrics.jsonl
    assert {a.path for a in client.list_artifacts(run["run_id"], "reward/seed0")} >= {"reward/seed0/manifest.json"}
