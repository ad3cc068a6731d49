"""Ground-truth evaluation of a learned reward: held-out preference accuracy and EPIC (docs/metrics.md).

Written against plain callables so it does not depend on the reward-model code:

  reward_fn(inputs: (N, D_o + D_a) float32) -> (N,)   # the ensemble-mean per-step reward r̂(s, a)

Inputs are obs first, then action (``SegmentBatch.inputs`` layout). Every function batches its calls to
``reward_fn`` (one call per quantity, never per step), so it is cheap for any batched model. Only numpy crosses
that boundary, so a learner on any device (``RewardLearner.reward`` moves rows to its device and the rewards
back) is evaluated by exactly the same code, and every random draw here stays on the caller's numpy generator.

Metric names returned by :func:`evaluate_reward` are logged by trials and must stay stable:
``pref_acc/original``, ``pref_acc/target``, ``epic/original``, ``epic/target``, ``epic/style`` and, given ψ0's
canonicalised reward, ``epic/psi0``. :func:`relative_to_psi0` adds the chance-normalised ``retention`` and
``style_gain`` (docs/metrics.md explains every convention: coverage, action distribution, γ, the floor).
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from flora.types import PairBatch, SegmentBatch

RewardFn = Callable[[np.ndarray], np.ndarray]

METRIC_NAMES = ("pref_acc/original", "pref_acc/target", "epic/original", "epic/target", "epic/style", "epic/psi0")
RELATIVE_NAMES = ("retention", "retention_raw", "style_gain", "style_gain_raw")
CHANCE = 0.5  # the preference accuracy of a constant (or any uninformative) reward


def _call(reward_fn: RewardFn, inputs: np.ndarray) -> np.ndarray:
    """One batched reward call on (N, D) rows, checked to return (N,) and cast to float64."""
    n = inputs.shape[0]
    out = np.asarray(reward_fn(np.ascontiguousarray(inputs, dtype=np.float32)), dtype=np.float64)
    if out.shape == (n, 1):  # tolerate a (N, 1) head
        out = out[:, 0]
    if out.shape != (n,):
        raise ValueError(f"reward_fn returned shape {out.shape} for {n} inputs, expected ({n},)")
    return out


def segment_returns(reward_fn: RewardFn, segments: SegmentBatch) -> np.ndarray:
    """Predicted return R̂(σ) = Σ_t r̂(s_t, a_t) of each segment, as the reference's Bradley-Terry model.

    Args:
      reward_fn: per-step reward, see the module docstring.
      segments: B segments of L steps.

    Returns:
      (B,) float64 predicted returns; one ``reward_fn`` call on all B*L rows.
    """
    x = segments.inputs()  # (B, L, D)
    b, length, d = x.shape
    return _call(reward_fn, x.reshape(b * length, d)).reshape(b, length).sum(axis=1)


def preference_accuracy(pred_first: np.ndarray, pred_second: np.ndarray,
                        true_first: np.ndarray, true_second: np.ndarray) -> float:
    """Fraction of pairs where the predicted preference matches the true one.

    Args:
      pred_first, pred_second: (B,) predicted returns of each half.
      true_first, true_second: (B,) ground-truth returns of each half.

    Returns:
      Accuracy over pairs with unequal true returns (pairs with exactly equal true returns have no right answer and
      are ignored). A predicted tie counts as "first preferred", the teacher's tie rule (docs/reference-notes.md,
      'Scripted teacher'). NaN when every pair is a true tie.
    """
    pf, ps, tf, ts = (np.asarray(a, dtype=np.float64).reshape(-1) for a in (pred_first, pred_second, true_first, true_second))
    if not pf.shape == ps.shape == tf.shape == ts.shape:
        raise ValueError(f"shapes differ: {pf.shape}, {ps.shape}, {tf.shape}, {ts.shape}")
    keep = tf != ts
    if not keep.any():
        return float("nan")
    return float(np.mean((ps > pf)[keep] == (ts > tf)[keep]))


def _is_constant(x: np.ndarray) -> bool:
    """Constant up to float rounding: range <= 1e-9 x magnitude (centring a constant leaves ~1e-17 noise)."""
    spread = float(np.ptp(x))
    return spread == 0.0 or spread <= 1e-9 * float(np.max(np.abs(x)))


def epic_distance(pred: np.ndarray, truth: np.ndarray) -> float:
    """Pearson distance D_ρ = sqrt((1 - ρ) / 2) between two canonicalised rewards (Gleave et al., EPIC).

    Args:
      pred, truth: (N,) rewards on the same N transitions, each already canonicalised (constants do not matter).

    Returns:
      A value in [0, 1]: 0 for a positive affine copy, 1 for a negated copy. If either side is constant there is no
      correlation to measure; we return sqrt(0.5) (ρ = 0, the distance of an unrelated reward) rather than NaN, so
      a collapsed reward scores as uninformative and the metric stays loggable.
    """
    x = np.asarray(pred, dtype=np.float64).reshape(-1)
    y = np.asarray(truth, dtype=np.float64).reshape(-1)
    if x.shape != y.shape or x.size < 2:
        raise ValueError(f"need two equal-length arrays of >= 2 samples, got {x.shape} and {y.shape}")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise ValueError("epic_distance got non-finite rewards")
    if _is_constant(x) or _is_constant(y):
        return float(np.sqrt(0.5))
    xc, yc = x - x.mean(), y - y.mean()
    rho = float(np.dot(xc, yc) / np.sqrt(np.dot(xc, xc) * np.dot(yc, yc)))
    rho = min(1.0, max(-1.0, rho))  # rounding can push |ρ| a hair past 1
    return float(np.sqrt((1.0 - rho) / 2.0))


def _mean_over_actions(reward_fn: RewardFn, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """E_A r̂(s, A) by Monte Carlo: obs (N, D_o), actions (N, K, D_a) -> (N,). One reward call on N*K rows."""
    n, k, d_a = actions.shape
    rows = np.concatenate([np.repeat(obs, k, axis=0), actions.reshape(n * k, d_a)], axis=1)
    return _call(reward_fn, rows).reshape(n, k).mean(axis=1)


def canonicalize_learned(reward_fn: RewardFn, obs: np.ndarray, act: np.ndarray, next_obs: np.ndarray,
                         action_samples: int, discount: float, rng: np.random.Generator) -> np.ndarray:
    """EPIC canonicalisation of a learned r̂(s, a) on N transitions (Gleave et al., EPIC).

    C(r̂)(s, a, s') = r̂(s, a) - E_A r̂(s, A) + γ E_A r̂(s', A), with A ~ Uniform[-1, 1]^{D_a}, estimated with
    ``action_samples`` draws per state (one batched call per expectation). The global constant -γ E[r̂(S, A)] of
    the full definition is dropped: Pearson correlation ignores constants.

    Consequence used in the tests: for any g(s), C(r̂ + g) = C(r̂) + γ g(s') (the E_A of g(s) is g(s) itself), so
    an (s, a)-reward alone cannot express potential shaping; shaping γΦ(s') - Φ(s) is removed once the s'-term is
    canonicalised by centring, as it is for the ground truth.

    Args:
      reward_fn: per-step reward, see the module docstring.
      obs: (N, D_o) s; act: (N, D_a) a; next_obs: (N, D_o) s'.
      action_samples: K >= 1 action draws per state.
      discount: γ in [0, 1].
      rng: draws the (N, K, D_a) actions for s, then those for s'.

    Returns:
      (N,) float64 canonicalised reward, up to an additive constant.
    """
    obs = np.asarray(obs, dtype=np.float32)
    act = np.asarray(act, dtype=np.float32)
    next_obs = np.asarray(next_obs, dtype=np.float32)
    n = obs.shape[0]
    if act.shape[0] != n or next_obs.shape != obs.shape:
        raise ValueError(f"obs {obs.shape}, act {act.shape} and next_obs {next_obs.shape} disagree")
    if action_samples < 1:
        raise ValueError(f"action_samples must be >= 1, got {action_samples}")
    d_a = act.shape[1]
    r_sa = _call(reward_fn, np.concatenate([obs, act], axis=1))
    a_s = rng.uniform(-1.0, 1.0, size=(n, action_samples, d_a)).astype(np.float32)
    a_next = rng.uniform(-1.0, 1.0, size=(n, action_samples, d_a)).astype(np.float32)
    return r_sa - _mean_over_actions(reward_fn, obs, a_s) + discount * _mean_over_actions(reward_fn, next_obs, a_next)


def epic_canon(reward_fn: RewardFn, transitions: tuple[np.ndarray, ...], action_samples: int, discount: float,
               rng: np.random.Generator) -> np.ndarray:
    """:func:`canonicalize_learned` on a coverage set ``(obs, act, next_obs, original, style)``: (N,) float64.

    With a fresh generator of the same seed it draws exactly what :func:`evaluate_reward` draws, so ψ0's
    canonical reward computed once can be compared with every adapted reward (``epic/psi0``).
    """
    obs, act, next_obs = transitions[:3]
    return canonicalize_learned(reward_fn, obs, act, next_obs, action_samples, discount, rng)


def relative_to_psi0(after: dict[str, float], before: dict[str, float]) -> dict[str, float]:
    """Forgetting and adaptation as fractions of what there was to keep and to gain.

    ``retention`` = (acc_after − ½) / (acc_ψ0 − ½) on original-reward pairs: ψ0 scores 1, a constant or unrelated
    reward 0 (chance), a reward that inverts the task below 0. The raw ratio acc_after / acc_ψ0 (``retention_raw``)
    leaves only a narrow band between "nothing forgotten" and "all forgotten": a constant reward keeps ½ / acc_ψ0 of
    it, about 0.7 for a ψ0 at 0.73. NaN when ψ0 is itself at or below chance (there is nothing to retain).

    ``style_gain`` = (acc_after − acc_ψ0) / (1 − acc_ψ0) on target (original + style) pairs: the fraction of the
    accuracy ψ0 left to gain that the adapted reward gained; 0 = no change, 1 = perfect, < 0 = worse than ψ0.
    ``style_gain_raw`` = acc_after − acc_ψ0. NaN when ψ0 is already perfect.
    """
    o_after, o_before = after["pref_acc/original"], before["pref_acc/original"]
    t_after, t_before = after["pref_acc/target"], before["pref_acc/target"]
    return {
        "retention": (o_after - CHANCE) / (o_before - CHANCE) if o_before > CHANCE else float("nan"),
        "retention_raw": o_after / o_before if o_before > 0 else float("nan"),
        "style_gain": (t_after - t_before) / (1.0 - t_before) if t_before < 1.0 else float("nan"),
        "style_gain_raw": t_after - t_before,
    }


def evaluate_reward(reward_fn: RewardFn, heldout_pairs: PairBatch,
                    transitions: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray],
                    style_weight: float, action_samples: int, discount: float,
                    rng: np.random.Generator, psi0_canon: np.ndarray | None = None) -> dict[str, float]:
    """All ground-truth metrics of one learned reward (the dict trials log).

    Args:
      reward_fn: per-step reward, see the module docstring.
      heldout_pairs: B held-out pairs (never shown to the oracle) for preference accuracy.
      transitions: (obs (N, D_o), act (N, D_a), next_obs (N, D_o), original (N,), style (N,)), the coverage
        samples for EPIC; ``original`` and ``style`` are the true rewards of each transition.
      style_weight: the target is original + style_weight * style, as the oracle's (flora/preferences/oracle.py).
      action_samples: K for :func:`canonicalize_learned` (``EvalConfig.epic_action_samples``).
      discount: γ (``EvalConfig.discount``).
      rng: for the canonicalisation's action samples.
      psi0_canon: ψ0's :func:`epic_canon` on the same transitions with the same draws; adds ``epic/psi0``.

    Returns:
      {"pref_acc/original", "pref_acc/target": accuracy in [0, 1] (NaN if all true ties),
       "epic/original", "epic/target", "epic/style" (and "epic/psi0"): EPIC distance in [0, 1]}.

    Ground truth is treated as a function of the state after the step, R(s'): the dm_control rewards and the style
    rewards are computed from the physics after the step. With EPIC's independent S' ~ D_S, such a reward
    canonicalises to R(s') - const, i.e. centring only, which Pearson already does (docs/reference-notes.md,
    'Evaluation in the references'), so the true rewards are used as they are. This is an approximation in
    two ways: the physics state is richer than the observation (the walker move term reads ``subtree_linvel``),
    and Meta-World rewards also read the object state in s' (and for some tasks the gripper action); we ignore any (s, a) dependence those terms have.
    """
    obs, act, next_obs, original, style = transitions
    original = np.asarray(original, dtype=np.float64)
    style = np.asarray(style, dtype=np.float64)
    target = original + style_weight * style

    b = len(heldout_pairs)
    both = segment_returns(reward_fn, SegmentBatch.concat([heldout_pairs.first, heldout_pairs.second]))
    pred_first, pred_second = both[:b], both[b:]

    def true_returns(half: SegmentBatch, w: float) -> np.ndarray:
        return half.original.astype(np.float64).sum(axis=1) + w * half.style.astype(np.float64).sum(axis=1)

    canon = canonicalize_learned(reward_fn, obs, act, next_obs, action_samples, discount, rng)
    extra = {} if psi0_canon is None else {"epic/psi0": epic_distance(canon, psi0_canon)}
    return {
        "pref_acc/original": preference_accuracy(pred_first, pred_second, true_returns(heldout_pairs.first, 0.0),
                                                 true_returns(heldout_pairs.second, 0.0)),
        "pref_acc/target": preference_accuracy(pred_first, pred_second, true_returns(heldout_pairs.first, style_weight),
                                               true_returns(heldout_pairs.second, style_weight)),
        "epic/original": epic_distance(canon, original),
        "epic/target": epic_distance(canon, target),
        "epic/style": epic_distance(canon, style),
        **extra,
    }
