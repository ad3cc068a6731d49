"""flora's Adam (flora/rewards/adam.py) is torch.optim.Adam's CPU update, bit for bit, without importing dynamo."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import torch

from flora.rewards.adam import Adam

ROOT = Path(__file__).resolve().parents[2]


def _params(seed: int) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(16, 7, generator=g).requires_grad_(True), torch.randn(5, generator=g).requires_grad_(True),
            torch.randn(3, 3, generator=g).requires_grad_(True)]


@pytest.mark.parametrize("lr, betas, eps", [(3e-4, (0.9, 0.999), 1e-8), (1e-2, (0.5, 0.9), 1e-6)])
def test_every_step_is_torchs_adam_bit_for_bit(lr, betas, eps):
    ours, theirs = _params(0), _params(0)
    opt_ours = Adam(ours, lr=lr, betas=betas, eps=eps)
    opt_theirs = torch.optim.Adam(theirs, lr=lr, betas=betas, eps=eps)
    g = torch.Generator().manual_seed(1)
    for step in range(60):
        grads = [torch.randn(p.shape, generator=g) * 10 ** (step % 5 - 2) for p in ours]
        for i, (a, b, gr) in enumerate(zip(ours, theirs, grads)):
            if i == 2 and step % 3 == 0:  # a parameter without a gradient this step is skipped, moments and all
                a.grad = b.grad = None
                continue
            a.grad, b.grad = gr.clone(), gr.clone()
        opt_ours.step()
        opt_theirs.step()
        for a, b in zip(ours, theirs):
            assert torch.equal(a, b), f"step {step}"
        opt_ours.zero_grad(set_to_none=True)
        opt_theirs.zero_grad(set_to_none=True)
        assert all(p.grad is None for p in ours)


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="betas"):
        Adam(_params(0), lr=1e-3, betas=(1.0, 0.999))


def test_training_a_reward_never_imports_dynamo():
    """What the optimiser is for: torch.optim imports torch._dynamo (about 0.7 s per fresh process)."""
    code = """
import sys
import numpy as np
from flora.config import AdapterConfig, RewardConfig, SchemeConfig
from flora.rewards.learner import build_learner
from flora.rewards.nets import RewardEnsemble
from flora.types import PairBatch, Preferences
from tests.unit.synthetic import random_segments
rng = np.random.default_rng(0)
pairs = PairBatch(random_segments(rng, 8, 5), random_segments(rng, 8, 5))
learner = build_learner(RewardEnsemble(6, 2, 8, 2), AdapterConfig(kind="lora", rank=2, alpha=2.0),
                        SchemeConfig(kind="supervised"), RewardConfig(epochs=2))
assert learner.update(Preferences(pairs, np.ones(8, np.float32)))["reward/steps"] > 0
print("torch._dynamo" in sys.modules)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0 and out.stdout.strip() == "False", out.stderr[-2000:]
