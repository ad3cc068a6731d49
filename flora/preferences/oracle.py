"""Preference oracles: who answers "which of these two segments is better?".

:class:`PreferenceOracle` is the one interface the query loop talks to. :class:`ScriptedTeacher` implements
it with B-Pref's scripted teacher (docs/reference-notes.md, 'Scripted teacher') on a per-step target reward
``original + style_weight * style`` (FLoRA combines them 1:1; docs/reference-notes.md, 'Target reward'). A
human oracle (a web form, a labelling queue) implements the same Protocol later, so nothing downstream may
depend on the teacher being scripted: it only ever sees :class:`~flora.types.PreferenceLabels` and the budget counters.

Label convention (flora/types.py): y = P(second preferred); 1 = second, 0 = first, 0.5 = equal.

Departures from the reference, on purpose (docs/reference-notes.md, 'Known weaknesses of the references'):
  * Thresholds are ``margin * eps`` on every call of :meth:`ScriptedTeacher.set_thresholds`; the reference
    multiplies by eps twice after its first round.
  * Randomness comes from the injected ``np.random.Generator`` only, never from global numpy/torch state.
  * Myopic weights are one vectorised dot product, not the reference's O(L^2) python loop.
  * Skipped pairs are reported (``skipped`` mask) rather than dropped, so the caller keeps the pair/label alignment;
    they still cost budget, as every asked pair does in the reference (``total_feedback += mb_size``).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from flora.config import OracleConfig
from flora.errors import BudgetExceeded
from flora.types import PairBatch, PreferenceLabels


@runtime_checkable
class PreferenceOracle(Protocol):
    """Answers preference queries within a fixed budget of asked pairs.

    Contract:
      * ``label(pairs)`` returns one label per pair (``label`` (B,) float32 P(second preferred), ``skipped`` (B,)
        bool); every asked pair costs one unit of budget, answered or skipped.
      * Asking for more than ``remaining`` raises :class:`~flora.errors.BudgetExceeded` and changes nothing.
      * ``used + remaining`` is the total budget and never changes.
    """

    def label(self, pairs: PairBatch) -> PreferenceLabels: ...

    @property
    def remaining(self) -> int: ...

    @property
    def used(self) -> int: ...


def step_targets(pairs: PairBatch, style_weight: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-step target rewards of both halves of ``pairs``, (B, L) float64 each: original + style_weight * style
    (FLoRA's target; what the scripted teacher labels by and a human oracle's answers are scored against)."""
    w = float(style_weight)
    r1 = pairs.first.original.astype(np.float64) + w * pairs.first.style.astype(np.float64)
    r2 = pairs.second.original.astype(np.float64) + w * pairs.second.style.astype(np.float64)
    return r1, r2


def _sigmoid(x: np.ndarray) -> np.ndarray:
    """Numerically stable logistic function: exp(-log(1 + exp(-x))), no overflow for any finite x."""
    return np.exp(-np.logaddexp(0.0, -x))


class ScriptedTeacher:
    """B-Pref's scripted teacher on the target reward ``original + style_weight * style``.

    Args:
      cfg: the teacher's noise model (β, γ, ε_mistake, ε_skip, ε_equal), valid by construction.
      budget: how many pairs may be asked in total (>= 0).
      rng: the teacher's own generator; it is the only source of label noise.
      style_weight: per-step target = original + style_weight * style. 0 gives original-only labels (ψ0 pretraining
        and D_orig for co-training).

    Skip and equal masks need thresholds: call :meth:`set_thresholds` before the first :meth:`label` when
    ``eps_skip > 0`` or ``eps_equal > 0`` (otherwise ``label`` raises, rather than silently using a 0 threshold).

    Random draws per call, in order (so a run is reproducible from the rng's seed): B uniforms for the β > 0
    Bernoulli (only if β > 0), then B uniforms for mistakes (only if ε_mistake > 0). They are drawn for all B pairs,
    skipped ones included, so the stream depends only on how many pairs were asked. The rational, mistake-free
    teacher draws nothing.
    """

    def __init__(self, cfg: OracleConfig, budget: int, rng: np.random.Generator, style_weight: float = 1.0):
        if budget < 0:
            raise ValueError(f"budget must be >= 0, got {budget}")
        self.cfg = cfg
        self.budget = int(budget)
        self.style_weight = float(style_weight)
        self._rng = rng
        self._used = 0
        self.answered = 0  # asked and not skipped
        self.skipped = 0  # asked and skipped (still counted in ``used``)
        self.margin: float | None = None  # set by set_thresholds
        self.thres_skip = 0.0
        self.thres_equal = 0.0

    # -- budget -------------------------------------------------------------------------------------------------
    @property
    def used(self) -> int:
        """Pairs asked so far (answered + skipped)."""
        return self._used

    @property
    def remaining(self) -> int:
        return self.budget - self._used

    # -- thresholds ---------------------------------------------------------------------------------------------
    def set_thresholds(self, mean_original_episode_return: float, segment_len: int, episode_len: int) -> None:
        """Set the skip/equal thresholds from the current mean episode return (as B-Pref's training loop).

        margin = mean_return * segment_len / episode_len (the expected return of one segment), then
        thres_skip = margin * eps_skip and thres_equal = margin * eps_equal. Computed the same way on every call: the
        reference multiplies by eps a second time after its first round, shrinking the thresholds to margin * eps^2;
        we do not. The reference uses the *original* return here even in FLoRA; the caller chooses what to pass.

        Args:
          mean_original_episode_return: mean undiscounted return of recent (or bank) episodes.
          segment_len: L, steps per labelled segment (> 0).
          episode_len: steps per episode (> 0).
        """
        if segment_len <= 0 or episode_len <= 0:
            raise ValueError(f"segment_len and episode_len must be > 0, got {segment_len} and {episode_len}")
        margin = float(mean_original_episode_return) * segment_len / episode_len
        self.margin = margin
        self.thres_skip = margin * self.cfg.eps_skip
        self.thres_equal = margin * self.cfg.eps_equal

    def summary(self) -> dict[str, float]:
        """Nothing to report: the teacher's noise is its config (a human oracle reports its annotators here)."""
        return {}

    # -- labelling ----------------------------------------------------------------------------------------------
    def target_returns(self, pairs: PairBatch) -> tuple[np.ndarray, np.ndarray]:
        """Per-step target rewards of both halves, (B, L) float64 each: original + style_weight * style."""
        return step_targets(pairs, self.style_weight)

    def label(self, pairs: PairBatch) -> PreferenceLabels:
        """Label B pairs. Costs B units of budget.

        Args:
          pairs: B pairs of L-step segments.

        Returns:
          ``label`` (B,) float32 in {0, 1, 0.5} (P(second preferred); NaN where skipped, so that training on a
          skipped pair fails loudly) and ``skipped`` (B,) bool.

        Raises:
          BudgetExceeded: B > remaining; nothing is counted and no random number is drawn.
          RuntimeError: ε_skip or ε_equal > 0 but :meth:`set_thresholds` was never called.
        """
        b = len(pairs)
        if b > self.remaining:
            raise BudgetExceeded(f"asked to label {b} pairs but only {self.remaining} of the budget of "
                                 f"{self.budget} remain ({self._used} used)")
        cfg = self.cfg
        if (cfg.eps_skip > 0 or cfg.eps_equal > 0) and self.margin is None:
            raise RuntimeError("ScriptedTeacher with eps_skip or eps_equal > 0 needs set_thresholds() before label()")

        r1, r2 = self.target_returns(pairs)
        s1, s2 = r1.sum(axis=1), r2.sum(axis=1)  # undiscounted: skip and equal use these (B-Pref's get_label)

        # 1. Skip: both segments are bad. Only active when ε_skip > 0 (the reference gates on thres_skip > 0).
        skipped = np.maximum(s1, s2) <= self.thres_skip if cfg.eps_skip > 0 else np.zeros(b, dtype=bool)
        # 2. Equal mask, computed on undiscounted sums now and applied last (step 6).
        equal = np.abs(s1 - s2) < self.thres_equal if cfg.eps_equal > 0 else np.zeros(b, dtype=bool)

        # 3. Myopia: step t of an L-step segment weighs γ^(L-1-t), so the most recent step weighs 1.
        length = r1.shape[1]
        weights = cfg.gamma ** np.arange(length - 1, -1, -1, dtype=np.float64)  # (L,)
        g1, g2 = r1 @ weights, r2 @ weights  # (B,)

        # 4. Rationality. softmax(β[S1, S2])[1] = sigmoid(β (S2 - S1)).
        if cfg.beta > 0:
            p_second = _sigmoid(cfg.beta * (g2 - g1))
            y = self._rng.random(b) < p_second
        else:
            y = g1 < g2  # ties -> 0 (first), as the reference's 1*(S1 < S2)

        # 5. Mistakes. P(u < ε) = ε exactly for u ~ U[0, 1); the reference's `<=` would flip at ε = 0 when u == 0.
        if cfg.eps_mistake > 0:
            y = np.logical_xor(y, self._rng.random(b) < cfg.eps_mistake)

        label = y.astype(np.float32)
        label[equal] = 0.5  # 6. equal overrides everything above
        label[skipped] = np.nan

        n_skipped = int(skipped.sum())
        self._used += b
        self.skipped += n_skipped
        self.answered += b - n_skipped
        return PreferenceLabels(label=label, skipped=skipped)
