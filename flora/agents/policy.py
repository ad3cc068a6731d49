"""The deterministic SAC policy in numpy only, for evaluation workers.

Env workers evaluate the agent in processes apart from the training env; what crosses to them is the
actor's weights as numpy arrays (:meth:`flora.agents.sac.SAC.actor_numpy`), and they
need neither torch threads nor an RNG to act.
"""

from __future__ import annotations

import numpy as np


class NumpyActor:
    """The deterministic policy ``tanh(mu(obs))`` from :meth:`SAC.actor_numpy`, in numpy only.

    Evaluation workers run it: no torch threads, no Generator, identical to ``SAC.act(deterministic=True)``
    up to float32 rounding (fp32 weights, no autocast).
    """

    def __init__(self, weights: dict[str, np.ndarray], act_dim: int):
        n = len([k for k in weights if k.startswith("weights.")])
        self.w = [weights[f"weights.{i}"][0] for i in range(n)]
        self.b = [weights[f"biases.{i}"][0, 0] for i in range(n)]
        self.act_dim = int(act_dim)

    def reset(self) -> None:
        pass

    def act(self, obs: np.ndarray) -> np.ndarray:
        x = np.asarray(obs, np.float32)
        for j, (w, b) in enumerate(zip(self.w, self.b)):
            x = x @ w + b
            if j < len(self.w) - 1:
                x = np.maximum(x, 0.0)
        return np.tanh(x[..., :self.act_dim]).astype(np.float32)
