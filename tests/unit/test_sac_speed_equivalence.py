"""The fast paths of SAC's update (flora/agents/sac.py) against plain formulations.

Bit for bit: the output layers' hand-written gradients (:class:`flora.agents.sac._OutputLayer`) equal autograd's
through ``torch.baddbmm``, and the temperature's closed-form gradient equals autograd's through the α loss.
Within a tolerance: whole updates equal a textbook SAC update (Haarnoja et al. 2018, "Soft Actor-Critic Algorithms
and Applications"; the losses of rll-research/BPref ``agent/sac.py``) with the single-tensor Adam, plain autograd
through an undetached critic, a separate α loss and a two-op Polyak average, written without any of the fast paths.
"""

from __future__ import annotations

import math

import pytest
import torch
from torch.nn import functional as F

from flora.agents.replay import ReplayBatch
from flora.agents.sac import LOG_STD_MAX, LOG_STD_MIN, SAC, BatchedMLP, SACParams, _OutputLayer

D_O, D_A = 17, 6  # cheetah-run; the CPU preset's 256x2 nets and batch 256 are SACParams' defaults
# The plain formulation rounds differently (its Normal log-density and its Polyak average; Adam is the same):
# weights whose gradient is near zero move by up to ~3e-6 apart in Adam's first, sign-like step. A wrong gradient
# would move a weight by ~lr = 5e-4. bf16 rounding compounds such differences, so bf16 compares fewer updates.
RTOL, ATOL = 1e-4, 1e-5


def _grads(fn, *inputs: torch.Tensor) -> list[torch.Tensor]:
    leaves = [t.detach().clone().requires_grad_(True) for t in inputs]
    out = fn(*leaves)
    g = torch.Generator().manual_seed(7)
    upstream = torch.randn(out.shape, generator=g) / out.shape[1]
    upstream[:, ::5] = 0.0  # exact zeros, as the min over the twin Qs sends to the critic it did not pick
    out.backward(upstream)
    grads = []
    for t in leaves:
        assert t.grad is not None
        grads.append(t.grad)
    return grads


@pytest.mark.parametrize("n,rows,hidden,cols", [(2, 256, 256, 1), (1, 256, 256, 12), (2, 64, 32, 1), (1, 3, 32, 4)])
@pytest.mark.parametrize("bf16_inputs", [False, True])
def test_output_layer_gradients_are_autograds_bit_for_bit(n, rows, hidden, cols, bf16_inputs):
    g = torch.Generator().manual_seed(rows + cols)
    x = torch.relu(torch.randn(n, rows, hidden, generator=g))
    if bf16_inputs:  # the bf16 agent feeds the fp32 layer its bf16 activations, upcast
        x = x.bfloat16().float()
    w = torch.randn(n, hidden, cols, generator=g) * 0.1
    w[:, ::7] = 0.0
    b = torch.randn(n, 1, cols, generator=g)
    fast = _grads(_OutputLayer.apply, x, w, b)
    ref = _grads(torch.baddbmm, b, x, w)
    for got, want in zip(fast, [ref[1], ref[2], ref[0]]):
        assert got.shape == want.shape
        assert torch.equal(got, want)
        assert torch.equal(torch.signbit(got), torch.signbit(want))  # even the zeros' signs
    with torch.no_grad():
        assert torch.equal(_OutputLayer.apply(x, w, b), torch.baddbmm(b, x, w))


def test_the_temperature_gradient_is_autograds_bit_for_bit():
    g = torch.Generator().manual_seed(0)
    for _ in range(200):
        log_alpha = torch.tensor(math.log(0.1) + float(torch.randn((), generator=g)), requires_grad=True)
        logp = torch.randn(256, generator=g) * 3
        (log_alpha.exp() * (-logp - -float(D_A))).mean().backward()
        alpha = log_alpha.detach().exp()
        closed = ((-logp - -float(D_A)) / logp.shape[0]).sum() * alpha  # as SAC.update writes it
        assert torch.equal(closed, log_alpha.grad)


# ------------------------------------------------------------------------------------------------ whole update

def _plain_mlp(net: BatchedMLP, x: torch.Tensor) -> torch.Tensor:
    """The textbook forward: ReLU layers, the output layer in fp32, autograd through everything."""
    last = len(net.weights) - 1
    for j, (w, b) in enumerate(zip(net.weights, net.biases)):
        if j < last:
            x = F.relu(torch.baddbmm(b, x, w))
        else:
            with torch.autocast("cpu", enabled=False):
                x = torch.baddbmm(b, x.float(), w)
    return x


def _plain_sample(r: SAC, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    mu, log_std = _plain_mlp(r.actor, obs.unsqueeze(0))[0].float().chunk(2, dim=-1)
    log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (torch.tanh(log_std) + 1.0)
    u = mu + log_std.exp() * r._noise(mu.shape)
    logp = torch.distributions.Normal(mu, log_std.exp()).log_prob(u).sum(-1)
    logp = logp - (2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))).sum(-1)  # log(1 - tanh(u)^2), stably
    return torch.tanh(u), logp


def _plain_q(net: BatchedMLP, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
    return _plain_mlp(net, torch.cat([obs, act], -1).unsqueeze(0).expand(2, -1, -1))[..., 0].float()


class PlainSAC:
    """SAC's update as the paper states it, on a copy of an agent's state (its Generator too)."""

    def __init__(self, r: SAC):
        self.r = r
        self.critic_opt = torch.optim.Adam(r.critic.parameters(), lr=r.p.lr, foreach=False)
        self.actor_opt = torch.optim.Adam(r.actor.parameters(), lr=r.p.lr, foreach=False)
        self.alpha_opt = torch.optim.Adam([r.log_alpha], lr=r.p.alpha_lr, betas=(0.9, 0.999), foreach=False)

    def update(self, batch: ReplayBatch) -> None:
        r, p = self.r, self.r.p
        obs, act, rew, next_obs, not_done = batch
        assert rew is not None
        alpha = r.log_alpha.exp().detach()
        with r._autocast():
            with torch.no_grad():
                next_a, next_logp = _plain_sample(r, next_obs)
                v = _plain_q(r.critic_target, next_obs, next_a).min(0).values - alpha * next_logp
                target = rew + p.discount * not_done * v
            q = _plain_q(r.critic, obs, act)
            critic_loss = F.mse_loss(q[0], target) + F.mse_loss(q[1], target)
        self.critic_opt.zero_grad()
        critic_loss.backward()
        self.critic_opt.step()
        with r._autocast():
            a, logp = _plain_sample(r, obs)
            actor_loss = (alpha * logp - _plain_q(r.critic, obs, a).min(0).values).mean()
        self.actor_opt.zero_grad()
        actor_loss.backward()  # also fills critic gradients, which the next critic step zeroes
        self.actor_opt.step()
        alpha_loss = (r.log_alpha.exp() * (-logp.detach() - r.target_entropy)).mean()
        self.alpha_opt.zero_grad()
        alpha_loss.backward()
        self.alpha_opt.step()
        r.updates += 1
        if r.updates % p.target_every == 0:
            with torch.no_grad():
                for t, s in zip(r.critic_target.parameters(), r.critic.parameters()):
                    t.mul_(1.0 - p.tau).add_(p.tau * s)


def _batch(seed: int, n: int = 256) -> ReplayBatch:
    g = torch.Generator().manual_seed(seed)
    return ReplayBatch(obs=torch.randn(n, D_O, generator=g), act=torch.rand(n, D_A, generator=g) * 2 - 1,
                       reward=torch.rand(n, generator=g), next_obs=torch.randn(n, D_O, generator=g),
                       not_done=(torch.rand(n, generator=g) > 0.1).float())


@pytest.mark.parametrize("bf16,updates", [(False, 5), (True, 3)])
def test_updates_match_the_plain_formulation_within_tolerance(bf16, updates):
    fast = SAC(SACParams(D_O, D_A, bf16=bf16), seed=3, threads=1)
    ref = SAC(SACParams(D_O, D_A, bf16=bf16), seed=3, threads=1)
    plain = PlainSAC(ref)
    for step in range(updates):
        b = _batch(step)
        fast.update(b)
        plain.update(b)
        for name in ("actor", "critic", "critic_target"):
            for (k, x), y in zip(getattr(fast, name).state_dict().items(), getattr(ref, name).state_dict().values()):
                torch.testing.assert_close(x, y, rtol=RTOL, atol=ATOL, msg=f"{name}.{k} after {step + 1} updates")
        torch.testing.assert_close(fast.log_alpha.detach(), ref.log_alpha.detach(), rtol=RTOL, atol=ATOL)
        # Adam is blind to a gradient's scale, so the closed-form α gradient is also compared directly
        torch.testing.assert_close(fast.log_alpha.grad, ref.log_alpha.grad, rtol=RTOL, atol=1e-7)
    assert torch.equal(fast.gen.get_state(), ref.gen.get_state())  # the same noise draws, in the same order
