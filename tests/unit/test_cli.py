"""`flora adapt` input errors: exit 2, the key named, nothing cached or written."""

import subprocess
import sys

import pytest


def _flora(*args, cwd, env_extra=None):
    import os

    env = {**os.environ, **(env_extra or {})}
    return subprocess.run([sys.executable, "-m", "flora_cli", *args], capture_output=True, text=True, cwd=cwd, env=env)


@pytest.mark.parametrize("args,key", [
    (["--rank", "0"], "adapter.rank"),
    (["--rank", "300"], "adapter.rank"),
    (["--alpha", "-1"], "adapter.alpha"),
    (["--budget", "0"], "query.budget"),
    (["--method", "nope"], "method"),
    (["--env", "hopper"], "env.name"),
    (["--set", "query.selctor=entropy"], "query.selctor"),
])
def test_bad_adapt_input_exits_2_and_caches_nothing(tmp_path, args, key):
    cache = tmp_path / "cache"
    out = tmp_path / "out.json"
    p = _flora("adapt", *args, "--json", str(out), cwd=tmp_path, env_extra={"FLORA_CACHE": str(cache)})
    assert p.returncode == 2, p.stderr
    assert key in p.stderr
    assert "Traceback" not in p.stderr
    assert not cache.exists() and not out.exists()


def test_help_is_fast_and_lists_commands(tmp_path):
    p = _flora("--help", cwd=tmp_path)
    assert p.returncode == 0
    for cmd in ("adapt", "bank", "env", "pretrain", "reward", "demo", "config"):
        assert cmd in p.stdout


def test_config_keys_explains_every_key_and_refuses_an_unknown_one(tmp_path):
    p = _flora("config", "keys", "adapter", cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    assert "adapter.rank" in p.stdout and "LoRA rank" in p.stdout and "query.budget" not in p.stdout
    p = _flora("config", "keys", "--sweep", "early_terminate", cwd=tmp_path)
    assert p.returncode == 0 and "early_terminate.n_startup_trials" in p.stdout
    p = _flora("config", "keys", "adapterr", cwd=tmp_path)
    assert p.returncode == 2 and "adapterr" in p.stderr and len(p.stderr.strip().splitlines()) == 1
