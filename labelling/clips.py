"""Clips of queued segments: re-rendered from per-step physics states (qpos), cached as MP4 files.

A queued pair names its bank by path and content hash and each side by (episode id, start step, length)
(:meth:`flora.preferences.human.HumanOracle.segments`). A bank that stores ``physics`` (qpos per step, after the
step: :class:`flora.preferences.bank.SegmentBank`) can show any segment again: set the model's qpos, run
``mj_forward`` (MuJoCo computes positions from qpos alone, so velocities are not needed for a frame;
https://mujoco.readthedocs.io/en/stable/APIreference/APIfunctions.html#mj-forward) and render with the task's
camera (:meth:`flora.envs.base.FloraEnv.render`). Banks without it (collected before physics was stored) have no
clips, and the page says so. An online trial's pairs come from its replay buffer, which no file holds: each side
carries its qpos inline instead (``segment[side]["qpos"]``, with the task in ``segment["env"]``;
:mod:`flora.online.human`), rendered the same way.

Clips are cached under ``$FLORA_CACHE/clips``: a bank's by (bank hash, episode, start, length), an inline one by a
hash of its task and qpos. Both are immutable, so a clip never goes stale, and a clip asked twice (two pages, a
restarted server, a prefetch and then the page) is rendered once.
"""

from __future__ import annotations

import hashlib
import threading
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from flora.envs.video import render_env, render_qpos, render_segment

SIDES = ("first", "second")


def inline_qpos(segment: dict[str, Any], side: str) -> np.ndarray | None:
    """(L, nq) float64 qpos stored inline with ``segment[side]``, or None (a bank's segment)."""
    q = segment.get(side, {}).get("qpos")
    return None if q is None or not segment.get("env") else np.asarray(q, np.float64)


class ClipCache:
    """Renders and caches clips; ``clip(segment, side)`` is the app's clip hook, ``prefetch(segment)`` its
    render-ahead."""

    def __init__(self, directory: str | Path = ""):
        if not directory:
            from flora.cache import cache_root

            directory = cache_root() / "clips"
        self.dir = Path(directory)
        self._banks: dict[str, Any] = {}
        self._envs: dict[str, Any] = {}  # one open render env per task, reused by every clip of it
        # Every render runs on this one thread: an EGL/GL context is current on one thread only
        # (eglMakeCurrent fails with EGL_BAD_ACCESS elsewhere), and the web server answers from a thread pool.
        self._renderer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="flora-clips")
        self._queued: dict[Path, Future] = {}  # renders submitted and not finished, by output file
        # the web server's threads submit concurrently; reentrant: a future that is already done (or cancelled)
        # runs its done callback (_forget) at once, in the thread that holds the lock
        self._lock = threading.RLock()

    def close(self) -> None:
        def shut() -> None:
            for env in self._envs.values():
                env.close()
            self._envs.clear()

        with self._lock:  # prefetched clips nobody has asked for yet are not worth rendering on the way out
            for fut in list(self._queued.values()):
                fut.cancel()
        self._renderer.submit(shut).result()
        self._renderer.shutdown()

    def bank(self, path: str, digest: str) -> Any:
        from flora.errors import DataError
        from flora.preferences.bank import SegmentBank

        if digest not in self._banks:
            bank = SegmentBank.load(path)
            if bank.content_hash() != digest:
                raise DataError(f"bank {path} is not the bank the trial asked from (content hash differs)")
            self._banks[digest] = bank
        return self._banks[digest]

    @staticmethod
    def renderable(segment: dict[str, Any]) -> bool:
        """Whether ``segment`` names what a clip is rendered from: a bank (which may still lack physics states:
        :meth:`clip` says) or inline qpos on both sides."""
        if segment.get("bank_path") and segment.get("bank_hash"):
            return True
        return all(inline_qpos(segment, side) is not None for side in SIDES)

    def path(self, segment: dict[str, Any], side: str) -> Path:
        q = None if segment.get("bank_hash") else inline_qpos(segment, side)
        if q is not None:  # the task and every qpos bit: the same states render the same clip
            h = hashlib.sha256(f"{segment['env']}\x00{q.shape}\x00".encode() + q.tobytes()).hexdigest()[:32]
            return self.dir / "inline" / f"{h}.mp4"
        s = segment[side]
        return self.dir / segment["bank_hash"][:32] / f"e{s['episode']}-s{s['start']}-l{segment['length']}.mp4"

    def clip(self, segment: dict[str, Any], side: str) -> Path | None:
        """The MP4 of ``segment[side]``, rendered on first use (or waited for, when a prefetch queued it); None
        where nothing to render it from is stored (no bank and no inline qpos, or a bank without physics)."""
        if not self.renderable(segment):
            return None
        out = self.path(segment, side)
        if out.is_file():
            return out
        return self._submit(segment, side, out).result()

    def prefetch(self, segment: dict[str, Any]) -> None:
        """Queue the renders of both sides of ``segment`` on the render thread and return at once. A side already
        rendered or already queued is not queued again; a render that fails here fails again when :meth:`clip`
        asks for it, where the error is seen."""
        if not self.renderable(segment):
            return
        for side in SIDES:
            out = self.path(segment, side)
            if not out.is_file():
                self._submit(segment, side, out)

    def _submit(self, segment: dict[str, Any], side: str, out: Path) -> Future:
        """The render of ``out``: the one already queued, or a new one."""
        with self._lock:
            fut = self._queued.get(out)
            if fut is None or fut.cancelled():
                fut = self._queued[out] = self._renderer.submit(self._render, segment, side, out)
                fut.add_done_callback(lambda f: self._forget(out, f))
            return fut

    def _forget(self, out: Path, fut: Future) -> None:
        with self._lock:
            if self._queued.get(out) is fut:
                del self._queued[out]

    def _render(self, segment: dict[str, Any], side: str, out: Path) -> Path | None:
        if out.is_file():  # a request queued behind the one that rendered it
            return out
        qpos = None if segment.get("bank_hash") else inline_qpos(segment, side)
        if qpos is not None:
            env_name = segment["env"]
        else:
            bank = self.bank(segment["bank_path"], segment["bank_hash"])
            if getattr(bank, "physics", None) is None:
                return None
            env_name = bank.env
        if env_name not in self._envs:
            self._envs[env_name] = render_env(env_name)
        if qpos is not None:
            frames, fps = render_qpos(env_name, qpos, self._envs[env_name])
        else:
            s = segment[side]
            frames, fps = render_segment(bank, int(s["episode"]), int(s["start"]), int(segment["length"]),
                                         self._envs[env_name])
        from flora.envs.video import write_mp4

        write_mp4(out, frames, fps)  # atomic: a reader sees a whole clip or none
        return out
