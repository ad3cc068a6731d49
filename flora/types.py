"""Data that crosses a role or process boundary: frozen dataclasses of numpy arrays, so they pickle cleanly.

Tensors never appear here; they stay inside learners. Every array is float32 unless stated.

Conventions used everywhere in flora:
  * B = batch of pairs (or segments), L = segment length, D_o = observation size, D_a = action size.
  * A preference label y is the probability that the *second* segment is preferred
    (y = 1: second, y = 0: first, y = 0.5: equal). This matches B-Pref's cross-entropy target
    index, so logits are ``[R(first), R(second)]``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class SegmentBatch:
    """B segments of L consecutive steps, each within one episode.

    Attributes:
      obs: (B, L, D_o) observation s_t before the action.
      act: (B, L, D_a) action a_t in [-1, 1].
      original: (B, L) the task's own reward for step t.
      style: (B, L) the trial's style reward for step t (computed from physics state after the step).
      episode: (B,) int64 episode id in the bank; start: (B,) int64 start step within the episode.
      physics: (B, L, nq) float64 MuJoCo qpos after step t, or None: what a person's clip of the segment is rendered
        from where no bank holds it (an online human oracle's replay pairs, :mod:`flora.online.human`).
    """

    obs: np.ndarray
    act: np.ndarray
    original: np.ndarray
    style: np.ndarray
    episode: np.ndarray
    start: np.ndarray
    physics: np.ndarray | None = None

    def __post_init__(self) -> None:
        b, length = self.obs.shape[:2]
        for name in ("act",) + (("physics",) if self.physics is not None else ()):
            if getattr(self, name).shape[:2] != (b, length):
                raise ValueError(f"SegmentBatch.{name} has shape {getattr(self, name).shape}, expected ({b}, {length}, ...)")
        for name in ("original", "style"):
            if getattr(self, name).shape != (b, length):
                raise ValueError(f"SegmentBatch.{name} has shape {getattr(self, name).shape}, expected ({b}, {length})")

    def __len__(self) -> int:
        return int(self.obs.shape[0])

    @property
    def length(self) -> int:
        return int(self.obs.shape[1])

    def take(self, index: np.ndarray) -> "SegmentBatch":
        """Rows ``index`` (any numpy index over B)."""
        return SegmentBatch(self.obs[index], self.act[index], self.original[index], self.style[index],
                            self.episode[index], self.start[index],
                            None if self.physics is None else self.physics[index])

    def window(self, start: int, stop: int) -> "SegmentBatch":
        """Steps [start, stop) of every segment (SURF labels the central 50 of 60 steps, as alinlab/SURF)."""
        return SegmentBatch(self.obs[:, start:stop], self.act[:, start:stop], self.original[:, start:stop],
                            self.style[:, start:stop], self.episode, self.start + start,
                            None if self.physics is None else self.physics[:, start:stop])

    def inputs(self) -> np.ndarray:
        """(B, L, D_o + D_a) reward-model input, obs first then action (the reference layout)."""
        return np.concatenate([self.obs, self.act], axis=-1).astype(np.float32, copy=False)

    @staticmethod
    def concat(parts: "list[SegmentBatch]") -> "SegmentBatch":
        def cat(f: str) -> np.ndarray:
            return np.concatenate([getattr(p, f) for p in parts])

        # physics where every part has it, else none: a batch's segments are all shown or none is
        physics = cat("physics") if parts and all(p.physics is not None for p in parts) else None
        return SegmentBatch(cat("obs"), cat("act"), cat("original"), cat("style"), cat("episode"), cat("start"),
                            physics)


@dataclass(frozen=True)
class PairBatch:
    """B candidate pairs (first[i], second[i]) of equal length."""

    first: SegmentBatch
    second: SegmentBatch

    def __post_init__(self) -> None:
        if len(self.first) != len(self.second) or self.first.length != self.second.length:
            raise ValueError("PairBatch halves differ in size or segment length")

    def __len__(self) -> int:
        return len(self.first)

    def take(self, index: np.ndarray) -> "PairBatch":
        return PairBatch(self.first.take(index), self.second.take(index))

    def window(self, start: int, stop: int) -> "PairBatch":
        return PairBatch(self.first.window(start, stop), self.second.window(start, stop))

    @staticmethod
    def concat(parts: "list[PairBatch]") -> "PairBatch":
        return PairBatch(SegmentBatch.concat([p.first for p in parts]), SegmentBatch.concat([p.second for p in parts]))


@dataclass(frozen=True)
class PreferenceLabels:
    """The oracle's answer for B pairs.

    Attributes:
      label: (B,) float32 in {0, 1, 0.5}: P(second preferred); 0.5 marks "equal".
      skipped: (B,) bool: the teacher declined to answer (B-Pref ε_skip); ``label`` is meaningless there.
      timed_out: (B,) bool or None: of ``skipped``, the pairs nobody answered in time (a human oracle's; None from
        an oracle that always answers, the scripted teacher).
    """

    label: np.ndarray
    skipped: np.ndarray
    timed_out: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.label.shape[0])

    @property
    def answered(self) -> np.ndarray:
        return ~self.skipped


@dataclass(frozen=True)
class Preferences:
    """A labelled preference dataset: pairs plus labels, skipped pairs already removed.

    This is what a reward learner trains on (D_style, or D_orig for co-training and ψ0 pretraining).
    """

    pairs: PairBatch
    label: np.ndarray  # (B,) float32, P(second preferred)

    def __len__(self) -> int:
        return int(self.label.shape[0])

    @staticmethod
    def from_labels(pairs: PairBatch, labels: PreferenceLabels) -> "Preferences":
        keep = np.flatnonzero(labels.answered)
        return Preferences(pairs.take(keep), labels.label[keep].astype(np.float32))

    @staticmethod
    def concat(parts: "list[Preferences]") -> "Preferences":
        parts = [p for p in parts if len(p)]
        if not parts:
            raise ValueError("no preferences to concatenate")
        return Preferences(PairBatch.concat([p.pairs for p in parts]), np.concatenate([p.label for p in parts]))


@dataclass(frozen=True)
class Trajectory:
    """One rollout returned by an env worker. T steps.

    Attributes:
      obs: (T, D_o) s_t; next_obs: (T, D_o) s_{t+1}; act: (T, D_a);
      original: (T,); styles: name -> (T,) every style reward the task defines;
      success: (T,) bool (Meta-World; all False elsewhere).
      physics: (T, nq) float64 MuJoCo qpos after each step, or None: what a segment is re-rendered from
        (labelling.clips); env workers record it for banks, other rollouts leave it out.
    """

    obs: np.ndarray
    next_obs: np.ndarray
    act: np.ndarray
    original: np.ndarray
    styles: dict[str, np.ndarray] = field(default_factory=dict)
    success: np.ndarray | None = None
    physics: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.obs.shape[0])
