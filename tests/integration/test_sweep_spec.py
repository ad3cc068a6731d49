"""Sweep spec validation: the malformed corpus and the bundled specs.

Every file in ``malformed/`` starts with ``# expect: <key path substring>``. ``flora sweep run`` on it
must exit 2 with one line that names that key, and create nothing: no Optuna database (so no study and
no trial) and no MLflow database (so no run). No trial runs in this module.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from sweeps.cli import main
from sweeps.space import SpecError
from sweeps.smoke import smoke
from sweeps.spec import load_spec, parse_spec

ROOT = Path(__file__).resolve().parents[2]
MALFORMED = sorted((Path(__file__).parent / "malformed").glob("*.yaml"))
BUNDLED = sorted((ROOT / "sweeps").glob("*.yaml"))


def _expect(path: Path) -> str:
    first = path.read_text().splitlines()[0]
    assert first.startswith("# expect: "), f"{path.name}: first line must be '# expect: <key>'"
    return first[len("# expect: "):].strip()


def test_corpus_is_large_enough():
    assert len(MALFORMED) >= 20


@pytest.mark.parametrize("path", MALFORMED, ids=[p.stem for p in MALFORMED])
def test_malformed_spec_exits_2_naming_the_key_and_writes_nothing(path, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the MLflow/Optuna defaults would land here
    monkeypatch.delenv("FLORA_OPTUNA_STORAGE", raising=False)
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    optuna_db, mlflow_db = tmp_path / "optuna.db", tmp_path / "mlflow.db"
    rc = main(["sweep", "run", str(path), "--inline", "--storage", f"sqlite:///{optuna_db}",
               "--tracking-uri", f"sqlite:///{mlflow_db}"])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert _expect(path) in err, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert not optuna_db.exists() and not mlflow_db.exists()
    assert sorted(os.listdir(tmp_path)) == [], "nothing may be written before the spec is valid"


def test_malformed_spec_exit_code_from_a_real_process(tmp_path):
    """The same through a process: exit status 2 and a one-line message on stderr."""
    path = MALFORMED[0]
    proc = subprocess.run([sys.executable, "-m", "sweeps.cli", "sweep", "run", str(path), "--inline",
                           "--storage", f"sqlite:///{tmp_path}/o.db", "--tracking-uri", f"sqlite:///{tmp_path}/m.db"],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert _expect(path) in proc.stderr and proc.stderr.startswith("flora: error:")
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("path", BUNDLED, ids=[p.stem for p in BUNDLED])
def test_bundled_specs_validate_and_shrink(path):
    sweep = load_spec(path)
    tiny = smoke(sweep)
    assert tiny.run_cap == 2 and tiny.name == f"{sweep.name}-smoke" and len(tiny.seeds) == 1
    assert sweep.run_cap >= 2
    # the spec a smoke run logs (its raw form) is the sweep it ran: parsed again it gives the same trials
    again = parse_spec(tiny.raw)
    assert (again.name, again.base, again.dims, again.seeds, again.run_cap, again.cases) == \
        (tiny.name, tiny.base, tiny.dims, tiny.seeds, tiny.run_cap, tiny.cases)


def test_two_vocabularies_map_to_the_same_distributions():
    common = {"name": "x", "metric": {"name": "pref_acc/target", "goal": "maximize"}, "run_cap": 2}
    wandb = parse_spec({**common, "parameters": {
        "adapter.rank": {"values": [2, 8]},
        "adapter.alpha": {"distribution": "log_uniform_values", "min": 1, "max": 64},
        "query.budget": {"distribution": "q_uniform", "min": 25, "max": 200, "q": 25}}})
    optuna_form = parse_spec({**common, "parameters": {"adapter": {
        "rank": {"type": "categorical", "choices": [2, 8]},
        "alpha": {"type": "float", "low": 1.0, "high": 64.0, "log": True}},
        "query": {"parameters": {"budget": {"type": "int", "low": 25, "high": 200, "step": 25}}}}})
    dists = lambda s: {d.name: d.distribution() for d in s.dims}  # noqa: E731
    assert dists(wandb) == dists(optuna_form)


def test_spec_hash_ignores_operational_keys_only():
    spec = {"name": "x", "metric": {"name": "pref_acc/target", "goal": "maximize"}, "run_cap": 2,
            "parameters": {"adapter.rank": {"values": [2, 8]}}}
    a = parse_spec(spec)
    assert parse_spec({**spec, "run_cap": 9, "max_concurrency": 4, "description": "more"}).sha == a.sha
    assert parse_spec({**spec, "parameters": {"adapter.rank": {"values": [2, 16]}}}).sha != a.sha


def test_online_spec_errors_name_their_key(tmp_path, capsys, monkeypatch):
    """Online sweeps validate like offline ones: a wrong online key or a contradicting base.mode is exit 2,
    nothing written."""
    monkeypatch.chdir(tmp_path)
    spec = ROOT / "sweeps" / "online_walker_cpu.yaml"
    for sets, key in ((["--set", "online.stepz=3"], "online.stepz"), (["--set", "mode=offline"], "base.mode"),
                      (["--set", "online.steps=100"], "base.online.steps")):
        rc = main(["sweep", "run", str(spec), "--inline", "--storage", f"sqlite:///{tmp_path}/o.db",
                   "--tracking-uri", f"sqlite:///{tmp_path}/m.db", *sets])
        err = capsys.readouterr().err
        assert rc == 2 and key in err, err
    assert not list(tmp_path.iterdir())


def test_errors_carry_the_key_path():
    with pytest.raises(SpecError) as info:
        parse_spec({"name": "x", "metric": {"name": "pref_acc/target", "goal": "maximize"}, "run_cap": 2,
                    "parameters": {"adapter.rank": {"values": [4, -1]}}})
    assert info.value.key == "parameters.adapter.rank.values[1]"


def test_paper_table_resolves_the_papers_protocol_per_task():
    """sweeps/paper_table.yaml: the budgets, ψ0 labels, schedule and epochs of the FLoRA paper, per task."""
    from flora.config import trial_config
    from sweeps.space import resolve

    s = load_spec(ROOT / "sweeps/paper_table.yaml")
    assert s.run_cap == 5 * 6 * 2 and s.seeds == (0, 1, 2, 3, 4)
    want = {"walker-walk": (50, 100, 500, 10, 20000, 50), "cheetah-run": (20, 50, 500, 10, 20000, 50),
            "quadruped-walk": (50, 100, 500, 10, 20000, 50), "button-press": (200, 400, 20000, 80, 5000, 10),
            "button-press-wall": (200, 400, 20000, 80, 5000, 10), "drawer-close": (200, 400, 5000, 80, 5000, 10)}
    for env, (low, high, psi0, rounds, every, epochs) in want.items():
        got = []
        for level in ("low", "high"):
            c = trial_config(resolve(s.base, list(s.dims), {"method": "flora", "env.name": env, "query.budget": level},
                                     0, s.cases))
            got.append(c.query.budget)
            assert (c.psi0.queries, c.query.rounds, c.online.feedback_every, c.reward.epochs) == (psi0, rounds, every,
                                                                                                epochs), env
            assert c.reward.initial_epochs == 200 and c.online.steps == 1_000_000 and c.agent.preset == "paper"
            suite = "metaworld" if env in ("button-press", "button-press-wall", "drawer-close") else "dm_control"
            assert c.agent.resolved(suite)["batch"] == (512 if suite == "metaworld" else 256)
        assert got == [low, high], env


def test_a_spec_file_without_a_name_is_named_after_the_file(tmp_path):
    """W&B specs need no name; flora's study is then named after the file (and a dict spec still needs one)."""
    from sweeps.spec import load_spec, parse_spec

    path = tmp_path / "rank-study.yaml"
    path.write_text("metric: {name: pref_acc/target, goal: maximize}\nparameters:\n  adapter.rank: {values: [2, 8]}\n"
                    "method: grid\n")
    assert load_spec(path).name == "rank-study"
    with pytest.raises(SpecError, match="name: required key is missing"):
        parse_spec({"metric": {"name": "pref_acc/target", "goal": "maximize"}, "method": "grid",
                    "parameters": {"adapter.rank": {"values": [2, 8]}}})


def test_per_round_metrics_a_pruner_may_name_are_what_trials_log():
    from sweeps.spec import ONLINE_ROUND_METRICS, parse_spec

    spec = {"name": "p", "metric": {"name": "pref_acc/target", "goal": "maximize"}, "run_cap": 2,
            "parameters": {"adapter.rank": {"values": [2, 8]}},
            "early_terminate": {"type": "median", "metric": "reward/train_acc", "goal": "maximize"}}
    assert parse_spec(spec).early_terminate.metric == "reward/train_acc"
    assert "sac/critic_loss" in ONLINE_ROUND_METRICS and "eval/original_return" in ONLINE_ROUND_METRICS


@pytest.mark.parametrize("extra,key,names", [
    ({"program": "train.py"}, "program", "flora adapt"),
    ({"command": ["python"]}, "command", "flora train"),
    ({"project": "p"}, "project", "tracking_uri"),
    ({"entity": "e"}, "entity", "MLFLOW_TRACKING_URI"),
    ({"method": "bayes"}, "method", "method: gp"),
    ({"early_terminate": {"type": "hyperband", "s": 2}}, "early_terminate.s", "min_iter, max_iter and eta"),
    ({"early_terminate": {"type": "hyperband", "strict": True}}, "early_terminate.strict", "eta"),
    ({"metric": {"name": "pref_acc/target", "goal": "maximize", "target": 0.9}}, "metric.target", "run_cap"),
    ({"method": "random", "parameters": {"adapter.rank": {"values": [2, 8], "probabilities": [0.5, 0.5]}}},
     "parameters.adapter.rank.probabilities", "values"),
])
def test_wandb_keys_are_refused_naming_what_to_use_instead(extra, key, names):
    spec = {"name": "w", "metric": {"name": "pref_acc/target", "goal": "maximize"}, "run_cap": 2,
            "parameters": {"adapter.rank": {"values": [2, 8]}}, **extra}
    with pytest.raises(SpecError) as info:
        parse_spec(spec)
    assert info.value.key == key and names in str(info.value) and "unknown key" not in str(info.value)
