"""dm_control suite tasks (walker-walk, cheetah-run, quadruped-walk) as :class:`FloraEnv`.

Matches the reference's dmc2gym setup (docs/reference-notes.md, 'Environments'): ``suite.load(domain, task,
task_kwargs={'random': seed})``, no action repeat (one flora step = one dm_control control step =
``n_sub_steps`` physics steps), observation = the ``time_step.observation`` dict concatenated in
dict order (walker 24, cheetah 17, quadruped 78), actions in [-1, 1] mapped to the true bounds,
1000-step episodes that end in ``truncated`` (a time limit, never ``terminated``).

flora owns the time limit: dm_control's is set to infinity so it never ends (or silently resets)
an episode on its own, and ``truncated`` comes from one integer counter.
"""

from __future__ import annotations

import warnings

import numpy as np

from flora.envs.base import FloraEnv
from flora.envs.registry import TaskSpec

with warnings.catch_warnings():
    # dm_control probes GLFW at import; on headless machines that warns about DISPLAY. flora never renders.
    warnings.filterwarnings("ignore", message=r".*DISPLAY.*")
    from dm_control import suite


class DMCEnv(FloraEnv):
    """One dm_control suite task. ``task.name`` is ``<domain>-<task>`` (``walker-walk``).

    Attributes:
      suite_env: the wrapped ``dm_control.rl.control.Environment`` (its own ``step`` is the
        library baseline in ``bench/envs.py``).
      n_sub_steps: physics steps per control step (walker 10, cheetah 1, quadruped 4).
    """

    # the camera frames are rendered from: the ones dm_control's own videos of these tasks use (tracking the body)
    CAMERAS = {"walker": "side", "cheetah": "side", "quadruped": "x"}

    def __init__(self, task: TaskSpec, seed: int):
        domain, name = task.name.split("-", 1)
        self.camera = self.CAMERAS.get(domain, 0)
        self.suite_env = suite.load(domain, name, task_kwargs={"random": int(seed), "time_limit": float("inf")})
        spec = self.suite_env.action_spec()
        super().__init__(task, seed, spec.minimum, spec.maximum)
        physics = self.suite_env.physics
        self.n_sub_steps = int(round(self.suite_env.control_timestep() / physics.timestep()))
        # Preallocated slices of the concatenated observation, in dict order (as dmc2gym concatenates it).
        slices, start = [], 0
        for key, s in self.suite_env.observation_spec().items():
            size = int(np.prod(s.shape))
            slices.append(slice(start, start + size))
            start += size
        if start != task.obs_dim:
            raise ValueError(f"{task.name}: dm_control observation has {start} values, registry says {task.obs_dim}")
        self._slices = tuple(slices)
        self._obs_keys = tuple(self.suite_env.observation_spec())
        self._model = physics.model.ptr
        self._data = physics.data.ptr
        self._bind_styles()

    def mj(self):
        return self._model, self._data

    def _flatten(self, observation) -> np.ndarray:
        obs = np.empty(self.task.obs_dim, np.float32)
        for sl, value in zip(self._slices, observation.values()):
            obs[sl] = value
        return obs

    def _reset_sim(self, seed: int | None) -> np.ndarray:
        if seed is not None:
            # dm_control draws every initial state from Task._random, a RandomState built from
            # task_kwargs['random']; replacing it equals building the env with this seed.
            self.suite_env.task._random = np.random.RandomState(int(seed))
        time_step = self.suite_env.reset()
        self._data = self.suite_env.physics.data.ptr  # reset keeps the struct; refresh anyway
        return self._flatten(time_step.observation)

    def step(self, action):
        """One control step. See :class:`~flora.envs.base.FloraEnv` for the return values."""
        if self._needs_reset:
            self._check_running()
        # _flatten is inlined: this method is the hot loop of bank collection.
        a = self.map_action(action)
        time_step = self.suite_env.step(a)
        obs = np.empty(self.task.obs_dim, np.float32)
        for sl, value in zip(self._slices, time_step.observation.values()):
            obs[sl] = value
        self.t += 1
        truncated = self.t >= self._len
        terminated = time_step.step_type.last() and not truncated  # never for these tasks
        if truncated or terminated:
            self._needs_reset = True
        reward = float(time_step.reward)
        data = self._data
        info = {"original": reward, "styles": {name: value(data) for name, value in self._styles}, "success": False}
        return obs, reward, terminated, truncated, info

    def close(self) -> None:
        self.close_renderer()
        self.suite_env.close()
