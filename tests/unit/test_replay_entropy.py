"""Replay buffer (lazy rewards, queries from recent episodes) and the k-NN state-entropy reward (issue #6, item 2)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from flora.agents.entropy import RunningMeanStd, knn_distance, knn_distance_reference
from flora.agents.replay import ReplayBuffer

STYLES = ("a", "b")


def fill(buf: ReplayBuffer, steps: int, episode_len: int, labelled: bool = True) -> None:
    for i in range(steps):
        ep, t = divmod(i, episode_len)
        buf.add(np.full(3, i, np.float32), np.full(2, t, np.float32), np.full(3, i + 1, np.float32), False,
                float(i), [float(t), -float(t)], ep, t, reward=float(i) if labelled else None)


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
    assert float(s["obs"][:, 0].max()) < 30  # the 5 pending rows are never drawn
    np.testing.assert_array_equal(s["reward"].numpy(), s["obs"][:, 0].numpy() * 2)
    n = buf.relabel(lambda z: -z[:, 0])
    assert n == 35 and buf.ready == 35 and float(buf.reward[34]) == -34


def test_wrapped_buffer_samples_only_stored_labelled_rows():
    buf = ReplayBuffer(20, 3, 2, STYLES)
    fill(buf, 50, 10)
    assert buf.size == 20 and buf.ready == 20
    s = buf.sample(1000, torch.Generator().manual_seed(1))
    assert float(s["obs"][:, 0].min()) >= 30  # rows 0..29 were overwritten


def test_query_segments_stay_within_one_episode_of_the_recent_ones():
    buf = ReplayBuffer(200, 3, 2, STYLES, "b")
    fill(buf, 120, 25)  # episodes 0..3 complete, episode 4 running (20 steps)
    pairs = buf.sample_pairs(64, 10, np.random.default_rng(0), recent=2)
    for half in (pairs.first, pairs.second):
        assert set(half.episode.tolist()) <= {3, 4}  # episode 4 has 20 >= 10 steps, so it counts
        steps = half.act[:, :, 0]  # act = t within the episode
        np.testing.assert_array_equal(np.diff(steps, axis=1), 1)
        np.testing.assert_array_equal(half.style, -steps)  # the oracle's style column is "b"
        np.testing.assert_array_equal(steps[:, 0], half.start)
    with pytest.raises(ValueError, match="no stored episode"):
        buf.sample_pairs(1, 30, np.random.default_rng(0), recent=2)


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
    b = ReplayBuffer(50, 3, 2, STYLES)
    b.load_state_dict(a.state_dict())
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    assert all(torch.equal(x, y) for x, y in zip(a.sample(8, g1).values(), b.sample(8, g2).values()))


@pytest.mark.parametrize("n,chunk", [(700, 16384), (700, 128), (50, 7)])
def test_knn_matches_the_reference_formulation(n, chunk):
    g = torch.Generator().manual_seed(0)
    buf = torch.randn(n, 24, generator=g)
    x = buf[torch.randperm(n, generator=g)[:32]]
    ours = knn_distance(x, buf, k=5, chunk=chunk)
    ref = knn_distance_reference(x, buf, k=5)
    np.testing.assert_allclose(ours.numpy(), ref.numpy(), rtol=1e-4, atol=1e-4)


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
