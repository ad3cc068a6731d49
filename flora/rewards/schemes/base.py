"""The ``TrainingScheme`` role: how one feedback round's labels train the ensemble.

A scheme gets a :class:`FitContext` from the :class:`~flora.rewards.learner.RewardLearner` (the ensemble with
its adapter attached, the learner's persistent Adam, the reward config) plus the labelled buffer, the optional
unlabelled pool and the learner's ``numpy.random.Generator``. All randomness (permutations, crops) comes from
that generator, so a round is bitwise reproducible given the seed and thread count. What a scheme needs from the
queries themselves (stored segment length, the labelled window inside it, unlabelled pairs) it declares as a
:class:`QueryNeeds`, which the preference loop (:mod:`flora.loop`) follows without knowing the scheme.

Every tensor a scheme makes (inputs, labels, indices, crops, masks, counters) lives on ``FitContext.device``; the
random draws stay numpy draws from that generator, in the same order on every device, so a GPU run consumes the
same stream as a CPU run (only float rounding differs).

Shared helpers here: numpy -> tensor conversion, per-member permutations (members train on their own shuffles
of the same data, as B-Pref's ``train_reward``), an exhaust-then-reshuffle batch stream, and the one Adam step.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np
import torch
from torch import nn

from flora.config import RewardConfig, SchemeConfig
from flora.hardware import autocast
from flora.types import PairBatch, Preferences

if TYPE_CHECKING:
    from flora.rewards.nets import RewardEnsemble


@dataclass(frozen=True)
class QueryNeeds:
    """What a training scheme needs from each feedback round (its ``query_needs``; the loop reads nothing else).

    Attributes:
      stored: steps per stored segment, what the learner trains on.
      window_start, window_len: the steps of a stored segment that the query selector scores and the oracle labels.
      unlabelled_per_query: pairs drawn per asked pair that never reach the oracle (0: none).
    """

    stored: int
    window_start: int
    window_len: int
    unlabelled_per_query: int = 0

    def __post_init__(self) -> None:
        if not (self.window_len >= 1 and self.window_start >= 0 and self.window_start + self.window_len <= self.stored
                and self.unlabelled_per_query >= 0):
            raise ValueError(f"inconsistent query needs {self}")

    @classmethod
    def labelled(cls, segment: int) -> "QueryNeeds":
        """Labelled pairs of ``segment`` steps, labelled whole, and nothing else (supervised training)."""
        return cls(segment, 0, segment)

    def label_window(self, pairs: PairBatch) -> PairBatch:
        """The labelled steps of stored ``pairs`` (the pairs themselves when the window is the whole segment)."""
        if self.window_start == 0 and self.window_len == pairs.first.length:
            return pairs
        return pairs.window(self.window_start, self.window_start + self.window_len)


class Optimizer(Protocol):
    """What a scheme asks of the learner's optimiser (:class:`flora.rewards.adam.Adam`, or any ``torch.optim`` one)."""

    def zero_grad(self, set_to_none: bool = True) -> None: ...

    def step(self) -> object: ...


@dataclass
class FitContext:
    """What a scheme may touch. Built by the learner; never leaves it.

    Attributes:
      ensemble: the RewardEnsemble, adapter attached and *unmerged*.
      optimizer: the learner's Adam over ``params`` (state persists across rounds, as in the reference).
      params: the adapter's trainable parameters.
      cfg: batch size, epochs, early stop, label margin, lr.
      bf16: run forward/backward under bfloat16 autocast (returns and losses stay float32); already resolved for
        ``device`` (:func:`flora.hardware.bf16_on`).
      device: where the ensemble lives; schemes put every tensor they make there (:meth:`tensor`).
    """

    ensemble: RewardEnsemble
    optimizer: Optimizer
    params: list[nn.Parameter]
    cfg: RewardConfig
    bf16: bool = False
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))

    @property
    def members(self) -> int:
        return len(self.ensemble.members)

    def autocast(self) -> contextlib.AbstractContextManager:
        return autocast(self.device, self.bf16)

    def tensor(self, array: np.ndarray) -> torch.Tensor:
        """A numpy array on :attr:`device` (on the CPU it shares the array's memory, as ``torch.from_numpy``)."""
        return torch.from_numpy(array).to(self.device)

    def step(self, loss_per_member: torch.Tensor) -> None:
        """Sum the members' losses and take one Adam step (the reference's per-minibatch update)."""
        self.zero_grad()
        self.backward(loss_per_member)
        self.optimizer.step()

    # For gradient accumulation over chunks of one minibatch: zero_grad(), backward() per chunk, optimizer.step().
    def zero_grad(self) -> None:
        self.optimizer.zero_grad(set_to_none=True)

    def backward(self, loss_per_member: torch.Tensor) -> None:
        loss_per_member.sum().backward()


@runtime_checkable
class TrainingScheme(Protocol):
    """One feedback round of reward training.

    ``query_needs`` (a classmethod: the trial asks it before any learner exists, which may be remote) says what
    the scheme needs from each round's queries, for ``segment``-step label windows; the preference loop
    (:mod:`flora.loop`) draws exactly that and knows nothing else about the scheme.
    ``fit`` returns scalar metrics (at least ``reward/loss``, ``reward/train_acc``, ``reward/steps``).
    ``labelled`` is the learner's whole buffer (old and new labels); ``unlabelled`` its pool of pairs that
    never reached the oracle (only SURF uses it; others ignore it).
    """

    name: str

    @classmethod
    def query_needs(cls, cfg: SchemeConfig, segment: int) -> QueryNeeds: ...

    def fit(self, ctx: FitContext, labelled: Preferences, unlabelled: PairBatch | None,
            rng: np.random.Generator) -> dict[str, float]: ...


def pair_tensors(pairs: PairBatch, device: torch.device | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(first, second) reward inputs, each (B, L, D) float32 (obs ‖ action), on ``device`` (None: the CPU).
    Only obs/act are read: a scheme never sees the ground-truth reward fields of a pair."""
    first, second = torch.from_numpy(pairs.first.inputs()), torch.from_numpy(pairs.second.inputs())
    return (first, second) if device is None else (first.to(device), second.to(device))


def member_permutations(rng: np.random.Generator, n: int, members: int) -> np.ndarray:
    """(M, n) int64: one independent permutation of range(n) per member."""
    return np.stack([rng.permutation(n) for _ in range(members)])


class BatchStream:
    """Per-member minibatch indices that walk their own permutation and reshuffle once exhausted (SURF).

    All members share ``n``, so every call returns an (M, b) array with the same b for all members; the last
    batch of a pass may be short.
    """

    def __init__(self, n: int, members: int, batch: int, rng: np.random.Generator):
        if n < 1:
            raise ValueError("BatchStream needs at least one item")
        self.n, self.members, self.batch, self.rng = n, members, max(1, int(batch)), rng
        self._perm = member_permutations(rng, n, members)
        self._pos = 0

    def next(self) -> np.ndarray:
        if self._pos >= self.n:
            self._perm, self._pos = member_permutations(self.rng, self.n, self.members), 0
        out = self._perm[:, self._pos:self._pos + self.batch]
        self._pos += self.batch
        return out


ROWS_PER_PASS = 16_384  # per member; measured: beyond ~16k rows a pass slows down (activations leave the cache)


def pairs_per_chunk(length: int) -> int:
    """Pairs of ``length``-step segments per forward/backward pass (both halves count) within ROWS_PER_PASS."""
    return max(1, ROWS_PER_PASS // (2 * length))


def mean_accuracy(correct: torch.Tensor, valid: torch.Tensor) -> float:
    """Pooled accuracy Σ correct / Σ valid over members (0 if only ties were seen).

    In an epoch every member sees every pair once, so the valid counts are equal and this *is* the mean of the
    members' accuracies, but computed with one division: 291/300 is exactly 0.97, while averaging three
    per-member fractions can land on 0.9700000000000001 and pass the strict "> 0.97" early stop by rounding.
    """
    return float(correct.sum()) / max(int(valid.sum()), 1)
