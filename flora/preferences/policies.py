"""Behaviour policies that fill a segment bank (issue #2, item 5).

The offline tier needs segments of *mixed* quality (algorithms.md §10, Tier 0: "mixed-quality
policies"), so that preference pairs differ in original return and in style. Without trained agents
yet, :class:`NoisyPolicy` spans behaviour by drawing one action process per episode:

* ``uniform``: i.i.d. uniform actions (the random policy);
* ``correlated``: a low-pass filtered (Ornstein-Uhlenbeck-like) Gaussian process with time scale
  tau in {2, 10, 50} steps and stationary std in {0.3, 0.6, 1.0}: smooth, sustained motions that
  move the body far more than white noise does;
* ``bias``: a constant action held for ``hold`` in {10, 50, 200} steps, then redrawn, plus small
  noise: postures (crouching, leaning, reaching to one side) that change the style rewards.

Every policy draws only from the ``numpy.random.Generator`` it was given (style rule 7).
Later issues add trained-agent checkpoints as one more kind: register a factory with
:func:`register_policy` (for example ``"agent"`` loading a SAC actor); the bank code needs no change.
"""

from __future__ import annotations

from typing import Callable, Protocol

import numpy as np

from flora.errors import ConfigError


class BehaviourPolicy(Protocol):
    """What an env worker needs from a behaviour policy."""

    def reset(self) -> None:
        """Start a new episode (stateful policies redraw their mode / state here)."""

    def act(self, obs: np.ndarray) -> np.ndarray:
        """``(D_o,)`` observation -> ``(act_dim,)`` float32 action in [-1, 1]."""


class RandomPolicy:
    """Uniform actions in [-1, 1]^act_dim, independent across steps (B-Pref's seed-step policy, §3)."""

    def __init__(self, act_dim: int, rng: np.random.Generator):
        self.act_dim = int(act_dim)
        self.rng = rng

    def reset(self) -> None:
        pass

    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.rng.uniform(-1.0, 1.0, self.act_dim).astype(np.float32)


class NoisyPolicy:
    """A per-episode mixture of action processes (see the module docstring).

    Attributes:
      mode: the current episode's process, ``uniform`` | ``correlated`` | ``bias``.
      params: its parameters (``tau``/``sigma`` or ``hold``/``sigma``), for logging and tests.
    """

    MODES = ("uniform", "correlated", "bias")
    MODE_PROBS = (0.2, 0.5, 0.3)  # correlated noise is the most varied family, so it gets half
    TAUS = (2.0, 10.0, 50.0)
    SIGMAS = (0.3, 0.6, 1.0)
    HOLDS = (10, 50, 200)
    BIAS_NOISE = 0.1

    def __init__(self, act_dim: int, rng: np.random.Generator):
        self.act_dim = int(act_dim)
        self.rng = rng
        self.mode = "uniform"
        self.params: dict[str, float] = {}
        self._x = np.zeros(self.act_dim)
        self._decay = 0.0
        self._kick = 0.0
        self._hold = 0
        self._left = 0

    def reset(self) -> None:
        rng = self.rng
        self.mode = self.MODES[int(rng.choice(len(self.MODES), p=self.MODE_PROBS))]
        if self.mode == "correlated":
            tau = float(rng.choice(self.TAUS))
            sigma = float(rng.choice(self.SIGMAS))
            # x_{t+1} = d x_t + sigma sqrt(1 - d^2) eps keeps std sigma with correlation time tau.
            self._decay = float(np.exp(-1.0 / tau))
            self._kick = sigma * float(np.sqrt(1.0 - self._decay ** 2))
            self._x = rng.normal(0.0, sigma, self.act_dim)  # start in the stationary distribution
            self.params = {"tau": tau, "sigma": sigma}
        elif self.mode == "bias":
            self._hold = int(rng.choice(self.HOLDS))
            self._left = 0
            self.params = {"hold": float(self._hold), "sigma": self.BIAS_NOISE}
        else:
            self.params = {}

    def act(self, obs: np.ndarray) -> np.ndarray:
        rng = self.rng
        if self.mode == "correlated":
            self._x = self._decay * self._x + self._kick * rng.standard_normal(self.act_dim)
            a = self._x
        elif self.mode == "bias":
            if self._left == 0:
                self._x = rng.uniform(-1.0, 1.0, self.act_dim)
                self._left = self._hold
            self._left -= 1
            a = self._x + self.BIAS_NOISE * rng.standard_normal(self.act_dim)
        else:
            a = rng.uniform(-1.0, 1.0, self.act_dim)
        return np.clip(a, -1.0, 1.0).astype(np.float32)


PolicyFactory = Callable[[int, np.random.Generator], BehaviourPolicy]

POLICIES: dict[str, PolicyFactory] = {"random": RandomPolicy, "noisy": NoisyPolicy}


def register_policy(kind: str, factory: PolicyFactory) -> None:
    """Add a policy kind (e.g. a trained-agent checkpoint loader). Raises on a duplicate name."""
    if kind in POLICIES:
        raise ValueError(f"policy kind {kind!r} is already registered")
    POLICIES[kind] = factory


def make_policy(kind: str, act_dim: int, rng: np.random.Generator) -> BehaviourPolicy:
    """Build a behaviour policy of ``kind`` for ``act_dim``-dimensional actions drawing from ``rng``.

    Raises:
      ConfigError: unknown ``kind`` (key ``policy``, message lists the known kinds).
    """
    if kind not in POLICIES:
        raise ConfigError("policy", f"unknown behaviour policy {kind!r}; choose from {sorted(POLICIES)}")
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    return POLICIES[kind](act_dim, rng)
