"""RewardEnsemble layout/inference and ψ0 checkpoints (flora format, reference import, D_orig, cli_score)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from flora.errors import DataError
from flora.rewards import checkpoint as ckpt
from flora.rewards.adapters import LoRAAdapter
from flora.rewards.nets import RewardEnsemble
from flora.types import PairBatch, Preferences, SegmentBatch

REFERENCE = ckpt.bundled_dir("authors/walker")
REFERENCE_SHA = {  # the authors' published files (flora/data/psi0/authors-walker/README.md)
    "walker_reward_model_0.pt": "380dd5510d5e45983b55cf28ed0a7b3c715e5acee7e9528030975f711a8b868e",
    "walker_reward_model_1.pt": "7c8180848211c592ad8db3c73e21d3a95730b5b7d23b9f73c83cf446e743e2aa",
    "walker_reward_model_2.pt": "3fee6af2a3caa60c4dd296f7f958966e3891563a2d4ea7f43f70677caa5f711f",
}


def small(seed: int = 0) -> RewardEnsemble:
    return RewardEnsemble(10, members=2, hidden=16, layers=2, seed=seed)


def prefs(rng: np.random.Generator, b: int = 6, length: int = 5) -> Preferences:
    def seg() -> SegmentBatch:
        return SegmentBatch(rng.standard_normal((b, length, 7)).astype(np.float32),
                            rng.uniform(-1, 1, (b, length, 3)).astype(np.float32),
                            rng.standard_normal((b, length)).astype(np.float32),
                            rng.standard_normal((b, length)).astype(np.float32),
                            rng.integers(0, 9, b), rng.integers(0, 100, b))
    return Preferences(PairBatch(seg(), seg()), rng.choice([0.0, 0.5, 1.0], b).astype(np.float32))


# ------------------------------------------------------------------------------------------ nets

def test_member_layout_matches_reference_indices():
    ens = RewardEnsemble(30, seed=0)
    member = ens.members[0]
    assert [type(m) for m in member] == [nn.Linear, nn.LeakyReLU] * 3 + [nn.Linear, nn.Tanh]
    assert all(member[i].negative_slope == 0.01 for i in (1, 3, 5))
    assert sorted(member.state_dict()) == sorted(f"{i}.{p}" for i in (0, 2, 4, 6) for p in ("weight", "bias"))
    assert sum(p.numel() for p in member.parameters()) == 139_777


def test_construction_is_seeded_and_leaves_global_rng_alone():
    state = torch.get_rng_state()
    a, b, c = small(1), small(1), small(2)
    assert torch.equal(torch.get_rng_state(), state)
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    assert not torch.equal(a.members[0][0].weight, c.members[0][0].weight)
    assert not torch.equal(a.members[0][0].weight, a.members[1][0].weight)  # members are independent


def test_forward_shapes_and_predict_matches_mean():
    ens = small()
    x = torch.randn(4, 3, 10)
    assert ens(x).shape == (2, 4, 3)
    assert ens.forward_members(torch.randn(2, 5, 10)).shape == (2, 5)
    rows = np.random.default_rng(0).standard_normal((1000, 10)).astype(np.float32)
    with torch.no_grad():
        ref = ens.mean(torch.from_numpy(rows)).numpy()
    np.testing.assert_allclose(ens.predict(rows), ref, atol=1e-6)
    np.testing.assert_array_equal(ens.predict(rows, chunk=7), ens.predict(rows, chunk=7))
    np.testing.assert_allclose(ens.predict(rows, chunk=7), ref, atol=1e-6)
    np.testing.assert_allclose(ens.predict(rows, bf16=True), ref, atol=5e-2)
    with pytest.raises(ValueError, match="expects"):
        ens.predict(rows[:, :9])


# ------------------------------------------------------------------------------------------ reference import

def test_reference_walker_loads_strictly():
    for name, sha in REFERENCE_SHA.items():
        assert hashlib.sha256((REFERENCE / name).read_bytes()).hexdigest() == sha
    ens = ckpt.load_psi0("authors/walker")
    assert (ens.in_dim, ens.num_members, ens.hidden, ens.layers) == (30, 3, 256, 3)
    assert sum(p.numel() for p in ens.parameters()) == 419_331
    for m in range(3):
        raw = torch.load(REFERENCE / f"walker_reward_model_{m}.pt", map_location="cpu", weights_only=True)
        ens.members[m].load_state_dict(raw, strict=True)  # the rebuilt net accepts the file as is
        for k, v in raw.items():
            assert torch.equal(ens.psi0_state_dict()[f"members.{m}.{k}"], v)
    r = ens.predict(np.zeros((2, 30), np.float32))
    assert np.all(np.abs(r) < 1)


def _write_reference(folder: Path, shapes: dict[str, tuple[int, ...]], members: int = 2) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for m in range(members):
        torch.save({k: torch.zeros(s) for k, s in shapes.items()}, folder / f"toy_reward_model_{m}.pt")


def _toy_shapes(in_dim: int = 10, hidden: int = 8) -> dict[str, tuple[int, ...]]:
    return {"0.weight": (hidden, in_dim), "0.bias": (hidden,), "2.weight": (hidden, hidden), "2.bias": (hidden,),
            "4.weight": (1, hidden), "4.bias": (1,)}


def test_import_reference_of_other_sizes(tmp_path):
    _write_reference(tmp_path, _toy_shapes())
    ens = ckpt.import_reference(tmp_path, env="toy", obs_dim=7, act_dim=3)
    assert (ens.in_dim, ens.num_members, ens.hidden, ens.layers) == (10, 2, 8, 2)


def test_strict_load_names_key_and_both_shapes(tmp_path):
    _write_reference(tmp_path, _toy_shapes())
    bad = _toy_shapes()
    bad["2.weight"] = (8, 5)
    torch.save({k: torch.zeros(s) for k, s in bad.items()}, tmp_path / "toy_reward_model_1.pt")
    with pytest.raises(DataError, match=r"toy_reward_model_1\.pt.*'2\.weight'.*\(8, 5\).*\(8, 8\)"):
        ckpt.import_reference(tmp_path, env="toy", obs_dim=7, act_dim=3)
    state = small().psi0_state_dict()
    state["members.1.2.weight"] = torch.zeros(3, 3)
    with pytest.raises(DataError, match=r"'members\.1\.2\.weight'.*\(3, 3\).*\(16, 16\)"):
        ckpt.load_state_strict(small(), state, "src")
    del state["members.0.0.bias"]
    with pytest.raises(DataError, match="missing keys.*members.0.0.bias"):
        ckpt.load_state_strict(small(), state, "src")


def test_import_reference_errors_name_paths_and_widths(tmp_path):
    with pytest.raises(DataError, match=str(tmp_path / "nope")):
        ckpt.import_reference(tmp_path / "nope")
    _write_reference(tmp_path / "w", _toy_shapes(in_dim=10))
    with pytest.raises(DataError, match="input width 10.*30"):
        ckpt.import_reference(tmp_path / "w")  # walker defaults: 24 + 6
    with pytest.raises(DataError, match="neither a flora checkpoint"):
        ckpt.load_psi0(tmp_path)


# ------------------------------------------------------------------------------------------ flora format

def test_safetensors_round_trip_and_manifest(tmp_path):
    ens = small(3)
    out = ckpt.save_ensemble(tmp_path / "psi0", ens, env="toy", obs_dim=7, act_dim=3, provenance={"seed": 3})
    assert sorted(p.name for p in out.iterdir()) == ["ensemble.safetensors", "manifest.json"]  # no temp files
    manifest = ckpt.read_manifest(out)
    assert manifest["env"] == "toy" and manifest["members"] == 2 and manifest["provenance"] == {"seed": 3}
    digest = hashlib.sha256((out / "ensemble.safetensors").read_bytes()).hexdigest()
    assert manifest["sha256"]["ensemble.safetensors"] == digest
    back = ckpt.load_psi0(out)
    for k, v in ens.state_dict().items():
        assert torch.equal(back.state_dict()[k], v)
    with pytest.raises(DataError, match="'toy'.*'walker-walk'"):
        ckpt.load_ensemble(out, env="walker-walk")


def test_load_errors_name_the_path(tmp_path):
    with pytest.raises(DataError, match=str(tmp_path / "missing")):
        ckpt.load_ensemble(tmp_path / "missing")
    out = ckpt.save_ensemble(tmp_path / "p", small(), env="toy", obs_dim=7, act_dim=3)
    (out / "ensemble.safetensors").write_bytes(b"truncated")
    with pytest.raises(DataError, match="sha256"):
        ckpt.load_ensemble(out)
    (out / "ensemble.safetensors").unlink()
    with pytest.raises(DataError, match="ensemble.safetensors"):
        ckpt.load_ensemble(out)


def test_psi0_saved_through_attached_lora_is_psi0(tmp_path):
    ens = small(4)
    before = ens.psi0_state_dict()
    ad = LoRAAdapter(rank=2, alpha=2, seed=0)
    ad.attach(ens)
    with torch.no_grad():
        for p in ad.trainable_parameters():
            p.add_(1.0)
    out = ckpt.save_ensemble(tmp_path / "p", ens, env="toy", obs_dim=7, act_dim=3)
    back = ckpt.load_ensemble(out)
    assert all(torch.equal(back.state_dict()[k], v) for k, v in before.items())
    ad.merge()
    with pytest.raises(RuntimeError, match="merged"):
        ens.psi0_state_dict()
    ad.unmerge()
    ckpt.load_state_strict(ens, before, "again")  # ψ0 is loadable into an adapted ensemble too


def test_preferences_round_trip_and_d_orig(tmp_path):
    p = prefs(np.random.default_rng(0))
    path = ckpt.save_preferences(tmp_path / "d.npz", p)
    back = ckpt.load_preferences(path)
    np.testing.assert_array_equal(back.label, p.label)
    for half in ("first", "second"):
        for f in ("obs", "act", "original", "style", "episode", "start"):
            np.testing.assert_array_equal(getattr(getattr(back.pairs, half), f), getattr(getattr(p.pairs, half), f))
    out = ckpt.save_ensemble(tmp_path / "psi0", small(), env="toy", obs_dim=7, act_dim=3, d_orig=p)
    assert "d_orig.npz" in json.loads((out / "manifest.json").read_text())["sha256"]
    np.testing.assert_array_equal(ckpt.load_d_orig(out).label, p.label)
    assert ckpt.load_d_orig(ckpt.save_ensemble(tmp_path / "bare", small(), env="toy", obs_dim=7, act_dim=3)) is None
    with pytest.raises(DataError, match="no preference file"):
        ckpt.load_preferences(tmp_path / "none.npz")


def test_cli_score(tmp_path):
    ens = small(5)
    out = ckpt.save_ensemble(tmp_path / "psi0", ens, env="toy", obs_dim=7, act_dim=3)
    rows = np.random.default_rng(1).standard_normal((50, 10)).astype(np.float32)
    np.save(tmp_path / "in.npy", rows)
    assert ckpt.cli_score(out, tmp_path / "in.npy", tmp_path / "out.npy") == 0
    scores = np.load(tmp_path / "out.npy")
    assert scores.shape == (50,) and scores.dtype == np.float32
    np.testing.assert_allclose(scores, ens.predict(rows), atol=1e-7)
    np.save(tmp_path / "bad.npy", rows[:, :8])
    with pytest.raises(DataError, match=r"bad\.npy.*width 8.*width 10"):
        ckpt.cli_score(out, tmp_path / "bad.npy", tmp_path / "o2.npy")
    nan = rows.copy()
    nan[3, 2] = np.nan
    np.save(tmp_path / "nan.npy", nan)
    with pytest.raises(DataError, match=r"nan\.npy.*non-finite"):
        ckpt.cli_score(out, tmp_path / "nan.npy", tmp_path / "o3.npy")
    assert not (tmp_path / "o2.npy").exists() and not (tmp_path / "o3.npy").exists()


def test_save_ensemble_state_from_numpy_weights(tmp_path):
    from flora.config import RewardConfig

    ens = small(6)
    state = {k: v.numpy() for k, v in ens.psi0_state_dict().items()}
    out = ckpt.save_ensemble_state(tmp_path / "p", state, env="toy", obs_dim=7, act_dim=3,
                                   reward_cfg=RewardConfig(ensemble=2, hidden=16, layers=2),
                                   provenance={"steps": np.int64(5), "mean": np.float32(0.5)})
    assert ckpt.read_manifest(out)["provenance"] == {"steps": 5, "mean": 0.5}
    back = ckpt.load_ensemble(out)
    assert all(torch.equal(back.state_dict()[k], v) for k, v in ens.state_dict().items())
    with pytest.raises(DataError, match=r"reward\.ensemble=2, config says 3"):
        ckpt.save_ensemble_state(tmp_path / "q", state, env="toy", obs_dim=7, act_dim=3, reward_cfg=RewardConfig())
    ckpt.save_preferences(out / "d_orig.npz", prefs(np.random.default_rng(2)))
    assert len(ckpt.load_d_orig(out)) == 6  # written after the manifest: read without a sha check
