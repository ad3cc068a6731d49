"""Hostile and careless inputs to the `flora` CLI: each exits 2 with one stderr line naming the key or file,
no traceback, and nothing written - no cache entry, no output file, no run directory.

Every case must be refused before any work: the expensive steps (bank collection, ψ0 pretraining, the
trial's evaluation, SAC, PEBBLE pretraining, Ray) are replaced by tripwires, so a check that moved after
the work fails here at once instead of running a trial.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

import hostile_files as hf
from flora_cli.main import main


class WorkStarted(AssertionError):
    """Raised by a tripwire: the command got past its checks into real work."""


@pytest.fixture
def tripwires(monkeypatch):
    def trip(*args, **kwargs):
        raise WorkStarted("the command started work before refusing its input")

    monkeypatch.setattr("flora.preferences.bank.collect_bank", trip)
    monkeypatch.setattr("flora.pretrain.pretrain_psi0", trip)
    monkeypatch.setattr("flora.trial.TrialCoordinator.eval_data", trip)
    monkeypatch.setattr("flora.online.trial.SAC", trip)
    monkeypatch.setattr("flora.online.pretrain.pretrain_online", trip)
    monkeypatch.setattr("flora.agents.snapshots.train_snapshots", trip)
    import orchestration.cluster

    monkeypatch.setattr(orchestration.cluster, "run_trial", trip)


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    """Input files shared by the cases (read only): banks, ψ0s, configs."""
    d = tmp_path_factory.mktemp("inputs")
    out = {"good-bank": hf.write_bank(d / "good-bank.npz"), **hf.broken_banks(d)}
    out["button-psi0"] = hf.save_psi0(d / "button-psi0", "button-press")  # 39 + 4 inputs, like drawer-close
    out["walker-64"] = hf.save_psi0(d / "walker-64", "walker-walk", hidden=64)
    out["walker-20-10"] = hf.save_psi0(d / "walker-20-10", "walker-walk", obs_dim=20, act_dim=10)  # 30 inputs
    out["nan-d-orig"] = hf.psi0_with_d_orig(d / "nan-d-orig", first_original=_nan_at(hf.d_orig_arrays()["first_original"]))
    out["nan-weight"] = hf.psi0_with_nan_weight(d / "nan-weight")
    (d / "bad.yaml").write_text("seed: [1, 2\nmethod: flora\n")
    (d / "latin1.yaml").write_bytes("method: flora  # caf\xe9\n".encode("latin-1"))
    (d / "list.yaml").write_text("- seed: 1\n")
    (d / "deep.yaml").write_text("seed: " + "[" * 1_000 + "\n")
    (d / "dup.yaml").write_text("seed: 1\nmethod: flora\nseed: 2\n")
    (d / "online.yaml").write_text("mode: online\n")
    (d / "a-dir.yaml").mkdir()
    (d / "a-file").write_text("not a directory\n")
    for name in ("bad.yaml", "latin1.yaml", "list.yaml", "deep.yaml", "dup.yaml", "online.yaml", "a-dir.yaml", "a-file"):
        out[name.replace(".", "-")] = d / name  # str.format placeholders cannot hold dots
    return out


def _nan_at(a):
    a = a.copy()
    a[0, 0] = float("nan")
    return a


A, T, P, B = ["adapt"], ["train"], ["pretrain"], ["bank", "collect"]
GOOD = ["--bank", "{good-bank}"]
# (argv with {file} placeholders and OUT for the empty output dir, substrings the one stderr line must hold)
CASES = {
    # non-finite floats, negative seeds, sizes past the limits (flora.bounds)
    "alpha-inf": (A + ["--alpha", "inf"], ["adapter.alpha", "finite"]),
    "seed-negative": (A + ["--seed", "-1"], ["seed", ">= 0"]),
    "style-weight-nan": (A + ["--set", "env.style_weight=nan"], ["env.style_weight", "finite"]),
    "lr-inf": (A + ["--set", "reward.lr=inf"], ["reward.lr", "finite"]),
    "lr-yaml-inf": (A + ["--set", "reward.lr=.inf"], ["reward.lr", "finite"]),
    "beta-nan": (A + ["--set", "oracle.beta=nan"], ["oracle.beta", "finite"]),
    "alphas-inf": (A + ["--eval-alphas", "0,1,inf"], ["eval.alphas", "finite"]),
    "lr-huge": (A + ["--set", "reward.lr=1e300"], ["reward.lr", "1e+06"]),
    "budget-1e6": (A + ["--budget", "1000000"], ["query.budget", "100,000", "label"]),
    "hidden-1e6": (A + ["--set", "reward.hidden=1000000"], ["reward.hidden", "4,096", "GB"]),
    "bank-seed-huge": (A + ["--set", "bank.seed=99999999999"], ["bank.seed", "32-bit"]),
    "segment-past-limit": (A + ["--set", "query.segment=5000"], ["query.segment", "1000"]),
    "segment-past-episode": (A + ["--env", "drawer-close", "--set", "query.segment=800"],
                             ["query.segment", "episode length", "500"]),
    "memory-product": (A + ["--budget", "100000", "--set", "query.segment=1000", "--set", "query.large_batch=1000"],
                       ["query.large_batch", "GiB", "this machine"]),
    "nul-in-path": (A + ["--set", 'bank.path="a\\0b"'], ["bank.path", "NUL"]),
    "train-seed-negative": (T + ["--set", "seed=-1", "--out", "OUT/run"], ["seed", ">= 0"]),
    "train-steps-huge": (T + ["--set", "online.steps=1000000000", "--out", "OUT/run"], ["online.steps", "10,000,000"]),
    "pretrain-online-lr": (P + ["--online", "--env", "walker", "--set", "reward.lr=inf", "--out", "OUT/p"], ["reward.lr"]),
    "collect-steps-huge": (B + ["--env", "walker", "--steps", "100000000", "--out", "OUT/b.npz"], ["bank.steps"]),
    "collect-seed-negative": (B + ["--env", "walker", "--steps", "100", "--seed", "-1", "--out", "OUT/b.npz"],
                              ["bank.seed"]),
    # values that are not YAML, and config files that are not YAML mappings in UTF-8
    "set-not-yaml": (A + ["--set", "reward.lr=[1,"], ["reward.lr", "not valid YAML"]),
    "set-python-tag": (A + ["--set", "seed=!!python/object/apply:os.system [touch OUT/pwned]"], ["seed", "YAML"]),
    "set-deep-nesting": (A + ["--set", "seed=" + "[" * 1_000], ["seed", "nested"]),
    "config-bad-yaml": (A + ["--config", "{bad-yaml}"], ["--config", "bad.yaml", "not valid YAML"]),
    "config-not-utf8": (A + ["--config", "{latin1-yaml}"], ["--config", "latin1.yaml", "UTF-8"]),
    "config-deep": (A + ["--config", "{deep-yaml}"], ["--config", "deep.yaml", "nested"]),
    "config-duplicate-key": (A + ["--config", "{dup-yaml}"], ["--config", "seed", "dup.yaml"]),
    "config-list": (A + ["--config", "{list-yaml}"], ["--config", "list.yaml", "mapping"]),
    "config-missing": (A + ["--config", "OUT/none.yaml"], ["--config", "none.yaml", "does not exist"]),
    "config-a-dir": (A + ["--config", "{a-dir-yaml}"], ["--config", "a-dir.yaml"]),
    "train-config-not-utf8": (T + ["{latin1-yaml}", "--out", "OUT/run"], ["CONFIG", "latin1.yaml", "UTF-8"]),
    # output paths, checked before the work
    "json-is-a-dir": (A + GOOD + ["--psi0", "authors/walker", "--json", "OUT"], ["--json", "is a directory"]),
    "json-under-a-file": (A + GOOD + ["--psi0", "authors/walker", "--json", "{a-file}/r.json"], ["--json", "a-file"]),
    "train-out-a-file": (T + ["{online-yaml}", "--out", "{a-file}"], ["--out", "a-file"]),
    "pretrain-out-a-file": (P + GOOD + ["--out", "{a-file}"], ["--out", "a-file"]),
    "collect-out-a-dir": (B + ["--env", "walker", "--steps", "100", "--out", "OUT"], ["--out", "is a directory"]),
    "score-out-a-dir": (["reward", "score", "--psi0", "authors/walker", "--input", "x.npy", "--out", "OUT"],
                        ["--out", "is a directory"]),
    # ψ0 identity: env, input layout, architecture (flora.rewards.identity)
    "psi0-other-task-same-width": (A + ["--env", "drawer-close", "--psi0", "{button-psi0}"],
                                   ["psi0.path", "'button-press'", "'drawer-close'"]),
    "psi0-hidden-64-vs-128": (A + ["--psi0", "{walker-64}", "--set", "reward.hidden=128"],
                              ["reward.hidden", "hidden 64", "is 128"]),
    "psi0-hidden-64-vs-default": (A + ["--psi0", "{walker-64}"], ["reward.hidden", "hidden 64", "is 256"]),
    "psi0-layout": (A + ["--psi0", "{walker-20-10}"], ["psi0.path", "(20, 10)", "(24, 6)"]),
    "psi0-bundled-hidden": (A + ["--psi0", "authors/walker", "--set", "reward.hidden=128"],
                            ["reward.hidden", "authors/walker", "hidden 256", "is 128"]),
    "psi0-bundled-layers": (A + ["--psi0", "authors/walker", "--set", "reward.layers=2"], ["reward.layers"]),
    "psi0-bundled-other-env": (A + ["--env", "cheetah", "--psi0", "authors/walker"], ["psi0.path", "walker-walk"]),
    "psi0-other-task-ray": (A + ["--executor", "ray", "--env", "drawer-close", "--psi0", "{button-psi0}"],
                            ["psi0.path", "'button-press'"]),
    "train-psi0-other-task": (T + ["--set", "env.name=drawer-close", "--set", "psi0.path={button-psi0}", "--out",
                                   "OUT/run"], ["psi0.path", "'button-press'", "'drawer-close'"]),
    # non-finite or absurd data in banks, D_orig and ψ0 weights (flora.bounds)
    "bank-nan-rewards": (A + ["--bank", "{nan-rewards}"], ["nan-rewards.npz", "original", "non-finite"]),
    "bank-inf-obs": (A + ["--bank", "{inf-obs}"], ["inf-obs.npz", "obs", "non-finite"]),
    "bank-nan-style": (A + ["--bank", "{nan-style}"], ["nan-style.npz", "style", "non-finite"]),
    "bank-rewards-x1e30": (A + ["--bank", "{rewards-x1e30}"], ["rewards-x1e30.npz", "original", "1e+30", "10000"]),
    "bank-other-width": (A + ["--bank", "{other-width}"], ["other-width.npz", "(17, 6)", "(24, 6)"]),
    "pretrain-nan-bank": (P + ["--bank", "{nan-rewards}", "--out", "OUT/p"], ["nan-rewards.npz", "non-finite"]),
    "d-orig-nan": (A + GOOD + ["--psi0", "{nan-d-orig}"], ["d_orig.npz", "first_original", "non-finite"]),
    "psi0-nan-weight": (A + GOOD + ["--psi0", "{nan-weight}"], ["ensemble.safetensors", "non-finite"]),
}


def _argv(template: list[str], files: dict[str, Path], out: Path) -> list[str]:
    return [a.replace("OUT", str(out)).format(**{k: str(v) for k, v in files.items()}) for a in template]


@pytest.fixture
def dirs(tmp_path, flora_cache, monkeypatch):
    """(cache, out, cwd): all must stay empty. cwd catches relative defaults such as runs/."""
    out, cwd = tmp_path / "out", tmp_path / "cwd"
    out.mkdir()
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    return flora_cache, out, cwd


def _assert_untouched(cache: Path, out: Path, cwd: Path) -> None:
    assert not cache.exists() or not any(cache.rglob("*")), sorted(cache.rglob("*"))
    assert not any(out.iterdir()), sorted(out.iterdir())
    assert not any(cwd.iterdir()), sorted(cwd.iterdir())


@pytest.mark.parametrize("case", sorted(CASES))
def test_hostile_input_exits_2_with_one_line_and_writes_nothing(case, files, dirs, tripwires, capsys):
    cache, out, cwd = dirs
    template, needles = CASES[case]
    code = main(_argv(template, files, out))
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert code == 2, err
    assert len(lines) == 1 and lines[0].startswith("flora: error: "), err
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    _assert_untouched(cache, out, cwd)


@pytest.mark.parametrize("case", ["config-not-utf8", "set-not-yaml", "psi0-other-task-same-width", "bank-nan-rewards"])
def test_hostile_input_from_a_shell_prints_no_traceback(case, files, tmp_path):
    """The real entry point: Python's own error printing would show a traceback for any uncaught exception."""
    cache, out, cwd = tmp_path / "cache", tmp_path / "out", tmp_path / "cwd"
    out.mkdir()
    cwd.mkdir()
    template, needles = CASES[case]
    p = subprocess.run([sys.executable, "-m", "flora_cli", *_argv(template, files, out)], capture_output=True,
                       text=True, cwd=cwd, env={**os.environ, "FLORA_CACHE": str(cache), "OMP_NUM_THREADS": "1"})
    assert p.returncode == 2, p.stderr
    assert "Traceback" not in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert all(n in p.stderr for n in needles), p.stderr
    _assert_untouched(cache, out, cwd)


def test_every_integer_field_has_a_documented_limit():
    import dataclasses

    from flora.bounds import INT_LIMITS
    from flora.config import TrialConfig

    def ints(cls, prefix=""):
        import typing

        for f in dataclasses.fields(cls):
            tp = typing.get_type_hints(cls)[f.name]
            if dataclasses.is_dataclass(tp):
                yield from ints(tp, f"{prefix}{f.name}.")
            elif tp is int:
                yield f"{prefix}{f.name}"

    fields = set(ints(TrialConfig))
    assert fields - set(INT_LIMITS) == set(), "choose a limit (and say why) for every new integer field"
    assert set(INT_LIMITS) - fields == set(), "a limit names a field that no longer exists"
    assert all(len(why) > 20 for _, why in INT_LIMITS.values())


def test_an_online_human_trial_counts_its_qpos_log_in_the_memory_check():
    """A person's clips are rendered from the qpos of every step (flora.online.human.QposLog): 8 bytes x nq x
    online.steps, 72 MB for a 1M-step walker run, which the memory check must see before the run starts."""
    from flora.bounds import memory_parts
    from flora.config import trial_config

    base = {"mode": "online", "env": {"name": "walker"}, "online": {"steps": 1_000_000}}
    human = trial_config({**base, "oracle": {"kind": "human"}})
    scripted = trial_config(base)
    qpos = [b for k, b, what in memory_parts(human) if "qpos" in what]
    assert qpos == [1_000_000 * 9 * 8]
    assert not [b for k, b, what in memory_parts(scripted) if "qpos" in what]


def test_the_memory_limit_is_the_trial_machines_when_the_driver_is_told(monkeypatch):
    """A driver validating for bigger cluster workers sets FLORA_MEMORY_GIB; a bad value is named."""
    from flora.bounds import check_memory, machine_memory
    from flora.config import trial_config
    from flora.errors import ConfigError

    cfg = trial_config({"env": {"name": "walker"}})
    monkeypatch.setenv("FLORA_MEMORY_GIB", "0.001")
    assert machine_memory() == int(0.001 * 1024**3)
    with pytest.raises(ConfigError, match="GiB of memory"):
        check_memory(cfg)
    monkeypatch.setenv("FLORA_MEMORY_GIB", "4096")
    check_memory(cfg)
    monkeypatch.setenv("FLORA_MEMORY_GIB", "lots")
    with pytest.raises(ConfigError, match="FLORA_MEMORY_GIB"):
        machine_memory()
