"""LoRA and full adapters: invariants and a peft cross-check (peft is a test oracle only)."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from torch import nn

from flora.config import AdapterConfig
from flora.errors import ConfigError, DataError
from flora.rewards.adapters import ADAPTERS, FullAdapter, LoRAAdapter, LoRALinear, make_adapter
from flora.rewards.nets import RewardEnsemble


def small(seed: int = 0) -> RewardEnsemble:
    return RewardEnsemble(10, members=2, hidden=16, layers=3, seed=seed)


def randomize_b(adapter: LoRAAdapter, seed: int = 0) -> None:
    """B starts at zero; give it values so the adapter actually changes outputs."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for layer in adapter.layers().values():
            layer.lora_B.copy_(torch.randn(layer.lora_B.shape, generator=g) * 0.1)


def test_walker_rank16_has_20960_params_per_member():
    ens = RewardEnsemble(30, seed=0)
    ad = LoRAAdapter(rank=16, alpha=16, seed=0)
    ad.attach(ens)
    shapes = [(tuple(layer.lora_A.shape), tuple(layer.lora_B.shape))
              for k, layer in ad.layers().items() if k.startswith("members.0.")]
    assert shapes == [((16, 30), (256, 16)), ((16, 256), (256, 16)), ((16, 256), (256, 16))]
    assert ad.num_trainable() == 20_960 == 4_576 + 8_192 + 8_192
    assert ad.num_trainable(per_member=False) == 3 * 20_960
    assert isinstance(ens.members[0][6], nn.Linear)  # the output head stays plain, as in the reference


def test_attach_is_an_exact_no_op_and_freezes_psi0():
    ens = small()
    x = torch.randn(20, 10)
    before = ens(x).detach()
    ad = LoRAAdapter(rank=4, alpha=8, seed=1)
    ad.attach(ens)
    assert torch.equal(ens(x).detach(), before)
    trainable = {id(p) for p in ad.trainable_parameters()}
    assert all((p.requires_grad == (id(p) in trainable)) for p in ens.parameters())
    with pytest.raises(RuntimeError, match="already attached"):
        ad.attach(ens)


def test_merge_matches_unmerged_and_unmerge_is_bitwise():
    ens = small()
    ad = LoRAAdapter(rank=4, alpha=8, seed=1)
    ad.attach(ens)
    randomize_b(ad)
    psi0 = ens.psi0_state_dict()
    x = torch.randn(64, 10)
    with torch.no_grad():
        unmerged = ens(x)
        ad.merge()
        merged = ens(x)
        ad.merge()  # idempotent
    torch.testing.assert_close(merged, unmerged, atol=1e-5, rtol=0)
    ad.unmerge()
    assert all(torch.equal(ens.psi0_state_dict()[k], v) for k, v in psi0.items())
    with torch.no_grad():
        assert torch.equal(ens(x), unmerged)
    ad.merge()
    with pytest.raises(RuntimeError, match="unmerge"):
        ens(x)  # gradients through a merged layer would never reach A/B


def test_only_adapter_params_get_gradients():
    ens = small()
    ad = LoRAAdapter(rank=4, alpha=4, seed=0)
    ad.attach(ens)
    randomize_b(ad)  # with B = 0, A's gradient is zero by construction
    ens(torch.randn(32, 10)).sum().backward()
    lora = {id(p) for p in ad.trainable_parameters()}
    for name, p in ens.named_parameters():
        if id(p) in lora:
            assert p.grad is not None and p.grad.abs().sum() > 0, name
        else:
            assert p.grad is None, name


def test_targets_select_linear_positions():
    def wrapped(targets: str) -> list[int]:
        ens = small()
        ad = LoRAAdapter(rank=2, alpha=2, targets=targets, seed=0)
        ad.attach(ens)
        assert len(ad.trainable_parameters()) == 2 * len(ad.layers())  # found by module type: A and B each
        return [j for j, m in enumerate(ens.members[1]) if isinstance(m, LoRALinear)]

    assert wrapped("hidden") == [0, 2, 4]
    assert wrapped("all") == [0, 2, 4, 6]
    assert wrapped("0,2") == [0, 4]  # positions among the Linears, not Sequential indices
    with pytest.raises(ConfigError, match="adapter.targets"):
        wrapped("4")


def test_adapter_state_round_trips_into_a_fresh_ensemble():
    a_ens, b_ens = small(), small()
    a, b = LoRAAdapter(rank=3, alpha=6, seed=1), LoRAAdapter(rank=3, alpha=6, seed=2)
    a.attach(a_ens)
    b.attach(b_ens)
    randomize_b(a)
    state = a.adapter_state()
    assert sorted(state) == sorted(f"members.{m}.{j}.lora_{ab}" for m in range(2) for j in (0, 2, 4) for ab in "AB")
    assert all(isinstance(v, np.ndarray) and v.dtype == np.float32 for v in state.values())
    b.load_adapter_state(state)
    x = torch.randn(16, 10)
    with torch.no_grad():
        assert torch.equal(a_ens(x), b_ens(x))
    state["members.0.2.lora_A"] = np.zeros((5, 16), np.float32)
    with pytest.raises(DataError, match=r"members\.0\.2\.lora_A.*\(5, 16\).*\(3, 16\)"):
        b.load_adapter_state(state)


def test_set_scale_is_the_alpha_dial():
    ens = small()
    psi0 = copy.deepcopy(ens)
    ad = LoRAAdapter(rank=4, alpha=8, seed=0)
    ad.attach(ens)
    randomize_b(ad)
    x = torch.randn(16, 10)
    with torch.no_grad():
        full = ens(x)
        ad.set_scale(0.0)
        assert torch.equal(ens(x), psi0(x))  # multiplier 0 is ψ0 exactly
        ad.set_scale(2.0)
        doubled = ens(x)
        ad.merge()
        torch.testing.assert_close(ens(x), doubled, atol=1e-5, rtol=0)
        with pytest.raises(RuntimeError, match="unmerge"):
            ad.set_scale(1.0)
        ad.unmerge()
        ad.set_scale(1.0)
        assert torch.equal(ens(x), full)
    layer = next(iter(ad.layers().values()))
    assert layer.scale == 8 / 4


@pytest.mark.parametrize("rank, alpha", [(2, 1.0), (4, 16.0), (8, 2.0)])
def test_the_adapter_moves_each_layer_by_alpha_over_rank(rank, alpha):
    """Observed on outputs, not on the ``scale`` attribute: an adapted layer computes base(x) + (α/r)·x Aᵀ Bᵀ,
    unmerged and merged, and the whole ensemble's change from ψ0 depends on α/r (doubling α is not a no-op)."""
    x = torch.randn(32, 10)
    outs = []
    for a in (alpha, 2 * alpha):
        ens = small()
        psi0 = copy.deepcopy(ens)
        ad = LoRAAdapter(rank=rank, alpha=a, seed=0)
        ad.attach(ens)
        randomize_b(ad)
        layer = ens.members[0][0]
        with torch.no_grad():
            want = psi0.members[0][0](x) + (a / rank) * (x @ layer.lora_A.T) @ layer.lora_B.T
            torch.testing.assert_close(layer(x), want, atol=1e-5, rtol=1e-5)
            outs.append(ens(x))
            ad.merge()
            torch.testing.assert_close(layer(x), want, atol=1e-5, rtol=1e-5)
            torch.testing.assert_close(ens(x), outs[-1], atol=1e-5, rtol=1e-5)
            ad.unmerge()
            outs.append(psi0(x))
    (out_a, psi0_out, out_2a, _) = outs
    assert not torch.allclose(out_a, psi0_out, atol=1e-4) and not torch.allclose(out_a, out_2a, atol=1e-4)


def test_peft_gives_the_same_function_and_gradients():
    peft = pytest.importorskip("peft")
    ens = RewardEnsemble(30, members=1, seed=3)
    reference = copy.deepcopy(ens.members[0])
    ad = LoRAAdapter(rank=8, alpha=32, seed=5)
    ad.attach(ens)
    randomize_b(ad, seed=7)
    cfg = peft.LoraConfig(r=8, lora_alpha=32, target_modules=["0", "2", "4"], lora_dropout=0.0, init_lora_weights=True)
    oracle = peft.inject_adapter_in_model(cfg, reference)
    with torch.no_grad():
        for j in (0, 2, 4):
            ours = ens.members[0][j]
            oracle[j].lora_A["default"].weight.copy_(ours.lora_A)
            oracle[j].lora_B["default"].weight.copy_(ours.lora_B)
    x = torch.randn(3, 7, 30)
    ours_out, peft_out = ens.members[0](x), oracle(x)
    torch.testing.assert_close(ours_out, peft_out, atol=1e-5, rtol=0)
    ours_out.sum().backward()
    peft_out.sum().backward()
    for j in (0, 2, 4):
        for ab in "AB":
            torch.testing.assert_close(getattr(ens.members[0][j], f"lora_{ab}").grad,
                                       getattr(oracle[j], f"lora_{ab}")["default"].weight.grad, atol=1e-4, rtol=1e-4)
    assert sorted(n for n, p in oracle.named_parameters() if p.requires_grad) == sorted(
        f"{j}.lora_{ab}.default.weight" for j in (0, 2, 4) for ab in "AB")


def test_a_init_is_seeded_kaiming_uniform():
    a, b = LoRAAdapter(rank=4, seed=1), LoRAAdapter(rank=4, seed=1)
    ea, eb = small(), small()
    a.attach(ea)
    b.attach(eb)
    assert all(torch.equal(x.lora_A, y.lora_A) for x, y in zip(a.layers().values(), b.layers().values()))
    first = next(iter(a.layers().values()))
    bound = 1 / np.sqrt(first.lora_A.shape[1])  # kaiming_uniform(a=sqrt 5) = U(±1/sqrt(fan_in))
    assert first.lora_A.abs().max() <= bound and torch.count_nonzero(first.lora_B) == 0


def test_full_adapter_trains_everything():
    ens = small()
    ad = FullAdapter()
    ad.attach(ens)
    assert ad.trainable_parameters() == list(ens.parameters())
    assert ad.num_trainable() == sum(p.numel() for p in ens.members[0].parameters())
    ad.merge()
    ad.unmerge()
    state = ad.adapter_state()
    assert sorted(state) == sorted(ens.psi0_state_dict())
    other = FullAdapter()
    other_ens = small(9)
    other.attach(other_ens)
    other.load_adapter_state(state)
    x = torch.randn(5, 10)
    with torch.no_grad():
        assert torch.equal(other_ens(x), ens(x))
    ad.set_scale(1.0)
    with pytest.raises(ValueError, match="LoRA"):
        ad.set_scale(0.0)


def test_make_adapter_registry():
    assert set(ADAPTERS) == {"lora", "full"}
    lora = make_adapter(AdapterConfig(kind="lora", rank=4, alpha=2.0, targets="all"), seed=3)
    assert isinstance(lora, LoRAAdapter) and (lora.rank, lora.alpha, lora.targets, lora.seed) == (4, 2.0, "all", 3)
    assert isinstance(make_adapter(AdapterConfig(), kind="full"), FullAdapter)
    with pytest.raises(ConfigError, match="adapter.kind"):
        make_adapter(AdapterConfig())
