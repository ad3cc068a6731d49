"""Behaviour policies that fill a segment bank.

The offline tier needs segments of *mixed* quality, so that preference pairs differ in original
return and in style. Without a trained agent, :class:`NoisyPolicy` spans behaviour by drawing one
action process per episode:

* ``uniform``: i.i.d. uniform actions (the random policy);
* ``correlated``: a low-pass filtered (Ornstein-Uhlenbeck-like) Gaussian process with time scale
  tau in {2, 10, 50} steps and stationary std in {0.3, 0.6, 1.0}: smooth, sustained motions that
  move the body far more than white noise does;
* ``bias``: a constant action held for ``hold`` in {10, 50, 200} steps, then redrawn, plus small
  noise: postures (crouching, leaning, reaching to one side) that change the style rewards.

Random and noisy motion barely covers the task: walker's noisy episodes return 23-54 of ~1000, so a
reward pretrained on them has little task competence to forget. :class:`AgentMixturePolicy` (kind
``agents``, the default of offline banks) draws each episode's behaviour from SAC actor snapshots taken
along one training run on the original reward (:mod:`flora.agents.snapshots`: untrained to competent),
each acting deterministically plus Gaussian action noise of a per-episode scale, or, for a fixed share
of episodes, from :class:`NoisyPolicy`, which keeps the postures and motions no agent makes.

Every policy draws only from the ``numpy.random.Generator`` it was given, so banks are reproducible.
Register more kinds with :func:`register_policy`; the bank code needs no change.
"""

from __future__ import annotations

from typing import Callable, Protocol, Sequence

import numpy as np

from flora.errors import ConfigError


class BehaviourPolicy(Protocol):
    """What an env worker needs from a behaviour policy."""

    def reset(self) -> None:
        """Start a new episode (stateful policies redraw their mode / state here)."""

    def act(self, obs: np.ndarray) -> np.ndarray:
        """``(D_o,)`` observation -> ``(act_dim,)`` float32 action in [-1, 1]."""


class RandomPolicy:
    """Uniform actions in [-1, 1]^act_dim, independent across steps (B-Pref's seed-step policy)."""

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


class Actor(Protocol):
    """A deterministic policy, e.g. :class:`flora.agents.policy.NumpyActor`."""

    def act(self, obs: np.ndarray) -> np.ndarray: ...


class AgentMixturePolicy:
    """Per episode: a noisy-policy episode with probability ``noisy_share``, else one actor drawn
    uniformly from ``actors``, acting ``clip(actor(obs) + sigma * N(0, I))`` with ``sigma`` drawn from
    ``sigmas`` (see the module docstring).

    Uniform over snapshots because they are taken along the run's learning curve: each is one level of
    competence, and a bank should hold every level. sigma 0 is the snapshot itself; 0.1 and 0.3 blur it
    toward the next level down, filling the gaps between snapshots' returns.

    Attributes:
      mode: ``agent`` | ``noisy`` for the current episode. params: ``snapshot`` (its index in
        ``actors``) and ``sigma``, or the noisy policy's parameters.
    """

    NOISY_SHARE = 0.25
    SIGMAS = (0.0, 0.1, 0.3)

    def __init__(self, act_dim: int, rng: np.random.Generator, actors: Sequence[Actor],
                 noisy_share: float = NOISY_SHARE, sigmas: Sequence[float] = SIGMAS):
        if not actors:
            raise ValueError("AgentMixturePolicy needs at least one actor")
        if not 0.0 <= noisy_share <= 1.0:
            raise ValueError(f"noisy_share must be in [0, 1], got {noisy_share}")
        if not sigmas or min(sigmas) < 0:
            raise ValueError(f"sigmas must be a non-empty set of scales >= 0, got {sigmas}")
        self.act_dim = int(act_dim)
        self.rng = rng
        self.actors = list(actors)
        self.noisy_share = float(noisy_share)
        self.sigmas = tuple(float(x) for x in sigmas)
        self.noisy = NoisyPolicy(act_dim, rng)
        self.mode = "agent"
        self.params: dict[str, float] = {}
        self._actor: Actor = self.actors[0]
        self._sigma = 0.0

    def reset(self) -> None:
        rng = self.rng
        if rng.random() < self.noisy_share:
            self.mode = "noisy"
            self.noisy.reset()
            self.params = dict(self.noisy.params)
            return
        self.mode = "agent"
        i = int(rng.integers(len(self.actors)))
        self._actor = self.actors[i]
        self._sigma = float(self.sigmas[int(rng.integers(len(self.sigmas)))])
        self.params = {"snapshot": float(i), "sigma": self._sigma}

    def act(self, obs: np.ndarray) -> np.ndarray:
        if self.mode == "noisy":
            return self.noisy.act(obs)
        a = self._actor.act(obs)
        if self._sigma > 0.0:
            a = a + self._sigma * self.rng.standard_normal(self.act_dim)
        return np.clip(a, -1.0, 1.0).astype(np.float32)


PolicyFactory = Callable[[int, np.random.Generator], BehaviourPolicy]

POLICIES: dict[str, PolicyFactory] = {"random": RandomPolicy, "noisy": NoisyPolicy}
AGENTS = "agents"  # the snapshot-mixture kind; it needs actors, so make_policy builds it, not POLICIES


def register_policy(kind: str, factory: PolicyFactory) -> None:
    """Add a policy kind built from (act_dim, rng) alone. Raises on a duplicate name."""
    if kind in POLICIES or kind == AGENTS:
        raise ValueError(f"policy kind {kind!r} is already registered")
    POLICIES[kind] = factory



def policy_kinds() -> list[str]:
    return sorted([*POLICIES, AGENTS])


def parse_policy(policy: str) -> tuple[str, str]:
    """A worker's policy string -> (kind, snapshot directory).

    ``agents`` = the snapshot set shipped for the worker's task; ``agents:DIR`` = the set in DIR. The
    directory travels inside the string so ``collect(steps, policy, seed)`` stays one contract for local
    workers and Ray proxies. Other kinds take no directory.

    Raises:
      ConfigError: unknown kind, or a directory given to a kind other than ``agents`` (key ``policy``).
    """
    kind, sep, directory = str(policy).partition(":")
    if kind not in policy_kinds():
        raise ConfigError("policy", f"unknown behaviour policy {kind!r}; choose from {policy_kinds()}")
    if sep and kind != AGENTS:
        raise ConfigError("policy", f"only {AGENTS!r} takes a snapshot directory, got {policy!r}")
    return kind, directory


def make_policy(kind: str, act_dim: int, rng: np.random.Generator,
                actors: Sequence[Actor] | None = None) -> BehaviourPolicy:
    """Build a behaviour policy of ``kind`` for ``act_dim``-dimensional actions drawing from ``rng``.

    ``actors`` (kind ``agents`` only, required there): the deterministic snapshot policies to mix.

    Raises:
      ConfigError: unknown ``kind`` (key ``policy``, message lists the known kinds).
    """
    if kind not in policy_kinds():
        raise ConfigError("policy", f"unknown behaviour policy {kind!r}; choose from {policy_kinds()}")
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    if kind == AGENTS:
        if not actors:
            raise ValueError("policy 'agents' needs its snapshot actors")
        return AgentMixturePolicy(act_dim, rng, actors)
    return POLICIES[kind](act_dim, rng)
