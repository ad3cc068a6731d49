"""The human oracle: a person answers the trial's pairs through the label queue (`flora label serve`).

:class:`HumanOracle` keeps :class:`flora.preferences.oracle.PreferenceOracle`'s contract exactly as the scripted
teacher does, so the loop cannot tell them apart: ``label(pairs)`` returns one label per pair in the same convention
(y = P(second preferred): the page's "left" is the first segment, 0; "right" the second, 1; "equal" 0.5; "skip"
skipped), every asked pair costs one unit of budget whether it is answered, skipped or never answered before
``timeout_s``, and asking for more than ``remaining`` raises BudgetExceeded and changes nothing.

A round queues its pairs (:class:`flora.preferences.label_queue.LabelQueue`) and waits for their answers, looking
every ``poll_s`` seconds. Pairs still unanswered after ``timeout_s`` are stored as timed-out skips and reported as
skipped (:attr:`timed_out` counts them, for the trial's metrics). Pair ids depend on (study, round, index) only, so
a trial restarted with the same config re-asks the same ids and gets the stored answers back at once.
"""

from __future__ import annotations

import sys
import time
from typing import Any, Callable

import numpy as np

from flora.config import OracleConfig
from flora.errors import BudgetExceeded
from flora.preferences.label_queue import LABEL_VALUE, LabelQueue
from flora.types import PairBatch, PreferenceLabels


class HumanOracle:
    """Labels from people, through a :class:`LabelQueue`.

    Args:
      cfg: ``timeout_s`` and ``poll_s`` are read (the scripted noise fields are not).
      budget: how many pairs may be asked in total (>= 0).
      queue: the label queue (shared with the labelling page).
      study: this trial's name in the queue.
      segment_info: what a renderer needs to find the segments again: ``bank_path``, ``bank_hash``, ``env``,
        ``style`` (stored with every pair; '' where there is no bank, e.g. online replay pairs).
      clock, sleep: injected for tests (time.monotonic, time.sleep).
    """

    def __init__(self, cfg: OracleConfig, budget: int, queue: LabelQueue, study: str,
                 segment_info: dict[str, str] | None = None, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep):
        if budget < 0:
            raise ValueError(f"budget must be >= 0, got {budget}")
        self.cfg = cfg
        self.budget = int(budget)
        self.queue = queue
        self.study = study
        self.info = dict(segment_info or {})
        self._clock, self._sleep = clock, sleep
        self._used = 0
        self._round = 0
        self.answered = 0  # asked and answered left/right/equal
        self.skipped = 0  # asked and skipped (by the person, or timed out; still counted in ``used``)
        self.timed_out = 0  # of ``skipped``: nobody answered within timeout_s
        queue.open_study(study, self.budget, self.info.get("env", ""), self.info.get("style", ""))

    @property
    def used(self) -> int:
        """Pairs asked so far (answered + skipped, timed out included)."""
        return self._used

    @property
    def remaining(self) -> int:
        return self.budget - self._used

    def set_thresholds(self, mean_original_episode_return: float, segment_len: int, episode_len: int) -> None:
        """A person needs no skip/equal thresholds (they are the scripted teacher's model of one): nothing to do."""

    def segments(self, pairs: PairBatch) -> list[dict[str, Any]]:
        """What is stored per pair: the bank's identity and, per side, the episode id and start step."""
        length = pairs.first.length
        return [{**self.info, "length": int(length),
                 "first": {"episode": int(pairs.first.episode[i]), "start": int(pairs.first.start[i])},
                 "second": {"episode": int(pairs.second.episode[i]), "start": int(pairs.second.start[i])}}
                for i in range(len(pairs))]

    def label(self, pairs: PairBatch) -> PreferenceLabels:
        """Queue B pairs, wait for their answers (at most ``timeout_s``) and return them. Costs B units of budget.

        Returns:
          ``label`` (B,) float32 in {0, 1, 0.5} (NaN where skipped) and ``skipped`` (B,) bool: skipped by the
          person or unanswered within ``timeout_s``.

        Raises:
          BudgetExceeded: B > remaining; nothing is queued or counted.
        """
        b = len(pairs)
        if b > self.remaining:
            raise BudgetExceeded(f"asked to label {b} pairs but only {self.remaining} of the budget of "
                                 f"{self.budget} remain ({self._used} used)")
        ids = self.queue.enqueue(self.study, self._round, self.segments(pairs))
        deadline = self._clock() + float(self.cfg.timeout_s)
        got = self.queue.answers(ids)
        if len(got) < b:  # the person at the page needs to know where to look (the trial is silent otherwise)
            print(f"human oracle: {b - len(got)} pairs of round {self._round} wait in study {self.study!r} of "
                  f"{self.queue.url}; answer them with `flora label serve --queue {self.queue.url} --study "
                  f"{self.study}` (waiting up to {self.cfg.timeout_s:g} s)", file=sys.stderr, flush=True)
        while len(got) < b and self._clock() < deadline:
            self._sleep(min(float(self.cfg.poll_s), max(0.0, deadline - self._clock())))
            got = self.queue.answers(ids)
        if len(got) < b:
            got = self.queue.expire(ids)  # stores the timeouts, so a restart sees these skips too

        label = np.full(b, np.nan, dtype=np.float32)
        skipped = np.ones(b, dtype=bool)
        late = np.zeros(b, dtype=bool)
        for i, pid in enumerate(ids):
            a = got[pid]
            if a.label in LABEL_VALUE:
                label[i], skipped[i] = LABEL_VALUE[a.label], False
            late[i] = a.timed_out
        self._round += 1
        self._used += b
        n_skipped = int(skipped.sum())
        self.skipped += n_skipped
        self.timed_out += int(late.sum())
        self.answered += b - n_skipped
        return PreferenceLabels(label=label, skipped=skipped, timed_out=late)
