"""The SAC agent, its replay buffer and the k-NN entropy on a torch device (flora/agents, flora/online).

Without a GPU, ``auto`` and ``cpu`` are the CPU and every result must be bitwise what it was before devices existed;
the buffer's GPU layout (one packed tensor) is exercised on the CPU through ``packed=True``. The last test runs the
agent and buffer on CUDA against the CPU and is skipped on machines without one.
"""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
import torch

from flora.agents.entropy import knn_distance
from flora.agents.replay import ReplayBatch, ReplayBuffer
from flora.agents.sac import SAC, SACParams
from flora.config import trial_config
from flora.errors import ConfigError
from flora.hardware import bf16_on, resolve_device
from flora.online import checkpoint as ckpt
from flora.online.trial import OnlineTrial
from flora.roles import InlineRoles, LearnerSpec
from flora.types import SegmentBatch
from tests.conftest import TINY_ONLINE

D_O, D_A = 5, 2
STYLES = ("a", "b")
HAS_CUDA = torch.cuda.is_available()


def params(**kw) -> SACParams:
    return SACParams(D_O, D_A, hidden=32, layers=2, batch=64, **{"bf16": False, **kw})


def batch(seed: int, n: int = 64) -> ReplayBatch:
    g = torch.Generator().manual_seed(seed)
    return ReplayBatch(obs=torch.randn(n, D_O, generator=g), act=torch.rand(n, D_A, generator=g) * 2 - 1,
                       reward=torch.randn(n, generator=g), next_obs=torch.randn(n, D_O, generator=g),
                       not_done=(torch.rand(n, generator=g) > 0.1).float())


def fill(buf: ReplayBuffer, steps: int, episode_len: int, labelled: bool = True, seed: int = 0) -> None:
    """Random transitions in ``episode_len``-step episodes; obs[0] = the ever-written index (to see which rows)."""
    rng = np.random.default_rng(seed)
    for i in range(steps):
        ep, t = divmod(i, episode_len)
        obs = rng.normal(size=buf.obs_dim).astype(np.float32)
        obs[0] = i
        buf.add(obs, rng.uniform(-1, 1, buf.act_dim).astype(np.float32),
                rng.normal(size=buf.obs_dim).astype(np.float32), bool(rng.random() < 0.05), float(rng.normal()),
                list(rng.normal(size=len(STYLES))), ep, t, reward=float(rng.normal()) if labelled else None,
                success=bool(rng.random() < 0.5), episode_end=t == episode_len - 1)


def fields(seg: SegmentBatch) -> tuple:
    return seg.obs, seg.act, seg.original, seg.style, seg.episode, seg.start


def same(a, b) -> bool:
    """Bitwise equality of two (nested) results: tensors, arrays, tuples, dicts, numbers."""
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a.cpu(), b.cpu())
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and np.array_equal(a, b)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    return a == b


# ------------------------------------------------------------------------------------------------ resolution
def test_cpu_and_auto_resolve_here_and_place_agent_and_buffer_there():
    assert resolve_device("cpu") == torch.device("cpu")
    auto = resolve_device("auto")
    assert auto.type == ("cuda" if HAS_CUDA else "cpu")
    for device in (resolve_device("cpu"), auto):
        agent = SAC(params(), seed=0, device=device)
        tensors = [*agent.actor.parameters(), *agent.critic.parameters(), *agent.critic_target.parameters(),
                   agent.log_alpha]
        assert all(t.device.type == device.type for t in tensors)
        buf = ReplayBuffer(50, D_O, D_A, STYLES, device=device)
        fill(buf, 20, 10)
        assert all(getattr(buf, f).device.type == device.type for f in ("obs", "act", "next_obs", "reward", "not_done"))
        # the oracle's and banks' columns stay on the host on every device
        assert all(getattr(buf, f).device.type == "cpu" for f in ("original", "styles", "success", "episode", "t"))
        b = buf.sample(8, torch.Generator().manual_seed(0))
        assert all(t is not None and t.device.type == device.type for t in b)
        m = agent.update(b)
        assert all(isinstance(v, float) for v in m.values())


@pytest.mark.skipif(HAS_CUDA, reason="needs a machine without CUDA")
def test_asking_for_cuda_without_one_names_the_key():
    with pytest.raises(ConfigError, match="resources.device"):
        resolve_device("cuda")
    trial = OnlineTrial(trial_config(copy.deepcopy(TINY_ONLINE), **{"resources.device": "cuda",
                                                                   "online.reward": "original"}))
    with pytest.raises(ConfigError, match="resources.device"):
        trial._build()


class _Stop(Exception):
    """Ends a trial's build once the learner spec is seen (no ψ0 bank to build)."""


@pytest.mark.parametrize("asked", ["auto", "cpu"])
def test_trial_builds_on_the_resolved_device_and_passes_the_asked_one_to_the_learner(monkeypatch, asked):
    roles, seen = InlineRoles(), []

    def learner(spec: LearnerSpec):
        seen.append(spec)
        raise _Stop

    monkeypatch.setattr(roles, "learner", learner)
    trial = OnlineTrial(trial_config(copy.deepcopy(TINY_ONLINE), **{"resources.device": asked}), roles)
    with pytest.raises(_Stop):
        trial._build()
    assert trial.device == resolve_device(asked)
    assert trial.agent.device == trial.buffer.device == trial.device
    assert seen[0].device == asked  # the learner's own process resolves it against the GPUs it sees


# ------------------------------------------------------------------------------------------------ CPU: bitwise
@pytest.mark.parametrize("device", ["cpu", torch.device("cpu")])
def test_an_explicit_cpu_agent_is_bitwise_the_default(device):
    a, b = SAC(params(), seed=3), SAC(params(), seed=3, device=device)
    assert b.noise_gen is b.gen  # on the CPU one Generator draws init and noise, as before devices existed
    assert same(a.state_dict(), b.state_dict())
    obs = np.linspace(-1, 1, D_O).astype(np.float32)
    for i in range(4):
        assert a.update(batch(i)) == b.update(batch(i))
        assert np.array_equal(a.act(obs), b.act(obs))
    a.reset_critic()
    b.reset_critic()
    assert a.update(batch(9)) == b.update(batch(9))
    assert same(a.state_dict(), b.state_dict()) and set(a.state_dict()) == set(b.state_dict())
    assert same(a.actor_numpy(), b.actor_numpy())
    assert all(v.dtype == np.float32 for v in b.actor_numpy().values())


def _old_sample(buf: ReplayBuffer, n: int, gen: torch.Generator) -> tuple:
    """``ReplayBuffer.sample`` as it was before devices existed (the indices of the caller's CPU Generator)."""
    idx = torch.randint(0, buf.ready, (n,), generator=gen)
    if buf.total > buf.capacity:
        idx = (idx + (buf.total - buf.size)) % buf.capacity
    return buf.obs[idx], buf.act[idx], buf.reward[idx], buf.next_obs[idx], buf.not_done[idx]


@pytest.mark.parametrize("steps", [30, 95])  # 95 > capacity: the wrapped buffer's offset
def test_sampling_gives_the_batch_of_before_for_the_same_generator_state(steps):
    default, cpu = ReplayBuffer(60, D_O, D_A, STYLES), ReplayBuffer(60, D_O, D_A, STYLES, device="cpu")
    packed = ReplayBuffer(60, D_O, D_A, STYLES, packed=True)
    for buf in (default, cpu, packed):
        fill(buf, steps, 10)
    g = torch.Generator().manual_seed(11)
    g.manual_seed(int(torch.randint(0, 2 ** 31, (1,), generator=g)))  # a state mid-stream, not a fresh seed
    want = _old_sample(default, 64, torch.Generator().set_state(g.get_state()))
    for buf in (default, cpu, packed):
        gen = torch.Generator().set_state(g.get_state())
        got = buf.sample(64, gen)
        assert same(tuple(got), want)
        ref = torch.Generator().set_state(g.get_state())
        torch.randint(0, buf.ready, (64,), generator=ref)
        assert torch.equal(gen.get_state(), ref.get_state())  # the Generator advanced by the one draw of before


def test_the_packed_layout_serves_bitwise_what_the_per_column_one_does():
    cols, packed = ReplayBuffer(60, D_O, D_A, STYLES, "b"), ReplayBuffer(60, D_O, D_A, STYLES, "b", packed=True)
    assert packed._packed is not None and cols._packed is None
    for buf in (cols, packed):
        fill(buf, 45, 10, labelled=False)
    assert same(cols.pending_inputs(), packed.pending_inputs())
    rewards = np.arange(45, dtype=np.float32) * 0.5
    for buf in (cols, packed):
        buf.set_rewards(rewards)
    assert same(cols.reward, packed.reward) and same(cols.not_done, packed.not_done)
    for buf in (cols, packed):
        for i in range(45, 100):  # past the capacity: wraps
            buf.add(np.full(D_O, i, np.float32), np.full(D_A, 0.1 * (i % 10), np.float32), np.zeros(D_O, np.float32),
                    i % 17 == 0, float(i), [float(i % 10), -float(i % 10)], i // 10, i % 10, reward=None,
                    episode_end=i % 10 == 9)
    assert same(cols.pending_inputs(), packed.pending_inputs())
    assert cols.relabel(lambda x: x[:, 0] - x[:, -1], chunk=7) == packed.relabel(lambda x: x[:, 0] - x[:, -1], chunk=7)
    for name in ("obs", "act", "next_obs", "reward", "not_done", "original", "styles", "success", "episode", "t"):
        assert same(getattr(cols, name), getattr(packed, name)), name
    g1, g2 = torch.Generator().manual_seed(4), torch.Generator().manual_seed(4)
    assert same(tuple(cols.sample(32, g1)), tuple(packed.sample(32, g2)))
    assert same(tuple(cols.sample_any(32, g1)), tuple(packed.sample_any(32, g2)))
    assert same(cols.episodes(), packed.episodes())
    p1 = cols.sample_pairs(16, 5, np.random.default_rng(0), recent=100)
    p2 = packed.sample_pairs(16, 5, np.random.default_rng(0), recent=100)
    assert same(fields(p1.first), fields(p2.first)) and same(fields(p1.second), fields(p2.second))
    assert isinstance(p2.first.obs, np.ndarray) and isinstance(p2.first.act, np.ndarray)
    t1, t2 = cols.trajectories(), packed.trajectories()
    assert len(t1) == len(t2) > 0
    for a, b in zip(t1, t2):
        assert same((a.obs, a.next_obs, a.act, a.original, a.styles, a.success),
                    (b.obs, b.next_obs, b.act, b.original, b.styles, b.success))
    s1, s2 = cols.state_dict(), packed.state_dict()
    assert same(s1, s2) and all(v.is_contiguous() for v in s2.values() if isinstance(v, torch.Tensor))
    back = ReplayBuffer(60, D_O, D_A, STYLES, "b", packed=True)
    back.load_state_dict(s1)  # a per-column state loads into the packed layout: the layout is not in the state
    assert same(back.state_dict(), s1) and back.complete_episodes() == cols.complete_episodes()
    s2["obs"][0, 0] = -1.0
    assert float(packed.obs[0, 0]) != -1.0  # the state is a copy, not a view of the storage


def test_a_transition_of_the_wrong_size_is_refused_by_the_packed_layout():
    buf = ReplayBuffer(10, D_O, D_A, STYLES, packed=True)
    with pytest.raises(ValueError, match="expected"):
        buf.add(np.zeros(D_O + 1), np.zeros(D_A), np.zeros(D_O), False, 0.0, [0.0, 0.0], 0, 0, reward=0.0)


def test_checkpoints_hold_host_tensors_and_load_back_bitwise(tmp_path: Path):
    agent = SAC(params(), seed=5)
    for i in range(3):
        agent.update(batch(i))
    buf = ReplayBuffer(40, D_O, D_A, STYLES)
    fill(buf, 25, 10)
    ckpt.save(tmp_path, {"config": {}}, agent.state_dict(), None, None, buf.state_dict())
    state = ckpt.load(tmp_path, {})
    tensors = [v for v in state["agent"]["actor"].values()] + list(state["buffer"].values())
    assert all(t.device.type == "cpu" for t in tensors if isinstance(t, torch.Tensor))
    assert isinstance(state["agent"]["alpha_opt"]["param_groups"][0]["betas"], tuple)
    again = SAC(params(), seed=99)
    again.load_state_dict(state["agent"])
    assert again.update(batch(7)) == agent.update(batch(7))
    back = ReplayBuffer(40, D_O, D_A, STYLES)
    back.load_state_dict(state["buffer"])
    assert same(back.state_dict(), buf.state_dict())


# ------------------------------------------------------------------------------------------------ CUDA
# fp32 on both sides (bf16 off, TF32 off): what may differ is the order of float32 reductions, so a few Adam steps
# agree to well within these (the learning rate, 3e-4 a step, bounds how far any weight can move)
RTOL, ATOL = 1e-4, 1e-5


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_agent_and_buffer_match_the_cpu_run_within_fp32_tolerance():
    cuda = resolve_device("cuda")
    precision = torch.get_float32_matmul_precision()
    torch.set_float32_matmul_precision("highest")  # no TF32: the comparison is fp32 against fp32
    try:
        agents = {d: SAC(params(), seed=1, device=d) for d in ("cpu", cuda)}
        assert agents[cuda].noise_gen.device.type == "cuda"
        assert same(agents["cpu"].actor_numpy(), agents[cuda].actor_numpy())  # init on the CPU: the same weights
        for d, a in agents.items():  # one noise stream for both: the CUDA Generator's differs from the CPU's by design
            noise = torch.Generator().manual_seed(2)
            a._noise = (lambda g, dev: lambda shape: torch.randn(shape, generator=g).to(dev))(noise, a.device)
        bufs = {d: ReplayBuffer(300, D_O, D_A, STYLES, "b", device=d) for d in ("cpu", cuda)}
        for b in bufs.values():
            fill(b, 250, 50, labelled=False)
        assert bufs[cuda]._packed is not None and bufs[cuda].obs.device.type == "cuda"
        assert same(bufs["cpu"].pending_inputs(), bufs[cuda].pending_inputs())
        for b in bufs.values():
            b.set_rewards(np.linspace(-1, 1, 250).astype(np.float32))
        gens = {d: torch.Generator().manual_seed(3) for d in bufs}
        for _ in range(5):
            batches = {d: bufs[d].sample(64, gens[d]) for d in bufs}
            assert same(tuple(batches["cpu"]), tuple(batches[cuda]))  # gathers are exact
            m_cpu, m_gpu = (agents[d].update(batches[d]) for d in ("cpu", cuda))
            np.testing.assert_allclose(list(m_gpu.values()), list(m_cpu.values()), rtol=RTOL, atol=ATOL)
        for k, v in agents["cpu"].actor_numpy().items():
            np.testing.assert_allclose(agents[cuda].actor_numpy()[k], v, rtol=RTOL, atol=ATOL)
        for p_cpu, p_gpu in zip(agents["cpu"].critic.parameters(), agents[cuda].critic.parameters()):
            np.testing.assert_allclose(p_gpu.detach().cpu().numpy(), p_cpu.detach().numpy(), rtol=RTOL, atol=ATOL)
        obs = np.linspace(-1, 1, D_O).astype(np.float32)
        act = agents[cuda].act(obs, deterministic=True)
        assert isinstance(act, np.ndarray) and act.dtype == np.float32
        np.testing.assert_allclose(act, agents["cpu"].act(obs, deterministic=True), rtol=RTOL, atol=ATOL)
        # the k-NN entropy on the buffer's device, exact to float32 rounding on both
        b_cpu, b_gpu = bufs["cpu"].sample_any(64, gens["cpu"]), bufs[cuda].sample_any(64, gens[cuda])
        r_cpu = knn_distance(b_cpu.obs, bufs["cpu"].obs[:250], chunk=64)
        r_gpu = knn_distance(b_gpu.obs, bufs[cuda].obs[:250], chunk=64)
        assert r_gpu.device.type == "cuda"
        np.testing.assert_allclose(r_gpu.cpu().numpy(), r_cpu.numpy(), rtol=RTOL, atol=ATOL)
        # relabelling writes the learner's numpy rewards back into device storage; everything leaving is host
        for b in bufs.values():
            b.relabel(lambda x: x.sum(1), chunk=64)
        assert same(bufs["cpu"].reward, bufs[cuda].reward)
        pairs = [b.sample_pairs(8, 10, np.random.default_rng(0), recent=100) for b in bufs.values()]
        assert same(fields(pairs[0].first), fields(pairs[1].first))
        assert all(t.device.type == "cpu" for t in bufs[cuda].state_dict().values() if isinstance(t, torch.Tensor))
        # a CUDA agent's state goes through a host checkpoint and back
        state = ckpt._on_host(agents[cuda].state_dict())
        again = SAC(params(), seed=8, device=cuda)
        again.load_state_dict(state)
        assert same(again.actor_numpy(), agents[cuda].actor_numpy())
        assert torch.equal(again.noise_gen.get_state(), agents[cuda].noise_gen.get_state())
        # bf16 autocast where the card has it: a step runs and reports finite floats
        if bf16_on(cuda, True):
            fast = SAC(params(bf16=True), seed=1, device=cuda)
            assert fast.bf16
            assert all(np.isfinite(v) for v in fast.update(bufs[cuda].sample(64, gens[cuda])).values())
    finally:
        torch.set_float32_matmul_precision(precision)
