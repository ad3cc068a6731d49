"""Bradley-Terry maths and the three training schemes, on tiny seeded ensembles."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import nn

from flora.config import CotrainConfig, RewardConfig, SchemeConfig, SurfConfig, trial_config
from flora.errors import ConfigError
from flora.rewards.adapters import FullAdapter, LoRAAdapter
from flora.rewards.bradley_terry import accuracy, bt_loss, pair_logits, soft_targets
from flora.rewards.nets import RewardEnsemble
from flora.rewards.schemes import SCHEMES, FitContext, make_scheme
from flora.rewards.schemes.base import BatchStream
from flora.rewards.schemes.surf import crop_mask, draw_crops, gather_crops, pseudo_labels, surf_iterations
from flora.seeding import make_rng
from flora.types import PairBatch, Preferences, SegmentBatch
from synthetic import random_segments

OBS, ACT = 4, 2


def segments(rng: np.random.Generator, b: int, length: int, gt: float = 0.0) -> SegmentBatch:
    return random_segments(rng, b, length, OBS, ACT, gt)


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
        assert np.any(s + length == 60)  # the last valid start is reachable (no off-by-one)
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
    cfg = SchemeConfig(surf=SurfConfig(crop=2, tau=0.6, mu=2.0, iter_factor=5))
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
    low = make_scheme("surf", SchemeConfig(surf=SurfConfig(crop=2, tau=0.5, iter_factor=2))).fit(
        context(batch_pairs=8), labelled, unlabelled, np.random.default_rng(0))
    assert low["surf/pseudo_frac"] == 1.0
    ctx = context(LoRAAdapter(rank=2, alpha=2, seed=0), batch_pairs=8)
    m = make_scheme("surf", SchemeConfig(surf=SurfConfig(crop=2, tau=1.0, iter_factor=2))).fit(
        ctx, labelled, None, np.random.default_rng(0))
    assert m["surf/pseudo_frac"] == 0.0 and m["reward/steps"] == 3
    with pytest.raises(ValueError, match="segment"):
        make_scheme("surf", SchemeConfig(surf=SurfConfig(crop=5))).fit(ctx, labelled, None, np.random.default_rng(0))


def test_surf_chunked_pseudo_loss_matches_one_pass(monkeypatch):
    """The unlabelled loss is back-propagated in chunks; the accumulated gradient must be the one-pass gradient."""
    import flora.rewards.schemes.surf as surf

    labelled, unlabelled = surf_data(2)
    cfg = SchemeConfig(surf=SurfConfig(crop=2, tau=0.5, mu=3.0, iter_factor=3))
    states, metrics = [], []
    for chunk in (10_000, 7):  # 24 unlabelled pairs per batch: one pass vs four chunks (7, 7, 7, 3)
        monkeypatch.setattr(surf, "pairs_per_chunk", lambda length, c=chunk: c)
        ctx = context(batch_pairs=8)
        metrics.append(make_scheme("surf", cfg).fit(ctx, labelled, unlabelled, np.random.default_rng(0)))
        states.append(ctx.ensemble.psi0_state_dict())
    assert metrics[0]["surf/pseudo_frac"] == metrics[1]["surf/pseudo_frac"] == 1.0
    assert metrics[0]["surf/pseudo_loss"] == pytest.approx(metrics[1]["surf/pseudo_loss"], rel=1e-5)
    for k in states[0]:
        torch.testing.assert_close(states[0][k], states[1][k], atol=1e-6, rtol=0)


def test_surf_budget_is_its_own_and_follows_the_authors_schedule():
    """Iterations per round = ceil(factor * labelled so far / batch) (alinlab/SURF reward_update); reward.epochs,
    which the supervised arms and ψ0 pretraining use, plays no part."""
    walker = SchemeConfig()  # the SURF authors' walker_walk factor, 1000
    offline = [surf_iterations(walker, n, 128) for n in (10, 20, 30, 40, 50)]  # budget 50 in 5 rounds
    assert offline == [79, 157, 235, 313, 391] and sum(offline) == 1175
    assert sum(surf_iterations(walker, 5 * k, 128) for k in range(1, 11)) == 2155  # 10 rounds of 5
    assert surf_iterations(SchemeConfig(surf=SurfConfig(iter_factor=128)), 3, 128) == 3  # exact multiple: no float round-up
    assert surf_iterations(SchemeConfig(surf=SurfConfig(iter_factor=1)), 1, 128) == 1  # at least one
    assert surf_iterations(SchemeConfig(surf=SurfConfig(max_iterations=100)), 50, 128) == 100
    labelled, unlabelled = surf_data(3)
    cfg = SchemeConfig(surf=SurfConfig(crop=2, iter_factor=3))
    for epochs in (1, 50):
        m = make_scheme("surf", cfg).fit(context(epochs=epochs, batch_pairs=8), labelled, unlabelled,
                                         make_rng(0, "surf-fit"))
        assert m["reward/steps"] == m["surf/iterations"] == math.ceil(3 * 12 / 8)


def test_surf_fields_change_neither_the_supervised_nor_the_cotrain_arm():
    """Bitwise: the other arms never read a scheme.surf field."""
    style, d_orig = linear_prefs(5), linear_prefs(6, b=20, length=10)
    changed = SchemeConfig(surf=SurfConfig(iter_factor=7, max_iterations=2, unlabelled_ratio=3, tau=0.6, mu=1.5,
                                           lambda_u=0.25, crop=1))
    for kind in ("supervised", "cotrain"):
        out = []
        for cfg in (SchemeConfig(), changed):
            ctx = context(epochs=4)
            metrics = make_scheme(kind, cfg, d_orig=d_orig).fit(ctx, style, None, make_rng(0, "arm-fit"))
            out.append((metrics, ctx.ensemble.psi0_state_dict()))
        assert out[0][0] == out[1][0], kind
        assert all(torch.equal(out[0][1][k], out[1][1][k]) for k in out[0][1]), kind


def test_surf_fields_do_not_reach_the_psi0_cache(tiny_trial, flora_cache):
    """ψ0 is pretrained with the supervised scheme; its cache key holds reward.*, not scheme.*: a SURF trial with
    other SURF settings finds the same ψ0 as a fine-tune trial."""
    from flora.trial import TrialCoordinator

    tiny_trial["bank"]["policy"] = "noisy"  # no agent snapshots needed: this test is about the key only
    tiny_trial["reward"] = {"hidden": 32, "epochs": 5, "bf16": False}  # a small, quick ψ0
    plain = TrialCoordinator(trial_config(tiny_trial, method="finetune"))
    bank, train, _held = plain.load_bank()
    first = plain.psi0_dir(bank, train)
    surf = TrialCoordinator(trial_config(tiny_trial, method="surf", **{
        "scheme.surf.iter_factor": 3, "scheme.surf.unlabelled_ratio": 2, "scheme.surf.tau": 0.7}))
    assert surf.psi0_dir(bank, train) == first
    assert [p.name for p in (flora_cache / "psi0").iterdir() if not p.name.startswith(".")] == [first.name]


def _trained_state(labelled: Preferences, pool: PairBatch, cfg: SchemeConfig) -> tuple[dict, dict[str, float]]:
    ctx = context(batch_pairs=8)
    metrics = make_scheme("surf", cfg).fit(ctx, labelled, pool, make_rng(0, "surf-fit"))
    return ctx.ensemble.psi0_state_dict(), metrics


def _same(a: dict, b: dict) -> bool:
    return all(torch.equal(a[k], b[k]) for k in a)


def test_surf_pseudo_label_loss_trains_only_on_confident_pairs():
    """The unlabelled pool moves the parameters through the pseudo-label loss (λ > 0 differs from λ = 0 with the
    same draws), and only through pairs the member is confident about: a pool whose halves are identical gives
    p = 0.5 for every pair, so at τ = 0.6 it must leave the result bitwise equal to λ = 0."""
    labelled, distinct = surf_data(4)
    twins = PairBatch(distinct.first, distinct.first)
    base = dict(crop=2, mu=2.0, iter_factor=4)
    off, _ = _trained_state(labelled, distinct, SchemeConfig(surf=SurfConfig(lambda_u=0.0, tau=0.5, **base)))
    on, m = _trained_state(labelled, distinct, SchemeConfig(surf=SurfConfig(lambda_u=1.0, tau=0.5, **base)))
    assert not _same(on, off)  # the pseudo-label loss is back-propagated
    assert m["surf/pseudo_frac"] == 1.0 and m["surf/pseudo_loss"] > 0
    twin_off, _ = _trained_state(labelled, twins, SchemeConfig(surf=SurfConfig(lambda_u=0.0, tau=0.6, **base)))
    twin_on, m = _trained_state(labelled, twins, SchemeConfig(surf=SurfConfig(lambda_u=1.0, tau=0.6, **base)))
    assert _same(twin_on, twin_off)  # unconfident pairs contribute nothing
    assert m["surf/pseudo_frac"] == 0.0 and m["surf/pseudo_loss"] == 0.0


def _row_keys(x: torch.Tensor) -> list[bytes]:
    return [r.numpy().tobytes() for r in x.detach().reshape(-1, x.shape[-1])]


def test_surf_losses_see_random_crops_and_pseudo_labels_see_the_central_steps():
    """Observed at the first Linear of every member: which stored steps each forward reads, and which of them get
    gradient. Steps beyond a crop's length are masked, so their rows get exactly zero gradient; the rows with
    gradient are the crop. Every crop must be a contiguous window of L in [segment - crop, segment + crop]
    steps, L shared by both halves, starts drawn independently over the whole stored segment; the no-gradient
    pseudo-label pass must read exactly the central ``segment`` steps."""
    stored, crop = 14, 2
    segment = stored - 2 * crop
    labelled, pool = surf_data(5, n=6, nu=6, stored=stored)
    where: dict[bytes, tuple[str, int, int, int]] = {}  # row -> (set, pair, half, step)
    for name, pairs in (("labelled", labelled.pairs), ("unlabelled", pool)):
        for half, seg in enumerate((pairs.first, pairs.second)):
            rows = torch.from_numpy(seg.inputs())
            for i in range(len(seg)):
                for t, key in enumerate(_row_keys(rows[i])):
                    where[key] = (name, i, half, t)
    assert len(where) == 2 * 2 * 6 * stored  # every stored row is unique, so a row names its step

    crops: list[dict[tuple[str, int, int], list[int]]] = []  # per forward with grad: (set, pair, half) -> steps
    central_reads: list[set[int]] = []

    def hook(module, inputs, output):
        keys = _row_keys(inputs[0])
        if not output.requires_grad:  # the pseudo-label pass
            central_reads.append({where[k][3] for k in keys})
            return

        def grad_hook(grad: torch.Tensor) -> None:
            seen: dict[tuple[str, int, int], list[int]] = {}
            for k, g in zip(keys, grad.reshape(-1, grad.shape[-1])):
                if torch.any(g != 0):
                    name, i, half, t = where[k]
                    seen.setdefault((name, i, half), []).append(t)
            crops.append(seen)
        output.register_hook(grad_hook)

    ctx = context(batch_pairs=8)
    handles = [member[0].register_forward_hook(hook) for member in ctx.ensemble.members]
    cfg = SchemeConfig(surf=SurfConfig(crop=crop, tau=0.5, mu=1.0, iter_factor=40))  # τ = 0.5 keeps every pair
    m = make_scheme("surf", cfg).fit(ctx, labelled, pool, make_rng(0, "surf-fit"))
    for h in handles:
        h.remove()
    assert m["surf/pseudo_frac"] == 1.0
    assert central_reads and all(r == set(range(crop, crop + segment)) for r in central_reads)

    lengths: dict[str, set[int]] = {"labelled": set(), "unlabelled": set()}
    starts: dict[str, set[int]] = {"labelled": set(), "unlabelled": set()}
    independent = 0
    for seen in crops:
        for (name, i, half), steps in seen.items():
            steps = sorted(set(steps))
            assert steps == list(range(steps[0], steps[0] + len(steps))), steps  # one contiguous window
            assert segment - crop <= len(steps) <= segment + crop and steps[-1] < stored
            other = sorted(set(seen[(name, i, 1 - half)]))
            assert len(other) == len(steps)  # the length is shared by both halves of a pair
            independent += other[0] != steps[0]
            lengths[name].add(len(steps))
            starts[name].add(steps[0])
    for name in ("labelled", "unlabelled"):
        assert lengths[name] == set(range(segment - crop, segment + crop + 1)), name  # lengths vary over the range
        assert min(starts[name]) == 0 and max(starts[name]) == stored - (segment - crop), name
    assert independent > 0  # each half has its own start


# ------------------------------------------------------------------------------------------ cotrain + registry

def test_cotrain_requires_d_orig_and_trains_on_both():
    with pytest.raises(ConfigError, match="D_orig"):
        make_scheme("cotrain", SchemeConfig())
    style, d_orig = linear_prefs(3), linear_prefs(4, b=25, length=6)
    m = make_scheme("cotrain", SchemeConfig(cotrain=CotrainConfig(weight=0.5)), d_orig=d_orig).fit(
        context(epochs=3), style, None, np.random.default_rng(0))
    assert m["reward/steps"] == 3 * math.ceil(40 / 16)
    assert np.isfinite(m["cotrain/orig_loss"]) and 0 <= m["cotrain/orig_acc"] <= 1


def region_prefs(seed: int, b: int, region: float, feature: int, length: int = 10) -> Preferences:
    """Pairs in one region of input space (obs[2] = region at every step), labelled by the summed obs[feature]."""
    rng = make_rng(seed, "region-prefs")
    halves = []
    for _ in range(2):
        seg = segments(rng, b, length)
        seg.obs[..., 2] = region
        halves.append(seg)
    pairs = PairBatch(*halves)
    y = pairs.second.obs[..., feature].sum(1) > pairs.first.obs[..., feature].sum(1)
    return Preferences(pairs, y.astype(np.float32))


def test_cotrain_keeps_the_original_preferences_that_plain_training_forgets():
    """D_orig lives in one region (labels follow obs[1]) and the new style in another (labels follow obs[0]), so
    only a model that trains on D_orig ranks held-out D_orig-like pairs well. Weight 0 must behave like plain
    supervised training on the style set; weight 1 must keep the original ranking."""
    style, d_orig = region_prefs(7, 40, -2.0, 0), region_prefs(8, 40, 2.0, 1)
    held_out = region_prefs(9, 300, 2.0, 1)
    halves = tuple(torch.from_numpy(h.inputs()) for h in (held_out.pairs.first, held_out.pairs.second))

    def orig_accuracy(weight: float) -> float:
        ctx = context(epochs=25)
        make_scheme("cotrain", SchemeConfig(cotrain=CotrainConfig(weight=weight)), d_orig=d_orig).fit(
            ctx, style, None, make_rng(0, "cotrain-fit"))
        with torch.no_grad():
            return accuracy(pair_logits(ctx.ensemble, *halves), torch.from_numpy(held_out.label)).mean().item()

    kept, forgotten = orig_accuracy(1.0), orig_accuracy(0.0)  # measured: 0.855 and 0.557 (mean of 2 members)
    assert kept > 0.75, kept
    assert forgotten < kept - 0.2, (forgotten, kept)


def test_scheme_registry():
    assert set(SCHEMES) == {"supervised", "surf", "cotrain"}
    with pytest.raises(ConfigError, match="scheme.kind"):
        make_scheme("pebble")
    with pytest.raises(ConfigError, match="unresolved"):
        make_scheme("")
