"""The one env interface every flora task implements.

``FloraEnv`` is a ``gymnasium.Env`` over a MuJoCo task with

* ``observation_space``: Box float32 ``(task.obs_dim,)``; ``action_space``: Box [-1, 1]^act_dim float32.
  Actions are mapped affinely onto the simulator's true bounds, as in the reference
  (docs/reference-notes.md, 'Environments').
* ``step(action) -> (obs, reward, terminated, truncated, info)`` where ``reward`` is the task's own
  reward and ``info`` holds ``"original"`` (float, = reward), ``"styles"`` (every style name of the
  task -> float, computed from physics state *after* the step, :mod:`flora.envs.styles`) and
  ``"success"`` (bool; Meta-World's success flag, always False for dm_control).
* fixed-length episodes: ``truncated=True`` on step ``task.episode_len`` (a time limit, never
  ``terminated``); stepping past it raises until ``reset()``.
* seeded physics: the constructor seed, or ``reset(seed=...)``, fixes every random initial state,
  so the same seed and actions reproduce a trajectory bit for bit.

* ``render()``: with ``render_mode="rgb_array"`` (:func:`flora.envs.registry.make`, or ``gymnasium.make`` of a
  ``flora/<task>`` id, :mod:`flora.envs.gym`) an ``(height, width, 3)`` uint8 frame of the current state from
  the task's camera, rendered offscreen by MuJoCo (``MUJOCO_GL=egl`` or ``osmesa`` where there is no display).

Subclasses implement :meth:`_reset_sim`, :meth:`step` and :meth:`mj`. The base keeps the
per-step work small: the action map is precomputed and skipped when the bounds are already
[-1, 1] (a 1.3x overhead budget over the library's own step, bench/envs.py, leaves ~9 us on
cheetah's 30 us step).
"""

from __future__ import annotations

import atexit
import weakref
from typing import Any

import gymnasium
import mujoco
import numpy as np

from flora.envs import styles as style_lib
from flora.envs.registry import TaskSpec

# Envs holding an offscreen renderer. MuJoCo frees an EGL context through module globals that are gone once the
# interpreter tears its modules down (an AttributeError printed at exit), so renderers still open then are closed
# at exit, by a handler registered after MuJoCo's GL backend was imported (atexit runs the last-registered first).
_RENDERING: weakref.WeakSet[FloraEnv] = weakref.WeakSet()


def _close_renderers() -> None:
    for env in list(_RENDERING):
        env.close_renderer()


class FloraEnv(gymnasium.Env):
    """Base class of :class:`~flora.envs.dmc.DMCEnv` and :class:`~flora.envs.metaworld.MetaWorldEnv`.

    Attributes:
      task: the :class:`~flora.envs.registry.TaskSpec` (name, sizes, episode length, styles).
      base_seed: the constructor seed.
      t: steps taken in the current episode (0 right after ``reset``).
    """

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"]}
    render_mode: str | None = None
    camera: int | str = -1  # the camera frames are rendered from (-1: MuJoCo's free camera); subclasses name one
    camera_upside_down = False  # turn frames by 180 degrees (a rotation, never a mirror image)

    def __init__(self, task: TaskSpec, seed: int, low: np.ndarray, high: np.ndarray):
        """Args:
          task: the task's static facts.
          seed: physics seed of the first episode.
          low, high: ``(act_dim,)`` true action bounds of the simulator.
        """
        self.task = task
        self.base_seed = int(seed)
        low = np.asarray(low, dtype=np.float64)
        high = np.asarray(high, dtype=np.float64)
        if low.shape != (task.act_dim,) or high.shape != (task.act_dim,):
            raise ValueError(f"{task.name}: simulator action bounds have shape {low.shape}, registry says ({task.act_dim},)")
        self.observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (task.obs_dim,), np.float32)
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (task.act_dim,), np.float32)
        # a_true = centre + half * a maps [-1, 1] onto [low, high]; MuJoCo clamps ctrl to ctrlrange,
        # so out-of-range inputs behave as if clipped without a per-step np.clip.
        self._centre = (high + low) / 2.0
        self._half = (high - low) / 2.0
        self._identity = bool(np.all(low == -1.0) and np.all(high == 1.0))
        self._act_shape = (task.act_dim,)
        self._styles: tuple[tuple[str, style_lib.StyleValue], ...] = ()
        self._len = task.episode_len
        self.t = 0
        self._needs_reset = True
        self._renderer: mujoco.Renderer | None = None  # made on the first render() in rgb_array mode
        self._render_size = (240, 320)  # (height, width); set_render changes it

    # -- subclass hooks -------------------------------------------------------------------------
    def mj(self) -> tuple[mujoco.MjModel, mujoco.MjData]:
        """The raw MuJoCo model and data behind the task (for styles, tests and the benchmark)."""
        raise NotImplementedError

    def _reset_sim(self, seed: int | None) -> np.ndarray:
        """Reset the simulator (reseeding it first when ``seed`` is not None); return obs float32."""
        raise NotImplementedError

    # -- shared ---------------------------------------------------------------------------------
    def _bind_styles(self) -> None:
        model, _ = self.mj()
        self._styles = style_lib.bind_styles(self.task.styles, model)

    def styles(self) -> dict[str, float]:
        """Every style of the task on the current physics state: ``{name: float}``."""
        data = self.mj()[1]
        return {name: value(data) for name, value in self._styles}

    def map_action(self, action: Any) -> np.ndarray:
        """``(act_dim,)`` action in [-1, 1] -> float64 action in the simulator's bounds.

        Raises:
          ValueError: the action does not have shape ``(act_dim,)``.
        """
        a = np.asarray(action, dtype=np.float64)
        if a.shape != self._act_shape:
            raise ValueError(f"{self.task.name}: action has shape {a.shape}, expected {self._act_shape}")
        return a if self._identity else self._centre + self._half * a

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        """Start an episode. ``seed`` reseeds the physics RNG (None: continue its stream); ``options`` is unused.

        Returns:
          obs: ``(obs_dim,)`` float32; info: ``{}``.
        """
        super().reset(seed=seed)
        obs = self._reset_sim(seed)
        self.t = 0
        self._needs_reset = False
        return obs, {}

    # -- rendering ------------------------------------------------------------------------------
    def set_render(self, mode: str | None, width: int = 320, height: int = 240) -> None:
        """Choose the render mode (None or "rgb_array") and frame size; the frame rate is the control rate."""
        if mode not in (None, "rgb_array"):
            raise ValueError(f"{self.task.name}: render_mode must be None or 'rgb_array', got {mode!r}")
        model, _ = self.mj()
        control_dt = float(model.opt.timestep) * int(getattr(self, "n_sub_steps", 1))
        self.metadata = {**type(self).metadata, "render_fps": int(round(1.0 / control_dt))}
        self.render_mode, self._render_size = mode, (int(height), int(width))

    def render(self) -> np.ndarray | None:
        """The current frame, ``(height, width, 3)`` uint8, in ``rgb_array`` mode; None without a render mode."""
        if self.render_mode is None:
            return None
        model, data = self.mj()
        renderer = self._renderer
        if renderer is None:
            height, width = self._render_size
            try:
                renderer = mujoco.Renderer(model, height=height, width=width)
            except Exception as exc:  # noqa: BLE001 - no GL backend: say how to get one
                raise RuntimeError(f"{self.task.name}: MuJoCo cannot render here ({exc}); without a display set "
                                   "MUJOCO_GL=egl (or osmesa) before flora is imported") from None
            self._renderer = renderer
            if not _RENDERING:
                atexit.unregister(_close_renderers)
                atexit.register(_close_renderers)
            _RENDERING.add(self)
        renderer.update_scene(data, camera=self.camera)
        frame = renderer.render()
        return np.ascontiguousarray(frame[::-1, ::-1]) if self.camera_upside_down else frame

    def close_renderer(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def _check_running(self) -> None:
        if self._needs_reset:
            raise RuntimeError(f"{self.task.name}: call reset() before step() (new env or episode over after "
                               f"{self._len} steps)")

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.task.name!r}, seed={self.base_seed})"
