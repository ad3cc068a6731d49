"""Ground-truth evaluation (flora/rewards/evaluation.py): returns, preference accuracy, EPIC (docs/metrics.md)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flora.rewards.evaluation import (METRIC_NAMES, canonicalize_learned, epic_canon, epic_distance, evaluate_reward,
                                      preference_accuracy, relative_to_psi0, segment_returns)
from flora.types import PairBatch, SegmentBatch

D_O, D_A, GAMMA = 3, 2, 0.9


class Counting:
    """Wraps a reward function and records the row count of every call."""

    def __init__(self, fn):
        self.fn, self.calls = fn, []

    def __call__(self, x: np.ndarray) -> np.ndarray:
        assert x.dtype == np.float32 and x.ndim == 2
        self.calls.append(x.shape[0])
        return self.fn(x)


def nonlinear(x: np.ndarray) -> np.ndarray:
    """Some r̂(s, a) that mixes state and action."""
    s, a = x[:, :D_O].astype(np.float64), x[:, D_O:].astype(np.float64)
    return np.tanh(s @ np.array([0.5, -1.0, 0.3]) + a @ np.array([1.0, 0.7])) + s[:, 0] * a[:, 1]


def g(s: np.ndarray) -> np.ndarray:
    return np.sin(s.astype(np.float64)).sum(axis=1) + s[:, 0].astype(np.float64) ** 2


def transitions(n: int = 256, seed: int = 0):
    r = np.random.default_rng(seed)
    obs = r.normal(size=(n, D_O)).astype(np.float32)
    return obs, r.uniform(-1, 1, size=(n, D_A)).astype(np.float32), r.normal(size=(n, D_O)).astype(np.float32)


def canon(fn, obs, act, next_obs, k=8, seed=7):
    return canonicalize_learned(fn, obs, act, next_obs, k, GAMMA, np.random.default_rng(seed))


def test_segment_returns_one_batched_call():
    r = np.random.default_rng(0)
    b, length = 4, 6
    zeros = np.zeros((b, length), np.float32)
    seg = SegmentBatch(r.normal(size=(b, length, D_O)).astype(np.float32),
                       r.uniform(-1, 1, (b, length, D_A)).astype(np.float32), zeros, zeros,
                       np.zeros(b, np.int64), np.zeros(b, np.int64))
    fn = Counting(nonlinear)
    out = segment_returns(fn, seg)
    expected = [sum(nonlinear(seg.inputs()[i, t][None])[0] for t in range(length)) for i in range(b)]
    np.testing.assert_allclose(out, expected, rtol=1e-6)
    assert fn.calls == [b * length] and out.shape == (b,)


def test_preference_accuracy_constructed():
    true_first, true_second = np.array([1, 3, 2, 0.0]), np.array([2, 1, 2, 5.0])  # pair 2 is a true tie
    pred_first, pred_second = np.array([0, 0, 9, 5.0]), np.array([1, 1, 0, 0.0])  # right, wrong, ignored, wrong
    assert preference_accuracy(pred_first, pred_second, true_first, true_second) == pytest.approx(1 / 3)
    # A predicted tie means "first preferred".
    assert preference_accuracy(np.array([1.0]), np.array([1.0]), np.array([2.0]), np.array([1.0])) == 1.0
    assert np.isnan(preference_accuracy(np.zeros(2), np.ones(2), np.ones(2), np.ones(2)))


def test_epic_distance_extremes():
    x = np.random.default_rng(1).normal(size=1000)
    assert epic_distance(3.0 * x + 7.0, x) == pytest.approx(0.0, abs=1e-6)
    assert epic_distance(-x, x) == pytest.approx(1.0, abs=1e-9)
    assert epic_distance(np.full(1000, 0.1), x) == pytest.approx(np.sqrt(0.5))
    assert epic_distance(x, np.zeros(1000)) == pytest.approx(np.sqrt(0.5))
    unrelated = np.random.default_rng(2).normal(size=1000)
    assert epic_distance(unrelated, x) == pytest.approx(np.sqrt(0.5), abs=0.05)
    with pytest.raises(ValueError):
        epic_distance(np.array([np.nan, 1.0]), np.array([0.0, 1.0]))


def test_canonicalization_batches_three_calls():
    obs, act, next_obs = transitions(50)
    fn = Counting(nonlinear)
    out = canon(fn, obs, act, next_obs, k=4)
    assert out.shape == (50,) and fn.calls == [50, 200, 200]


def test_adding_a_state_function_becomes_gamma_g_of_next_state():
    # C(r̂ + g)(s, a, s') = r̂(s,a) + g(s) - [E_A r̂(s,A) + g(s)] + γ [E_A r̂(s',A) + g(s')] = C(r̂) + γ g(s').
    obs, act, next_obs = transitions()
    shifted = canon(lambda x: nonlinear(x) + g(x[:, :D_O]), obs, act, next_obs)
    np.testing.assert_allclose(shifted - canon(nonlinear, obs, act, next_obs), GAMMA * g(next_obs), atol=1e-9)


def test_potential_shaping_is_removed():
    # Shaped reward r̂(s,a) + γΦ(s') - Φ(s): the (s,a) part goes through canonicalize_learned, and the s'-only term
    # γΦ(s') canonicalises to itself up to a constant (centring only). The identity above cancels it.
    obs, act, next_obs = transitions()
    phi = g
    shaped = canon(lambda x: nonlinear(x) - phi(x[:, :D_O]), obs, act, next_obs) + GAMMA * phi(next_obs)
    plain = canon(nonlinear, obs, act, next_obs)
    np.testing.assert_allclose(shaped, plain, atol=1e-9)
    assert epic_distance(shaped, plain) == pytest.approx(0.0, abs=1e-6)
    # Without canonicalisation, shaping does move the raw reward a lot.
    raw = nonlinear(np.concatenate([obs, act], 1))
    assert epic_distance(raw - phi(obs) + GAMMA * phi(next_obs), raw) > 0.2


def test_action_expectation_is_uniform_on_the_box():
    # r̂ = a_0^2: E_A r̂ = 1/3 for A ~ U[-1, 1], so C = a_0^2 - 1/3 + γ/3 per transition.
    obs, act, next_obs = transitions(64)
    out = canon(lambda x: x[:, D_O].astype(np.float64) ** 2, obs, act, next_obs, k=4000)
    offset = out - act[:, 0].astype(np.float64) ** 2
    # Monte-Carlo sd per transition ~0.006 (Var a^2 = 4/45, two means of 4000); over 64 transitions ~0.001.
    np.testing.assert_allclose(offset, (GAMMA - 1) / 3, atol=0.04)
    assert offset.mean() == pytest.approx((GAMMA - 1) / 3, abs=0.005)


def test_evaluate_reward_on_a_toy_task():
    # Per-step original = s_0, style = s_1; the learned reward is exactly original + style.
    r = np.random.default_rng(3)
    b, length, w = 200, 5, 1.0

    def seg():
        obs = r.normal(size=(b, length, D_O)).astype(np.float32)
        return SegmentBatch(obs, r.uniform(-1, 1, (b, length, D_A)).astype(np.float32), obs[..., 0], obs[..., 1],
                            np.zeros(b, np.int64), np.zeros(b, np.int64))

    def learned(x):
        return x[:, 0].astype(np.float64) + x[:, 1]

    obs, act, next_obs = transitions(4000)
    trans = (obs, act, next_obs, next_obs[:, 0], next_obs[:, 1])  # the truth reads s'
    out = evaluate_reward(learned, PairBatch(seg(), seg()), trans, w, 4, GAMMA, np.random.default_rng(0))
    assert tuple(out) == METRIC_NAMES[:-1] and all(isinstance(v, float) for v in out.values())
    # epic/psi0 with ψ0's canonical reward on the same draws: 0 for ψ0 itself, > 0 for another reward
    psi0_canon = epic_canon(learned, trans, 4, GAMMA, np.random.default_rng(0))
    same = evaluate_reward(learned, PairBatch(seg(), seg()), trans, w, 4, GAMMA, np.random.default_rng(0), psi0_canon)
    assert tuple(same) == METRIC_NAMES and same["epic/psi0"] < 1e-6

    def other(x):
        return x[:, 1].astype(np.float64) - x[:, 0]

    moved = evaluate_reward(other, PairBatch(seg(), seg()), trans, w, 4, GAMMA, np.random.default_rng(0), psi0_canon)
    assert moved["epic/psi0"] > 0.3
    assert out["pref_acc/target"] == 1.0
    assert 0.6 < out["pref_acc/original"] < 0.9
    # C(learned) = γ (s'_0 + s'_1): identical to the target, ρ = 1/√2 with each part.
    assert out["epic/target"] == pytest.approx(0.0, abs=1e-6)
    expected = np.sqrt((1 - 1 / np.sqrt(2)) / 2)
    assert out["epic/original"] == pytest.approx(expected, abs=0.03)
    assert out["epic/style"] == pytest.approx(expected, abs=0.03)


# ------------------------------------------------------------------------------------------ the EPIC floor

# docs/metrics.md: the perfect per-step predictor (the simulator) on walker-walk random-action coverage, γ 0.99,
# from `python bench/epic_floor.py`. The test's smaller sample must land near it.
WALKER_FLOOR = 0.165


def test_epic_floor_of_a_perfect_per_step_predictor_is_pinned():
    from flora.envs.simulated_reward import SimulatedReward
    from flora.rewards.evaluation import canonicalize_learned, epic_distance

    sim = SimulatedReward("walker-walk", 0)
    obs, act, nxt, r = sim.rollout(200, np.random.default_rng(0))
    assert np.abs(sim(np.concatenate([obs, act], 1)) - r).max() < 1e-6  # it is the simulator's own reward
    canon = canonicalize_learned(sim, obs, act, nxt, 8, 0.99, np.random.default_rng(1))
    floor = epic_distance(canon, r)
    assert abs(floor - WALKER_FLOOR) < 0.04
    # the floor is real (the convention cannot reach 0) but far below an unrelated reward (sqrt(1/2))
    assert 0.05 < floor < 0.3
    assert epic_distance(np.random.default_rng(2).standard_normal(len(r)), r) > 0.6


def test_retention_and_style_gain_are_chance_normalised():
    psi0 = {"pref_acc/original": 0.75, "pref_acc/target": 0.6}
    kept = relative_to_psi0({"pref_acc/original": 0.75, "pref_acc/target": 0.8}, psi0)
    assert kept["retention"] == pytest.approx(1.0) and kept["style_gain"] == pytest.approx(0.5)
    chance = relative_to_psi0({"pref_acc/original": 0.5, "pref_acc/target": 0.6}, psi0)
    assert chance["retention"] == pytest.approx(0.0) and chance["style_gain"] == pytest.approx(0.0)
    assert chance["retention_raw"] == pytest.approx(0.5 / 0.75)  # the raw ratio: 0.67 for a reward that knows nothing
    inverted = relative_to_psi0({"pref_acc/original": 0.25, "pref_acc/target": 0.4}, psi0)
    assert inverted["retention"] == pytest.approx(-1.0) and inverted["style_gain"] < 0
    assert math.isnan(relative_to_psi0(psi0, {"pref_acc/original": 0.5, "pref_acc/target": 1.0})["retention"])
