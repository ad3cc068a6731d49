"""Every bundled spec (sweeps/*.yaml) runs with ``--smoke --inline``, so no bundled spec rots.

``--smoke`` shrinks a spec to 2 tiny trials of flora's real offline or online trial (online: a few
thousand env steps of SAC + PEBBLE, ψ0 pretrained online where the spec gives none). The
MLflow layout of each smoke run is checked in detail (docs/reference-notes.md, 'MLflow layout').
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

optuna = pytest.importorskip("optuna")
pytest.importorskip("mlflow")

from mlflow import MlflowClient  # noqa: E402
from optuna.trial import TrialState  # noqa: E402

from orchestration.store_layout import HEADLINE_METRICS  # noqa: E402
from flora_cli.main import main as main_flora  # noqa: E402
from sweeps.cli import main  # noqa: E402
from sweeps.resume import make_storage  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
BUNDLED = sorted((ROOT / "sweeps").glob("*.yaml"))


@pytest.mark.parametrize("path", BUNDLED, ids=[p.stem for p in BUNDLED])
def test_bundled_spec_smoke(path, tmp_path, cache, mlflow_template, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("FLORA_CACHE", str(cache))
    spec = yaml.safe_load(path.read_text())
    args = ["sweep", "run", str(path), "--smoke", "--inline", "--storage", f"sqlite:///{tmp_path}/optuna.db",
            "--tracking-uri", f"sqlite:///{tmp_path}/mlflow.db"]
    online = spec.get("mode") == "online"
    shutil.copy(mlflow_template, tmp_path / "mlflow.db")
    assert main(args) == 0, capsys.readouterr().err[-3000:]
    out = capsys.readouterr().out
    assert f"mlflow ui --backend-store-uri sqlite:///{tmp_path}/mlflow.db" in out
    assert f"optuna-dashboard sqlite:///{tmp_path}/optuna.db" in out
    name = f"{spec['name']}-smoke"
    assert f"flora report {name} --out reports/{name} --tracking-uri sqlite:///{tmp_path}/mlflow.db" in out
    study = optuna.load_study(study_name=name, storage=make_storage(f"sqlite:///{tmp_path}/optuna.db"))
    assert [t.state for t in study.trials] == [TrialState.COMPLETE] * 2
    _check_layout(MlflowClient(f"sqlite:///{tmp_path}/mlflow.db"), name, study, spec, online, tmp_path, monkeypatch)
    if "compose" in spec.get("base", {}):  # a composition sweep's report: its own table (and figure)
        from dashboards.report import build_report

        build_report(name, tmp_path / "report", f"sqlite:///{tmp_path}/mlflow.db", f"sqlite:///{tmp_path}/optuna.db")
        md = (tmp_path / "report" / "report.md").read_text()
        assert "## Style composition" in md and "| ψ0" in md, md[:2000]
        for style in spec["base"]["compose"]["styles"].split(","):
            assert f"acc {style}" in md
    if online:  # the report on the online tier: it draws the eval curves from this real sweep
        from dashboards.report import build_report

        rep = build_report(name, tmp_path / "report", f"sqlite:///{tmp_path}/mlflow.db",
                           f"sqlite:///{tmp_path}/optuna.db")
        assert "online" not in rep.skipped, rep.skipped
        assert (tmp_path / "report" / "figures" / "online_returns.png").stat().st_size > 10_000
        md = (tmp_path / "report" / "report.md").read_text()
        assert "figures/online_returns.png" in md and "original return" in md


def _check_layout(client: MlflowClient, name: str, study, spec: dict, online: bool = False, tmp_path=None,
                  monkeypatch=None) -> None:
    from flora.envs import registry

    # experiment flora/<env>/<name>: "multi" when env.name is searched, else the base's task (walker by default)
    base_env = registry.spec(spec.get("base", {}).get("env", {}).get("name", "walker-walk")).name
    env = "multi" if "env.name" in spec["parameters"] else base_env
    exp = client.get_experiment_by_name(f"flora/{env}/{name}")
    assert exp is not None
    (parent,) = client.search_runs([exp.experiment_id], "tags.`flora.kind` = 'sweep'")
    assert parent.info.run_name == f"sweep:{name}" and parent.info.status == "FINISHED"
    tags = parent.data.tags
    assert tags["optuna.study_name"] == name and tags["flora.spec_sha"] == study.user_attrs["flora.spec_sha"]
    assert tags["flora.directions"] == ",".join(d.name.lower() for d in study.directions)
    artifacts = {a.path for a in client.list_artifacts(parent.info.run_id)}
    mo = len(study.directions) > 1
    assert {"sweep.yaml", "pareto.csv" if mo else "best.csv"} <= artifacts
    if mo:
        assert client.get_metric_history(parent.info.run_id, "sweep/hypervolume")
    children = client.search_runs([exp.experiment_id], f"tags.`mlflow.parentRunId` = '{parent.info.run_id}'")
    assert len(children) == 2
    for run in children:
        t = study.trials[int(run.data.tags["optuna.trial_number"])]
        assert run.info.run_id == t.user_attrs["mlflow_run_id"] and run.info.status == "FINISHED"
        # the headline results reach the study too (optuna-dashboard's trial table), equal to the run's finals
        shown = {k: v for k, v in t.user_attrs.items() if k in HEADLINE_METRICS}
        assert shown and all(run.data.metrics[f"final/{k}"] == pytest.approx(v) for k, v in shown.items())
        assert ("eval/original_return" in shown) == online and ("pref_acc/target" in shown) == (not online)
        assert run.info.run_name.startswith(f"t{t.number:04d}-")
        for key in ("method", "adapter", "scheme", "budget", "env", "seed", "flora.pareto", "flora.state"):
            assert key in run.data.tags, key
        assert run.data.tags["flora.state"] == "COMPLETE"
        # provenance: the code (a git checkout here, as on CI), who ran it, the packages that change numbers
        head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True)
        assert run.data.tags["mlflow.source.git.commit"] == head.stdout.strip()
        assert "torch=" in run.data.tags["flora.packages"] and run.data.tags["mlflow.user"]
        for metric in study.metric_names:
            assert run.data.metrics[f"final/{metric}"] == pytest.approx(
                t.values[study.metric_names.index(metric)])
        if online:  # curves at x = env step; feedback rounds at the schedule's steps (SMOKE: 2 of 5 labels)
            assert run.data.params["mode"] == "online" and run.data.params["query.budget"] == "10"
            for key in ("eval/original_return", "eval/style_return"):
                assert [m.step for m in client.get_metric_history(run.info.run_id, key)] == [1000, 2000, 3000]
            history = client.get_metric_history(run.info.run_id, "pref/labels_used")
            assert [(m.step, m.value) for m in history] == [(1000, 5.0), (2000, 10.0)]
            continue
        assert run.data.params["query.budget"] == "20"
        # exactly the params the trial read: the LoRA shape only for LoRA, no SAC or PEBBLE field offline
        assert ("adapter.rank" in run.data.params) == (run.data.tags["adapter"] == "lora")
        assert not [k for k in run.data.params if k.startswith(("agent.", "online.")) or k == "psi0.online_steps"]
        if "flora.reused_from" in run.data.tags:  # its source's finals, not a computation of its own
            continue
        history = client.get_metric_history(run.info.run_id, "pref/labels_used")
        steps = [m.step for m in history]
        assert steps == [int(m.value) for m in history], "step = labels used"
        if "compose.styles" in run.data.params:  # each style adapter's rounds in turn (flora.compose)
            assert steps == sorted(steps) and steps[-1] == run.data.metrics["final/labels_used"] == 40
            _reload_style_adapters(client, run, spec, tmp_path / f"a{t.number}")
        else:
            assert steps == [10, 20]
        if tmp_path is not None:
            _reload_adapted_reward(client, run, tmp_path / f"t{t.number}", monkeypatch)


def _reload_style_adapters(client, run, spec: dict, tmp_path) -> None:
    """A composition trial's adapters are artifacts adapters/seed<k>/<style>, each bound to the sweep's ψ0."""
    from flora.errors import DataError
    from flora.rewards.identity import psi0_digest, resolve_psi0
    from flora.rewards.style_adapters import load_style_adapter

    tmp_path.mkdir(parents=True, exist_ok=True)
    (seed_dir,) = [a.path for a in client.list_artifacts(run.info.run_id, "adapters")]
    local = Path(client.download_artifacts(run.info.run_id, seed_dir, str(tmp_path)))
    digest = psi0_digest(resolve_psi0(spec["base"]["psi0"]["path"]))
    loaded = [load_style_adapter(d, digest) for d in sorted(local.iterdir())]
    styles = spec["base"]["compose"]["styles"].split(",")
    want = ["+".join(styles)] if run.data.params["compose.train"] == "summed" else styles
    assert sorted(a.name for a in loaded) == sorted(want)
    with pytest.raises(DataError, match="trained on ψ0"):
        load_style_adapter(sorted(local.iterdir())[0], "0" * 64)


def _reload_adapted_reward(client, run, tmp_path, monkeypatch) -> None:
    """The trial's adapted reward is an artifact that `flora reward score --psi0 runs:/...` loads and that scores
    the trial's probe as the trial's own model did (probe inputs are stored rounded to 5 decimals)."""
    import json

    import numpy as np

    tmp_path.mkdir(parents=True, exist_ok=True)
    (seed_dir,) = [a.path for a in client.list_artifacts(run.info.run_id, "reward")]
    (result_file,) = [a.path for a in client.list_artifacts(run.info.run_id, "results")]
    result = json.loads(Path(client.download_artifacts(run.info.run_id, result_file, str(tmp_path))).read_text())
    probe = result["probe"]
    rows, out = tmp_path / "rows.npy", tmp_path / "scores.npy"
    np.save(rows, np.asarray(probe["inputs"], np.float32))
    monkeypatch.setenv("MLFLOW_TRACKING_URI", client.tracking_uri)
    assert main_flora(["reward", "score", "--psi0", f"runs:/{run.info.run_id}/{seed_dir}", "--input", str(rows),
                       "--out", str(out)]) == 0
    np.testing.assert_allclose(np.load(out), probe["adapted"], atol=1e-3)
    assert not np.allclose(np.load(out), probe["psi0"], atol=1e-6)
