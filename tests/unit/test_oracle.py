"""ScriptedTeacher (flora/preferences/oracle.py) against B-Pref's scripted teacher (rll-research/BPref)."""

from __future__ import annotations

import numpy as np
import pytest

from flora.config import OracleConfig
from flora.errors import BudgetExceeded
from flora.preferences.oracle import PreferenceOracle, ScriptedTeacher
from flora.types import PairBatch, Preferences, SegmentBatch

RATIONAL = OracleConfig(beta=-1.0, gamma=1.0, eps_mistake=0.0, eps_skip=0.0, eps_equal=0.0)


def segments(original: np.ndarray, style: np.ndarray | None = None) -> SegmentBatch:
    original = np.asarray(original, dtype=np.float32)
    b, length = original.shape
    style = np.zeros_like(original) if style is None else np.asarray(style, dtype=np.float32)
    return SegmentBatch(np.zeros((b, length, 2), np.float32), np.zeros((b, length, 1), np.float32), original, style,
                        np.zeros(b, np.int64), np.zeros(b, np.int64))


def pairs(r1, r2, s1=None, s2=None) -> PairBatch:
    return PairBatch(segments(r1, s1), segments(r2, s2))


def totals(*returns: tuple[float, float]) -> PairBatch:
    """One-step segments with the given (S1, S2) returns."""
    a = np.array(returns, dtype=np.float32)
    return pairs(a[:, :1], a[:, 1:])


def teacher(cfg=RATIONAL, budget=100_000, seed=0, **kw) -> ScriptedTeacher:
    return ScriptedTeacher(cfg, budget, np.random.default_rng(seed), **kw)


def random_pairs(b: int, length: int = 5, seed: int = 1) -> PairBatch:
    rng = np.random.default_rng(seed)
    return pairs(rng.normal(size=(b, length)), rng.normal(size=(b, length)))


def test_satisfies_protocol():
    assert isinstance(teacher(), PreferenceOracle)


def test_rational_teacher_is_argmax_of_returns_and_draws_nothing():
    p = random_pairs(500)
    t = teacher()
    state = t._rng.bit_generator.state
    out = t.label(p)
    s1, s2 = p.first.original.sum(1), p.second.original.sum(1)
    np.testing.assert_array_equal(out.label, (s1 < s2).astype(np.float32))
    assert out.label.dtype == np.float32 and not out.skipped.any()
    assert t._rng.bit_generator.state == state


def test_ties_go_to_first():
    assert teacher().label(totals((1.0, 1.0), (0.0, 0.0))).label.tolist() == [0.0, 0.0]


def test_style_weight_sets_the_target():
    # Original prefers the first segment, style prefers the second by more.
    p = pairs([[1.0]], [[0.0]], [[0.0]], [[2.0]])
    assert teacher(style_weight=0.0).label(p).label[0] == 0.0
    assert teacher(style_weight=1.0).label(p).label[0] == 1.0
    assert teacher(style_weight=0.4).label(p).label[0] == 0.0  # 1 vs 0.8


def test_mistakes_flip_ten_percent():
    p = random_pairs(20_000, length=3)
    clean = teacher().label(p).label
    noisy = teacher(OracleConfig(eps_mistake=0.1), seed=3).label(p).label
    assert abs(np.mean(clean != noisy) - 0.1) < 0.01


def test_myopic_weights_hand_computed():
    # L = 3, γ = 0.5: weights (0.25, 0.5, 1) for steps (0, 1, 2).
    cfg = OracleConfig(gamma=0.5, eps_mistake=0.0)
    early = [[1.0, 0.0, 0.0]]  # S^γ = 0.25
    middle = [[0.0, 1.0, 0.0]]  # S^γ = 0.5
    t = teacher(cfg)
    assert t.label(pairs(early, [[0.0, 0.0, 0.26]])).label[0] == 1.0
    assert t.label(pairs(early, [[0.0, 0.0, 0.24]])).label[0] == 0.0
    assert t.label(pairs(middle, [[0.0, 0.0, 0.51]])).label[0] == 1.0
    assert t.label(pairs(middle, [[0.0, 0.0, 0.49]])).label[0] == 0.0
    # The undiscounted teacher prefers the early reward (1 > 0.26); the myopic one the late one.
    assert teacher().label(pairs(early, [[0.0, 0.0, 0.26]])).label[0] == 0.0


@pytest.mark.parametrize("beta", [0.5, 2.0])
def test_bradley_terry_frequency_matches_sigmoid(beta):
    diffs = np.array([-2.0, 0.0, 0.5, 2.0])
    per = 5000
    d = np.repeat(diffs, per)
    p = totals(*zip(np.zeros_like(d), d))
    y = teacher(OracleConfig(beta=beta, eps_mistake=0.0), seed=11).label(p).label.reshape(len(diffs), per)
    expected = 1.0 / (1.0 + np.exp(-beta * diffs))
    np.testing.assert_allclose(y.mean(axis=1), expected, atol=0.025)


def test_bradley_terry_is_stable_for_huge_returns():
    with np.errstate(over="raise", invalid="raise"):
        y = teacher(OracleConfig(beta=1.0, eps_mistake=0.0)).label(totals((0.0, 1e4), (1e4, 0.0))).label
    assert y.tolist() == [1.0, 0.0]


def test_skip_mask_marks_both_bad_pairs_and_costs_budget():
    t = teacher(OracleConfig(eps_mistake=0.0, eps_skip=0.1), budget=10)
    t.set_thresholds(1000.0, segment_len=50, episode_len=1000)  # margin 50 -> thres_skip 5
    p = totals((1.0, 2.0), (6.0, 1.0), (5.0, 5.0), (-3.0, 7.0))
    out = t.label(p)
    assert out.skipped.tolist() == [True, False, True, False]
    assert np.isnan(out.label[out.skipped]).all()
    assert out.label[~out.skipped].tolist() == [0.0, 1.0]
    assert (t.used, t.answered, t.skipped, t.remaining) == (4, 2, 2, 6)
    prefs = Preferences.from_labels(p, out)
    assert len(prefs) == 2 and prefs.label.tolist() == [0.0, 1.0]


def test_skip_uses_undiscounted_returns():
    t = teacher(OracleConfig(gamma=0.1, eps_mistake=0.0, eps_skip=0.1))
    t.set_thresholds(1000.0, 50, 1000)  # thres_skip 5
    out = t.label(pairs([[6.0, 0.0]], [[0.0, 0.0]]))  # S = 6 > 5, though S^γ = 0.6
    assert not out.skipped[0]


def test_equal_mask_gives_half_and_overrides_mistakes():
    t = teacher(OracleConfig(eps_mistake=0.0, eps_equal=0.1))
    t.set_thresholds(1000.0, 50, 1000)  # thres_equal 5
    p = totals((10.0, 14.0), (10.0, 16.0), (14.0, 10.0))
    assert t.label(p).label.tolist() == [0.5, 1.0, 0.5]
    always_wrong = teacher(OracleConfig(eps_mistake=1.0, eps_equal=0.1))
    always_wrong.set_thresholds(1000.0, 50, 1000)
    assert always_wrong.label(p).label.tolist() == [0.5, 0.0, 0.5]


def test_thresholds_are_recomputed_not_compounded():
    t = teacher(OracleConfig(eps_skip=0.1, eps_equal=0.2))
    for _ in range(2):  # the reference would give margin * eps^2 on the second call
        t.set_thresholds(1000.0, 50, 1000)
        assert t.margin == pytest.approx(50.0)
        assert t.thres_skip == pytest.approx(5.0)
        assert t.thres_equal == pytest.approx(10.0)
    t.set_thresholds(500.0, 50, 1000)
    assert (t.thres_skip, t.thres_equal) == pytest.approx((2.5, 5.0))


def test_skip_and_equal_decisions_do_not_drift_over_rounds():
    """B-Pref's training loop passes ``new_margin * eps`` to setters that multiply by eps again, so from its
    second round on the thresholds are margin * eps^2 (rll-research/BPref train_PEBBLE.py,
    ``set_teacher_thres_skip`` / ``set_teacher_thres_equal``). Same return every round: same decisions."""
    t = teacher(OracleConfig(eps_mistake=0.0, eps_skip=0.1, eps_equal=0.1), budget=30)
    p = totals((4.0, 4.5), (20.0, 24.0), (20.0, 26.0))  # margin 50: skip if both <= 5, equal if |S1 - S2| < 5
    for _ in range(10):  # ten rounds, as FLoRA's 10 feedback rounds
        t.set_thresholds(1000.0, 50, 1000)
        out = t.label(p)
        assert out.skipped.tolist() == [True, False, False]  # margin * eps^2 = 0.5 would answer the first pair
        assert out.label[1:].tolist() == [0.5, 1.0]  # ... and call the second one a clear preference
    assert t.remaining == 0


def test_skip_or_equal_without_thresholds_fails_loudly():
    with pytest.raises(RuntimeError, match="set_thresholds"):
        teacher(OracleConfig(eps_skip=0.1)).label(totals((1.0, 2.0)))


def test_budget_accounting_and_no_change_on_error():
    t = teacher(OracleConfig(eps_mistake=0.1), budget=10)
    t.label(random_pairs(4))
    assert (t.used, t.remaining) == (4, 6)
    state = t._rng.bit_generator.state
    with pytest.raises(BudgetExceeded, match=r"7 pairs.*only 6"):
        t.label(random_pairs(7))
    assert (t.used, t.remaining, t.answered, t.skipped) == (4, 6, 4, 0)
    assert t._rng.bit_generator.state == state
    t.label(random_pairs(6))
    assert (t.used, t.remaining) == (10, 0)
    assert len(t.label(random_pairs(0))) == 0
    with pytest.raises(BudgetExceeded, match="only 0"):
        t.label(random_pairs(1))


def test_same_seed_same_labels():
    cfg = OracleConfig(beta=1.0, eps_mistake=0.2)
    p = random_pairs(300)
    a, b = teacher(cfg, seed=5).label(p).label, teacher(cfg, seed=5).label(p).label
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, teacher(cfg, seed=6).label(p).label)


def test_rejects_bad_config_and_budget():
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match="gamma"):  # a section is valid by construction
        OracleConfig(gamma=0.0)
    with pytest.raises(ValueError):
        teacher(budget=-1)
