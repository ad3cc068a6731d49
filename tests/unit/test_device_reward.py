"""The reward learner's device: everything on ``RewardLearner.device``, numpy in and out, CPU bitwise unchanged.

Most tests run on the CPU (every machine has one) and pin the CPU path: ``device="cpu"`` given explicitly is
bitwise the learner built without a device, and ``auto`` is the CPU where no GPU is visible. The CUDA test runs
only where torch sees a GPU and compares a GPU-trained learner with the same learner trained on the CPU.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch

from flora.config import AdapterConfig, CotrainConfig, RewardConfig, SchemeConfig, SurfConfig, trial_config
from flora.errors import ConfigError
from flora.rewards.learner import RewardLearner, build_learner, build_learner_from_spec, learner_from_trial
from flora.rewards.nets import RewardEnsemble
from flora.rewards.schemes import FitContext
from flora.types import PairBatch, Preferences, SegmentBatch
from synthetic import random_segments

OBS, ACT = 4, 2
RCFG = RewardConfig(lr=3e-3, batch_pairs=8, epochs=3, early_stop_acc=0.0)
CUDA_ATOL = 1e-4  # fp32 on both sides; a few Adam steps keep the GPU's different summation order near 1e-6

no_cuda = pytest.mark.skipif(torch.cuda.is_available(), reason="checks a machine without CUDA")
needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


def psi0(seed: int = 0) -> RewardEnsemble:
    return RewardEnsemble(OBS + ACT, members=2, hidden=16, layers=2, seed=seed)


def segments(rng: np.random.Generator, b: int, length: int, gt: float = 0.0) -> SegmentBatch:
    return random_segments(rng, b, length, OBS, ACT, gt)


def pairs(seed: int, b: int, length: int) -> PairBatch:
    rng = np.random.default_rng(seed)
    return PairBatch(segments(rng, b, length), segments(rng, b, length))


def prefs(seed: int, b: int = 20, length: int = 8) -> Preferences:
    p = pairs(seed, b, length)
    y = p.second.obs[..., 1].sum(1) > p.first.obs[..., 1].sum(1)
    return Preferences(p, y.astype(np.float32))


def rows(n: int = 50) -> np.ndarray:
    return np.random.default_rng(7).standard_normal((n, OBS + ACT)).astype(np.float32)


# Each case: (adapter kind, scheme kind, scheme config, segment length of its data); all three schemes and both
# adapters, so every place that makes a tensor runs.
CASES = {
    "lora+supervised": ("lora", "supervised", SchemeConfig(), 8),
    "full+cotrain": ("full", "cotrain", SchemeConfig(cotrain=CotrainConfig(weight=0.5)), 8),
    # tau 0.5 keeps every pseudo-label (a 2-way softmax max is >= 0.5), so no pair sits on the threshold
    "lora+surf": ("lora", "surf", SchemeConfig(surf=SurfConfig(crop=2, tau=0.5, mu=2.0, iter_factor=2)), 12),
}


def make(case: str, **device: Any) -> RewardLearner:
    adapter, scheme, cfg, _ = CASES[case]
    return build_learner(psi0(), AdapterConfig(rank=2, alpha=2.0), cfg, RCFG, d_orig=prefs(9), seed=3,
                         adapter_kind=adapter, scheme_kind=scheme, bf16=False, **device)


def run_rounds(learner: RewardLearner, case: str) -> tuple[list[dict[str, float]], np.ndarray, np.ndarray]:
    """Two rounds of training (metrics), then the rewards of fixed rows and the member probabilities."""
    length = CASES[case][3]
    unlabelled = pairs(5, 16, length) if CASES[case][1] == "surf" else None
    metrics = [learner.update(prefs(r, length=length), unlabelled) for r in range(2)]
    return metrics, learner.reward(rows()), learner.member_probs(pairs(6, 10, length))


def tensors_on(learner: RewardLearner) -> set[torch.device]:
    """Every device a parameter or an Adam state tensor of ``learner`` sits on."""
    found = {p.device for p in learner.ensemble.parameters()}
    for state in learner.optimizer.state.values():
        found |= {v.device for v in state.values() if isinstance(v, torch.Tensor) and v.dim() > 0}
    return found


# ------------------------------------------------------------------------------------------ resolution

@pytest.mark.parametrize("requested", ["cpu", "auto"])
def test_trial_device_is_resolved_and_everything_lives_there(requested):
    cfg = trial_config(method="flora", seed=1, **{"resources.device": requested, "adapter.rank": 2})
    learner = learner_from_trial(cfg, psi0())
    want = torch.device("cuda" if requested == "auto" and torch.cuda.is_available() else "cpu")
    assert learner.device.type == want.type and isinstance(learner.device, torch.device)
    learner.update(prefs(0))
    assert {d.type for d in tensors_on(learner)} == {want.type} and learner.optimizer.state  # Adam state exists
    r, probs = learner.reward(rows()), learner.member_probs(pairs(6, 10, 8))
    assert isinstance(r, np.ndarray) and r.shape == (50,) and r.dtype == np.float32
    assert isinstance(probs, np.ndarray) and probs.shape == (2, 10)
    state = learner.get_state()
    assert all(isinstance(v, np.ndarray) for v in state.values())  # numpy (CPU) copies, whatever the device
    learner.set_state(state)
    assert {d.type for d in tensors_on(learner)} == {want.type}


@no_cuda
def test_cuda_without_a_gpu_names_the_key():
    with pytest.raises(ConfigError, match=r"resources\.device"):
        learner_from_trial(trial_config(method="flora", **{"resources.device": "cuda"}), psi0())
    from flora.roles import LearnerSpec

    spec = LearnerSpec("", OBS + ACT, "full", "supervised", RewardConfig(ensemble=2, hidden=8, layers=1),
                       AdapterConfig(), SchemeConfig(), 8, seed=0, device="cuda")
    with pytest.raises(ConfigError, match=r"resources\.device"):
        build_learner_from_spec(spec)


def test_spec_device_reaches_the_learner(tmp_path):
    from flora.rewards.checkpoint import save_ensemble
    from flora.roles import LearnerSpec

    r = RewardConfig(ensemble=2, hidden=8, layers=1, epochs=1, early_stop_acc=0.0)
    fresh = build_learner_from_spec(LearnerSpec("", OBS + ACT, "full", "supervised", r, AdapterConfig(),
                                                SchemeConfig(), 8, seed=0, device="cpu"))
    assert fresh.device == torch.device("cpu")
    d = save_ensemble(tmp_path / "psi0", fresh.ensemble, env="toy", obs_dim=OBS, act_dim=ACT)
    loaded = build_learner_from_spec(LearnerSpec(str(d), OBS + ACT, "lora", "supervised", r, AdapterConfig(rank=2),
                                                 SchemeConfig(), 8, seed=0, device="auto"))
    assert loaded.device.type == ("cuda" if torch.cuda.is_available() else "cpu")
    assert {p.device for p in loaded.ensemble.parameters()} == {loaded.device}


# ------------------------------------------------------------------------------------------ CPU bitwise

@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("device", ["cpu", torch.device("cpu")])
def test_explicit_cpu_is_bitwise_the_default(case, device):
    base_metrics, base_r, base_p = run_rounds(make(case), case)
    metrics, r, p = run_rounds(make(case, device=device), case)
    assert metrics == base_metrics  # exact float equality, key by key
    np.testing.assert_array_equal(r, base_r)
    np.testing.assert_array_equal(p, base_p)


def test_fit_context_defaults_to_the_cpu_and_converts_there():
    ens = psi0()
    params = list(ens.parameters())
    ctx = FitContext(ens, torch.optim.Adam(params), params, RCFG)
    assert ctx.device == torch.device("cpu")
    a = np.arange(6, dtype=np.int64)
    t = ctx.tensor(a)
    assert t.device == ctx.device and t.data_ptr() == a.ctypes.data  # the CPU path shares memory: no copy
    with ctx.autocast():  # bf16 off: a no-op context
        assert ens(torch.zeros(3, OBS + ACT)).dtype == torch.float32


def test_lora_merge_round_trip_is_bitwise_and_state_is_numpy():
    learner = make("lora+supervised")
    learner.update(prefs(0))
    before = learner.ensemble.psi0_state_dict()
    learner.reward(rows())  # merges
    learner.set_scale(1.0)  # unmerges
    after = learner.ensemble.psi0_state_dict()
    assert all(torch.equal(after[k], v) for k, v in before.items())
    state = learner.get_state()
    other = make("lora+supervised")
    other.set_state(state)
    np.testing.assert_array_equal(other.reward(rows()), learner.reward(rows()))


# ------------------------------------------------------------------------------------------ on a GPU

@needs_cuda
@pytest.mark.parametrize("case", list(CASES))
def test_cuda_learner_agrees_with_the_cpu(case):
    cpu_metrics, cpu_r, cpu_p = run_rounds(make(case, device="cpu"), case)
    gpu = make(case, device="cuda")
    assert gpu.device == torch.device("cuda", torch.cuda.current_device())  # indexed: equal to its tensors'
    gpu_metrics, gpu_r, gpu_p = run_rounds(gpu, case)
    assert {d.type for d in tensors_on(gpu)} == {"cuda"}
    # Same numpy draws in the same order: the step counts and label counts agree exactly.
    for c, g in zip(cpu_metrics, gpu_metrics):
        assert c.keys() == g.keys() and c["reward/steps"] == g["reward/steps"]
        assert c["reward/loss"] == pytest.approx(g["reward/loss"], abs=CUDA_ATOL)
    np.testing.assert_allclose(gpu_r, cpu_r, atol=CUDA_ATOL)
    np.testing.assert_allclose(gpu_p, cpu_p, atol=CUDA_ATOL)
    state = gpu.get_state()
    assert all(isinstance(v, np.ndarray) for v in state.values())
    gpu.set_scale(1.0)  # unmerged, so ψ0 can be read
    before = gpu.ensemble.psi0_state_dict()
    gpu.reward(rows())  # merges in place on the GPU ...
    gpu.set_state(state)  # ... and this unmerges: the ψ0 weights come back bitwise there too
    assert all(v.device.type == "cuda" and torch.equal(gpu.ensemble.psi0_state_dict()[k], v)
               for k, v in before.items())


@needs_cuda
def test_cuda_bf16_follows_the_card():
    learner = build_learner(psi0(), AdapterConfig(rank=2, alpha=2.0), SchemeConfig(), RCFG, seed=0,
                            adapter_kind="lora", scheme_kind="supervised", bf16=True, device="cuda")
    assert learner.bf16 is torch.cuda.is_bf16_supported()
    learner.update(prefs(0))
    assert np.all(np.isfinite(learner.reward(rows(), bf16=True)))
