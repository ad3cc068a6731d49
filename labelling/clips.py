"""Clips of queued segments: re-rendered from the bank's per-step physics states, cached as MP4 files.

A queued pair names its bank by path and content hash and each side by (episode id, start step, length)
(:meth:`flora.preferences.human.HumanOracle.segments`). A bank that stores ``physics`` (qpos per step, after the
step: :class:`flora.preferences.bank.SegmentBank`) can show any segment again: set the model's qpos, run
``mj_forward`` (MuJoCo computes positions from qpos alone, so velocities are not needed for a frame;
https://mujoco.readthedocs.io/en/stable/APIreference/APIfunctions.html#mj-forward) and render with the task's
camera (:meth:`flora.envs.base.FloraEnv.render`). Banks without it (collected before physics was stored) have no
clips, and the page says so.

Clips are cached under ``$FLORA_CACHE/clips`` by (bank hash, episode, start, length): the bank is immutable, so a
clip never goes stale, and a clip asked twice (two pages, a restarted server) is rendered once.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from flora.envs.video import render_env, render_segment


class ClipCache:
    """Renders and caches clips; ``clip(segment, side)`` is the app's clip hook."""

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

    def close(self) -> None:
        def shut() -> None:
            for env in self._envs.values():
                env.close()
            self._envs.clear()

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

    def path(self, segment: dict[str, Any], side: str) -> Path:
        s = segment[side]
        return self.dir / segment["bank_hash"][:32] / f"e{s['episode']}-s{s['start']}-l{segment['length']}.mp4"

    def clip(self, segment: dict[str, Any], side: str) -> Path | None:
        """The MP4 of ``segment[side]``, rendered on first use; None where the bank stores no physics states."""
        if not segment.get("bank_path") or not segment.get("bank_hash"):
            return None
        out = self.path(segment, side)
        if out.is_file():
            return out
        return self._renderer.submit(self._render, segment, side, out).result()

    def _render(self, segment: dict[str, Any], side: str, out: Path) -> Path | None:
        if out.is_file():  # a request queued behind the one that rendered it
            return out
        bank = self.bank(segment["bank_path"], segment["bank_hash"])
        if getattr(bank, "physics", None) is None:
            return None
        s = segment[side]
        if bank.env not in self._envs:
            self._envs[bank.env] = render_env(bank.env)
        frames, fps = render_segment(bank, int(s["episode"]), int(s["start"]), int(segment["length"]),
                                     self._envs[bank.env])
        from flora.envs.video import write_mp4

        write_mp4(out, frames, fps)  # atomic: a reader sees a whole clip or none
        return out
