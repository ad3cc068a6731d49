"""Replay buffer (lazy rewards, queries from recent complete episodes) and the k-NN state-entropy reward."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from flora.agents.entropy import RunningMeanStd, knn_distance, knn_distance_reference
from flora.agents.replay import ReplayBuffer
from flora.seeding import make_rng

STYLES = ("a", "b")


def fill(buf: ReplayBuffer, steps: int, episode_len: int, labelled: bool = True) -> None:
    """``steps`` env steps of ``episode_len``-step episodes; obs = ever-written index, act = t in its episode."""
    for i in range(steps):
        ep, t = divmod(i, episode_len)
        buf.add(np.full(3, i, np.float32), np.full(2, t, np.float32), np.full(3, i + 1, np.float32), False,
                float(i), [float(t), -float(t)], ep, t, reward=float(i) if labelled else None,
                episode_end=t == episode_len - 1)


def episodes_drawn(buf: ReplayBuffer, length: int, recent: int, n: int = 400) -> set[int]:
    pairs = buf.sample_pairs(n, length, np.random.default_rng(0), recent=recent)
    return set(pairs.first.episode.tolist()) | set(pairs.second.episode.tolist())


def test_only_labelled_rows_are_sampled():
    buf = ReplayBuffer(100, 3, 2, STYLES, "b")
    fill(buf, 30, 10, labelled=False)
    assert buf.ready == 0
    with pytest.raises(RuntimeError):
        buf.sample(4, torch.Generator())
    x = buf.pending_inputs()
    assert x.shape == (30, 5)
    buf.set_rewards(x[:, 0] * 2)
    for i in range(30, 35):
        buf.add(np.full(3, i, np.float32), np.zeros(2, np.float32), np.zeros(3, np.float32), False, 0.0, [0, 0], 3, i - 30)
    assert buf.ready == 30 and buf.total == 35
    s = buf.sample(500, torch.Generator().manual_seed(0))
    assert float(s.obs[:, 0].max()) < 30  # the 5 pending rows are never drawn
    np.testing.assert_array_equal(s.reward.numpy(), s.obs[:, 0].numpy() * 2)
    n = buf.relabel(lambda z: -z[:, 0])
    assert n == 35 and buf.ready == 35 and float(buf.reward[34]) == -34


def test_wrapped_buffer_samples_only_stored_labelled_rows():
    buf = ReplayBuffer(20, 3, 2, STYLES)
    fill(buf, 50, 10)
    assert buf.size == 20 and buf.ready == 20
    s = buf.sample(1000, torch.Generator().manual_seed(1))
    assert float(s.obs[:, 0].min()) >= 30  # rows 0..29 were overwritten


def test_query_segments_stay_within_one_episode_of_the_recent_complete_ones():
    buf = ReplayBuffer(200, 3, 2, STYLES, "b")
    fill(buf, 120, 25)  # episodes 0..3 complete, episode 4 running (20 steps)
    pairs = buf.sample_pairs(64, 10, np.random.default_rng(0), recent=2)
    for half in (pairs.first, pairs.second):
        # B-Pref's get_queries never cuts from the running episode, though episode 4 has 20 >= 10 steps
        assert set(half.episode.tolist()) == {2, 3}
        steps = half.act[:, :, 0]  # act = t within the episode
        np.testing.assert_array_equal(np.diff(steps, axis=1), 1)
        np.testing.assert_array_equal(half.style, -steps)  # the oracle's style column is "b"
        np.testing.assert_array_equal(steps[:, 0], half.start)
    with pytest.raises(ValueError, match="no stored episode"):
        buf.sample_pairs(1, 30, np.random.default_rng(0), recent=2)


def test_queries_come_from_the_last_100_complete_episodes():
    buf = ReplayBuffer(1000, 3, 2, STYLES)
    fill(buf, 105 * 4 + 3, 4)  # episodes 0..104 complete, episode 105 running (3 steps)
    assert [e[0] for e in buf.complete_episodes()] == list(range(105))
    assert episodes_drawn(buf, 2, recent=100, n=2000) == set(range(5, 105))  # a FIFO of 100, uniform over it
    buf.add(np.zeros(3), np.zeros(2), np.zeros(3), False, 0.0, [0.0, 0.0], 105, 3, reward=0.0,
            episode_end=True)  # the step that ends episode 105 makes it complete at once
    assert episodes_drawn(buf, 2, recent=100, n=2000) == set(range(6, 106))


def test_before_any_episode_ends_the_running_one_serves():
    buf = ReplayBuffer(200, 3, 2, STYLES)
    fill(buf, 30, 50)  # episode 0 running, nothing complete yet (a short config's first round)
    assert buf.complete_episodes() == [] and episodes_drawn(buf, 10, recent=100) == {0}
    with pytest.raises(ValueError, match="no stored episode has 31 steps"):
        buf.sample_pairs(1, 31, np.random.default_rng(0), recent=100)
    later = ReplayBuffer(200, 3, 2, STYLES)
    fill(later, 80, 50)  # episode 0 ended at step 50; episode 1 runs with 30 steps
    assert [e[0] for e in later.complete_episodes()] == [0] and episodes_drawn(later, 10, recent=100) == {0}


def test_an_episode_cut_by_the_wrapped_buffer_is_not_complete():
    buf = ReplayBuffer(60, 3, 2, STYLES)
    fill(buf, 95, 25)  # rows 35..94 kept: episode 1 lost its first 10 steps, 2 complete, 3 running
    assert [e[0] for e in buf.episodes()] == [1, 2, 3]
    assert [e[0] for e in buf.complete_episodes()] == [2]
    assert episodes_drawn(buf, 5, recent=100) == {2}


def test_trajectories_are_the_complete_episodes_with_every_style():
    buf = ReplayBuffer(200, 3, 2, STYLES)
    fill(buf, 120, 25)
    trajs = buf.trajectories()
    assert [len(t) for t in trajs] == [25] * 4
    np.testing.assert_array_equal(trajs[1].styles["a"], np.arange(25))
    np.testing.assert_array_equal(trajs[1].obs[:, 0], np.arange(25, 50))


def test_buffer_state_round_trip():
    a = ReplayBuffer(50, 3, 2, STYLES)
    fill(a, 30, 10)
    running = ReplayBuffer(50, 3, 2, STYLES)
    fill(running, 25, 10)  # episode 2 running
    b = ReplayBuffer(50, 3, 2, STYLES)
    b.load_state_dict(running.state_dict())
    assert b.complete_episodes() == running.complete_episodes() == [(0, 0, 10), (1, 10, 10)]
    b = ReplayBuffer(50, 3, 2, STYLES)
    b.load_state_dict(a.state_dict())
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    assert all(torch.equal(x, y) for x, y in zip(a.sample(8, g1), b.sample(8, g2)))


@pytest.mark.parametrize("n,chunk", [(700, 16384), (700, 128), (50, 7)])
def test_knn_matches_the_reference_formulation(n, chunk):
    g = torch.Generator().manual_seed(0)
    buf = torch.randn(n, 24, generator=g)
    x = buf[torch.randperm(n, generator=g)[:32]]
    ours = knn_distance(x, buf, k=5, chunk=chunk)
    ref = knn_distance_reference(x, buf, k=5)
    np.testing.assert_allclose(ours.numpy(), ref.numpy(), rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("chunk,queries,offset", [(4096, 300, 0.2), (1000, 64, 0.2), (4096, 64, 50.0)])
def test_knn_is_exact_on_offset_low_spread_data(chunk, queries, offset):
    """Meta-World-like observations: coordinates around 0.2-0.8, a slow random walk, nearest neighbours
    ~1e-2 apart; the matmul expansion |x|^2 + |y|^2 - 2xy alone loses ~3e-2 relative here. Offsets of
    50-200 make the uncentred expansion's rounding exceed the neighbour distances: the candidate
    ranking itself then needs the centring."""
    rng = make_rng(0, "test-knn-offset-data", chunk, queries)
    n, d = 5000, 39  # 5000 = one full 4096-row tile + a ragged one + 8 rows outside every group
    walk = np.cumsum(1e-3 * rng.standard_normal((n, d)), axis=0)
    buf = torch.from_numpy((rng.uniform(offset, 4 * offset, d) + walk).astype(np.float32))
    x = buf[torch.from_numpy(rng.choice(n, queries, replace=False))]
    exact = torch.cdist(x.double(), buf.double(), compute_mode="donot_use_mm_for_euclid_dist").kthvalue(6, 1).values
    ours = knn_distance(x, buf, k=5, chunk=chunk).double()
    assert float(((ours - exact).abs() / exact).max()) < 1e-4


def test_knn_needs_k_plus_one_rows():
    with pytest.raises(ValueError, match="at least 6"):
        knn_distance(torch.zeros(1, 3), torch.zeros(5, 3), k=5)


def test_running_std_is_the_pooled_std():
    rs = RunningMeanStd(epsilon=0.0)
    rs.mean, rs.var, rs.count = 0.0, 0.0, 0.0
    parts = [torch.randn(n) * 3 + 1 for n in (10, 200, 37)]
    for p in parts:
        rs.update(p)
    allx = torch.cat(parts).numpy()
    assert rs.mean == pytest.approx(allx.mean(), rel=1e-5) and rs.std == pytest.approx(allx.std(), rel=1e-5)
