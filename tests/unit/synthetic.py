"""Synthetic preference data shared by the reward-side unit tests (one copy, so every test draws it alike)."""

from __future__ import annotations

import numpy as np

from flora.types import SegmentBatch


def random_segments(rng: np.random.Generator, b: int, length: int, obs: int = 4, act: int = 2,
                    gt: float = 0.0) -> SegmentBatch:
    """``b`` segments of ``length`` steps: standard-normal observations, uniform actions in [-1, 1] (drawn in that
    order from ``rng``), original and style rewards all ``gt``."""
    return SegmentBatch(rng.standard_normal((b, length, obs)).astype(np.float32),
                        rng.uniform(-1, 1, (b, length, act)).astype(np.float32),
                        np.full((b, length), gt, np.float32), np.full((b, length), gt, np.float32),
                        np.zeros(b, np.int64), np.zeros(b, np.int64))
