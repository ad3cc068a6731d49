"""The preference loop (flora/loop.py) and ψ0 pretraining (flora/pretrain.py).

* The loop's draws equal, bit for bit, the feedback round both tiers ran before the loop existed, restated here
  step by step as the executable reference (candidates, selection, labels, unlabelled pairs from one generator).
* A new training scheme needs nothing but a class under flora/rewards/schemes: the one defined in this file
  declares its own stored length, label window and unlabelled pairs, and the loop serves them untouched.
* ψ0 pretraining on a bank equals the rounds the offline trial ran before, and the online tier's PEBBLE run
  builds the very learner and teacher the offline one does.
"""

from __future__ import annotations

import numpy as np
import pytest

from flora.config import OracleConfig, RewardConfig, SchemeConfig, SurfConfig, trial_config
from flora.envs import registry
from flora.loop import BankPairs, PairSource, PreferenceLoop, RecentEpisodes, round_sizes
from flora.preferences.bank import SegmentBank
from flora.preferences.oracle import ScriptedTeacher
from flora.preferences.selectors import select
from flora.rewards import schemes
from flora.rewards.schemes.base import QueryNeeds
from flora.rewards.schemes.supervised import SupervisedScheme
from flora.roles import InlineRoles
from flora.types import PairBatch, Preferences, Trajectory

STYLE = "s"


def synthetic_bank(obs_dim: int = 3, act_dim: int = 2, episodes: int = 6, length: int = 40,
                   styles: tuple[str, ...] = (STYLE,), seed: int = 0) -> SegmentBank:
    rng = np.random.default_rng(seed)
    trajs = [Trajectory(rng.standard_normal((length, obs_dim)).astype(np.float32),
                        rng.standard_normal((length, obs_dim)).astype(np.float32),
                        rng.uniform(-1, 1, (length, act_dim)).astype(np.float32),
                        rng.random(length).astype(np.float32),
                        {s: rng.random(length).astype(np.float32) for s in styles})
             for _ in range(episodes)]
    return SegmentBank.from_trajectories(trajs, {"env": "synthetic"})


class StubLearner:
    """Deterministic per-member probabilities of the pairs it is shown; remembers every update."""

    def __init__(self):
        self.updates: list[tuple[Preferences, PairBatch | None]] = []
        self.scored: list[int] = []

    def member_probs(self, pairs: PairBatch) -> np.ndarray:
        self.scored.append(pairs.first.length)
        d = pairs.second.obs.sum(axis=(1, 2)) - pairs.first.obs.sum(axis=(1, 2))
        return np.stack([1 / (1 + np.exp(-s * d)) for s in (0.3, 1.0, 3.0)]).astype(np.float32)

    def update(self, new, unlabelled=None):
        self.updates.append((new, unlabelled))
        return {"reward/new_labels": float(len(new))}


def teacher(seed: int = 7) -> ScriptedTeacher:
    t = ScriptedTeacher(OracleConfig(eps_mistake=0.2, eps_equal=0.1), 1000, np.random.default_rng(seed))
    t.set_thresholds(20.0, 10, 40)
    return t


def reference_round(learner, oracle, bank, n, rng, *, selector, large_batch, segment, crop, unlabelled_ratio):
    """The feedback round as both tiers ran it before PreferenceLoop: SURF (crop > 0 or a ratio) stores
    segment + 2·crop steps and labels the central segment, then draws n·ratio unlabelled pairs."""
    surf = unlabelled_ratio > 0
    stored = segment + 2 * crop
    k = n if selector == "uniform" else n * large_batch
    cand = bank.sample_pairs(k, stored, rng, STYLE)
    probs = None
    if selector != "uniform":
        probs = learner.member_probs(cand.window(crop, crop + segment) if surf else cand)
    chosen = cand.take(select(selector, probs, n, rng))
    new = Preferences.from_labels(chosen, oracle.label(chosen.window(crop, crop + segment) if surf else chosen))
    unlabelled = bank.sample_pairs(n * unlabelled_ratio, stored, rng, STYLE) if surf else None
    learner.update(new, unlabelled)


def same_pairs(a: PairBatch | None, b: PairBatch | None) -> bool:
    if a is None or b is None:
        return a is b
    return all(np.array_equal(getattr(x, f), getattr(y, f)) for x, y in ((a.first, b.first), (a.second, b.second))
               for f in ("obs", "act", "original", "style", "episode", "start"))


NEEDS = {"supervised": (schemes.SupervisedScheme, 0, 0), "cotrain": (schemes.CotrainScheme, 0, 0),
         "surf": (schemes.SurfScheme, 3, 2), "surf-crop0": (schemes.SurfScheme, 0, 2)}


@pytest.mark.parametrize("selector", ["uniform", "disagreement", "entropy"])
@pytest.mark.parametrize("scheme", sorted(NEEDS))
def test_a_round_draws_what_the_old_feedback_round_drew(scheme, selector):
    cls, crop, ratio = NEEDS[scheme]
    cfg = SchemeConfig(surf=SurfConfig(crop=crop, unlabelled_ratio=max(ratio, 1)))
    needs = cls.query_needs(cfg, 10)
    bank = synthetic_bank()
    old_l, old_o, old_rng = StubLearner(), teacher(), np.random.default_rng(11)
    new_l, new_o, new_rng = StubLearner(), teacher(), np.random.default_rng(11)
    loop = PreferenceLoop(new_l, new_o, BankPairs(bank, STYLE), needs, new_rng, selector=selector, large_batch=4)
    for n in (5, 3, 4):
        reference_round(old_l, old_o, bank, n, old_rng, selector=selector, large_batch=4, segment=10, crop=crop,
                        unlabelled_ratio=ratio)
        loop.round(n)
    assert old_rng.bit_generator.state == new_rng.bit_generator.state
    assert old_o.used == new_o.used == 12 and old_o._rng.bit_generator.state == new_o._rng.bit_generator.state
    assert old_l.scored == new_l.scored
    for (a, ua), (b, ub) in zip(old_l.updates, new_l.updates, strict=True):
        assert same_pairs(a.pairs, b.pairs) and np.array_equal(a.label, b.label)
        assert same_pairs(ua, ub)


def test_the_shipped_schemes_declare_their_needs():
    cfg = SchemeConfig(surf=SurfConfig(crop=5, unlabelled_ratio=100))
    assert schemes.query_needs("supervised", cfg, 50) == QueryNeeds(50, 0, 50, 0)
    assert schemes.query_needs("cotrain", cfg, 50) == QueryNeeds(50, 0, 50, 0)
    assert schemes.query_needs("surf", cfg, 50) == QueryNeeds(60, 5, 50, 100)  # alinlab/SURF: 60 stored, 50 labelled
    with pytest.raises(ValueError):
        QueryNeeds(10, 5, 10)  # the label window must lie inside the stored segment


# ------------------------------------------------ a new scheme: one class, nothing else


class ContextScheme(SupervisedScheme):
    """An example scheme defined outside flora: it trains on 4 steps of context either side of the labelled
    window and takes one unlabelled pair per query, which it only counts."""

    name = "context"

    @classmethod
    def query_needs(cls, cfg, segment):
        return QueryNeeds(segment + 8, 4, segment, unlabelled_per_query=1)

    def fit(self, ctx, labelled, unlabelled, rng):
        self.seen = (labelled.pairs.first.length, len(labelled), len(unlabelled) if unlabelled is not None else 0)
        return super().fit(ctx, labelled, unlabelled, rng)


class RecordingTeacher(ScriptedTeacher):
    def label(self, pairs):
        self.lengths = getattr(self, "lengths", []) + [pairs.first.length]
        return super().label(pairs)


def test_a_new_scheme_needs_only_a_class_under_rewards_schemes(monkeypatch):
    from flora.rewards.adapters.full import FullAdapter
    from flora.rewards.learner import RewardLearner
    from flora.rewards.nets import RewardEnsemble

    monkeypatch.setitem(schemes.SCHEMES, "context", ContextScheme)  # what adding it to the registry does
    needs = schemes.query_needs("context", None, 10)
    scheme = schemes.make_scheme("context")
    learner = RewardLearner(RewardEnsemble(5, members=2, hidden=8, layers=2, seed=0), FullAdapter(), scheme,
                            RewardConfig(hidden=8, layers=2, epochs=2, batch_pairs=4, bf16=False), seed=0)
    oracle = RecordingTeacher(OracleConfig(), 100, np.random.default_rng(0))
    loop = PreferenceLoop(learner, oracle, BankPairs(synthetic_bank(), STYLE), needs, np.random.default_rng(1),
                          selector="disagreement", large_batch=3)
    rounds = list(loop.run(round_sizes(9, 2)))
    assert [len(r.new) for r in rounds] == [5, 4] and oracle.used == 9
    assert oracle.lengths == [10, 10]  # the oracle sees the window only
    assert scheme.seen == (18, 9, 9)  # the scheme trains on the stored steps, with its unlabelled pairs
    assert rounds[-1].metrics["reward/labels"] == 9.0


def test_both_sources_satisfy_the_protocol():
    assert isinstance(BankPairs(synthetic_bank(), STYLE), PairSource)
    assert isinstance(RecentEpisodes(object(), 5), PairSource)


# ------------------------------------------------ ψ0 pretraining


class KeepingRoles(InlineRoles):
    """The real inline roles, remembering every spec and the learners they built."""

    def __init__(self):
        self.learner_specs, self.oracle_specs, self.learners = [], [], []

    def learner(self, spec):
        self.learner_specs.append(spec)
        self.learners.append(super().learner(spec))
        return self.learners[-1]

    def oracle(self, spec):
        self.oracle_specs.append(spec)
        return super().oracle(spec)


def psi0_config(**dotted):
    return trial_config({"env": {"name": "walker-walk"}, "psi0": {"queries": 13}, "query": {"segment": 10},
                         "reward": {"hidden": 16, "layers": 2, "epochs": 3, "bf16": False}}, **dotted)


def test_pretraining_on_a_bank_is_the_offline_trials_old_pretraining(tmp_path):
    from flora.pretrain import pretrain_psi0, psi0_streams
    from flora.rewards.checkpoint import load_preferences
    from flora.roles import LearnerSpec, OracleSpec

    cfg = psi0_config()
    spec = registry.spec("walker-walk")
    train = synthetic_bank(spec.obs_dim, spec.act_dim, episodes=3, length=60, styles=spec.styles)
    roles = KeepingRoles()
    pretrain_psi0(cfg, train, tmp_path / "psi0", roles)

    # the rounds of TrialCoordinator._pretrain before the loop, restated
    streams = psi0_streams(cfg.bank.seed)
    rng = streams.rng("queries")
    old = InlineRoles()
    learner = old.learner(LearnerSpec("", spec.obs_dim + spec.act_dim, "full", "supervised", cfg.reward, cfg.adapter,
                                      cfg.scheme, 10, seed=streams.seed("learner"), threads=1))
    oracle = old.oracle(OracleSpec(cfg.oracle, 13, streams.seed("teacher"), style_weight=0.0))
    oracle.set_thresholds(float(np.mean(train.original)) * spec.episode_len, 10, spec.episode_len)
    prefs = []
    for n in round_sizes(13, 5):
        pairs = train.sample_pairs(n, 10, rng, cfg.style_name)
        p = Preferences.from_labels(pairs, oracle.label(pairs))
        if len(p):
            learner.update(p, None)
            prefs.append(p)

    new_state, old_state = roles.learners[0].get_state(), learner.get_state()
    assert sorted(new_state) == sorted(old_state)
    assert all(np.array_equal(new_state[k], old_state[k]) for k in old_state)
    d_orig, expected = load_preferences(tmp_path / "psi0" / "d_orig.npz"), Preferences.concat(prefs)
    assert same_pairs(d_orig.pairs, expected.pairs) and np.array_equal(d_orig.label, expected.label)


def test_online_psi0_run_builds_the_same_learner_and_teacher_as_the_bank_one(tmp_path):
    """flora.online.pretrain's PEBBLE run reaches ψ0 through a trial config (method finetune, psi0 scratch,
    style weight 0); its learner and teacher are exactly flora.pretrain's."""
    from flora.online.pretrain import pretrain_config
    from flora.online.trial import OnlineTrial
    from flora.pretrain import PSI0_ROLE, psi0_learner_spec, psi0_streams, psi0_teacher_spec, pretrain_psi0

    cfg = psi0_config(**{"mode": "online", "agent.hidden": 32, "agent.batch": 32, "psi0.online_steps": 1000,
                         "online.seed_steps": 100, "online.unsup_steps": 100, "bank.seed": 3})
    online = KeepingRoles()
    t = OnlineTrial(pretrain_config(cfg), online, role=PSI0_ROLE)
    t._build()
    t._make_oracle(t.cfg.query.budget, t.streams.seed("teacher"))
    spec = registry.spec("walker-walk")
    streams = psi0_streams(3)
    assert online.learner_specs == [psi0_learner_spec(spec.obs_dim + spec.act_dim, cfg.reward, 10,
                                                      streams.seed("learner"), 1, cfg.resources.device)]
    assert online.oracle_specs == [psi0_teacher_spec(cfg.oracle, 13, streams.seed("teacher"))]

    offline = KeepingRoles()
    pretrain_psi0(cfg, synthetic_bank(spec.obs_dim, spec.act_dim, 2, 30, spec.styles), tmp_path / "psi0", offline)
    # the one difference: the online run computes on one thread, since SAC shares its process and SAC's numbers
    # depend on the count (flora.online.trial); the bank run's learner takes auto, which changes no reward number
    # (tests/unit/test_threads.py)
    assert [s.threads for s in offline.learner_specs] == [0]
    import dataclasses

    assert [dataclasses.replace(s, threads=1) for s in offline.learner_specs] == online.learner_specs
    assert offline.oracle_specs == online.oracle_specs
