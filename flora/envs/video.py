"""Clips of a policy acting in a task, so a style can be watched: frames from the env's offscreen renderer
(:meth:`flora.envs.base.FloraEnv.render`), written as an H.264 MP4 by imageio's ffmpeg plugin (imageio-ffmpeg
ships its own ffmpeg binary; the ``render`` extra installs both).

Policies are what flora trains or ships: a SAC actor of a snapshot set (the bank agents), the agent of an online
run's checkpoint (``flora train --out DIR``), a policy artifact (below), or uniform random actions.

A policy artifact is the final deterministic actor of an online sweep trial, which the sweep controller logs as
``policy/seed<k>`` of the trial's MLflow run (:func:`save_policy`; ``flora render --policy runs:/RUN/policy/seed0``
and the clips of ``flora report``). It is a folder of

  actor.safetensors   the actor of :meth:`flora.agents.sac.SAC.actor_numpy` (fp32, no pickle)
  policy.json         format, task, obs/act sizes, the actor file's sha256, method, style, seed, env steps

and loading checks the hash, the task, every layer's shape against the task's sizes and every weight for
finiteness (:func:`flora.agents.snapshots.check_actor`): a downloaded folder is data, never code.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Callable, Protocol

import numpy as np

from flora.errors import ConfigError, DataError

# The result key of an online trial's final actor weights (dict of numpy arrays, SAC.actor_numpy): like the adapted
# reward (flora.trial.REWARD_STATE) it travels in the result across the trial's process boundary and is stored as
# files by whoever receives it, never as JSON.
POLICY_STATE = "policy_state"
POLICY_FORMAT = 1
POLICY_MANIFEST, POLICY_FILE = "policy.json", "actor.safetensors"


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


def save_policy(directory: str | Path, result: dict[str, Any]) -> Path:
    """An online trial result's final actor (``result[POLICY_STATE]``) as a policy artifact folder (module
    docstring); the manifest is written last, so a folder without one was never finished."""
    from flora.agents.snapshots import check_actor, save_actor
    from flora.envs import registry
    from flora.files import write_text

    cfg = result["config"]
    spec = registry.spec(cfg["env"]["name"])
    weights = result[POLICY_STATE]
    check_actor(weights, spec.obs_dim, spec.act_dim, "the trial's final actor")
    folder = Path(directory)
    sha = save_actor(folder / POLICY_FILE, weights)
    manifest = {"format": POLICY_FORMAT, "kind": "flora-policy", "env": spec.name, "obs_dim": spec.obs_dim,
                "act_dim": spec.act_dim, "file": POLICY_FILE, "sha256": sha, "method": result.get("method", ""),
                "style": result.get("style", ""), "seed": cfg.get("seed"), "env_steps": result.get("env_steps")}
    write_text(folder / POLICY_MANIFEST, json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    return folder


def resolve_policy(source: str) -> Path:
    """A policy artifact's folder: ``source`` itself, or an MLflow artifact URI (``runs:/RUN/policy/seed0``)
    downloaded once through the resolvers the command line installs (:mod:`orchestration.artifacts`)."""
    from flora.rewards.identity import ARTIFACT_SCHEMES, URI_RESOLVERS

    if source.startswith(ARTIFACT_SCHEMES):
        for prefix, resolve in URI_RESOLVERS.items():
            if source.startswith(prefix):
                return resolve(source)
        raise ConfigError("--policy", f"{source} is an MLflow artifact URI, which needs flora's MLflow integration "
                                      "(the flora command line installs it; pip install 'flora-rl[sweeps]')")
    folder = Path(source)
    if not folder.is_dir():
        raise DataError(f"--policy: {folder} is not a policy folder (it holds {POLICY_MANIFEST} and {POLICY_FILE})")
    return folder


def load_policy(source: str | Path) -> tuple[Policy, str, str]:
    """The actor of a policy artifact (a folder or an MLflow URI); returns (policy, its env, a label).

    Raises:
      DataError: no or a malformed manifest, an unknown task, sizes that are not the task's, a file that
        differs from its sha256, wrong layer shapes or non-finite weights (the message names the folder).
    """
    from flora.agents.policy import NumpyActor
    from flora.agents.snapshots import load_actor
    from flora.envs import registry

    folder = resolve_policy(str(source))
    path = folder / POLICY_MANIFEST
    try:
        m = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise DataError(f"{path}: not a flora policy artifact ({exc})") from None
    need = {"format": int, "env": str, "obs_dim": int, "act_dim": int, "file": str, "sha256": str}
    if not isinstance(m, dict) or any(not isinstance(m.get(k), t) for k, t in need.items()):
        raise DataError(f"{path}: not a flora policy manifest (needs {', '.join(need)})")
    if m["format"] != POLICY_FORMAT:
        raise DataError(f"{path}: policy format {m['format']}, this flora reads format {POLICY_FORMAT}")
    try:
        spec = registry.spec(m["env"])
    except KeyError:
        raise DataError(f"{path}: unknown task {m['env']!r}") from None
    if (m["obs_dim"], m["act_dim"]) != (spec.obs_dim, spec.act_dim):
        raise DataError(f"{path}: sizes obs {m['obs_dim']} / act {m['act_dim']} are not {spec.name}'s "
                        f"({spec.obs_dim} / {spec.act_dim})")
    if m["file"] != POLICY_FILE:  # the manifest never names a path of its own choosing (no ../ escapes)
        raise DataError(f"{path}: the actor file must be {POLICY_FILE}, not {m['file']!r}")
    weights = load_actor(folder / POLICY_FILE, m["sha256"], spec.obs_dim, spec.act_dim)
    what = " ".join(str(m[k]) for k in ("method", "style") if m.get(k))
    label = f"policy {folder}" + (f" ({what}, seed {m.get('seed')}, {m.get('env_steps')} env steps)" if what else "")
    return NumpyActor(weights, spec.act_dim), spec.name, label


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


# ------------------------------------------------------------------------------------------------ bank segments
# A bank that stores ``physics`` (qpos per step, after the step: flora.preferences.bank.SegmentBank) can show any
# of its segments again: set the model's qpos, run ``mj_forward`` (MuJoCo computes positions from qpos alone, so
# velocities are not needed for a frame) and render with the task's camera. The labelling page
# (labelling.clips) and ``flora render --bank`` use these.
SEGMENT_WIDTH, SEGMENT_HEIGHT = 320, 240


def render_segment(bank: Any, episode: int, start: int, length: int, env: Any = None) -> tuple[list[np.ndarray], int]:
    """Frames of steps [start, start + length) of ``episode`` of ``bank`` from its stored qpos, and the fps."""
    rows = bank.episode_rows(episode)[start:start + length]
    return render_qpos(bank.env, bank.physics[rows], env)


def render_env(env_name: str, width: int = SEGMENT_WIDTH, height: int = SEGMENT_HEIGHT) -> Any:
    """A task env in rgb_array mode at the clip size, reset once (its model is all a clip needs)."""
    if not os.environ.get("DISPLAY"):
        os.environ.setdefault("MUJOCO_GL", "egl")  # as `flora render`: offscreen without a display
    from flora.envs import registry

    env = registry.make(env_name, 0, render_mode="rgb_array", width=width, height=height)
    env.reset(seed=0)
    return env


def render_qpos(env_name: str, qpos: np.ndarray, env: Any = None) -> tuple[list[np.ndarray], int]:
    """One frame per row of ``qpos`` (T, nq) in task ``env_name``'s camera, and the task's frame rate. ``env``: an
    open :func:`render_env` of that task to reuse (opening one and its first frame cost seconds in software GL)."""
    import mujoco

    own = env is None
    env = render_env(env_name) if own else env
    try:
        model, data = env.mj()
        frames = []
        for q in qpos:
            data.qpos[:] = q
            mujoco.mj_forward(model, data)
            frame = env.render()
            assert frame is not None  # rgb_array mode
            frames.append(frame.copy())
        return frames, int(env.metadata["render_fps"])
    finally:
        if own:
            env.close()
