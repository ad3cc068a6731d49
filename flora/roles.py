"""The roles a trial talks to, and how they are built (issue #4, item 1).

A trial (``flora.trial.TrialCoordinator``) never constructs its collaborators itself: it asks a
:class:`RoleFactory` for them. :class:`InlineRoles` returns plain objects in this process; the Ray
layer (``orchestration/``) returns actor proxies with the same methods. The specs below are frozen
and picklable, so the same spec builds the same object on either side - that is what makes inline
and Ray runs of one seed agree.

Role contracts (all data in and out is numpy / flora.types, never tensors):

* env worker  - ``collect(steps, policy, seed) -> list[Trajectory]`` (flora.envs.worker.EnvWorker)
* learner     - ``update(new: Preferences, unlabelled: PairBatch | None) -> dict[str, float]``,
                ``reward(inputs (N, D)) -> (N,)``, ``member_probs(pairs) -> (M, B)``,
                ``get_state()/set_state()``, ``trainable_params() -> int``, ``set_scale(m)``
                (flora.rewards.learner.RewardLearner)
* oracle      - ``label(pairs) -> PreferenceLabels``, ``set_thresholds(...)``, ``used``/``remaining``
                (flora.preferences.oracle.ScriptedTeacher)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

from flora.config import OracleConfig, RewardConfig, AdapterConfig, SchemeConfig


@dataclass(frozen=True)
class LearnerSpec:
    """Everything needed to build a reward learner.

    ``psi0_dir`` "" builds a freshly initialised ensemble (ψ0 pretraining); otherwise ψ0 is loaded
    from that checkpoint (flora format or the paper authors' folder) and frozen under the adapter.
    ``d_orig_path`` is the stored original-preference dataset, needed by the co-training scheme.
    """

    psi0_dir: str
    in_dim: int
    adapter_kind: str
    scheme_kind: str
    reward: RewardConfig
    adapter: AdapterConfig
    scheme: SchemeConfig
    segment: int
    seed: int
    threads: int = 1
    d_orig_path: str = ""


@dataclass(frozen=True)
class OracleSpec:
    """A scripted teacher: its noise model, budget, seed and how much the style counts."""

    oracle: OracleConfig
    budget: int
    seed: int
    style_weight: float


@dataclass(frozen=True)
class WorkerSpec:
    env_name: str
    seed: int
    worker_index: int


def build_learner(spec: LearnerSpec):
    """Construct the RewardLearner described by ``spec`` in this process."""
    from flora.rewards.learner import build_learner_from_spec

    return build_learner_from_spec(spec)


def build_oracle(spec: OracleSpec):
    from flora.preferences.oracle import ScriptedTeacher
    from flora.seeding import make_rng

    return ScriptedTeacher(spec.oracle, spec.budget, make_rng(spec.seed, "oracle"), style_weight=spec.style_weight)


def build_worker(spec: WorkerSpec):
    from flora.envs.worker import EnvWorker

    return EnvWorker(spec.env_name, spec.seed, spec.worker_index)


class RoleFactory(Protocol):
    """Builds the roles of one trial. Implementations: InlineRoles here, RayRoles in orchestration."""

    def env_workers(self, specs: list[WorkerSpec]) -> list[Any]: ...

    def learner(self, spec: LearnerSpec) -> Any: ...

    def oracle(self, spec: OracleSpec) -> Any: ...

    def release(self, role: Any) -> None:
        """The trial is done with ``role`` (Ray kills the actor; inline drops it)."""


class InlineRoles:
    """Plain objects in this process: the single-process mode used by tests and `--executor inline`."""

    def env_workers(self, specs: list[WorkerSpec]) -> list[Any]:
        return [build_worker(s) for s in specs]

    def learner(self, spec: LearnerSpec) -> Any:
        return build_learner(spec)

    def oracle(self, spec: OracleSpec) -> Any:
        return build_oracle(spec)

    def release(self, role: Any) -> None:
        return None
