"""Clips of queued segments: a segment re-rendered from its stored qpos looks as it did when it was collected."""

from __future__ import annotations

import os

import numpy as np
import pytest

from flora.preferences.bank import SegmentBank, collect_bank

os.environ.setdefault("MUJOCO_GL", "egl")


def test_a_segment_rerenders_from_its_qpos_as_the_live_env_drew_it():
    from flora.envs import registry
    from flora.envs.video import SEGMENT_HEIGHT as HEIGHT, SEGMENT_WIDTH as WIDTH, render_qpos

    env = registry.make("walker-walk", 3, render_mode="rgb_array", width=WIDTH, height=HEIGHT)
    try:
        env.reset(seed=3)
        rng = np.random.default_rng(0)
        live, qpos = [], []
        for _ in range(4):
            env.step(rng.uniform(-1, 1, env.action_space.shape))
            live.append(env.render())
            qpos.append(env.mj()[1].qpos.copy())
    finally:
        env.close()
    frames, fps = render_qpos("walker-walk", np.array(qpos))
    assert fps > 0 and len(frames) == 4
    for a, b in zip(live, frames):
        assert np.abs(a.astype(int) - b.astype(int)).mean() < 1.0  # same pose, same camera


def test_banks_store_physics_optionally_and_old_banks_keep_their_hash(tmp_path):
    bank = collect_bank("walker-walk", 120, "random", seed=1, progress=False)
    assert bank.physics is not None and bank.physics.shape[0] == len(bank)
    bank.save(tmp_path / "b.npz")
    loaded = SegmentBank.load(tmp_path / "b.npz")
    np.testing.assert_array_equal(loaded.physics, bank.physics)
    assert loaded.content_hash() == bank.content_hash()
    old = SegmentBank(bank.obs, bank.next_obs, bank.act, bank.original, bank.styles, bank.success, bank.episode,
                      bank.step, bank.meta)  # a bank as collected before physics was stored
    assert old.physics is None and old.content_hash() != bank.content_hash()
    old.save(tmp_path / "old.npz")
    assert SegmentBank.load(tmp_path / "old.npz").physics is None
    # two episodes of 60 steps: the split keeps each step's physics with it, and episode ids find it again
    two = SegmentBank(bank.obs, bank.next_obs, bank.act, bank.original, bank.styles, bank.success,
                      np.repeat([0, 1], 60), np.tile(np.arange(60), 2), bank.meta, physics=bank.physics)
    train, held = two.split(0.5, np.random.default_rng(0))
    e = int(train.episode[0])
    np.testing.assert_array_equal(train.physics[train.episode_rows(e)], two.physics[two.episode_rows(e)])


def test_clips_are_cached_and_absent_without_physics(tmp_path):
    pytest.importorskip("imageio_ffmpeg")
    from labelling.clips import ClipCache

    bank = collect_bank("walker-walk", 60, "random", seed=2, progress=False)
    bank.save(tmp_path / "b.npz")
    seg = {"bank_path": str(tmp_path / "b.npz"), "bank_hash": bank.content_hash(), "length": 3,
           "first": {"episode": 0, "start": 5}, "second": {"episode": 0, "start": 20}}
    cache = ClipCache(tmp_path / "clips")
    first = cache.clip(seg, "first")
    assert first is not None and first.stat().st_size > 0 and first.read_bytes()[4:8] == b"ftyp"
    mtime = first.stat().st_mtime_ns
    assert cache.clip(seg, "first").stat().st_mtime_ns == mtime  # rendered once
    old = SegmentBank(bank.obs, bank.next_obs, bank.act, bank.original, bank.styles, bank.success, bank.episode,
                      bank.step, bank.meta)
    old.save(tmp_path / "old.npz")
    assert ClipCache(tmp_path / "c2").clip({**seg, "bank_path": str(tmp_path / "old.npz"),
                                            "bank_hash": old.content_hash()}, "first") is None


def test_a_bank_without_physics_hashes_as_before_physics_existed():
    """The hash below is what flora's content_hash gave this bank before banks could store physics: ψ0 and D_orig
    cache keys of every existing bank depend on it."""
    n = 12
    r = np.arange(n * 3, dtype=np.float32).reshape(n, 3) / 7
    bank = SegmentBank(r, r + 1, r[:, :2] / 10, np.linspace(0, 1, n, dtype=np.float32),
                       {"walker/height": np.ones(n, np.float32)}, np.zeros(n, bool), np.repeat([0, 1], 6),
                       np.tile(np.arange(6), 2), {"env": "walker-walk", "created": "x"})
    assert bank.content_hash() == "2b76138991322ff53e62d7d557b529cc95aaeb84dd07918e3ca8864ea4b34a56"
