"""EnvWorker: one task plus a behaviour policy, rolled out into frozen trajectories.

A plain class: ``orchestration/actors.py`` wraps it with ``ray.remote`` (as RLlib's
EnvRunnerGroup does); it never imports ray. Its messages are :class:`flora.types.Trajectory`
objects of numpy arrays, so they pickle cleanly.

Seeding (:mod:`flora.seeding`): the worker's physics seed is
``child_seed(seed, "env", worker_index)``, which evaluation episodes use. Each ``collect`` call reseeds the
physics from ``(collect seed, "collect")`` and the policy from ``(collect seed, "policy")``: its result depends
only on the task and the call's arguments, never on which worker runs it or on earlier calls. So a bank is the
same whichever worker, and however many, collected its episodes (:func:`flora.preferences.bank.collect_bank`),
and a restarted remote worker replays exactly.

Policy ``agents`` (or ``agents:DIR``) acts with SAC actor snapshots (:mod:`flora.agents.snapshots`)
through :class:`flora.agents.policy.NumpyActor`: numpy only, so a worker never imports torch to act.
The worker loads a snapshot set once (each file checked against its manifest's sha256) and keeps it.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from flora.envs import registry
from flora.seeding import child_seed, make_rng
from flora.types import Trajectory


class EnvWorker:
    """Owns one env; ``collect`` rolls out a behaviour policy in it.

    Args:
      env_name: a task name or alias from ``flora env list``.
      seed: the run's base seed; worker_index: this worker's position in its pool (0 = local).
    """

    def __init__(self, env_name: str, seed: int, worker_index: int = 0):
        self.task = registry.spec(env_name)
        self.seed = int(seed)
        self.worker_index = int(worker_index)
        self.env_seed = child_seed(self.seed, "env", self.worker_index)
        self.env = registry.make(self.task.name, self.env_seed)
        self._actors: dict[tuple[str, str], list] = {}  # (snapshot directory, set sha256) -> NumpyActors

    def snapshot_actors(self, directory: str = "") -> list:
        """The deterministic actors of the snapshot set in ``directory`` ("" = shipped for this task).

        Kept per (directory, manifest digest): a set rewritten in place is reloaded (and checked) on the
        next call, so a long-lived worker never collects with the weights a bank's meta no longer names.
        """
        from flora.agents.policy import NumpyActor
        from flora.agents.snapshots import default_dir, load_snapshots, set_digest

        path = directory or str(default_dir(self.task.name))
        key = (path, set_digest(path))
        if key not in self._actors:
            snaps = load_snapshots(path, self.task.name)
            self._actors = {key: [NumpyActor(s.weights, self.task.act_dim) for s in snaps]}  # keep one set
        return self._actors[key]

    def collect(self, steps: int, policy: str, seed: int,
                progress: Callable[[int], None] | None = None) -> list[Trajectory]:
        """Roll out ``steps`` env steps as consecutive episodes of behaviour policy ``policy``.

        Episodes run whole (``task.episode_len`` steps each) except the last, which is cut at
        ``steps`` when ``steps`` is not a multiple of the episode length: its final transition
        is then not a time-limit step, only the end of the data.

        Args:
          steps: total env steps (>= 0); policy: a kind of :func:`flora.preferences.policies.make_policy`,
            ``agents:DIR`` for the snapshot set in DIR (:func:`flora.preferences.policies.parse_policy`).
          seed: this call's seed (physics and policy reseeded from it alone, see the module docstring). progress: optional callback receiving the steps done per episode
            (local callers only; a Ray proxy is called without it).

        Returns:
          Trajectories in rollout order, each with obs/next_obs ``(T, D_o)`` float32, act
          ``(T, D_a)`` float32, original ``(T,)`` float32, styles name -> ``(T,)`` float32 for every
          style of the task, success ``(T,)`` bool. Arrays are read-only.
        """
        from flora.preferences.policies import AGENTS, make_policy, parse_policy  # preferences imports envs, not the reverse

        steps = int(steps)
        if steps < 0:
            raise ValueError(f"steps must be >= 0, got {steps}")
        task, env = self.task, self.env
        kind, directory = parse_policy(policy)
        actors = self.snapshot_actors(directory) if kind == AGENTS else None
        pi = make_policy(kind, task.act_dim, make_rng(int(seed), "policy"), actors)
        trajs: list[Trajectory] = []
        first = True
        while steps > 0:
            T = min(steps, task.episode_len)
            obs, _ = env.reset(seed=child_seed(int(seed), "collect") if first else None)
            first = False
            pi.reset()
            traj = self._episode(obs, pi, T)
            trajs.append(traj)
            steps -= len(traj)
            if progress is not None:
                progress(len(traj))
        return trajs

    def _episode(self, obs: np.ndarray, pi, T: int) -> Trajectory:
        task, env = self.task, self.env
        obs_buf = np.empty((T + 1, task.obs_dim), np.float32)  # obs_buf[t + 1] = next_obs[t]
        act = np.empty((T, task.act_dim), np.float32)
        original = np.empty(T, np.float32)
        success = np.zeros(T, bool)
        style_buf = np.empty((len(task.styles), T), np.float32)
        qpos = np.empty((T, env.mj()[1].qpos.shape[0]), np.float64)  # what a clip is rendered from (labelling)
        names = task.styles
        obs_buf[0] = obs
        n = T
        for t in range(T):
            a = pi.act(obs)
            obs, reward, terminated, _truncated, info = env.step(a)
            act[t] = a
            obs_buf[t + 1] = obs
            original[t] = reward
            success[t] = info["success"]
            qpos[t] = env.mj()[1].qpos  # after the step, as the styles
            styles = info["styles"]
            for i, name in enumerate(names):
                style_buf[i, t] = styles[name]
            if terminated:  # no task here terminates; kept so a new one cannot corrupt the bank
                n = t + 1
                break
        arrays = dict(obs=obs_buf[:n], next_obs=obs_buf[1:n + 1], act=act[:n], original=original[:n], success=success[:n],
                      physics=qpos[:n])
        style_arrays = {name: style_buf[i, :n] for i, name in enumerate(names)}
        for v in list(arrays.values()) + list(style_arrays.values()):
            v.flags.writeable = False
        return Trajectory(styles=style_arrays, **arrays)

    def evaluate(self, actor: dict[str, np.ndarray], episodes: int, seed: int) -> list[Trajectory]:
        """Roll out ``episodes`` whole episodes of the deterministic policy ``tanh(mu(obs))``.

        Args:
          actor: :meth:`flora.agents.sac.SAC.actor_numpy` weights; episodes: >= 1; seed: episode
            ``e`` resets the physics from (worker env seed, "eval", seed, e), so one call's result
            depends only on its arguments.
        Returns: trajectories as :meth:`collect` returns them.
        """
        from flora.agents.policy import NumpyActor

        pi = NumpyActor(actor, self.task.act_dim)
        out = []
        for e in range(int(episodes)):
            obs, _ = self.env.reset(seed=child_seed(self.env_seed, "eval", int(seed), e))
            out.append(self._episode(obs, pi, self.task.episode_len))
        return out

    def info(self) -> dict:
        """Task facts: name, suite, obs/act sizes, episode length, styles, default style, seeds."""
        t = self.task
        return {"env": t.name, "suite": t.suite, "obs_dim": t.obs_dim, "act_dim": t.act_dim,
                "episode_len": t.episode_len, "styles": list(t.styles), "default_style": t.default_style,
                "seed": self.seed, "worker_index": self.worker_index, "env_seed": self.env_seed}

    def close(self) -> None:
        self.env.close()
