"""The preference loop of FLoRA's Algorithm 1 (Marta, Holk et al. 2025), shared by every tier and scheme.

One feedback round: draw candidate pairs from a :class:`PairSource`, select the ``n`` to ask with the query
selector, label them with the oracle (every asked pair counts against its budget), update the reward learner.
A run is one round per entry of a schedule of round sizes.

The loop knows neither the tier nor the scheme. Where pairs come from is a :class:`PairSource` (the offline tier
cuts them from a frozen segment bank, :class:`BankPairs`; the online tier from the replay buffer's most recent
episodes, :class:`RecentEpisodes`). How long a stored pair is, which steps of it the oracle labels and how many
unlabelled pairs go with each query, the scheme declares (its ``query_needs``, a
:class:`~flora.rewards.schemes.base.QueryNeeds`).

Every random draw of a round comes from the one generator the loop is given, in this order: candidates,
selection, unlabelled pairs (the oracle and the learner draw from their own seeded streams).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Iterable, Iterator, NamedTuple, Protocol, runtime_checkable

import numpy as np

from flora.preferences.selectors import candidates_for, select
from flora.types import PairBatch, Preferences

if TYPE_CHECKING:  # the schemes import torch; the loop itself does not need it
    from flora.config import TrialConfig
    from flora.rewards.schemes.base import QueryNeeds


@runtime_checkable
class PairSource(Protocol):
    """Where candidate pairs come from: ``n`` pairs of ``length``-step segments, every draw from ``rng``."""

    def sample(self, n: int, length: int, rng: np.random.Generator) -> PairBatch: ...


class BankPairs:
    """Pairs cut from a frozen segment bank (the offline tier, and ψ0 pretraining on a bank)."""

    def __init__(self, bank: Any, style: str):
        self.bank, self.style = bank, style

    def sample(self, n: int, length: int, rng: np.random.Generator) -> PairBatch:
        return self.bank.sample_pairs(n, length, rng, self.style)


class RecentEpisodes:
    """Pairs from the replay buffer's ``recent`` most recent complete episodes (the online tier; B-Pref,
    rll-research/BPref, queries its last 100 episodes)."""

    def __init__(self, buffer: Any, recent: int):
        self.buffer, self.recent = buffer, recent

    def sample(self, n: int, length: int, rng: np.random.Generator) -> PairBatch:
        return self.buffer.sample_pairs(n, length, rng, self.recent)


def round_sizes(budget: int, rounds: int) -> list[int]:
    """Split ``budget`` over ``rounds`` as evenly as possible, larger rounds first."""
    base, extra = divmod(budget, rounds)
    return [base + (1 if i < extra else 0) for i in range(rounds)]


class Round(NamedTuple):
    """What one feedback round returns: the learner's metrics ({} when no label came back) and the new labels."""

    metrics: dict[str, float]
    new: Preferences


class PreferenceLoop:
    """Feedback rounds of one reward learner against one oracle.

    Args:
      learner, oracle: the roles (in process or Ray proxies; see :mod:`flora.roles`).
      source: where candidates come from. needs: what the learner's scheme needs from its queries.
      rng: every draw of the loop (candidates, selection, unlabelled pairs).
      selector: the query selector (:mod:`flora.preferences.selectors`), or None to ask every candidate drawn
        (ψ0 pretraining labels random pairs, as many as it asks).
      large_batch: candidates drawn per asked pair for the model-based selectors (B-Pref's ``large_batch``).
    """

    def __init__(self, learner: Any, oracle: Any, source: PairSource, needs: QueryNeeds, rng: np.random.Generator,
                 *, selector: str | None, large_batch: int = 1):
        self.learner, self.oracle, self.source, self.needs, self.rng = learner, oracle, source, needs, rng
        self.selector, self.large_batch = selector, large_batch

    @classmethod
    def from_config(cls, cfg: TrialConfig, learner: Any, oracle: Any, source: PairSource,
                    rng: np.random.Generator) -> "PreferenceLoop":
        """The loop of trial ``cfg``: its scheme's query needs, its selector and large batch."""
        from flora.rewards.schemes import query_needs

        return cls(learner, oracle, source, query_needs(cfg.scheme_kind, cfg.scheme, cfg.query.segment), rng,
                   selector=cfg.query.selector, large_batch=cfg.query.large_batch)

    def round(self, n: int, selector: str | None = None) -> Round:
        """Ask ``n`` pairs and train on the answers. ``selector`` overrides the loop's for this round (PEBBLE,
        Lee et al. 2021, samples its first round uniformly)."""
        kind = selector or self.selector
        needs, rng = self.needs, self.rng
        # 1. candidates: as many as asked for uniform sampling and no selection, large_batch times more otherwise
        k = n if kind is None else candidates_for(n, self.large_batch, kind)
        candidates = self.source.sample(k, needs.stored, rng)
        # 2. selection, on the steps the oracle will label
        if kind is None:
            chosen = candidates
        else:
            probs = None if kind == "uniform" else self.learner.member_probs(needs.label_window(candidates))
            chosen = candidates.take(select(kind, probs, n, rng))
        # 3. labels: skipped queries cost budget but return no label
        labels = self.oracle.label(needs.label_window(chosen))
        new = Preferences.from_labels(chosen, labels)
        # 4. the reward update, with the unlabelled pairs the scheme asks for (they never reach the oracle)
        extra = n * needs.unlabelled_per_query
        unlabelled = self.source.sample(extra, needs.stored, rng) if extra else None
        metrics = dict(self.learner.update(new, unlabelled) if len(new) else {})
        if labels.timed_out is not None:  # an oracle that can fail to answer says how often it did
            metrics["pref/skipped"] = float(labels.skipped.sum())
            metrics["pref/timed_out"] = float(labels.timed_out.sum())
        return Round(metrics, new)

    def run(self, sizes: Iterable[int]) -> Iterator[Round]:
        """One :meth:`round` per entry of ``sizes`` (e.g. :func:`round_sizes` of the budget), lazily: the caller
        logs each round before the next one starts."""
        for n in sizes:
            yield self.round(n)
