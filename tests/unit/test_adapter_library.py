"""Several named LoRA adapters on one ψ0 (flora.rewards.adapters.library) and their files (style_adapters)."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest
import torch

from flora.errors import DataError
from flora.rewards.adapters import LoRAAdapter
from flora.rewards.adapters.library import AdapterLibrary
from flora.rewards.nets import RewardEnsemble
from flora.rewards.style_adapters import load_style_adapter, save_style_adapter


def small(seed: int = 0) -> RewardEnsemble:
    return RewardEnsemble(10, members=2, hidden=16, layers=3, seed=seed)


def trained_lora(psi0: RewardEnsemble, seed: int, rank: int = 4, alpha: float = 8.0) -> dict[str, np.ndarray]:
    """A LoRA adapter state with non-zero B (as training leaves it), from an ordinary LoRAAdapter."""
    ad = LoRAAdapter(rank=rank, alpha=alpha, seed=seed)
    ad.attach(copy.deepcopy(psi0))
    g = torch.Generator().manual_seed(100 + seed)
    with torch.no_grad():
        for layer in ad.layers().values():
            layer.lora_B.copy_(torch.randn(layer.lora_B.shape, generator=g) * 0.2)
    return ad.adapter_state()


def lora_alone(psi0: RewardEnsemble, state, rank: int = 4, alpha: float = 8.0) -> RewardEnsemble:
    ens = copy.deepcopy(psi0)
    ad = LoRAAdapter(rank=rank, alpha=alpha, seed=0)
    ad.attach(ens)
    ad.load_adapter_state(state)
    return ens


def library(psi0: RewardEnsemble, states: dict, rank: int = 4, alpha: float = 8.0):
    ens = copy.deepcopy(psi0)
    lib = AdapterLibrary()
    lib.attach(ens)
    for i, (name, state) in enumerate(states.items()):
        lib.add(name, rank, alpha, seed=i)
        lib.load_adapter_state(state, name)
    return ens, lib


X = torch.randn(64, 10, generator=torch.Generator().manual_seed(7))


def test_an_added_adapter_is_a_no_op_and_weight_zero_changes_no_output():
    psi0 = small()
    ens, lib = library(psi0, {})
    lib.add("height", 4, 8.0)  # B = 0
    assert torch.equal(ens(X), psi0(X))
    lib.load_adapter_state(trained_lora(psi0, 1), "height")
    lib.set_weights({"height": 0.0})
    assert torch.equal(ens(X), psi0(X))
    assert np.array_equal(ens.predict(X.numpy()), psi0.predict(X.numpy()))


def test_weights_one_zero_equal_the_first_adapter_alone_bitwise():
    psi0 = small()
    a, b = trained_lora(psi0, 1), trained_lora(psi0, 2)
    ens, lib = library(psi0, {"height": a, "upright": b})
    lib.set_weights({"height": 1.0, "upright": 0.0})
    assert torch.equal(ens(X), lora_alone(psi0, a)(X))
    lib.set_weights({"height": 0.0, "upright": 1.0})
    assert torch.equal(ens(X), lora_alone(psi0, b)(X))
    lib.set_weights({"height": 1.0, "upright": 1.0})
    assert not torch.allclose(ens(X), lora_alone(psi0, a)(X), atol=1e-4)


def test_merged_and_unmerged_compositions_agree_and_psi0_stays_bitwise():
    psi0 = small()
    ens, lib = library(psi0, {"height": trained_lora(psi0, 1), "upright": trained_lora(psi0, 2)})
    before = {k: v.clone() for k, v in psi0.psi0_state_dict().items()}
    for w in [(0.5, 0.5), (1.0, 2.0), (0.0, 0.3)]:
        lib.set_weights(dict(zip(("height", "upright"), w)))
        unmerged = ens(X).detach()
        lib.merge()
        with torch.no_grad():  # a merged layer refuses gradients, as LoRALinear does
            merged = ens(X)
        fast = ens.predict(X.numpy())
        lib.unmerge()
        torch.testing.assert_close(merged, unmerged, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(fast, unmerged.mean(0).numpy(), rtol=1e-5, atol=1e-6)
        for k, v in ens.psi0_state_dict().items():
            assert torch.equal(v, before[k]), k  # merge/unmerge never leaves residue in ψ0
    with pytest.raises(RuntimeError, match="merged"):
        lib.merge()
        lib.set_weights({"height": 1.0})
    lib.unmerge()


def test_only_the_active_adapter_trains():
    psi0 = small()
    a = trained_lora(psi0, 1)
    ens, lib = library(psi0, {"height": a})
    lib.add("upright", 4, 8.0, seed=5)  # now active
    params = lib.trainable_parameters()
    assert {id(p) for p in params} == {id(p) for layer in lib.layers().values()
                                       for p in (layer.lora_A["upright"], layer.lora_B["upright"])}
    opt = torch.optim.Adam(params, lr=1e-2)
    for _ in range(3):
        opt.zero_grad()
        ens(X).pow(2).mean().backward()
        opt.step()
    kept = lib.adapter_state("height")
    assert all(np.array_equal(kept[k], a[k]) for k in a), "a frozen adapter moved"
    assert any(np.abs(v).sum() > 0 for k, v in lib.adapter_state("upright").items() if k.endswith("lora_B"))
    assert all(not lib.layers()[k].base_layer.weight.requires_grad for k in lib.layers())


def test_the_alpha_dial_scales_the_active_adapter_only():
    psi0 = small()
    a, b = trained_lora(psi0, 1), trained_lora(psi0, 2)
    ens, lib = library(psi0, {"height": a, "upright": b})
    lib.set_weights({"height": 0.0, "upright": 1.0})
    lib.activate("height")
    lib.set_scale(0.0)
    assert torch.equal(ens(X), lora_alone(psi0, b)(X))
    assert lib.weights() == {"height": 0.0, "upright": 1.0}
    with pytest.raises(ValueError, match="finite"):
        lib.set_weights({"height": float("nan")})
    with pytest.raises(KeyError, match="no adapter"):
        lib.set_weights({"walk": 1.0})


def test_a_saved_adapter_loads_by_name_and_refuses_another_psi0(tmp_path):
    psi0 = small()
    a = trained_lora(psi0, 1)
    d = save_style_adapter(tmp_path / "height", a, name="height", style="walker/height", rank=4, alpha=8.0,
                           targets="hidden", env="walker-walk", psi0_sha256="f" * 64)
    loaded = load_style_adapter(d, "f" * 64)
    assert (loaded.name, loaded.style, loaded.rank, loaded.alpha) == ("height", "walker/height", 4, 8.0)
    assert all(np.array_equal(loaded.state[k], a[k]) for k in a)
    with pytest.raises(DataError, match="trained on ψ0"):
        load_style_adapter(d, "0" * 64)


def test_hostile_adapter_files_are_refused(tmp_path):
    psi0 = small()
    a = trained_lora(psi0, 1)
    kw = dict(name="h", style="walker/height", rank=4, alpha=8.0, targets="hidden", env="walker-walk",
              psi0_sha256="f" * 64)
    bad = {**a, next(iter(a)): np.full_like(next(iter(a.values())), np.nan)}
    with pytest.raises(DataError, match="non-finite"):
        save_style_adapter(tmp_path / "nan", bad, **kw)
    assert not (tmp_path / "nan" / "manifest.json").exists()
    d = save_style_adapter(tmp_path / "ok", a, **kw)
    blob = bytearray((d / "adapter.safetensors").read_bytes())
    blob[-1] ^= 1
    (d / "adapter.safetensors").write_bytes(bytes(blob))
    with pytest.raises(DataError, match="sha256"):
        load_style_adapter(d, "f" * 64)
    d = save_style_adapter(tmp_path / "rank", a, **kw)
    manifest = json.loads((d / "manifest.json").read_text())
    (d / "manifest.json").write_text(json.dumps({**manifest, "rank": 8}))
    with pytest.raises(DataError, match="rank 8"):
        load_style_adapter(d, "f" * 64)
    (d / "manifest.json").write_text("[1, 2]")
    with pytest.raises(DataError, match="format"):
        load_style_adapter(d, "f" * 64)
