"""Task table: names, aliases, sizes and style names. Importing this module loads no simulator."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class TaskSpec:
    """Static facts about a task (docs/reference-notes.md, 'Environments').

    Attributes:
      name: canonical name (``walker-walk``); suite: ``dm_control`` or ``metaworld``.
      obs_dim, act_dim: observation and action sizes; actions always lie in [-1, 1].
      episode_len: steps per episode (1000 DMC, no action repeat; 500 Meta-World).
      styles: the style reward names this task reports in ``info["styles"]``; default_style: the paper's.
      aliases: other accepted names (``walker``).
      nq: MuJoCo's generalised-position width (``qpos``), what a clip of the task is rendered from; known here so
        a trial's qpos log can be sized before any simulator loads (tests/unit/test_envs.py checks it).
    """

    name: str
    suite: str
    obs_dim: int
    act_dim: int
    episode_len: int
    styles: tuple[str, ...]
    default_style: str
    aliases: tuple[str, ...] = ()
    nq: int = 0


_MW_STYLES = ("metaworld/hand_x", "metaworld/slow_hand")

TASKS: tuple[TaskSpec, ...] = (
    TaskSpec("walker-walk", "dm_control", 24, 6, 1000, ("walker/height", "walker/upright"), "walker/height", ("walker",), nq=9),
    TaskSpec("cheetah-run", "dm_control", 17, 6, 1000, ("cheetah/head_height", "cheetah/rootz"), "cheetah/head_height", ("cheetah",), nq=9),
    TaskSpec("quadruped-walk", "dm_control", 78, 12, 1000, ("quadruped/torso_height",), "quadruped/torso_height", ("quadruped",), nq=23),
    TaskSpec("button-press", "metaworld", 39, 4, 500, _MW_STYLES, "metaworld/hand_x", ("button-press-v3",), nq=10),
    TaskSpec("button-press-wall", "metaworld", 39, 4, 500, _MW_STYLES, "metaworld/hand_x", ("button-press-wall-v3",), nq=10),
    TaskSpec("drawer-close", "metaworld", 39, 4, 500, _MW_STYLES, "metaworld/hand_x", ("drawer-close-v3",), nq=10),
)

_BY_NAME = {t.name: t for t in TASKS} | {a: t for t in TASKS for a in t.aliases}


def names() -> list[str]:
    return [t.name for t in TASKS]


def spec(name: str) -> TaskSpec:
    """The task called ``name`` (canonical or alias). Raises KeyError with the valid names."""
    try:
        return _BY_NAME[name]
    except KeyError:
        raise KeyError(f"unknown env {name!r}; choose from {names()} (aliases: "
                       f"{sorted(a for t in TASKS for a in t.aliases)})") from None


def make(name: str, seed: int, render_mode: str | None = None, width: int = 320, height: int = 240):
    """Build task ``name`` with physics seeded by ``seed``. Returns a :class:`flora.envs.base.FloraEnv`;
    ``render_mode="rgb_array"`` makes ``render()`` return ``(height, width, 3)`` frames."""
    s = spec(name)
    env: Any
    if s.suite == "dm_control":
        from flora.envs.dmc import DMCEnv

        env = DMCEnv(s, seed)
    else:
        from flora.envs.metaworld import MetaWorldEnv

        env = MetaWorldEnv(s, seed)
    if render_mode is not None:
        env.set_render(render_mode, width, height)
    return env
