"""One feedback round, shared by the offline and online trials (issue #3 item 9, issue #6 item 3).

draw candidates -> select with the query selector -> label with the oracle (every asked pair
counts against its budget) -> update the reward learner through its (adapter, scheme).
Where the candidates come from is injected: the offline tier cuts them from a frozen segment bank,
the online loop from its most recent episodes.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from flora.config import TrialConfig
from flora.preferences.selectors import candidates_for, select
from flora.types import PairBatch, Preferences

# sample(n, length) -> n candidate pairs of `length`-step segments
PairSource = Callable[[int, int], PairBatch]


def round_sizes(budget: int, rounds: int) -> list[int]:
    """Split ``budget`` over ``rounds`` as evenly as possible, larger rounds first."""
    base, extra = divmod(budget, rounds)
    return [base + (1 if i < extra else 0) for i in range(rounds)]


def feedback_round(cfg: TrialConfig, learner, oracle, sample: PairSource, n: int, rng: np.random.Generator,
                   selector: str | None = None) -> tuple[dict[str, float], Preferences]:
    """Ask ``n`` pairs and train on the answers; returns (learner metrics, the new preferences).

    SURF stores ``segment + 2 * crop`` steps and labels the central ``segment`` (algorithms.md §6.1),
    and draws ``n * surf_unlabelled_ratio`` unlabelled pairs that never reach the oracle.
    ``selector`` overrides ``cfg.query.selector`` (PEBBLE's first round is always uniform, §3).
    """
    selector = selector or cfg.query.selector
    surf = cfg.scheme_kind == "surf"
    crop = cfg.scheme.surf_crop if surf else 0
    seg = cfg.query.segment
    stored_len = seg + 2 * crop
    k = n if selector == "uniform" else candidates_for(n, cfg.query.large_batch)
    cand = sample(k, stored_len)
    probs = None
    if selector != "uniform":
        probs = learner.member_probs(cand.window(crop, crop + seg) if surf else cand)
    chosen = cand.take(select(selector, probs, n, rng))
    labels = oracle.label(chosen.window(crop, crop + seg) if surf else chosen)
    new = Preferences.from_labels(chosen, labels)
    unlabelled = sample(n * cfg.scheme.surf_unlabelled_ratio, stored_len) if surf else None
    metrics = learner.update(new, unlabelled) if len(new) else {}
    return dict(metrics), new
