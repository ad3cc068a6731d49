"""Every flora task as a registered gymnasium env: ``flora/<task>`` (``flora/walker-walk``, ``flora/drawer-close``).

Importing this module registers them, so either form works::

    import flora.envs.gym, gymnasium
    env = gymnasium.make("flora/walker-walk", render_mode="rgb_array")
    env = gymnasium.make("flora.envs.gym:flora/cheetah-run")   # gymnasium imports the module itself

The env is :class:`flora.envs.base.FloraEnv`: actions in [-1, 1], fixed-length episodes that end ``truncated``,
``info["styles"]`` with every style of the task, ``render()`` frames in ``rgb_array`` mode (offscreen MuJoCo:
``MUJOCO_GL=egl`` or ``osmesa`` without a display). gymnasium adds its usual wrappers (the passive env checker,
order enforcing); no time limit is added, since the task's own episode length already truncates.
"""

from __future__ import annotations

from typing import Any

import gymnasium

from flora.envs import registry

NAMESPACE = "flora"


def make_env(task: str, seed: int = 0, render_mode: str | None = None, width: int = 320, height: int = 240) -> Any:
    """gymnasium's entry point: :func:`flora.envs.registry.make` (``reset(seed=...)`` reseeds as usual)."""
    return registry.make(task, seed, render_mode=render_mode, width=width, height=height)


def register_all() -> list[str]:
    """Register ``flora/<task>`` for every task (again is a no-op); returns the ids."""
    ids = []
    for task in registry.TASKS:
        env_id = f"{NAMESPACE}/{task.name}"
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point=f"{__name__}:make_env", kwargs={"task": task.name})
        ids.append(env_id)
    return ids


IDS = register_all()
