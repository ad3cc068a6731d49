"""Independent randomness: ψ0 pretraining (seeded by bank.seed) and a trial (seeded by seed) never share a stream.

Both seeds default to 0, so any stream keyed by the seed alone is shared by the two roles: the LoRA A matrices
would repeat ψ0's initial weights, the two teachers would make the same mistakes, and an online trial at seed 0
would replay the PEBBLE run that made its ψ0. These tests run the real roles and compare what they drew.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from flora.config import OracleConfig, trial_config
from flora.roles import InlineRoles
from flora.rewards.learner import build_learner_from_spec
from flora.seeding import Streams
from flora.trial import TrialCoordinator
from tests.conftest import TINY_TRIAL


class RecordingRoles(InlineRoles):
    """The real inline roles, remembering the spec of every learner and oracle a trial asked for."""

    def __init__(self):
        self.learners, self.oracles = [], []

    def learner(self, spec):
        self.learners.append(spec)
        return super().learner(spec)

    def oracle(self, spec):
        self.oracles.append(spec)
        return super().oracle(spec)


@pytest.fixture(scope="module")
def seed0_trial(tmp_path_factory):
    """One tiny offline LoRA trial at seed 0 = bank.seed 0, ψ0 pretrained inside it."""
    import os

    old = os.environ.get("FLORA_CACHE")
    os.environ["FLORA_CACHE"] = str(tmp_path_factory.mktemp("cache"))
    try:
        roles = RecordingRoles()
        cfg = trial_config(copy.deepcopy(TINY_TRIAL), method="flora", seed=0,
                           **{"bank.seed": 0, "bank.policy": "noisy", "adapter.rank": 8})
        result = TrialCoordinator(cfg, roles).run()
    finally:
        if old is None:
            os.environ.pop("FLORA_CACHE")
        else:
            os.environ["FLORA_CACHE"] = old
    (psi0_spec,) = [s for s in roles.learners if not s.psi0_dir]
    (trial_spec,) = [s for s in roles.learners if s.psi0_dir]
    return roles, psi0_spec, trial_spec, result


def _rows(t: torch.Tensor) -> set[bytes]:
    return {r.numpy().tobytes() for r in t.detach().float()}


def test_no_lora_matrix_repeats_psi0_initial_weights(seed0_trial):
    _, psi0_spec, trial_spec, _ = seed0_trial
    psi0_init = build_learner_from_spec(psi0_spec).ensemble  # the fresh ensemble ψ0 was trained from
    init_rows: set[bytes] = set()
    for name, p in psi0_init.psi0_parameters().items():
        if name.endswith("weight"):
            init_rows |= _rows(p)
    adapted = build_learner_from_spec(trial_spec)
    a_mats = [p for n, p in adapted.ensemble.named_parameters() if n.endswith("lora_A")]
    assert a_mats, "the trial's learner has no LoRA A matrices"
    for a in a_mats:
        # A is (rank, in); a weight row of ψ0 is (in,): the old coupling made A = the first rank rows of W.
        assert not (_rows(a) & init_rows)


def test_psi0_and_trial_teachers_draw_different_mistakes(seed0_trial):
    roles, _, _, _ = seed0_trial
    psi0_oracle, trial_oracle = roles.oracles
    assert psi0_oracle.seed != trial_oracle.seed
    from flora.roles import OracleSpec, build_oracle
    from flora.types import PairBatch, SegmentBatch

    rng = np.random.default_rng(5)

    def half(bias: float) -> SegmentBatch:
        n, length = 200, 10
        return SegmentBatch(rng.normal(size=(n, length, 3)).astype(np.float32),
                            rng.normal(size=(n, length, 2)).astype(np.float32),
                            (rng.random((n, length)) + bias).astype(np.float32), np.zeros((n, length), np.float32),
                            np.zeros(n, np.int64), np.zeros(n, np.int64))

    pairs = PairBatch(half(0.0), half(1.0))  # the second half is always better: every label 1 without mistakes
    noisy = OracleConfig(eps_mistake=0.5)
    labels = [build_oracle(OracleSpec(noisy, 200, spec.seed, style_weight=0.0)).label(pairs).label
              for spec in roles.oracles]
    flips = [np.flatnonzero(lab == 0) for lab in labels]
    assert 50 < len(flips[0]) < 150 and 50 < len(flips[1]) < 150
    assert not np.array_equal(flips[0], flips[1])


def test_streams_of_two_roles_differ_for_equal_seeds():
    a, b = Streams(0, "psi0"), Streams(0, "trial")
    assert a.seed("learner") != b.seed("learner")
    assert not np.array_equal(a.rng("queries").random(8), b.rng("queries").random(8))
    assert Streams(3, "trial").seed("x") == Streams(3, "trial").seed("x")
    with pytest.raises(TypeError):
        Streams(0, "")


def test_online_trial_at_seed0_does_not_replay_its_psi0_run():
    """ψ0's PEBBLE run (flora pretrain --online, role psi0) and a trial at the same seed start differently."""
    from flora.online.pretrain import pretrain_config
    from flora.online.trial import OnlineTrial

    cfg = trial_config({"mode": "online", "seed": 0, "bank": {"seed": 0}, "env": {"name": "walker-walk"},
                        "agent": {"hidden": 32, "batch": 32},
                        "online": {"reward": "original", "steps": 400, "seed_steps": 100}})
    pcfg = pretrain_config(cfg)
    assert pcfg.seed == cfg.seed  # the coupling this test is about: equal seeds by default
    runs = {}
    for role in ("psi0", "trial"):
        t = OnlineTrial(cfg, role=role)
        t._build()
        obs, _ = t.env.reset(seed=t.streams.seed("train-env", 0))
        runs[role] = (t.agent.actor_numpy(), t.act_rng.uniform(-1, 1, 6), obs)
    (w0, a0, o0), (w1, a1, o1) = runs["psi0"], runs["trial"]
    assert not np.array_equal(a0, a1)
    assert not np.array_equal(o0, o1)
    assert any(not np.array_equal(w0[k], w1[k]) for k in w0)


@pytest.mark.e2e
def test_pretrain_online_does_not_share_the_trials_first_actions(tmp_path):
    """The real ψ0 PEBBLE run: its replay buffer's first (random) actions are not the seed-0 trial's."""
    from flora.online.pretrain import pretrain_online
    from flora.online.trial import OnlineTrial
    from flora.preferences.bank import SegmentBank

    cfg = trial_config({"mode": "online", "seed": 0, "bank": {"seed": 0}, "env": {"name": "walker-walk"},
                        "agent": {"hidden": 32, "batch": 32}, "query": {"rounds": 2},
                        "psi0": {"queries": 4, "online_steps": 1100},
                        "online": {"steps": 1100, "seed_steps": 200, "unsup_steps": 300, "eval_every": 1100,
                                   "eval_episodes": 1}})
    pretrain_online(cfg, tmp_path / "psi0")
    bank = SegmentBank.load(tmp_path / "psi0" / "bank.npz", env="walker-walk")
    t = OnlineTrial(cfg)  # the trial this ψ0 is for, same seed
    t._build()
    first = np.stack([t.act_rng.uniform(-1.0, 1.0, 6).astype(np.float32) for _ in range(5)])
    assert bank.act.shape[1] == 6
    assert not np.allclose(bank.act[:5], first)
    obs, _ = t.env.reset(seed=t.streams.seed("train-env", 0))
    assert not np.allclose(bank.obs[0], obs)
