"""A human oracle in the online trial: pairs a person can watch, and one study across a resume.

Offline pairs name their bank, and the labelling page re-renders each side from the bank's stored qpos
(:class:`labelling.clips.ClipCache`). Online pairs come from the replay buffer (:class:`flora.loop.RecentEpisodes`),
which no file holds and which a person cannot open. So a trial whose oracle is human keeps the qpos after every
step, as env workers record a bank's ``physics`` (:meth:`flora.envs.worker.EnvWorker.collect`), in a
:class:`QposLog` beside the buffer (row for row, in the buffer's checkpoint too), and the oracle its feedback loop
talks to (:class:`ShowPhysics`) attaches each asked segment's qpos to its pairs (``SegmentBatch.physics``) right
before they are labelled: :meth:`flora.preferences.human.HumanOracle.segments` stores them inline in the queued pair,
and the page renders the clip from them. Only the asked pairs carry them: the candidates the selector scores and the
labels the learner trains on are what they were. A scripted trial builds none of this (its buffer, checkpoint and
every number stay as they were).

The study (:func:`study_name`) is named from the config, as the offline tier's (``oracle.study``, else a hash of
the config without the resources), leaving out also what a resume may change (``online.steps``, ...:
:data:`flora.online.checkpoint.RESUMABLE_CHANGES`), so a resumed trial asks in the study it began. Its budget in the
queue is the trial's whole ``query.budget``. A resumed trial never repeats a finished round (they are in its
checkpoint), so its oracle starts at the first round not finished (:func:`oracle_spec`'s ``first_round``): a round
the interrupted run had already queued after its checkpoint is asked again under the same ids, with the same
segments (the resumed run repeats it step for step), and gets its stored answers back.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from flora.config import TrialConfig, to_dict
from flora.roles import OracleSpec
from flora.types import PairBatch, PreferenceLabels, SegmentBatch

QPOS = "qpos"  # its key in the buffer's checkpoint state (ReplayBuffer.load_state_dict reads its own keys only)


def qpos_log(cfg: TrialConfig, buffer: Any, env: Any) -> "QposLog | None":
    """The qpos log of a trial whose pairs a person answers (a learned reward, a human oracle), None otherwise."""
    if cfg.online.reward != "learned" or cfg.oracle.kind != "human":
        return None
    return QposLog(buffer.capacity, env.mj()[1].qpos.shape[0])


def study_name(cfg: TrialConfig) -> str:
    """``oracle.study``, else a hash of the config without the resources (how many CPUs ran it does not change which
    pairs are asked) and without what a resume may change: the same name for the run and every resume of it."""
    if cfg.oracle.study:
        return cfg.oracle.study
    from flora import cache
    from flora.online.checkpoint import RESUMABLE_CHANGES

    config = {k: v for k, v in to_dict(cfg).items() if k != "resources"}
    for key in RESUMABLE_CHANGES:
        section, name = key.split(".")
        config.get(section, {}).pop(name, None)
    return cache.key_of("online-study", config)


def oracle_spec(cfg: TrialConfig, budget: int, seed: int, env: str, style: str, first_round: int = 0) -> OracleSpec:
    """The human oracle of an online trial: ``budget`` of the study's ``query.budget`` left, asking from round
    ``first_round`` on (a resume's first round not finished), in the queue resolved here (on Ray, the driver's
    resolution, which reaches the trial as $FLORA_LABEL_QUEUE; as the offline tier's,
    :meth:`flora.trial.TrialCoordinator.oracle_spec`)."""
    from flora.preferences.label_queue import resolve_url

    oracle = dataclasses.replace(cfg.oracle, queue=resolve_url(cfg.oracle.queue))
    return OracleSpec(oracle, budget, seed, style_weight=cfg.env.style_weight, study=study_name(cfg), env=env,
                      style=style, first_round=first_round, study_budget=cfg.query.budget)


def rounds_asked(sizes: list[int], rounds_done: int) -> int:
    """Oracle rounds (``label`` calls) of the first ``rounds_done`` feedback rounds: one per round that asked
    anything. The rounds split the budget, so each asks its size, and only the empty ones at the end ask none."""
    return sum(1 for n in sizes[:rounds_done] if n > 0)


class QposLog:
    """(N, nq) float64 qpos after each step, storage row i beside the replay buffer's row i (N: its capacity).
    Rows never written (a resume from a checkpoint that kept no qpos) are NaN."""

    def __init__(self, capacity: int, nq: int):
        self.qpos = np.full((int(capacity), int(nq)), np.nan)

    def add(self, buffer: Any, qpos: np.ndarray) -> None:
        """The qpos of the step ``buffer.add`` has just stored (the buffer's rows are written in order)."""
        self.qpos[(buffer.total - 1) % buffer.capacity] = qpos

    def segments(self, buffer: Any, seg: SegmentBatch) -> np.ndarray | None:
        """(B, L, nq) qpos of ``seg``, cut from the buffer as :meth:`flora.agents.replay.ReplayBuffer.sample_pairs`
        cuts it (episode id -> its first stored row, plus the start step); None where any row has none."""
        first = {ep: row for ep, row, _ in buffer.episodes()}
        rows = (np.array([first[int(e)] for e in seg.episode], np.int64)[:, None] + seg.start[:, None]
                + np.arange(seg.length)[None, :]) % buffer.capacity
        out = self.qpos[rows]
        return None if np.isnan(out).any() else out

    def state(self, buffer: Any) -> np.ndarray:
        """The stored rows, as ``buffer.state_dict`` stores its own (rows [0, size) of storage)."""
        return self.qpos[:buffer.size].copy()

    def load(self, qpos: np.ndarray) -> None:
        self.qpos[:len(qpos)] = qpos


class ShowPhysics:
    """The oracle as a human online trial's feedback loop sees it: ``label`` gives it the pairs with their qpos
    (``SegmentBatch.physics``), everything else is the oracle's own (``used``, ``remaining``, ...)."""

    def __init__(self, oracle: Any, buffer: Any, log: QposLog):
        self.oracle, self.buffer, self.log = oracle, buffer, log

    def label(self, pairs: PairBatch) -> PreferenceLabels:
        first, second = (self.log.segments(self.buffer, s) for s in (pairs.first, pairs.second))
        if first is not None and second is not None:  # a pair is shown whole or not at all
            pairs = PairBatch(dataclasses.replace(pairs.first, physics=first),
                              dataclasses.replace(pairs.second, physics=second))
        return self.oracle.label(pairs)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.oracle, name)
