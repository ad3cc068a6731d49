"""The roles a trial talks to: their typed contracts, and how they are built.

A trial (``flora.trial.TrialCoordinator``, ``flora.online.trial.OnlineTrial``) never constructs its collaborators
itself: it asks a :class:`RoleFactory` for them. :class:`InlineRoles` returns plain objects in this process; the
Ray layer (``orchestration/``) returns remote handles that satisfy the same protocols. The specs below are frozen
and picklable, so the same spec builds the same object on either side — that is what makes inline and Ray runs of
one seed agree (acme's ``core.py`` role interfaces; RLlib's local vs remote workers).

The fourth contract of Algorithm 1, where a feedback round's candidate pairs come from, is
:class:`flora.loop.PairSource` (the offline bank, the online replay buffer).

All data in and out of a role is numpy arrays or the frozen dataclasses of :mod:`flora.types`, never tensors.
Shapes: N rows of ``obs || act`` inputs (N, D) with D = obs_dim + act_dim; B pairs; M ensemble members.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Mapping, Protocol, Sequence

import numpy as np

from flora.config import AdapterConfig, OracleConfig, RewardConfig, SchemeConfig
from flora.preferences.oracle import PreferenceOracle
from flora.types import PairBatch, Preferences, Trajectory


# ----------------------------------------------------------------------------------------- contracts
class EnvWorker(Protocol):
    """One env process: rolls out behaviour policies and evaluates actors (``flora.envs.worker.EnvWorker``)."""

    def collect(self, steps: int, policy: str, seed: int) -> Sequence[Trajectory]:
        """``steps`` env steps of behaviour ``policy`` as consecutive episodes, physics and policy seeded from
        ``seed`` alone (never from the worker), so any worker returns the same trajectories for one call."""
        ...

    def evaluate(self, actor: dict[str, np.ndarray], episodes: int, seed: int) -> Sequence[Trajectory]:
        """``episodes`` whole episodes of the deterministic actor whose numpy weights are ``actor``."""
        ...

    def info(self) -> dict[str, Any]:
        """Task facts of this worker: name, suite, obs_dim, act_dim, episode_len, styles."""
        ...


class WorkerGroup(Protocol):
    """The env workers of one trial, called together (RLlib's ``foreach_worker``)."""

    def __len__(self) -> int: ...

    def foreach(self, method: str, calls: Sequence[tuple[int, tuple[Any, ...]]],
                on_result: Callable[[int, Any], None] | None = None) -> list[Any]:
        """Run ``worker[i].method(*args)`` for every ``(i, args)`` of ``calls`` and return the results in the order
        of ``calls``. Remote workers run all of them at once; ``on_result(k, result)`` is called for call k as
        soon as its result is here (in order), e.g. to advance a progress bar."""
        ...

    def release(self) -> None:
        """The trial is done with these workers (Ray kills their actors; inline closes the envs)."""
        ...


class RewardLearner(Protocol):
    """ψ = ψ0 + adapter, its optimiser and the preferences of one trial (``flora.rewards.learner.RewardLearner``)."""

    def update(self, new: Preferences | None, unlabelled: PairBatch | None = None) -> dict[str, float]:
        """Add ``new`` labelled pairs (and SURF's ``unlabelled`` pool) and run one round of the training scheme;
        returns the round's metrics (``reward/loss``, ``reward/train_acc``, ...)."""
        ...

    def reward(self, inputs: np.ndarray, *, bf16: bool = False) -> np.ndarray:
        """Ensemble-mean reward (N,) float32 of ``inputs`` (N, D)."""
        ...

    def member_probs(self, pairs: PairBatch, *, chunk: int | None = None) -> np.ndarray:
        """(M, B) float32: each member's Bradley-Terry probability that the second segment is preferred."""
        ...

    def get_state(self) -> dict[str, np.ndarray]:
        """The adapter's trainable tensors as numpy arrays (ψ0 is frozen and never part of it)."""
        ...

    def set_state(self, state: Mapping[str, np.ndarray]) -> None: ...

    def reward_state(self) -> dict[str, np.ndarray]:
        """ψ as plain ensemble weights (``members.{m}.{j}.weight|bias``: ψ0 with the adapter's delta added), a
        reward that loads and scores without the adapter (``flora.rewards.checkpoint.save_ensemble_state``)."""
        ...

    def resume(self, state: Mapping[str, np.ndarray], labelled: Preferences | None) -> None:
        """Continue a checkpointed trial: adapter state and the labelled set so far."""
        ...

    def labelled_set(self) -> Preferences | None: ...

    def trainable_params(self) -> int:
        """Trainable parameters per ensemble member."""
        ...

    def set_scale(self, multiplier: float) -> None:
        """Multiply the adapter's α/r by ``multiplier`` (the alpha dial; 1 restores it)."""
        ...


class Oracle(PreferenceOracle, Protocol):
    """A preference oracle (``label``, ``used``, ``remaining``: :class:`flora.preferences.oracle.PreferenceOracle`)
    whose B-Pref thresholds scale with the task (``flora.preferences.oracle.ScriptedTeacher``)."""

    def set_thresholds(self, mean_original_episode_return: float, segment_len: int, episode_len: int) -> None: ...

    def summary(self) -> dict[str, float]:
        """What the oracle measured of itself over the trial, as flat metrics: a human oracle's annotator
        agreement and latency (``human/...``, flora.preferences.agreement); nothing for the scripted teacher."""
        ...


class RoleFactory(Protocol):
    """Builds the roles of one trial. Implementations: :class:`InlineRoles` here, ``RayRoles`` in orchestration."""

    def env_workers(self, specs: list[WorkerSpec]) -> WorkerGroup: ...

    def learner(self, spec: LearnerSpec) -> RewardLearner: ...

    def oracle(self, spec: OracleSpec) -> Oracle: ...

    def release(self, role: Any) -> None:
        """The trial is done with ``role`` (Ray kills the actor; inline drops it)."""
        ...


def contract_members(protocol: type) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(method names, property names) a role protocol declares, its bases included: what a remote handle of that
    role forwards, and nothing else."""
    methods: set[str] = set()
    props: set[str] = set()
    for cls in protocol.__mro__:
        if cls in (object, Protocol) or not getattr(cls, "_is_protocol", False):
            continue
        for name, value in vars(cls).items():
            if name.startswith("_"):
                continue
            if isinstance(value, property):
                props.add(name)
            elif callable(value):
                methods.add(name)
    return tuple(sorted(methods)), tuple(sorted(props))


# --------------------------------------------------------------------------------------------- specs
@dataclass(frozen=True)
class LearnerSpec:
    """Everything needed to build a reward learner.

    ``psi0_dir`` "" builds a freshly initialised ensemble (ψ0 pretraining); otherwise ψ0 is loaded
    from that checkpoint (flora format or the paper authors' folder) and frozen under the adapter.
    ``d_orig_path`` is the stored original-preference dataset, needed by the co-training scheme.
    ``device`` is ``resources.device`` as asked (auto | cpu | cuda); the process that builds the learner resolves
    it (:func:`flora.hardware.resolve_device`), since only it knows which GPUs it sees; ``threads`` likewise
    (:func:`flora.hardware.resolve_threads`, 0 = auto: under Ray, the CPUs the learner reserved).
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
    threads: int = 0
    d_orig_path: str = ""
    device: str = "cpu"


@dataclass(frozen=True)
class OracleSpec:
    """An oracle: ``oracle.kind`` scripted (its noise model, seed and how much the style counts) or human (the
    label queue ``oracle.queue``). A human oracle's pairs are stored under ``study`` with what a renderer needs to
    find their segments again: the bank file, its content hash, the task and the style ('' where unknown), and the
    gold pairs it mixes into its rounds (``oracle.gold`` per round; None without)."""

    oracle: OracleConfig
    budget: int
    seed: int
    style_weight: float
    study: str = ""
    bank_path: str = ""
    bank_hash: str = ""
    env: str = ""
    style: str = ""
    gold: PairBatch | None = None
    # A human oracle that continues its study (a resumed online trial): its first round's index and the study's
    # whole budget in the queue (0: ``budget``). Where a study goes on, not which one it is: not in its name.
    first_round: int = 0
    study_budget: int = 0

    def study_name(self) -> str:
        """``study``, else ``oracle.study``, else a hash of the whole spec: what a restarted trial finds again."""
        if self.study or self.oracle.study:
            return self.study or self.oracle.study
        import dataclasses
        import hashlib
        import json

        spec = {k: v for k, v in dataclasses.asdict(self).items() if k not in ("first_round", "study_budget")}
        blob = json.dumps(spec, sort_keys=True, default=str).encode()
        return hashlib.sha256(blob).hexdigest()[:16]


@dataclass(frozen=True)
class WorkerSpec:
    env_name: str
    seed: int
    worker_index: int


def build_learner(spec: LearnerSpec) -> RewardLearner:
    """Construct the RewardLearner described by ``spec`` in this process."""
    from flora.rewards.learner import build_learner_from_spec

    return build_learner_from_spec(spec)


def build_oracle(spec: OracleSpec) -> Oracle:
    """The oracle ``spec.oracle.kind`` names; both satisfy :class:`Oracle`, so the loop never asks which."""
    if spec.oracle.kind == "human":
        from flora.preferences.human import HumanOracle
        from flora.preferences.label_queue import LabelQueue

        info = {"bank_path": spec.bank_path, "bank_hash": spec.bank_hash, "env": spec.env, "style": spec.style}
        return HumanOracle(spec.oracle, spec.budget, LabelQueue(spec.oracle.queue), spec.study_name(), info,
                           gold=spec.gold, seed=spec.seed, style_weight=spec.style_weight,
                           first_round=spec.first_round, study_budget=spec.study_budget or None)
    from flora.preferences.oracle import ScriptedTeacher
    from flora.seeding import make_rng

    return ScriptedTeacher(spec.oracle, spec.budget, make_rng(spec.seed, "oracle"), style_weight=spec.style_weight)


def build_worker(spec: WorkerSpec) -> EnvWorker:
    from flora.envs.worker import EnvWorker as LocalEnvWorker

    return LocalEnvWorker(spec.env_name, spec.seed, spec.worker_index)


# ------------------------------------------------------------------------------------------- inline
class LocalWorkers:
    """A :class:`WorkerGroup` of plain objects in this process: the calls run one after another."""

    def __init__(self, workers: Sequence[Any]):
        self.workers = list(workers)

    def __len__(self) -> int:
        return len(self.workers)

    def __getitem__(self, i: int) -> Any:
        return self.workers[i]

    def foreach(self, method: str, calls: Sequence[tuple[int, tuple[Any, ...]]],
                on_result: Callable[[int, Any], None] | None = None) -> list[Any]:
        out = []
        for k, (i, args) in enumerate(calls):
            out.append(getattr(self.workers[i], method)(*args))
            if on_result is not None:
                on_result(k, out[-1])
        return out

    def release(self) -> None:
        for w in self.workers:
            close = getattr(w, "close", None)
            if close is not None:
                close()


class InlineRoles:
    """Plain objects in this process: the single-process mode used by tests and `--executor inline`."""

    def env_workers(self, specs: list[WorkerSpec]) -> LocalWorkers:
        return LocalWorkers([build_worker(s) for s in specs])

    def learner(self, spec: LearnerSpec) -> RewardLearner:
        return build_learner(spec)

    def oracle(self, spec: OracleSpec) -> Oracle:
        return build_oracle(spec)

    def release(self, role: Any) -> None:
        if isinstance(role, LocalWorkers):
            role.release()
