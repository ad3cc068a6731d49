"""The simulator as a per-step reward model r(s, a): the best any learned r̂(s, a) can be.

EPIC (Gleave et al. 2021, "Quantifying Differences in Reward Functions") canonicalises a learned r̂(s, a) with
action samples A ~ D_A at s and at s' (:func:`flora.rewards.evaluation.canonicalize_learned`), while the ground
truth R(s') is only centred. So even a perfect per-step predictor — r̂(s, a) = the reward the simulator returns
after taking a in s — does not score 0: its canonical form carries E_A r(s, A) and γ E_A r(s', A) terms that the
truth does not. That value is the *floor* of flora's EPIC convention, measured by ``bench/epic_floor.py`` and
pinned by a unit test (docs/metrics.md).

:class:`SimulatedReward` rolls out a behaviour policy, remembering the full MuJoCo state behind every observation
it saw, and answers ``reward_fn(rows)`` for rows obs‖action whose obs it saw by restoring that state and stepping
the simulator. It is a measurement tool: one simulator step per row.
"""

from __future__ import annotations

import mujoco
import numpy as np

from flora.envs import registry

_STATE = mujoco.mjtState.mjSTATE_INTEGRATION  # qpos, qvel, act, ctrl, mocap, time...: all a step depends on


class SimulatedReward:
    """The task's own per-step reward as a function of (obs, action), for observations seen in :meth:`rollout`.

    Args:
      env_name: a task name or alias. seed: physics seed of the rollouts.
    """

    def __init__(self, env_name: str, seed: int = 0):
        self.spec = registry.spec(env_name)
        self.env = registry.make(self.spec.name, seed)
        self._states: dict[bytes, np.ndarray] = {}

    def _save(self, obs: np.ndarray) -> None:
        model, data = self.env.mj()
        state = np.empty(mujoco.mj_stateSize(model, _STATE))
        mujoco.mj_getState(model, data, state, _STATE)
        self._states[np.asarray(obs, np.float32).tobytes()] = state

    def rollout(self, steps: int, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
        """``steps`` transitions of uniform random actions: (obs, act, next_obs, original reward), float32."""
        obs_l, act_l, nxt_l, rew_l = [], [], [], []
        obs, _ = self.env.reset(seed=int(rng.integers(2**31)))
        self._save(obs)
        for _ in range(steps):
            a = rng.uniform(-1.0, 1.0, self.spec.act_dim).astype(np.float32)
            nxt, r, terminated, truncated, _ = self.env.step(a)
            obs_l.append(obs)
            act_l.append(a)
            nxt_l.append(nxt)
            rew_l.append(r)
            self._save(nxt)
            obs = nxt
            if terminated or truncated:
                obs, _ = self.env.reset(seed=int(rng.integers(2**31)))
                self._save(obs)
        return (np.stack(obs_l), np.stack(act_l), np.stack(nxt_l), np.asarray(rew_l, np.float32))

    def __call__(self, rows: np.ndarray) -> np.ndarray:
        """(N, D_o + D_a) float32 -> (N,) float64: restore the state behind each obs, take the action, read r."""
        rows = np.asarray(rows, np.float32)
        d_o = self.spec.obs_dim
        model, data = self.env.mj()
        out = np.empty(len(rows))
        for i, row in enumerate(rows):
            state = self._states.get(row[:d_o].tobytes())
            if state is None:
                raise KeyError("SimulatedReward was asked about an observation it never saw in rollout()")
            mujoco.mj_setState(model, data, state, _STATE)
            mujoco.mj_forward(model, data)
            self.env.t, self.env._needs_reset = 0, False  # a single step from a restored state, not an episode
            inner = getattr(self.env, "mw_env", None)
            if inner is not None:  # Meta-World keeps its own step counter and refuses steps past its time limit
                inner.curr_path_length = 0
            _, r, _, _, _ = self.env.step(row[d_o:])
            out[i] = r
        return out
