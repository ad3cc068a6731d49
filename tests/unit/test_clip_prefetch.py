"""ClipCache beyond banks: a segment's clip from the qpos its queued pair carries inline (online trials), and
prefetch, which queues a pair's renders on the render thread without waiting for them."""

from __future__ import annotations

import os
import threading
import time

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")  # before MuJoCo is imported (tests/unit/test_clips.py)

from labelling.clips import ClipCache  # noqa: E402


def walker_qpos(steps: int, seed: int) -> list[list[float]]:
    from flora.envs import registry

    env = registry.make("walker-walk", seed)
    try:
        env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        out = []
        for _ in range(steps):
            env.step(rng.uniform(-1, 1, env.action_space.shape))
            out.append(env.mj()[1].qpos.tolist())
        return out
    finally:
        env.close()


def inline(first, second, episode: int = 0) -> dict:
    """A queued online pair: no bank, the task, each side's qpos."""
    return {"bank_path": "", "bank_hash": "", "env": "walker-walk", "style": "walker/upright", "length": len(first),
            "first": {"episode": episode, "start": 0, "qpos": first},
            "second": {"episode": episode, "start": 5, "qpos": second}}


def test_a_clip_renders_from_inline_qpos_and_is_cached_by_its_task_and_states(tmp_path):
    pytest.importorskip("imageio_ffmpeg")
    a, b = walker_qpos(2, 1), walker_qpos(2, 2)
    seg = inline(a, b)
    cache = ClipCache(tmp_path / "clips")
    try:
        assert cache.renderable(seg)
        clip = cache.clip(seg, "first")
        assert clip is not None and clip.read_bytes()[4:8] == b"ftyp"
        mtime = clip.stat().st_mtime_ns
        # the same states in another pair (other ids) are the same clip, rendered once; other states are not
        assert cache.clip(inline(b, a, episode=7), "second") == clip and clip.stat().st_mtime_ns == mtime
        assert cache.path(seg, "second") != clip
        assert cache.path({**seg, "env": "cheetah-run"}, "first") != clip
        # nothing to render from: no bank and no qpos (or qpos without its task)
        bare = {**seg, "first": {"episode": 0, "start": 0}, "second": {"episode": 0, "start": 5}}
        assert not cache.renderable(bare) and cache.clip(bare, "first") is None
        assert cache.clip({**seg, "env": ""}, "first") is None
    finally:
        cache.close()


class SlowRenders:
    """Stands in for ClipCache._render: records each render, holds it until ``go`` is set, writes a stub file."""

    def __init__(self):
        self.go, self.calls = threading.Event(), []

    def __call__(self, segment, side, out):
        self.calls.append((out.name, side))
        assert self.go.wait(10)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_bytes(b"clip")
        return out


def drain(cache: ClipCache) -> None:
    """Wait until every render queued so far has run (the render thread runs them in order)."""
    cache._renderer.submit(lambda: None).result()


def test_prefetch_queues_both_sides_once_and_returns_at_once(tmp_path):
    cache = ClipCache(tmp_path / "clips")
    slow = SlowRenders()
    cache._render = slow  # type: ignore[method-assign]
    seg = inline([[0.0] * 9] * 3, [[1.0] * 9] * 3)
    try:
        t0 = time.monotonic()
        cache.prefetch(seg)
        cache.prefetch(seg)  # already queued: not queued twice
        assert time.monotonic() - t0 < 1.0  # the renders wait on `go`; prefetch did not
        got = {}
        page = threading.Thread(target=lambda: got.setdefault("clip", cache.clip(seg, "second")))
        page.start()  # the page asks for a side being prefetched: it waits for that render, it starts none
        time.sleep(0.05)
        assert page.is_alive()
        slow.go.set()
        page.join(5)
        assert got["clip"] == cache.path(seg, "second") and got["clip"].read_bytes() == b"clip"
        assert sorted(side for _, side in slow.calls) == ["first", "second"]
        cache.prefetch(seg)  # rendered already: nothing to queue
        drain(cache)
        assert cache.clip(seg, "first") == cache.path(seg, "first")
        assert len(slow.calls) == 2
        cache.prefetch({**seg, "first": {"episode": 0, "start": 0}})  # not renderable: nothing queued, no error
        drain(cache)
        assert len(slow.calls) == 2
    finally:
        cache.close()


def test_close_drops_prefetched_renders_nobody_asked_for(tmp_path):
    cache = ClipCache(tmp_path / "clips")
    slow = SlowRenders()
    cache._render = slow  # type: ignore[method-assign]
    cache.prefetch(inline([[0.0] * 9] * 3, [[1.0] * 9] * 3))
    cache.prefetch(inline([[2.0] * 9] * 3, [[3.0] * 9] * 3))
    time.sleep(0.05)  # the first render has started and holds the thread; three wait behind it
    threading.Timer(0.1, slow.go.set).start()
    cache.close()
    assert len(slow.calls) == 1
