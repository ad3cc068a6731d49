"""Query selectors (flora/preferences/selectors.py) on constructed probabilities."""

from __future__ import annotations

import numpy as np
import pytest

from flora import config
from flora.preferences import selectors
from flora.preferences.selectors import SELECTORS, binary_entropy, candidates_for, select

# (M = 3 members, B = 5 candidates) of P(second preferred).
PROBS = np.array([
    [0.5, 0.0, 0.9, 0.6, 0.5],
    [0.5, 1.0, 0.1, 0.6, 0.7],
    [0.5, 0.0, 0.5, 0.6, 0.3],
])
# std across members: [0, 0.471, 0.327, 0, 0.163]
# mean binary entropy (nats): [0.693, 0, 0.448, 0.673, 0.638]


def rng(seed: int = 0) -> np.random.Generator:
    return np.random.default_rng(seed)


def test_registry_matches_config_names():
    assert set(SELECTORS) == set(config.SELECTORS)


def test_disagreement_takes_top_std():
    assert select("disagreement", PROBS, 3, rng()).tolist() == [1, 2, 4]


def test_entropy_is_mean_of_member_entropies():
    # Column 1 (confident members that disagree) has maximal disagreement but zero mean entropy.
    assert select("entropy", PROBS, 3, rng()).tolist() == [0, 3, 4]
    assert select("entropy", PROBS, 5, rng()).tolist()[-1] == 1
    np.testing.assert_allclose(binary_entropy(np.array([0.0, 0.5, 1.0])), [0.0, np.log(2), 0.0])


def test_ties_break_towards_lower_index():
    flat = np.full((2, 6), 0.3)
    assert select("disagreement", flat, 3, rng()).tolist() == [0, 1, 2]
    assert select("entropy", flat, 4, rng()).tolist() == [0, 1, 2, 3]


def test_model_selectors_ignore_rng():
    a = select("disagreement", PROBS, 2, rng(1))
    b = select("disagreement", PROBS, 2, rng(2))
    np.testing.assert_array_equal(a, b)


def test_uniform_distinct_and_seeded():
    idx = select("uniform", np.zeros((1, 50)), 20, rng(3))
    assert idx.dtype == np.int64 and len(set(idx.tolist())) == 20 and idx.min() >= 0 and idx.max() < 50
    np.testing.assert_array_equal(idx, select("uniform", np.zeros((1, 50)), 20, rng(3)))
    assert sorted(select("uniform", None, 7, rng()).tolist()) == list(range(7))


def test_errors():
    with pytest.raises(KeyError, match="choose from"):
        select("kcenter", PROBS, 1, rng())
    with pytest.raises(ValueError, match="cannot select 6 of 5"):
        select("entropy", PROBS, 6, rng())
    with pytest.raises(ValueError, match="needs member_probs"):
        select("disagreement", None, 1, rng())
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        select("entropy", PROBS * 2, 1, rng())
    with pytest.raises(ValueError, match="already registered"):
        selectors.register("uniform", selectors.uniform)


def test_candidates_for():
    assert candidates_for(5, 10) == 50
    assert candidates_for(5, 10, "disagreement") == 50
    assert candidates_for(5, 10, "uniform") == 5
