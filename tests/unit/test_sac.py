"""SAC (flora/agents/sac.py): init, sampling maths, learning signal, resets and state."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from flora.agents.policy import NumpyActor
from flora.agents.replay import ReplayBatch
from flora.agents.sac import SAC, SACParams

D_O, D_A = 5, 2


def agent(seed: int = 0, **kw) -> SAC:
    return SAC(SACParams(D_O, D_A, hidden=32, layers=2, batch=64, **kw), seed)


def batch(n: int = 64, reward: float = 1.0, not_done: float = 0.0, seed: int = 0) -> ReplayBatch:
    g = torch.Generator().manual_seed(seed)
    return ReplayBatch(obs=torch.randn(n, D_O, generator=g), act=torch.rand(n, D_A, generator=g) * 2 - 1,
                       reward=torch.full((n,), reward), next_obs=torch.randn(n, D_O, generator=g),
                       not_done=torch.full((n,), not_done))


def test_hidden_weights_are_orthogonal_and_biases_zero():
    a = agent()
    w = a.critic.weights[1][0]  # (in, out) = (32, 32)
    np.testing.assert_allclose((w.T @ w).detach().numpy(), np.eye(32), atol=1e-5)
    assert all(float(b.detach().abs().max()) == 0.0 for b in a.actor.biases)
    # the two critics are independent draws, not one copied
    assert not torch.equal(a.critic.weights[0][0], a.critic.weights[0][1])


def test_log_prob_matches_a_tanh_transformed_gaussian():
    a = agent()
    obs = torch.randn(256, D_O)
    act, logp = a._sample(obs)
    mu, log_std = a._policy(obs)
    dist = torch.distributions.TransformedDistribution(
        torch.distributions.Normal(mu, log_std.exp()), [torch.distributions.TanhTransform(cache_size=1)])
    ref = dist.log_prob(act.clamp(-1 + 1e-6, 1 - 1e-6)).sum(-1)
    keep = act.abs().max(-1).values < 0.999  # atanh is ill-conditioned at the edges
    np.testing.assert_allclose(logp[keep].detach().numpy(), ref[keep].detach().numpy(), atol=2e-3)
    assert float(act.detach().abs().max()) <= 1.0


def test_numpy_actor_is_the_deterministic_policy():
    a = agent()
    pi = NumpyActor(a.actor_numpy(), D_A)
    for obs in np.random.default_rng(0).normal(size=(10, D_O)).astype(np.float32):
        np.testing.assert_allclose(pi.act(obs), a.act(obs, deterministic=True), atol=1e-5)


@pytest.mark.parametrize("bf16", [False, True])
def test_critic_learns_a_terminal_reward(bf16):
    """With not_done = 0 the TD target is the reward itself: both Qs must converge to it."""
    a = agent(bf16=bf16)
    b = batch(reward=0.7, not_done=0.0)
    first = a.update(b)["sac/critic_loss"]
    for _ in range(400):
        m = a.update(b)
    q = a._q(a.critic, b.obs, b.act).detach()
    assert abs(float(q.mean()) - 0.7) < 0.05 and float((q - 0.7).abs().mean()) < 0.1
    assert m["sac/critic_loss"] < first / 10


def test_time_limit_ends_bootstrap():
    """not_done = 1 (a time limit, not a terminal) bootstraps: Q grows past the one-step reward."""
    qs = []
    for not_done in (0.0, 1.0):
        a = agent()
        b = batch(reward=1.0, not_done=not_done)
        for _ in range(300):
            a.update(b)
        qs.append(float(a._q(a.critic, b.obs, b.act).mean().detach()))
    assert qs[0] == pytest.approx(1.0, abs=0.1) and qs[1] > qs[0] + 0.15


def test_temperature_moves_towards_the_target_entropy():
    a = agent(alpha_lr=1e-2)
    b = batch()
    logp = a._sample(b.obs)[1].detach()
    before = float(a.alpha.detach())
    a.update(b)
    entropy = float(-logp.mean())
    # entropy above target -> alpha shrinks; below -> grows
    assert (float(a.alpha.detach()) < before) == (entropy > a.target_entropy)


def test_reset_critic_keeps_actor_and_temperature():
    a = agent()
    for _ in range(5):
        a.update(batch())
    actor = {k: v.clone() for k, v in a.actor.state_dict().items()}
    alpha = float(a.alpha.detach())
    q_before = a.critic.weights[0].detach().clone()
    a.reset_critic()
    assert not torch.equal(q_before, a.critic.weights[0])
    assert all(torch.equal(actor[k], v) for k, v in a.actor.state_dict().items())
    assert float(a.alpha.detach()) == alpha
    assert all(torch.equal(x, y) for x, y in zip(a.critic.parameters(), a.critic_target.parameters()))


def test_same_seed_same_updates_and_state_round_trip():
    a, b = agent(3), agent(3)
    assert [a.update(batch(seed=i)) for i in range(5)] == [b.update(batch(seed=i)) for i in range(5)]
    c = agent(99)
    c.load_state_dict(a.state_dict())
    assert c.update(batch(seed=7)) == a.update(batch(seed=7))
    assert np.array_equal(c.act(np.ones(D_O, np.float32)), a.act(np.ones(D_O, np.float32)))
