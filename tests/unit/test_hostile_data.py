"""Hostile files below the CLI: cache entries, checkpoints, D_orig, and the trial-level ψ0 checks.

A bad file is a one-line DataError naming it, and nothing derived from it is cached.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

import hostile_files as hf
from flora import cache
from flora.errors import ConfigError, DataError


class WorkStarted(AssertionError):
    pass


def _trip(*args, **kwargs):
    raise WorkStarted("work started before the input was refused")


def _one_line(exc: pytest.ExceptionInfo) -> str:
    text = str(exc.value)
    assert "\n" not in text
    return text


# -- cache entries: checksummed on write, verified on every hit ------------------------------------

def _entry(flora_cache):
    return cache.cached_file("banks", "k1", ".npz", lambda p: hf.write_bank(p))


def test_cache_entry_carries_sums_and_a_hit_does_not_rebuild(flora_cache):
    path = _entry(flora_cache)
    assert (path.parent / cache.SUMS).read_text().split() == [cache.file_sha256(path), path.name]
    assert cache.cached_file("banks", "k1", ".npz", _trip) == path


def test_two_callers_missing_one_entry_build_it_once(flora_cache):
    """The replicates of a sweep's first trial need one bank at the same moment: one builds, the other waits."""
    import threading
    import time

    builds, got = [], []

    def build(tmp):
        builds.append(threading.get_ident())
        time.sleep(0.3)  # long enough that the second caller arrives while the first builds
        (tmp / "x.txt").write_text("x")

    threads = [threading.Thread(target=lambda: got.append(cache.cached_dir("banks", "shared", build)))
               for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(builds) == 1 and len(got) == 2 and got[0] == got[1] and (got[0] / "x.txt").read_text() == "x"
    assert [p.name for p in (flora_cache / "banks").iterdir()] == ["shared"]


@pytest.mark.parametrize("damage", ["truncate", "flip", "plant", "drop-sums", "garble-sums"])
def test_damaged_cache_entry_is_named_and_not_rebuilt(flora_cache, damage):
    path = _entry(flora_cache)
    if damage == "truncate":
        path.write_bytes(path.read_bytes()[:100])
    elif damage == "flip":
        data = bytearray(path.read_bytes())
        data[len(data) // 2] ^= 1
        path.write_bytes(bytes(data))
    elif damage == "plant":
        (path.parent / "d_orig.npz").write_bytes(b"planted")
    elif damage == "drop-sums":  # an entry of the old layout
        (path.parent / cache.SUMS).unlink()
    else:
        (path.parent / cache.SUMS).write_text("not a sum\n")
    with pytest.raises(DataError) as err:
        cache.cached_file("banks", "k1", ".npz", _trip)
    msg = _one_line(err)
    assert str(path.parent) in msg and "delete" in msg


def test_cached_json_checks_values_before_writing_and_after_reading(flora_cache):
    from flora.bounds import check_metrics

    with pytest.raises(DataError, match="pref_acc/original"):
        cache.cached_json("psi0-eval", "k2", lambda: {"pref_acc/original": float("inf")}, check_metrics)
    assert not any((flora_cache / "psi0-eval").iterdir())  # never cached
    value = cache.cached_json("psi0-eval", "k3", lambda: {"a": 0.5, "b": float("nan")}, check_metrics)
    assert value["a"] == 0.5 and np.isnan(value["b"])  # NaN is the evaluation's "undefined", kept
    path = flora_cache / "psi0-eval" / "k3" / "k3.json"
    path.write_text(json.dumps({"a": "0.9"}))
    cache.write_sums(path.parent)  # even with matching sums, a value that is not a number is refused
    with pytest.raises(DataError, match=r"k3\.json.*'a'"):
        cache.cached_json("psi0-eval", "k3", _trip, check_metrics)
    path.write_text("{trunc")
    cache.write_sums(path.parent)
    with pytest.raises(DataError, match=r"k3\.json.*unreadable"):
        cache.cached_json("psi0-eval", "k3", _trip, check_metrics)


def test_cache_root_that_is_a_file_is_named(tmp_path, monkeypatch):
    (tmp_path / "c").write_text("")
    monkeypatch.setenv("FLORA_CACHE", str(tmp_path / "c"))
    with pytest.raises(DataError, match="FLORA_CACHE"):
        cache.cached_file("banks", "k", ".npz", _trip)


# -- checkpoints and D_orig ---------------------------------------------------------------------------

def test_a_diverged_psi0_is_never_saved(tmp_path):
    import torch

    from flora.rewards.checkpoint import save_ensemble
    from flora.rewards.nets import RewardEnsemble

    ens = RewardEnsemble(30, 2, 8, 2)
    with torch.no_grad():
        next(iter(ens.psi0_parameters().values())).fill_(float("nan"))
    with pytest.raises(DataError, match="not finite"):
        save_ensemble(tmp_path / "p", ens, env="walker-walk", obs_dim=24, act_dim=6)
    assert not (tmp_path / "p" / "manifest.json").exists()


@pytest.mark.parametrize("label", [2.0, float("nan"), -0.5])
def test_d_orig_labels_must_be_probabilities(tmp_path, label):
    from flora.rewards.checkpoint import load_preferences

    arrays = hf.d_orig_arrays()
    arrays["label"][3] = label
    np.savez(tmp_path / "d.npz", **arrays)
    with pytest.raises(DataError, match=r"d\.npz.*labels"):
        load_preferences(tmp_path / "d.npz")


def _walker_reward(**kw):
    from flora.config import RewardConfig

    return RewardConfig(**kw)


def test_learner_checks_the_loaded_psi0_against_the_config(tmp_path):
    from flora.config import AdapterConfig, SchemeConfig
    from flora.rewards.learner import build_learner_from_spec
    from flora.roles import LearnerSpec

    psi0 = hf.save_psi0(tmp_path / "p", "walker-walk", hidden=64)
    spec = LearnerSpec(str(psi0), 30, "lora", "supervised", _walker_reward(hidden=128), AdapterConfig(rank=4),
                       SchemeConfig(), 50, seed=0)
    with pytest.raises(DataError, match="reward.hidden 64.*says 128"):
        build_learner_from_spec(spec)


def test_learner_verifies_a_checkpoints_own_d_orig(tmp_path):
    from flora.config import AdapterConfig, SchemeConfig
    from flora.rewards.checkpoint import load_preferences, save_ensemble, save_preferences
    from flora.rewards.learner import build_learner_from_spec
    from flora.rewards.nets import RewardEnsemble
    from flora.roles import LearnerSpec

    np.savez(tmp_path / "a.npz", **hf.d_orig_arrays())
    other = hf.d_orig_arrays()
    other["label"] = 1.0 - other["label"]  # valid, but not the D_orig ψ0 was saved with
    np.savez(tmp_path / "b.npz", **other)
    d = save_ensemble(tmp_path / "p", RewardEnsemble(30, 3, 256, 3), env="walker-walk", obs_dim=24, act_dim=6,
                      d_orig=load_preferences(tmp_path / "a.npz"))
    save_preferences(d / "d_orig.npz", load_preferences(tmp_path / "b.npz"))
    spec = LearnerSpec(str(d), 30, "lora", "cotrain", _walker_reward(), AdapterConfig(rank=4), SchemeConfig(), 50,
                       seed=0, d_orig_path=str(d / "d_orig.npz"))
    with pytest.raises(DataError, match=r"d_orig\.npz.*sha256"):
        build_learner_from_spec(spec)


# -- trials refuse a foreign ψ0 before any work ---------------------------------------------------------

def test_offline_trial_refuses_a_foreign_psi0_before_building_anything(tmp_path, flora_cache):
    from flora.config import trial_config
    from flora.trial import run_offline_trial

    bank = hf.write_bank(tmp_path / "bank.npz")
    psi0 = hf.save_psi0(tmp_path / "p", "walker-walk", hidden=64)
    cfg = trial_config({"bank": {"path": str(bank)}, "psi0": {"path": str(psi0)}})
    with pytest.raises(ConfigError, match="reward.hidden.*hidden 64.*is 256"):
        run_offline_trial(cfg)
    assert not flora_cache.exists() or not any(flora_cache.rglob("*"))


def test_online_trial_refuses_a_foreign_psi0_before_building_anything(tmp_path, flora_cache, monkeypatch):
    from flora.config import trial_config
    from flora.online.trial import run_online_trial

    monkeypatch.setattr("flora.online.trial.SAC", _trip)
    psi0 = hf.save_psi0(tmp_path / "p", "button-press")
    cfg = trial_config({"mode": "online", "env": {"name": "drawer-close"}, "psi0": {"path": str(psi0)}})
    with pytest.raises(ConfigError, match="psi0.path.*'button-press'.*'drawer-close'"):
        run_online_trial(cfg)
    assert not flora_cache.exists() or not any(flora_cache.rglob("*"))


def test_bundled_psi0_still_matches_its_own_task(tmp_path):
    from flora.config import trial_config
    from flora.rewards.identity import check_psi0, psi0_identity

    ident = psi0_identity("authors/walker")[1]  # its .pt files record no task or layout: the table does
    assert (ident.env, ident.obs_dim, ident.act_dim, ident.hidden) == ("walker-walk", 24, 6, 256)

    assert check_psi0(trial_config({"psi0": {"path": "authors/walker"}})).name == "authors-walker"
    assert check_psi0(trial_config(**{"env.name": "walker", "psi0.path": "authors/walker", "mode": "online"}))


def test_a_failed_json_write_leaves_no_temp_file(tmp_path):
    from flora.files import write_json

    target = tmp_path / "r.json"
    (target / "x").mkdir(parents=True)  # a non-empty directory cannot be replaced by a file
    with pytest.raises(OSError):
        write_json(target, {"a": 1})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.json"]
