"""Meta-World v3 tasks (button-press, button-press-wall, drawer-close) as :class:`FloraEnv`.

The reference builds ``ALL_V2_ENVIRONMENTS[name]()`` with ``_freeze_rand_vec=False`` (a new random
object/goal every reset) and ``_set_task_called=True``, in a 500-step time limit
(docs/reference-notes.md, 'Environments'). With metaworld 3.1.1 the names end in ``-v3``. One more
flag matters for determinism: without ``seeded_rand_vec=True`` metaworld draws the object/goal from the
*global* ``np.random`` (``SawyerXYZEnv._get_state_rand_vec``); with it, from ``env.np_random``, which
``env.seed(seed)`` sets.

Observation: metaworld's 39 floats (hand xyz, gripper, objects, the previous frame of both, and a
zeroed goal since the env is partially observable), cast to float32. ``info["success"]`` is
metaworld's flag; ``info["metaworld"]`` is its own info dict, passed by reference (no copy).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, cast

import numpy as np

from flora.envs.base import FloraEnv
from flora.envs.registry import TaskSpec

if TYPE_CHECKING:
    from gymnasium.spaces import Box


class MetaWorldEnv(FloraEnv):
    """One Meta-World task. ``task.name`` is the v3 name without the suffix (``button-press``).

    Attributes:
      mw_env: the wrapped ``SawyerXYZEnv`` (its own ``step`` is the library baseline in ``bench/envs.py``).
      n_sub_steps: physics steps per control step (metaworld's ``frame_skip``, 5).
    """

    camera = "corner"  # Meta-World's own view of the table, gripper and object
    # Through mujoco.Renderer the corner cameras show the scene upside down (the arm hangs from the top edge, the
    # table's underside faces the viewer); a 180-degree turn shows it upright.
    camera_upside_down = True

    def __init__(self, task: TaskSpec, seed: int):
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS

        name = f"{task.name}-v3"
        if name not in ALL_V3_ENVIRONMENTS:
            raise ValueError(f"metaworld has no env {name!r}")
        env = ALL_V3_ENVIRONMENTS[name]()
        env._freeze_rand_vec = False  # new random object/goal each reset (as the reference)
        env._set_task_called = True  # no Task object: metaworld asserts one was set otherwise
        env.seeded_rand_vec = True  # draw them from env.np_random, not the global np.random
        env.seed(int(seed))
        if env.max_path_length != task.episode_len:
            raise ValueError(f"{name}: max_path_length {env.max_path_length} != registry episode_len {task.episode_len}")
        self.mw_env = env
        super().__init__(task, seed, cast("Box", env.action_space).low, cast("Box", env.action_space).high)
        self.n_sub_steps = int(env.frame_skip)
        self._bind_styles()

    def mj(self):
        return self.mw_env.model, self.mw_env.data

    def _reset_sim(self, seed: int | None) -> np.ndarray:
        if seed is not None:
            self.mw_env.seed(int(seed))
        obs, _ = self.mw_env.reset()
        if obs.shape != (self.task.obs_dim,):
            raise ValueError(f"{self.task.name}: metaworld observation has shape {obs.shape}, "
                             f"registry says ({self.task.obs_dim},)")
        return obs.astype(np.float32)

    def step(self, action):
        """One control step (``frame_skip`` physics steps). See :class:`~flora.envs.base.FloraEnv`."""
        if self._needs_reset:
            self._check_running()
        a = self.map_action(action)
        obs, reward, _terminated, _truncated, mw_info = self.mw_env.step(a)
        self.t += 1
        truncated = self.t >= self._len  # metaworld's own flag fires on the same step (max_path_length)
        if truncated:
            self._needs_reset = True
        reward = float(reward)
        data = self.mw_env.data
        info = {"original": reward, "styles": {name: value(data) for name, value in self._styles},
                "success": bool(mw_info["success"]), "metaworld": mw_info}
        return obs.astype(np.float32), reward, False, truncated, info

    def close(self) -> None:
        self.close_renderer()
        self.mw_env.close()
