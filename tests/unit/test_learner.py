"""RewardLearner: what trains, merge bookkeeping, numpy-only API, state shipping, determinism."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from flora.config import AdapterConfig, RewardConfig, SchemeConfig, trial_config
from flora.rewards.adapters import FullAdapter, LoRAAdapter
from flora.rewards.bradley_terry import pair_logits
from flora.rewards.learner import RewardLearner, build_learner, build_learner_from_spec, learner_from_trial
from flora.rewards.nets import RewardEnsemble
from flora.rewards.schemes import SupervisedScheme
from flora.types import PairBatch, Preferences, SegmentBatch
from synthetic import random_segments

OBS, ACT = 4, 2
RCFG = RewardConfig(lr=3e-3, batch_pairs=16, epochs=5, early_stop_acc=0.0)


def psi0(seed: int = 0) -> RewardEnsemble:
    return RewardEnsemble(OBS + ACT, members=3, hidden=32, layers=3, seed=seed)


def segments(rng: np.random.Generator, b: int, length: int, gt: float = 0.0) -> SegmentBatch:
    return random_segments(rng, b, length, OBS, ACT, gt)


def prefs(seed: int, b: int = 30, length: int = 8) -> Preferences:
    rng = np.random.default_rng(seed)
    pairs = PairBatch(segments(rng, b, length), segments(rng, b, length))
    y = pairs.second.obs[..., 1].sum(1) > pairs.first.obs[..., 1].sum(1)
    return Preferences(pairs, y.astype(np.float32))


def lora_learner(seed: int = 0, ensemble: RewardEnsemble | None = None) -> RewardLearner:
    adapter = LoRAAdapter(rank=4, alpha=4, seed=seed)
    return RewardLearner(ensemble or psi0(), adapter, SupervisedScheme(), RCFG, seed=seed)


def test_lora_trains_only_a_and_b():
    learner = lora_learner()
    base = learner.ensemble.psi0_state_dict()
    ab = learner.get_state()
    rows = np.random.default_rng(5).standard_normal((20, 6)).astype(np.float32)
    learner.reward(rows)  # leaves the adapter merged ...
    m = learner.update(prefs(0))  # ... and update must unmerge first
    assert m["reward/labels"] == 30 and m["reward/steps"] == 5 * 2
    after = learner.ensemble.psi0_state_dict()
    assert all(torch.equal(after[k], v) for k, v in base.items())  # ψ0 bitwise unchanged, head and biases too
    new = learner.get_state()
    assert any(not np.array_equal(new[k], ab[k]) for k in ab)
    learner.reward(rows)
    learner.set_scale(1.0)
    assert all(torch.equal(learner.ensemble.psi0_state_dict()[k], v) for k, v in base.items())
    assert learner.trainable_params() == 4 * (6 + 32) + 2 * 4 * (32 + 32)


def test_full_adapter_trains_all_params():
    learner = RewardLearner(psi0(), FullAdapter(), SupervisedScheme(), RCFG, seed=0)
    before = learner.ensemble.psi0_state_dict()
    learner.update(prefs(0))
    after = learner.ensemble.psi0_state_dict()
    assert all(not torch.equal(after[k], v) for k, v in before.items())
    assert learner.trainable_params() == sum(p.numel() for p in learner.ensemble.members[0].parameters())


def test_same_seed_is_bitwise_reproducible():
    runs = []
    for _ in range(2):
        learner = lora_learner(seed=7)
        metrics = [learner.update(prefs(1)), learner.update(prefs(2, b=10))]
        runs.append((learner.get_state(), metrics))
    (s1, m1), (s2, m2) = runs
    assert m1 == m2
    assert s1.keys() == s2.keys() and all(np.array_equal(s1[k], s2[k]) for k in s1)
    other = lora_learner(seed=8)
    other.update(prefs(1))
    assert any(not np.array_equal(other.get_state()[k], s1[k]) for k in s1)


def test_bf16_training_is_reproducible_and_learns():
    states = []
    for _ in range(2):
        adapter = LoRAAdapter(rank=4, alpha=4, seed=0)
        learner = RewardLearner(psi0(), adapter, SupervisedScheme(), RCFG, seed=0, bf16=True)
        m = learner.update(prefs(0))
        states.append(learner.get_state())
    assert all(np.array_equal(states[0][k], states[1][k]) for k in states[0])
    assert np.isfinite(m["reward/loss"]) and m["reward/steps"] == 10


def test_reward_and_member_probs_are_numpy_and_consistent():
    learner = lora_learner()
    learner.update(prefs(0))
    rows = np.random.default_rng(3).standard_normal((50, 6)).astype(np.float32)
    r = learner.reward(rows)
    assert r.shape == (50,) and r.dtype == np.float32
    learner._unmerge()
    with torch.no_grad():
        unmerged = learner.ensemble.mean(torch.from_numpy(rows)).numpy()
    np.testing.assert_allclose(r, unmerged, atol=1e-5)
    pairs = prefs(9, b=7).pairs
    p = learner.member_probs(pairs, chunk=3)
    assert p.shape == (3, 7) and p.dtype == np.float32 and np.all((p >= 0) & (p <= 1))
    learner._unmerge()
    with torch.no_grad():
        logits = pair_logits(learner.ensemble, torch.from_numpy(pairs.first.inputs()),
                             torch.from_numpy(pairs.second.inputs()))
    np.testing.assert_allclose(p, torch.softmax(logits, -1)[..., 1].numpy(), atol=1e-5)


def test_state_ships_between_learners_and_scale_zero_is_psi0():
    src = lora_learner()
    src.update(prefs(0))
    dst = lora_learner(seed=3)
    dst.set_state(src.get_state())
    rows = np.random.default_rng(4).standard_normal((40, 6)).astype(np.float32)
    np.testing.assert_array_equal(dst.reward(rows), src.reward(rows))
    dst.set_scale(0.0)
    np.testing.assert_array_equal(dst.reward(rows), psi0().predict(rows))


def test_empty_update_takes_no_step_and_buffers_accumulate():
    learner = lora_learner()
    empty = prefs(0).pairs.take(np.arange(0))
    m = learner.update(Preferences(empty, np.zeros(0, np.float32)))
    assert m["reward/steps"] == 0 and m["reward/labels"] == 0
    learner.update(prefs(0, b=5), unlabelled=prefs(1, b=4).pairs)
    learner.update(prefs(1, b=6), unlabelled=prefs(2, b=4).pairs)
    assert len(learner.labelled) == 11 and len(learner.unlabelled) == 8
    with pytest.raises(ValueError, match="steps"):
        learner.update(prefs(3, b=2, length=5))


def test_build_learner_copies_psi0_and_wires_the_trial():
    base = psi0()
    before = base.psi0_state_dict()
    learner = build_learner(base, AdapterConfig(kind="lora", rank=2, alpha=2.0), SchemeConfig(kind="supervised"),
                            RCFG, seed=1)
    learner.update(prefs(0))
    assert all(torch.equal(base.psi0_state_dict()[k], v) for k, v in before.items())
    assert not any(isinstance(m, torch.nn.Module) and m.__class__.__name__ == "LoRALinear" for m in base.modules())
    cfg = trial_config(method="finetune", seed=4)
    ft = learner_from_trial(cfg, base)
    assert isinstance(ft.adapter, FullAdapter) and ft.scheme.name == "supervised"
    surf = learner_from_trial(trial_config(method="flora+surf"), base)
    assert isinstance(surf.adapter, LoRAAdapter) and surf.scheme.name == "surf"


def test_build_learner_from_spec(tmp_path):
    from flora.rewards.checkpoint import save_ensemble, save_preferences
    from flora.roles import LearnerSpec

    r = RewardConfig(ensemble=2, hidden=16, layers=2, epochs=2, early_stop_acc=0.0)
    fresh = LearnerSpec("", 6, "full", "supervised", r, AdapterConfig(), SchemeConfig(), 8, seed=3)
    pre = build_learner_from_spec(fresh)
    assert pre.ensemble.num_members == 2 and pre.trainable_params() == 6 * 16 + 16 + 16 * 16 + 16 + 16 + 1
    pre.update(prefs(0))
    d = save_ensemble(tmp_path / "psi0", pre.ensemble, env="toy", obs_dim=OBS, act_dim=ACT)
    save_preferences(d / "d_orig.npz", prefs(1))
    spec = LearnerSpec(str(d), 6, "lora", "cotrain", r, AdapterConfig(rank=2), SchemeConfig(), 8, seed=0,
                       d_orig_path=str(d / "d_orig.npz"))
    learner = build_learner_from_spec(spec)
    assert learner.scheme.name == "cotrain" and "cotrain/orig_loss" in learner.update(prefs(2))


@pytest.mark.parametrize("adapter", ["lora", "full"])
def test_the_exported_reward_scores_exactly_as_the_learner(adapter, tmp_path):
    """reward_state is ψ0 plus the adapter's delta as merge() adds it: saved and loaded, it is the same function."""
    from flora.rewards.checkpoint import load_ensemble, save_ensemble_state

    learner = build_learner(psi0(), AdapterConfig(rank=4, alpha=8.0), SchemeConfig(), RCFG, seed=1,
                            adapter_kind=adapter, scheme_kind="supervised", bf16=False)
    learner.update(prefs(0))
    x = np.random.default_rng(5).standard_normal((64, OBS + ACT)).astype(np.float32)
    state = learner.reward_state()
    save_ensemble_state(tmp_path / "r", state, env="walker-walk", obs_dim=OBS, act_dim=ACT)
    np.testing.assert_array_equal(load_ensemble(tmp_path / "r").predict(x), learner.reward(x))
    assert not np.array_equal(learner.reward(x), psi0().predict(x)), "training changed the reward"
