"""Bradley-Terry maths and the three training schemes, on tiny seeded ensembles."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import nn

from flora.config import RewardConfig, SchemeConfig
from flora.errors import ConfigError
from flora.rewards.adapters import FullAdapter, LoRAAdapter
from flora.rewards.bradley_terry import accuracy, bt_loss, pair_logits, soft_targets
from flora.rewards.nets import RewardEnsemble
from flora.rewards.schemes import SCHEMES, FitContext, make_scheme
from flora.rewards.schemes.base import BatchStream
from flora.rewards.schemes.surf import crop_mask, draw_crops, gather_crops, pseudo_labels
from flora.types import PairBatch, Preferences, SegmentBatch

OBS, ACT = 4, 2


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


def segments(rng: np.random.Generator, b: int, length: int, gt: float = 0.0) -> SegmentBatch:
    return SegmentBatch(rng.standard_normal((b, length, OBS)).astype(np.float32),
                        rng.uniform(-1, 1, (b, length, ACT)).astype(np.float32),
                        np.full((b, length), gt, np.float32), np.full((b, length), gt, np.float32),
                        np.zeros(b, np.int64), np.zeros(b, np.int64))


def linear_prefs(seed: int, b: int = 40, length: int = 10) -> Preferences:
    """Labels from a linear per-step reward on obs[0]: separable for an MLP."""
    rng = np.random.default_rng(seed)
    pairs = PairBatch(segments(rng, b, length), segments(rng, b, length))
    y = pairs.second.obs[..., 0].sum(1) > pairs.first.obs[..., 0].sum(1)
    return Preferences(pairs, y.astype(np.float32))


def context(adapter=None, **cfg) -> FitContext:
    ens = RewardEnsemble(OBS + ACT, members=2, hidden=32, layers=2, seed=0)
    adapter = adapter or FullAdapter()
    adapter.attach(ens)
    params = adapter.trainable_parameters()
    rcfg = RewardConfig(**{"lr": 3e-3, "batch_pairs": 16, "epochs": 20, "early_stop_acc": 0.0, **cfg})
    return FitContext(ens, torch.optim.Adam(params, lr=rcfg.lr), params, rcfg)


# ------------------------------------------------------------------------------------------ Bradley-Terry

def test_bt_loss_equals_cross_entropy_for_hard_labels():
    logits = torch.randn(3, 8, 2)
    y = torch.tensor([0, 1, 1, 0, 1, 0, 0, 1.0])
    want = torch.stack([nn.functional.cross_entropy(logits[m], y.long()) for m in range(3)])
    torch.testing.assert_close(bt_loss(logits, y), want)


def test_soft_targets_ties_and_margin():
    assert soft_targets(torch.tensor([0.0, 1.0, 0.5]), 0.1).tolist() == pytest.approx([0.1, 0.9, 0.5])
    logits = torch.tensor([[[1.0, 3.0]]])
    ls = torch.log_softmax(logits, -1)[0, 0]
    assert bt_loss(logits, torch.tensor([0.5])).item() == pytest.approx(float(-(ls[0] + ls[1]) / 2))


def test_accuracy_ignores_ties_and_is_per_member():
    logits = torch.tensor([[[0.0, 1.0], [1.0, 0.0], [0.0, 1.0]], [[1.0, 0.0], [1.0, 0.0], [0.0, 0.0]]])
    y = torch.tensor([1.0, 0.0, 0.5])
    assert accuracy(logits, y).tolist() == [1.0, 0.5]


def test_pair_logits_shared_per_member_and_masked():
    ens = RewardEnsemble(OBS + ACT, members=2, hidden=8, layers=1, seed=0)
    f, s = torch.randn(5, 7, 6), torch.randn(5, 7, 6)
    with torch.no_grad():
        out = pair_logits(ens, f, s)
        assert out.shape == (2, 5, 2)
        torch.testing.assert_close(out[..., 0], ens(f).sum(-1))
        torch.testing.assert_close(out[..., 1], ens(s).sum(-1))
        per = pair_logits(ens, f.expand(2, -1, -1, -1), s.expand(2, -1, -1, -1))
        torch.testing.assert_close(per, out)
        mask = torch.zeros(5, 7)
        mask[:, :4] = 1
        torch.testing.assert_close(pair_logits(ens, f, s, mask), pair_logits(ens, f[:, :4], s[:, :4]))


# ------------------------------------------------------------------------------------------ supervised

def test_supervised_training_raises_accuracy():
    data = linear_prefs(0)
    ctx = context()
    with torch.no_grad():
        halves = (torch.from_numpy(h.inputs()) for h in (data.pairs.first, data.pairs.second))
        before = accuracy(pair_logits(ctx.ensemble, *halves), torch.from_numpy(data.label)).mean().item()
    m = make_scheme("supervised").fit(ctx, data, None, np.random.default_rng(0))
    assert m["reward/steps"] == 20 * math.ceil(40 / 16) and m["reward/epochs"] == 20
    assert m["reward/train_acc"] > max(before, 0.9)


def test_supervised_early_stop_and_at_least_one_step():
    data = linear_prefs(1)
    m = make_scheme("supervised").fit(context(early_stop_acc=0.01), data, None, np.random.default_rng(0))
    assert m["reward/epochs"] == 1 and m["reward/steps"] == math.ceil(40 / 16)
    one = linear_prefs(2, b=1)
    m = make_scheme("supervised").fit(context(early_stop_acc=0.01, epochs=1), one, None, np.random.default_rng(0))
    assert m["reward/steps"] == 1


def test_members_get_their_own_permutations():
    stream = BatchStream(10, 3, 4, np.random.default_rng(0))
    batches = [stream.next() for _ in range(3)]
    assert [b.shape for b in batches] == [(3, 4), (3, 4), (3, 2)]  # short last batch, same for every member
    full = np.concatenate(batches, axis=1)
    assert all(sorted(row) == list(range(10)) for row in full)
    assert not np.array_equal(full[0], full[1])
    assert stream.next().shape == (3, 4)  # reshuffled after exhaustion


# ------------------------------------------------------------------------------------------ SURF

def test_surf_crops_lie_in_range():
    rng = np.random.default_rng(0)
    length, s1, s2 = draw_crops(rng, (3, 4000), stored=60, segment=50, crop=5)
    assert length.min() == 45 and length.max() == 55
    for s in (s1, s2):
        assert s.min() == 0 and np.all(s + length <= 60)
        assert np.any(s + length == 60)  # the last valid start is reachable (fixes §9.7's off-by-one)
    assert not np.array_equal(s1, s2)
    x = torch.arange(2 * 60, dtype=torch.float32).reshape(2, 60, 1)
    idx, start = torch.tensor([[1, 0]]), torch.tensor([[3, 10]])
    win = gather_crops(x, idx, start, 55)
    assert win.shape == (1, 2, 55, 1) and win[0, 0, 0, 0] == 63 and win[0, 1, 0, 0] == 10
    mask = crop_mask(torch.tensor([[45, 55]]), 55)
    assert mask.sum(-1).tolist() == [[45.0, 55.0]]


def test_surf_pseudo_label_mask():
    logits = torch.tensor([[[0.0, 10.0], [3.0, 0.0], [0.0, 0.1]]])
    label, keep = pseudo_labels(logits, tau=0.95)
    assert label.tolist() == [[1.0, 0.0, 1.0]] and keep.tolist() == [[1.0, 1.0, 0.0]]
    _, keep = pseudo_labels(logits, tau=0.5)
    assert keep.tolist() == [[1.0, 1.0, 1.0]]


def surf_data(seed: int, n: int = 12, nu: int = 30, stored: int = 14) -> tuple[Preferences, PairBatch]:
    labelled = linear_prefs(seed, b=n, length=stored)
    rng = np.random.default_rng(seed + 100)
    return labelled, PairBatch(segments(rng, nu, stored, gt=np.nan), segments(rng, nu, stored, gt=np.nan))


def test_surf_fit_runs_reference_iterations_and_never_reads_ground_truth():
    labelled, unlabelled = surf_data(0)
    cfg = SchemeConfig(surf_crop=2, surf_tau=0.6, surf_mu=2.0)
    m = make_scheme("surf", cfg).fit(context(epochs=5, batch_pairs=8), labelled, unlabelled, np.random.default_rng(0))
    assert m["reward/steps"] == math.ceil(5 * 12 / 8)
    assert 0.0 <= m["surf/pseudo_frac"] <= 1.0 and all(np.isfinite(v) for v in m.values())  # NaN gt fields unused
    # Changing the unlabelled pairs' ground-truth fields changes nothing.
    other = PairBatch(*(SegmentBatch(h.obs, h.act, np.ones_like(h.original), -np.ones_like(h.style), h.episode, h.start)
                        for h in (unlabelled.first, unlabelled.second)))
    states = []
    for pool in (unlabelled, other):
        ctx = context(epochs=5, batch_pairs=8)
        make_scheme("surf", cfg).fit(ctx, labelled, pool, np.random.default_rng(0))
        states.append(ctx.ensemble.psi0_state_dict())
    assert all(torch.equal(states[0][k], states[1][k]) for k in states[0])


def test_surf_threshold_controls_pseudo_fraction_and_lora_works():
    labelled, unlabelled = surf_data(1)
    low = make_scheme("surf", SchemeConfig(surf_crop=2, surf_tau=0.5)).fit(
        context(epochs=2, batch_pairs=8), labelled, unlabelled, np.random.default_rng(0))
    assert low["surf/pseudo_frac"] == 1.0
    ctx = context(LoRAAdapter(rank=2, alpha=2, seed=0), epochs=2, batch_pairs=8)
    m = make_scheme("surf", SchemeConfig(surf_crop=2, surf_tau=1.0)).fit(ctx, labelled, None, np.random.default_rng(0))
    assert m["surf/pseudo_frac"] == 0.0 and m["reward/steps"] == 3
    with pytest.raises(ValueError, match="segment"):
        make_scheme("surf", SchemeConfig(surf_crop=5)).fit(ctx, labelled, None, np.random.default_rng(0))


def test_surf_chunked_pseudo_loss_matches_one_pass(monkeypatch):
    """The unlabelled loss is back-propagated in chunks; the accumulated gradient must be the one-pass gradient."""
    import flora.rewards.schemes.surf as surf

    labelled, unlabelled = surf_data(2)
    cfg = SchemeConfig(surf_crop=2, surf_tau=0.5, surf_mu=3.0)
    states, metrics = [], []
    for chunk in (10_000, 7):  # 24 unlabelled pairs per batch: one pass vs four chunks (7, 7, 7, 3)
        monkeypatch.setattr(surf, "pairs_per_chunk", lambda length, c=chunk: c)
        ctx = context(epochs=3, batch_pairs=8)
        metrics.append(make_scheme("surf", cfg).fit(ctx, labelled, unlabelled, np.random.default_rng(0)))
        states.append(ctx.ensemble.psi0_state_dict())
    assert metrics[0]["surf/pseudo_frac"] == metrics[1]["surf/pseudo_frac"] == 1.0
    assert metrics[0]["surf/pseudo_loss"] == pytest.approx(metrics[1]["surf/pseudo_loss"], rel=1e-5)
    for k in states[0]:
        torch.testing.assert_close(states[0][k], states[1][k], atol=1e-6, rtol=0)


# ------------------------------------------------------------------------------------------ cotrain + registry

def test_cotrain_requires_d_orig_and_trains_on_both():
    with pytest.raises(ConfigError, match="D_orig"):
        make_scheme("cotrain", SchemeConfig())
    style, d_orig = linear_prefs(3), linear_prefs(4, b=25, length=6)
    m = make_scheme("cotrain", SchemeConfig(cotrain_weight=0.5), d_orig=d_orig).fit(
        context(epochs=3), style, None, np.random.default_rng(0))
    assert m["reward/steps"] == 3 * math.ceil(40 / 16)
    assert np.isfinite(m["cotrain/orig_loss"]) and 0 <= m["cotrain/orig_acc"] <= 1


def test_scheme_registry():
    assert set(SCHEMES) == {"supervised", "surf", "cotrain"}
    with pytest.raises(ConfigError, match="scheme.kind"):
        make_scheme("pebble")
    with pytest.raises(ConfigError, match="unresolved"):
        make_scheme("")
