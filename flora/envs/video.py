"""Clips of a policy acting in a task, so a style can be watched: frames from the env's offscreen renderer
(:meth:`flora.envs.base.FloraEnv.render`), written as an H.264 MP4 by imageio's ffmpeg plugin (imageio-ffmpeg
ships its own ffmpeg binary; the ``render`` extra installs both).

Policies are what flora trains or ships: a SAC actor of a snapshot set (the bank agents), the agent of an online
run's checkpoint (``flora train --out DIR``), or uniform random actions.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Callable, Protocol

import numpy as np

from flora.errors import ConfigError, DataError


class Policy(Protocol):
    def act(self, obs: np.ndarray) -> np.ndarray:
        """(obs_dim,) float32 -> (act_dim,) action in [-1, 1]."""
        ...


class RandomPolicy:
    """Uniform actions in [-1, 1] from its own seeded generator."""

    def __init__(self, act_dim: int, seed: int):
        self.act_dim, self.rng = int(act_dim), np.random.default_rng(seed)

    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.rng.uniform(-1.0, 1.0, self.act_dim).astype(np.float32)


def snapshot_policy(env: str, directory: str | None, step: int | None) -> tuple[Policy, str]:
    """The actor saved at env step ``step`` (default: the last, most competent one) of a snapshot set (default:
    the set shipped for ``env``); returns (policy, a label)."""
    from flora.agents.policy import NumpyActor
    from flora.agents.snapshots import default_dir, load_snapshots
    from flora.envs import registry

    folder = Path(directory) if directory else default_dir(env)
    snaps = load_snapshots(folder, env)
    chosen = snaps[-1] if step is None else next((s for s in snaps if s.step == step), None)
    if chosen is None:
        raise ConfigError("--snapshot", f"{folder} has snapshots at steps {[s.step for s in snaps]}, not {step}")
    return NumpyActor(chosen.weights, registry.spec(env).act_dim), f"snapshot at step {chosen.step} of {folder}"


def run_policy(run_dir: str) -> tuple[Policy, str, str]:
    """The SAC agent of an online run's last checkpoint; returns (policy, its env, a label)."""
    from flora.agents.policy import NumpyActor
    from flora.agents.sac import SAC
    from flora.config import trial_config
    from flora.envs import registry
    from flora.online.checkpoint import CKPT, load
    from flora.online.trial import sac_params

    meta = Path(run_dir) / CKPT / "meta.json"
    try:
        config = json.loads(meta.read_text())["config"]
    except (OSError, ValueError, KeyError) as exc:
        raise DataError(f"--run: {meta} is not an online run's checkpoint ({exc})") from None
    cfg = trial_config(config)
    spec = registry.spec(cfg.env.name)
    state = load(Path(run_dir), config)
    agent = SAC(sac_params(cfg, spec.obs_dim, spec.act_dim, spec.suite), seed=0, device="cpu")
    agent.load_state_dict(state["agent"])
    step = state["meta"].get("step", "?")
    return NumpyActor(agent.actor_numpy(), spec.act_dim), spec.name, f"agent of {run_dir} at step {step}"


def record(env_name: str, policy: Policy, steps: int, seed: int, width: int = 320, height: int = 240,
           on_frame: Callable[[int], None] | None = None) -> tuple[list[np.ndarray], dict[str, Any]]:
    """``steps`` frames of ``policy`` from a fresh episode seeded by ``seed`` (a new episode starts when one
    ends), the first frame after the first step; returns (frames, stats: returns of the original reward and of
    every style over the clip, the frame rate)."""
    from flora.envs import registry

    env = registry.make(env_name, seed, render_mode="rgb_array", width=width, height=height)
    try:
        obs, _ = env.reset(seed=seed)
        frames: list[np.ndarray] = []
        totals: dict[str, float] = {"original": 0.0}
        for t in range(steps):
            obs, reward, terminated, truncated, info = env.step(policy.act(obs))
            totals["original"] += float(reward)
            for name, value in info["styles"].items():
                totals[name] = totals.get(name, 0.0) + float(value)
            frame = env.render()
            assert frame is not None  # rgb_array mode
            frames.append(frame)
            if on_frame is not None:
                on_frame(t)
            if terminated or truncated:
                obs, _ = env.reset()
        return frames, {"returns": totals, "fps": int(env.metadata["render_fps"]), "steps": steps}
    finally:
        env.close()


def write_mp4(path: Path, frames: list[np.ndarray], fps: int) -> None:
    """Frames as an H.264 MP4 (yuv420p, which every browser and player shows), written atomically (ffmpeg writes
    a temp file beside ``path``, renamed over it once complete)."""
    import os

    try:
        import imageio.v2 as imageio
        import imageio_ffmpeg  # noqa: F401 - the plugin imageio writes MP4 with
    except ModuleNotFoundError as exc:
        raise ConfigError("--out", f"writing video needs {exc.name}: pip install 'flora-rl[render]'") from None
    tmp = path.with_name(f".{path.name}.part.mp4")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        ims: list[Any] = list(frames)
        imageio.mimwrite(str(tmp), ims, fps=fps, codec="libx264", pixelformat="yuv420p", macro_block_size=8)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
