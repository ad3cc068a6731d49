"""ψ0 pretraining: a fresh reward ensemble trained whole on preferences of the original reward (D_orig).

FLoRA's ψ0 (Marta, Holk et al. 2025) is the reward model of the original task. flora makes it with the preference
loop (:mod:`flora.loop`) of every trial, with a fresh ensemble under the full adapter and the supervised scheme
(:func:`psi0_learner_spec`), taught by an oracle that scores the original reward only (:func:`psi0_teacher_spec`),
and with every stream keyed by ``bank.seed`` and the role ``psi0`` (never a trial's streams, even at equal seeds).
Two sources of pairs, two entry points:

* :func:`pretrain_psi0`: random pairs of a segment bank's training episodes, ``psi0.queries`` of them over
  :func:`pretrain_rounds`, all labelled. The offline trial (``TrialCoordinator.psi0_dir``, cached) and
  ``flora pretrain --bank`` call it.
* ``flora.online.pretrain.pretrain_online``: a PEBBLE run on the live task, whose feedback rounds draw from its
  replay buffer on the online schedule (online trials with an empty ``psi0.path``, ``flora pretrain --online``).

Either writes a flora checkpoint with its D_orig (:func:`save_psi0`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import numpy as np

from flora.config import AdapterConfig, OracleConfig, RewardConfig, SchemeConfig, TrialConfig, teacher_dict
from flora.envs import registry
from flora.loop import BankPairs, PreferenceLoop, round_sizes
from flora.progress import Progress, work
from flora.roles import InlineRoles, LearnerSpec, OracleSpec, RoleFactory
from flora.seeding import Streams
from flora.types import Preferences

PSI0_ROLE = "psi0"  # the Streams role of every ψ0 draw (learner init, teacher, queries, a PEBBLE run's agent)
PSI0_ADAPTER, PSI0_SCHEME = "full", "supervised"  # ψ0 trains every weight with plain Bradley-Terry


def psi0_streams(bank_seed: int) -> Streams:
    """The streams of ψ0 pretraining: seeded by the bank seed, so every trial of a bank shares one ψ0."""
    return Streams(bank_seed, PSI0_ROLE)


def psi0_learner_spec(in_dim: int, reward: RewardConfig, segment: int, seed: int, threads: int,
                      device: str = "cpu") -> LearnerSpec:
    """A freshly initialised ensemble (``psi0_dir`` "") under the full adapter and the supervised scheme. Their
    configs are the defaults: neither reads one, so ψ0 never depends on a trial's adapter or scheme settings."""
    return LearnerSpec("", in_dim, PSI0_ADAPTER, PSI0_SCHEME, reward, AdapterConfig(), SchemeConfig(), segment,
                       seed=seed, threads=threads, device=device)


def psi0_teacher_spec(oracle: OracleConfig, queries: int, seed: int) -> OracleSpec:
    """The teacher of the original reward: style weight 0, a budget of ``queries`` labels. Always the scripted
    teacher, even in a trial whose ``oracle.kind`` is human: ψ0 stands for the task's own reward, which the
    environment already knows, so no person is asked for it."""
    import dataclasses

    return OracleSpec(dataclasses.replace(oracle, kind="scripted"), queries, seed, style_weight=0.0)


def pretrain_rounds(queries: int) -> list[int]:
    """``queries`` split over up to five rounds (the default ``query.rounds``): ψ0 is refit as its labels grow."""
    return round_sizes(queries, max(1, min(5, queries)))


def bank_episode_return(bank: Any, episode_len: int) -> float:
    """Mean original return of a full episode, from the mean per-step reward (the bank's last episode of a worker
    may be cut short, so per-episode sums would underestimate it): the teacher's thresholds scale with it."""
    return float(np.mean(bank.original)) * episode_len


def save_psi0(out: Path, state: Mapping[str, np.ndarray], spec: Any, reward: RewardConfig,
              provenance: Mapping[str, Any], d_orig: Preferences | None) -> None:
    """Write ψ0 (a full adapter's state: every weight) as a flora checkpoint for task ``spec``, D_orig in its
    manifest so that its sha256 is checked whenever a trial reads it."""
    from flora.rewards.checkpoint import save_ensemble_state

    save_ensemble_state(out, state, env=spec.name, obs_dim=spec.obs_dim, act_dim=spec.act_dim, reward_cfg=reward,
                        provenance=provenance, d_orig=d_orig)


def pretrain_psi0(cfg: TrialConfig, train: Any, out: Path, roles: RoleFactory | None = None,
                  progress: Progress = False) -> None:
    """ψ0 of ``cfg`` from ``train``, the training split of its segment bank, written to ``out``.

    Reads ``env``, ``bank.seed``, ``psi0.queries``, ``reward``, ``oracle``, ``query.segment``, the style (it only
    fills the pairs' style field: the teacher ignores it) and ``resources.learner_threads`` of ``cfg``; nothing of
    the trial's method, budget or seed. ``progress`` hears the labels of each round once ψ0 is refit on them.
    """
    from flora.rewards.schemes import query_needs

    roles = roles or InlineRoles()
    spec = registry.spec(cfg.env.name)
    streams = psi0_streams(cfg.bank.seed)
    segment, queries = cfg.query.segment, cfg.psi0.queries
    learner = roles.learner(psi0_learner_spec(spec.obs_dim + spec.act_dim, cfg.reward, segment,
                                              streams.seed("learner"), cfg.resources.learner_threads,
                                              cfg.resources.device))
    oracle = roles.oracle(psi0_teacher_spec(cfg.oracle, queries, streams.seed("teacher")))
    oracle.set_thresholds(bank_episode_return(train, spec.episode_len), segment, spec.episode_len)
    loop = PreferenceLoop(learner, oracle, BankPairs(train, cfg.style_name), query_needs(PSI0_SCHEME, None, segment),
                          streams.rng("queries"), selector=None)  # random pairs, every one asked
    rounds = []
    with work(progress, f"pretrain ψ0 {spec.name}", queries, unit="label") as meter:
        for r in loop.run(pretrain_rounds(queries)):
            rounds.append(r)
            meter.update(len(r.new))
    d_orig = Preferences.concat([r.new for r in rounds if len(r.new)])
    save_psi0(out, learner.get_state(), spec, cfg.reward,
              {"bank": train.meta, "queries": queries, "oracle": teacher_dict(cfg.oracle), "seed": cfg.bank.seed}, d_orig)
    roles.release(learner)
    roles.release(oracle)
