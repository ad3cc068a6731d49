"""Soft Actor-Critic as PEBBLE runs it (docs/reference-notes.md, 'SAC'), written for small nets on a CPU.

The contract the online trial relies on (:class:`SAC`):

* ``act(obs (D_o,), deterministic) -> (D_a,)`` float32 in [-1, 1]; sampling draws from the agent's
  own torch Generator (never the global RNG), the deterministic action is ``tanh(mu)`` (the reference's eval).
* ``update(batch: dict of tensors) -> dict[str, float]`` one gradient step on critic, actor and
  temperature; ``batch`` = ``obs (B, D_o)``, ``act (B, D_a)``, ``reward (B,)``, ``next_obs (B, D_o)``,
  ``not_done (B,)`` where time-limit ends count as *not done* (the reference's ``not_done_no_max``).
* ``reset_critic()`` fresh Q, target and optimiser; actor and α kept (PEBBLE, after the first reward fit).
* ``state_dict()/load_state_dict()`` everything needed to resume, optimisers and RNG included.

Devices (``device``, resolved by the caller with :func:`flora.hardware.resolve_device`): networks, targets, log α
and optimiser state live there, and so must the batches. The weights are always *initialised* on the CPU from the
CPU Generator and then moved, so an agent starts from the same weights on every device. On the CPU the Generator
also draws the sampling noise, exactly as before devices existed; on a GPU the noise comes from a CUDA Generator
(seeded from ``seed``) so that no update waits on a host-to-device copy of it.

Why it is faster than a textbook implementation (measured in ``bench/agent.py``):
* the twin critics are one batched MLP (weights (2, in, out), ``torch.baddbmm``): one kernel per
  layer for both Qs instead of two;
* the actor loss reads the critic through *detached* weights, so its backward pass never computes
  critic weight gradients that would be thrown away;
* optional bfloat16 autocast for the matmuls (AMX on this CPU); losses, targets and optimiser
  state stay float32;
* the target network update is one fused ``torch._foreach_lerp_`` over all tensors;
* the narrow output layers get their gradients from faster kernels, bit for bit (:class:`_OutputLayer`), and the
  temperature's from its closed form, bit for bit, with no autograd graph.
"""

from __future__ import annotations

import contextlib
import copy
import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from flora.config import AgentConfig
from flora.hardware import autocast, bf16_on
from flora.agents.replay import ReplayBatch

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0  # reference sac.yaml; tanh-squashed into the range


_DEFAULTS = AgentConfig(preset="cpu").resolved("dm_control")


@dataclass(frozen=True)
class SACParams:
    """Resolved hyperparameters: what :meth:`flora.config.AgentConfig.resolved` gives for a suite, plus the sizes.
    The values are declared once, in :class:`flora.config.AgentConfig` and its presets; the defaults here are those
    of the CPU preset on DMC (for agents built directly, as tests and benchmarks do)."""

    obs_dim: int
    act_dim: int
    hidden: int = _DEFAULTS["hidden"]
    layers: int = _DEFAULTS["layers"]
    batch: int = _DEFAULTS["batch"]
    lr: float = _DEFAULTS["lr"]
    alpha_lr: float = _DEFAULTS["alpha_lr"]
    init_temperature: float = _DEFAULTS["init_temperature"]
    discount: float = _DEFAULTS["discount"]
    tau: float = _DEFAULTS["tau"]
    target_every: int = _DEFAULTS["target_every"]
    bf16: bool = _DEFAULTS["bf16"]


def _orthogonal(out_f: int, in_f: int, gen: torch.Generator) -> torch.Tensor:
    """An orthogonal (out_f, in_f) matrix from ``gen`` (QR of a Gaussian, sign-corrected: nn.init.orthogonal_)."""
    rows, cols = max(out_f, in_f), min(out_f, in_f)
    a = torch.randn(rows, cols, generator=gen)
    q, r = torch.linalg.qr(a)
    q = q * torch.sign(torch.diagonal(r))
    return (q if out_f >= in_f else q.T).contiguous()


class BatchedMLP(nn.Module):
    """``n`` independent ReLU MLPs evaluated together: x (n, B, in) -> (n, B, out).

    Weights are (n, in, out) so a layer is one ``baddbmm``. Orthogonal init, zero bias (reference).
    """

    def __init__(self, n: int, in_dim: int, hidden: int, layers: int, out_dim: int, gen: torch.Generator):
        super().__init__()
        dims = [in_dim] + [hidden] * layers + [out_dim]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for i, o in zip(dims[:-1], dims[1:]):
            w = torch.stack([_orthogonal(o, i, gen).T for _ in range(n)])
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(torch.zeros(n, 1, o)))

    def forward(self, x: torch.Tensor, detach: bool = False) -> torch.Tensor:
        last = len(self.weights) - 1
        for j, (w, b) in enumerate(zip(self.weights, self.biases)):
            if detach:
                w, b = w.detach(), b.detach()
            if j < last:
                x = torch.baddbmm(b, x, w).relu_()  # in place: baddbmm's backward never reads its output
            else:
                # The output layer always runs in fp32: Q-values of ~100 in bf16 would carry ~0.4 of
                # rounding noise, the size of a per-step reward, into every TD target.
                with torch.autocast(x.device.type, enabled=False):
                    x = _OutputLayer.apply(x.float(), w, b)
        return x


class _OutputLayer(torch.autograd.Function):
    """``baddbmm(b, x, w)`` for a narrow output layer (w (n, H, 1) or (n, H, 2 D_a)), with the gradients autograd
    would give, bit for bit, from faster kernels.

    With so few output columns the CPU ``bmm`` calls of ``baddbmm``'s autograd formula run a slow path (~80-110 µs
    for the twin critics' (2, 256, 256) x (2, 256, 1) products on one thread, where a broadcast multiply of the
    same size takes ~6 µs). Here dW = x^T g is computed as (g^T x)^T, whose kernel sums the same terms in the same
    order (~10 µs), and the one-column dx = g w^T, one product per entry, as a broadcast multiply. The forward stays
    ``baddbmm``: the faster kernels tried add the bias in another order. ``tests/unit/test_sac_speed_equivalence.py``
    pins the three gradients to autograd's, bit for bit.
    """

    @staticmethod
    def forward(ctx, x: torch.Tensor, w: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(x if ctx.needs_input_grad[1] else None, w if ctx.needs_input_grad[0] else None)
        return torch.baddbmm(b, x, w)

    @staticmethod
    def backward(ctx, g: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        x, w = ctx.saved_tensors
        gx = gw = gb = None
        if ctx.needs_input_grad[0]:
            if w.shape[-1] == 1:
                # + 0.0: the bmm sums from +0, so a -0 product comes out +0; this keeps even the zeros' signs
                gx = torch.mul(g, w.transpose(1, 2)).add_(0.0)
            else:
                gx = torch.bmm(g, w.transpose(1, 2))
        if ctx.needs_input_grad[1]:
            gw = torch.bmm(g.transpose(1, 2), x).transpose(1, 2)
        if ctx.needs_input_grad[2]:
            gb = g.sum(1, keepdim=True)  # what autograd's sum_to makes of the broadcast bias
        return gx, gw, gb


class SAC:
    """Tanh-Gaussian actor, twin critics, learnable temperature with target entropy −|A| (reference SAC)."""

    def __init__(self, params: SACParams, seed: int, threads: int | None = None,
                 device: torch.device | str = "cpu"):
        if threads is not None:
            torch.set_num_threads(int(threads))
        self.p = params
        self.device = torch.device(device)
        # only where the device multiplies bf16 in hardware (flora.hardware)
        self.bf16 = bf16_on(self.device, params.bf16)
        self.gen = torch.Generator().manual_seed(int(seed))  # weight init everywhere; noise on the CPU
        # A CUDA Generator cannot share the CPU one's stream; its own seed keeps GPU runs reproducible.
        self.noise_gen = self.gen if self.device.type == "cpu" else \
            torch.Generator(self.device).manual_seed(int(seed))
        p = params
        self.actor = BatchedMLP(1, p.obs_dim, p.hidden, p.layers, 2 * p.act_dim, self.gen).to(self.device)
        self.log_alpha = torch.tensor(math.log(p.init_temperature), requires_grad=True, device=self.device)
        self.target_entropy = -float(p.act_dim)
        self.actor_opt = self._adam(self.actor.parameters(), p.lr)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=p.alpha_lr, betas=(0.9, 0.999))
        self.reset_critic()
        self.updates = 0

    # ------------------------------------------------------------------ networks
    def reset_critic(self) -> None:
        """New critic, target and optimiser (PEBBLE's ``reset_critic``); actor and temperature are kept."""
        p = self.p
        self.critic = BatchedMLP(2, p.obs_dim + p.act_dim, p.hidden, p.layers, 1, self.gen).to(self.device)
        self.critic_target = BatchedMLP(2, p.obs_dim + p.act_dim, p.hidden, p.layers, 1, self.gen).to(self.device)
        self.critic_target.load_state_dict(self.critic.state_dict())
        for t in self.critic_target.parameters():
            t.requires_grad_(False)
        self.critic_opt = self._adam(self.critic.parameters(), self.p.lr)

    def _adam(self, params, lr: float) -> torch.optim.Adam:
        """Adam for the networks (PyTorch's defaults otherwise, as the reference), the multi-tensor kernel. The fused
        one makes one pass over parameters, gradients and moments where this one makes seven (on one CPU thread
        ~90 µs instead of ~220 µs per critic step, ~9% of a bf16 update) but rounds differently, by about an ulp a
        step, and training amplifies that: runs would no longer repeat those of before bit for bit."""
        return torch.optim.Adam(params, lr=lr, foreach=True)

    @property
    def alpha(self) -> torch.Tensor:
        return self.log_alpha.exp()

    def _autocast(self) -> contextlib.AbstractContextManager:
        return autocast(self.device, self.bf16)

    def _noise(self, shape: torch.Size) -> torch.Tensor:
        """Standard normal noise of ``shape`` on the agent's device (the only randomness after init)."""
        return torch.randn(shape, generator=self.noise_gen, device=self.device)

    def _policy(self, obs: torch.Tensor, detach: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """obs (B, D_o) -> (mu, log_std), each (B, D_a) float32."""
        out = self.actor(obs.unsqueeze(0), detach=detach)[0].float()
        mu, log_std = out.chunk(2, dim=-1)
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (torch.tanh(log_std) + 1.0)
        return mu, log_std

    def _sample(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterised tanh-Gaussian sample: (action (B, D_a), log_prob (B,))."""
        mu, log_std = self._policy(obs)
        std = log_std.exp()
        eps = self._noise(mu.shape)
        u = mu + std * eps
        a = torch.tanh(u)
        # log N(u; mu, std) - sum log(1 - tanh(u)^2), the latter in the stable softplus form
        logp = (-0.5 * eps.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        logp = logp - (2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))).sum(-1)
        return a, logp

    def _q(self, net: BatchedMLP, obs: torch.Tensor, act: torch.Tensor, detach: bool = False) -> torch.Tensor:
        """(2, B) twin Q values in float32."""
        x = torch.cat([obs, act], dim=-1).unsqueeze(0).expand(2, -1, -1)
        return net(x, detach=detach)[..., 0].float()

    # ------------------------------------------------------------------ acting
    @torch.no_grad()
    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        # one small copy each way per env step: the observation in, the action out
        o = torch.as_tensor(obs, dtype=torch.float32).reshape(1, -1).to(self.device)
        mu, log_std = self._policy(o)
        if deterministic:
            a = torch.tanh(mu)
        else:
            a = torch.tanh(mu + log_std.exp() * self._noise(mu.shape))
        return a[0].cpu().numpy().astype(np.float32)

    # ------------------------------------------------------------------ learning
    def update(self, batch: ReplayBatch) -> dict[str, float]:
        obs, act, rew, next_obs, not_done = batch
        if rew is None:
            raise ValueError("SAC update needs rewards: set the batch's reward (PEBBLE's unsupervised phase does)")
        p = self.p
        alpha = self.alpha.detach()
        with self._autocast():
            with torch.no_grad():
                next_a, next_logp = self._sample(next_obs)
                target_q = self._q(self.critic_target, next_obs, next_a).min(0).values - alpha * next_logp
                target = rew + p.discount * not_done * target_q
            q = self._q(self.critic, obs, act)
            critic_loss = (q - target.unsqueeze(0)).pow(2).mean(1).sum()  # sum of the two MSEs (reference)
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()

        with self._autocast():
            a, logp = self._sample(obs)
            q_pi = self._q(self.critic, obs, a, detach=True).min(0).values
            actor_loss = (alpha * logp - q_pi).mean()
        self.actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_opt.step()

        # The reference's α loss uses α, not log α (docs/reference-notes.md, 'SAC'): L = mean(α (-logp - H)).
        # Its gradient in closed form, dL/dlog α = sum((-logp - H) / B) α, is what autograd computes, in its
        # order (mean's backward scales by 1/B, exactly; mul's sums; exp's multiplies by α), without a graph.
        with torch.no_grad():
            self.log_alpha.grad = ((-logp.detach() - self.target_entropy) / logp.shape[0]).sum() * alpha
        self.alpha_opt.step()

        self.updates += 1
        if self.updates % p.target_every == 0:
            with torch.no_grad():
                torch._foreach_lerp_(list(self.critic_target.parameters()), list(self.critic.parameters()), p.tau)
        # one device-to-host copy for all five (each float() of a GPU tensor would be a copy and a sync)
        keys = ("sac/critic_loss", "sac/actor_loss", "sac/alpha", "sac/entropy", "sac/q")
        values = torch.stack([critic_loss.detach(), actor_loss.detach(), alpha, -logp.detach().mean(),
                              q.detach().mean()]).tolist()
        return dict(zip(keys, values))

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict:
        """Tensors on the agent's device (checkpoints copy them to the host); Generator states are CPU bytes."""
        out = {"actor": self.actor.state_dict(), "critic": self.critic.state_dict(),
               "critic_target": self.critic_target.state_dict(), "log_alpha": self.log_alpha.detach().clone(),
               "actor_opt": self.actor_opt.state_dict(), "critic_opt": self.critic_opt.state_dict(),
               "alpha_opt": self.alpha_opt.state_dict(), "gen": self.gen.get_state(), "updates": self.updates}
        if self.noise_gen is not self.gen:  # a CPU agent's state keeps exactly its old keys
            out["noise_gen"] = self.noise_gen.get_state()
        return out

    def load_state_dict(self, state: dict) -> None:
        """Loads a state from any device (a checkpoint's is on the CPU): modules, log α and Adam's moments are
        copied onto this agent's device."""
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.critic_target.load_state_dict(state["critic_target"])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        # deep copies: Adam keeps same-dtype state tensors as given, which would alias another agent's
        self.actor_opt.load_state_dict(copy.deepcopy(state["actor_opt"]))
        self.critic_opt.load_state_dict(copy.deepcopy(state["critic_opt"]))
        self.alpha_opt.load_state_dict(copy.deepcopy(state["alpha_opt"]))
        self.gen.set_state(state["gen"])
        if self.noise_gen is not self.gen and "noise_gen" in state:  # absent: a state saved by a CPU agent
            self.noise_gen.set_state(state["noise_gen"])
        self.updates = int(state["updates"])

    def actor_numpy(self) -> dict[str, np.ndarray]:
        """The actor's weights as numpy arrays: what crosses to evaluation workers (no tensors cross)."""
        return {k: v.detach().cpu().numpy().copy() for k, v in self.actor.state_dict().items()}

