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

Gold pairs (``oracle.gold`` per round, drawn by the trial from held-out segments the target reward orders by a wide
margin) are mixed into each round at positions drawn from the oracle's seed, so a person cannot tell them apart.
They measure the annotator (:mod:`flora.preferences.agreement`): their answers are never returned to the loop,
never trained on and not counted in the budget. A round waits for them as for the others, and a restarted trial
draws the same positions, so it re-asks the same ids.
"""

from __future__ import annotations

import sys
import time
from typing import Any, Callable

import numpy as np

from flora.config import OracleConfig
from flora.errors import BudgetExceeded
from flora.preferences import agreement
from flora.preferences.label_queue import LABEL_VALUE, LabelQueue, redact
from flora.seeding import make_rng
from flora.types import PairBatch, PreferenceLabels, SegmentBatch


class HumanOracle:
    """Labels from people, through a :class:`LabelQueue`.

    Args:
      cfg: ``timeout_s`` and ``poll_s`` are read (the scripted noise fields are not).
      budget: how many pairs may be asked in total (>= 0).
      queue: the label queue (shared with the labelling page).
      study: this trial's name in the queue.
      segment_info: what a renderer needs to find the segments again: ``bank_path``, ``bank_hash``, ``env``,
        ``style`` (stored with every pair; '' where there is no bank, e.g. online replay pairs).
      gold: the gold pairs, ``cfg.gold`` of them per round in order (None or fewer: fewer gold pairs).
      seed: draws where a round's gold pairs go among its pairs.
      style_weight: the target reward's ``original + style_weight * style``, which gold pairs and the target
        agreement of answers are scored with.
      clock, sleep: injected for tests (time.monotonic, time.sleep).
      first_round, study_budget: where this oracle continues a study an earlier one began (a resumed online trial,
        which never asks its finished rounds again): the index of its first round, and the study's whole budget in
        the queue (None: ``budget``; a resumed trial's ``budget`` is what is left of it).
    """

    def __init__(self, cfg: OracleConfig, budget: int, queue: LabelQueue, study: str,
                 segment_info: dict[str, str] | None = None, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep, *, gold: PairBatch | None = None, seed: int = 0,
                 style_weight: float = 1.0, first_round: int = 0, study_budget: int | None = None):
        if budget < 0:
            raise ValueError(f"budget must be >= 0, got {budget}")
        self.cfg = cfg
        self.budget = int(budget)
        self.queue = queue
        self.study = study
        self.info = dict(segment_info or {})
        self._clock, self._sleep = clock, sleep
        self._used = 0
        self._round = int(first_round)
        self.answered = 0  # asked and answered left/right/equal
        self.skipped = 0  # asked and skipped (by the person, or timed out; still counted in ``used``)
        self.timed_out = 0  # of ``skipped``: nobody answered within timeout_s
        self.gold = gold
        self.gold_asked = 0
        self.seed, self.style_weight = int(seed), float(style_weight)
        self._target: list[tuple[str, bool]] = []  # (annotator, agrees with the target) per answered pair
        queue.open_study(study, self.budget if study_budget is None else int(study_budget), self.info.get("env", ""),
                         self.info.get("style", ""))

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
        """What is stored per pair: the bank's identity and, per side, the episode id and start step; where the
        pairs carry their physics (online replay pairs, which no bank holds), also each side's qpos per step."""
        length = pairs.first.length

        def side(seg: SegmentBatch, i: int) -> dict[str, Any]:
            out: dict[str, Any] = {"episode": int(seg.episode[i]), "start": int(seg.start[i])}
            if seg.physics is not None:  # float64 to JSON and back is exact, so a re-asked pair compares equal
                out["qpos"] = np.asarray(seg.physics[i], np.float64).tolist()
            return out

        return [{**self.info, "length": int(length), "first": side(pairs.first, i), "second": side(pairs.second, i)}
                for i in range(len(pairs))]

    def _with_gold(self, pairs: PairBatch) -> tuple[PairBatch, np.ndarray, dict[int, str]]:
        """This round's pairs with its gold pairs mixed in: (the queued pairs, the queue position of each of
        ``pairs``, {position: gold label})."""
        b = len(pairs)
        g = 0 if self.gold is None else max(0, min(int(self.cfg.gold), len(self.gold) - self.gold_asked))
        if g == 0:
            return pairs, np.arange(b), {}
        assert self.gold is not None  # g > 0
        gold = self.gold.take(np.arange(self.gold_asked, self.gold_asked + g))
        order = make_rng(self.seed, "gold-order", self._round).permutation(b + g)  # order[pos] = source row
        queued = PairBatch.concat([pairs, gold]).take(order)
        position = np.argsort(order)[:b]
        expected = agreement.target_label(gold, self.style_weight)
        return queued, position, {int(pos): expected[int(j) - b] for pos, j in enumerate(order) if j >= b}

    def label(self, pairs: PairBatch) -> PreferenceLabels:
        """Queue B pairs (and this round's gold pairs), wait for their answers (at most ``timeout_s``) and return
        those of the B pairs. Costs B units of budget.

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
        queued, position, gold = self._with_gold(pairs)
        ids = self.queue.enqueue(self.study, self._round, self.segments(queued), gold=gold)
        deadline = self._clock() + float(self.cfg.timeout_s)
        got = self.queue.answers(ids)
        if len(got) < len(ids):  # the person at the page needs to know where to look (the trial is silent otherwise)
            url = redact(self.queue.url)  # never a database password in a log
            print(f"human oracle: {len(ids) - len(got)} pairs of round {self._round} wait in study {self.study!r} "
                  f"of {url}; answer them with `flora label serve --queue {url} --study {self.study}` (waiting up "
                  f"to {self.cfg.timeout_s:g} s)", file=sys.stderr, flush=True)
        while len(got) < len(ids) and self._clock() < deadline:
            self._sleep(min(float(self.cfg.poll_s), max(0.0, deadline - self._clock())))
            got = self.queue.answers(ids)
        if len(got) < len(ids):
            got = self.queue.expire(ids)  # stores the timeouts, so a restart sees these skips too

        label = np.full(b, np.nan, dtype=np.float32)
        skipped = np.ones(b, dtype=bool)
        late = np.zeros(b, dtype=bool)
        expected = agreement.target_label(pairs, self.style_weight)
        for i in range(b):
            a = got[ids[int(position[i])]]
            if a.label in LABEL_VALUE:
                label[i], skipped[i] = LABEL_VALUE[a.label], False
                self._target.append((a.annotator, a.label == expected[i]))
            late[i] = a.timed_out
        self._round += 1
        self._used += b
        self.gold_asked += len(gold)
        n_skipped = int(skipped.sum())
        self.skipped += n_skipped
        self.timed_out += int(late.sum())
        self.answered += b - n_skipped
        return PreferenceLabels(label=label, skipped=skipped, timed_out=late)

    def summary(self) -> dict[str, float]:
        """The annotators' measurements so far (:func:`flora.preferences.agreement.summarise`): answers, latency,
        gold and target agreement, inter-annotator agreement, overall and per annotator; and the counts of this
        trial's pairs that were skipped, timed out, and of gold pairs asked."""
        out = agreement.summarise(self.queue.annotations(self.study), self._target)
        out.update({"human/skipped": float(self.skipped), "human/timed_out": float(self.timed_out),
                    "human/gold_asked": float(self.gold_asked)})
        return out
