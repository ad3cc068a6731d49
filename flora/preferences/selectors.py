"""Query selectors: which of B candidate pairs go to the oracle (docs/reference-notes.md, 'Query selection').

Pure numpy. A selector sees only the reward ensemble's per-member preference probabilities, never the pairs, so it
works the same for any reward model and any oracle.

Shapes:
  member_probs: (M, B) float, P(second preferred) per ensemble member m and candidate pair b.
  returns: (n,) int64, n distinct indices into B, best first.

The reference's feed_types 0, 1, 2 map to ``uniform``, ``disagreement``, ``entropy``; the k-center variants
(3-5) are not implemented. The reference draws ``n * large_batch`` candidates for the model-based selectors and only
``n`` for uniform (:func:`candidates_for`). Its first round is always uniform; that is the query loop's choice,
not the selector's.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

Selector = Callable[[np.ndarray | None, int, np.random.Generator], np.ndarray]


def _check_probs(member_probs: np.ndarray | None, kind: str) -> np.ndarray:
    if member_probs is None:
        raise ValueError(f"selector {kind!r} needs member_probs of shape (M, B)")
    p = np.asarray(member_probs, dtype=np.float64)
    if p.ndim != 2 or p.shape[0] < 1:
        raise ValueError(f"member_probs must have shape (M, B) with M >= 1, got {p.shape}")
    if not np.all(np.isfinite(p)) or p.min(initial=0.0) < 0.0 or p.max(initial=0.0) > 1.0:
        raise ValueError("member_probs must be finite probabilities in [0, 1]")
    return p


def _top_n(score: np.ndarray, n: int) -> np.ndarray:
    """Indices of the n largest scores, largest first; equal scores keep index order (deterministic ties)."""
    return np.argsort(-score, kind="stable")[:n].astype(np.int64)


def binary_entropy(p: np.ndarray) -> np.ndarray:
    """H(p) = -p log p - (1-p) log(1-p) in nats, elementwise, with 0 log 0 = 0."""
    p = np.asarray(p, dtype=np.float64)
    q = 1.0 - p
    with np.errstate(divide="ignore", invalid="ignore"):
        h = -(np.where(p > 0, p * np.log(p), 0.0) + np.where(q > 0, q * np.log(q), 0.0))
    return h


def uniform(member_probs: np.ndarray | None, n: int, rng: np.random.Generator) -> np.ndarray:
    """n candidates uniformly without replacement (feed_type 0). ``member_probs`` only fixes B; None means B = n."""
    b = n if member_probs is None else np.asarray(member_probs).shape[-1]
    return rng.choice(b, size=n, replace=False).astype(np.int64)


def disagreement(member_probs: np.ndarray | None, n: int, rng: np.random.Generator) -> np.ndarray:
    """Top-n by the std across members of P (feed_type 1). Uses no randomness."""
    p = _check_probs(member_probs, "disagreement")
    return _top_n(p.std(axis=0), n)


def entropy(member_probs: np.ndarray | None, n: int, rng: np.random.Generator) -> np.ndarray:
    """Top-n by the mean across members of the binary entropy of P (feed_type 2).

    The mean of the members' entropies, not the entropy of the mean probability: a pair on which the members
    confidently disagree (P = 0 and 1) scores 0 here, as in the reference.
    """
    p = _check_probs(member_probs, "entropy")
    return _top_n(binary_entropy(p).mean(axis=0), n)


SELECTORS: dict[str, Selector] = {}


def register(name: str, fn: Selector) -> None:
    """Add a selector under ``name``; a name may be registered once, so no selector is silently replaced."""
    if name in SELECTORS:
        raise ValueError(f"selector {name!r} is already registered")
    SELECTORS[name] = fn


for _name, _fn in (("uniform", uniform), ("disagreement", disagreement), ("entropy", entropy)):
    register(_name, _fn)


def get(kind: str) -> Selector:
    """The selector called ``kind``. Raises KeyError naming the valid kinds."""
    try:
        return SELECTORS[kind]
    except KeyError:
        raise KeyError(f"unknown selector {kind!r}; choose from {sorted(SELECTORS)}") from None


def select(kind: str, member_probs: np.ndarray | None, n: int, rng: np.random.Generator) -> np.ndarray:
    """Pick n distinct candidate indices with selector ``kind``.

    Args:
      kind: a key of :data:`SELECTORS` (``uniform``, ``disagreement``, ``entropy``).
      member_probs: (M, B) P(second preferred) per member; may be None for ``uniform`` (then B = n).
      n: how many to pick, 0 <= n <= B.
      rng: used by ``uniform`` only; the model-based selectors are deterministic (ties -> lower index).

    Returns:
      (n,) int64 distinct indices into B.
    """
    fn = get(kind)
    b = n if member_probs is None else np.asarray(member_probs).shape[-1]
    if not 0 <= n <= b:
        raise ValueError(f"cannot select {n} of {b} candidates")
    return fn(member_probs, n, rng)


def candidates_for(n: int, large_batch: int, kind: str | None = None) -> int:
    """How many candidate pairs to draw in order to ask n: n * large_batch, or n for ``uniform`` (as B-Pref)."""
    if n < 0 or large_batch < 1:
        raise ValueError(f"need n >= 0 and large_batch >= 1, got {n} and {large_batch}")
    return n if kind == "uniform" else n * large_batch
