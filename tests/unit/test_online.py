"""The online trial (flora/online): Algorithm 1's schedule and budget, evaluation, determinism,
checkpoints and --resume, ψ0 pretraining, and the `flora train` CLI. Inline roles, no Ray."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest
import torch

from flora_cli.main import main
from flora.config import trial_config
from flora.errors import ConfigError
from flora.metrics import MemorySink
from flora.online.trial import OnlineTrial, feedback_schedule, run_online_trial

from tests.conftest import TINY_ONLINE as TINY


def tiny(**overrides):
    return trial_config(copy.deepcopy(TINY), **overrides)


def test_feedback_schedule_paper_cpu_and_explicit():
    paper = tiny(**{"agent.preset": "paper", "online.feedback_every": 0, "online.steps": 1_000_000,
                    "online.seed_steps": 1000, "online.unsup_steps": 9000, "query.rounds": 10,
                    "query.budget": 50})
    assert feedback_schedule(paper, "dm_control") == [10_000 + 20_000 * i for i in range(10)]  # seed + unsup, then 20k
    cpu = tiny(**{"online.feedback_every": 0})
    assert feedback_schedule(cpu, "dm_control") == [500, 833, 1166]  # evenly, the last leaves as much after it
    assert feedback_schedule(tiny(), "dm_control") == [500, 800, 1100]
    assert feedback_schedule(tiny(**{"online.feedback_every": 600}), "dm_control") == [500, 1100]  # 1700 > steps


@pytest.mark.e2e
def test_online_trial_spends_the_budget_and_logs_curves():
    sink = MemorySink()
    r = run_online_trial(tiny(), sink=sink)
    assert r["labels_used"] == 6 and [h["step"] for h in r["rounds"]] == [500, 800, 1100]
    assert [c["step"] for c in r["curve"]] == [500, 1000, 1500]
    from flora.rewards.evaluation import METRIC_NAMES, RELATIVE_NAMES

    reward_metrics = {f"reward/{k}" for k in METRIC_NAMES + RELATIVE_NAMES}
    assert set(r["metrics"]) == {"eval/original_return", "eval/style_return", "eval/learned_return"} | reward_metrics
    # the learned reward scored on the bank's held-out set at every evaluation, against ψ0's own scores
    first = r["curve"][0]
    assert set(r["psi0"]["metrics"]) == set(METRIC_NAMES[:-1])
    # Two labels barely move a rank-16 adapter: the first evaluation scores close to ψ0 on the same pairs. (Not "above
    # chance": this tiny bank holds out one episode, which one depends on the CPU's float rounding in the snapshot
    # policies, and on an Intel AMX machine the authors' ψ0 ranks 0.46 of its 100 pairs.)
    assert 0.0 <= first["reward/epic/psi0"] <= 1.0
    assert abs(first["reward/pref_acc/original"] - r["psi0"]["metrics"]["pref_acc/original"]) <= 0.1
    assert all(c["reward/epic/psi0"] > 0 for c in r["curve"])  # the adapter has moved the reward off ψ0
    assert r["trainable_params"] == 20_960  # LoRA r=16 on the authors' 256x3 walker net
    assert r["env_steps"] == 1500
    steps = {k: [s for s, m in sink.records if k in m] for k in ("eval/original_return", "train/original_return",
                                                                  "pref/labels_used", "sac/critic_loss")}
    assert steps["eval/original_return"] == [500, 1000, 1500]
    assert steps["train/original_return"] == [1000, 1500]  # per episode (the last one cut at 1500)
    assert steps["pref/labels_used"] == [500, 800, 1100]
    labels = [m["pref/labels_used"] for s, m in sink.records if "pref/labels_used" in m]
    assert labels == [2, 4, 6]
    assert len({s for s, _ in sink.records}) == len(sink.records)  # one record per step (sweeps.report.StepMeans)
    assert all(abs(c["eval/style_return"]) <= 1000.0 for c in r["curve"])  # cos(pitch) per step


@pytest.mark.e2e
def test_two_runs_are_identical():
    a, b = run_online_trial(tiny(seed=3)), run_online_trial(tiny(seed=3))

    def untimed(rounds):
        return [{k: v for k, v in r.items() if not k.endswith("_s")} for r in rounds]

    # compared as JSON so that NaN (a retention whose ψ0 is at chance) equals NaN
    assert json.dumps(a["curve"]) == json.dumps(b["curve"])
    assert json.dumps(untimed(a["rounds"])) == json.dumps(untimed(b["rounds"]))
    c = run_online_trial(tiny(seed=4))
    assert json.dumps(c["curve"]) != json.dumps(a["curve"])


@pytest.mark.e2e
def test_true_reward_mode_uses_no_oracle():
    r = run_online_trial(tiny(**{"online.reward": "original", "online.steps": 600}))
    assert r["labels_used"] == 0 and r["rounds"] == [] and r["method"] == "sac/original"
    assert "eval/learned_return" not in r["metrics"] and [c["step"] for c in r["curve"]] == [500, 600]


@pytest.mark.e2e
def test_checkpoint_and_resume_continue_without_respending_labels(tmp_path):
    first = run_online_trial(tiny(**{"online.steps": 1000}), run_dir=tmp_path)
    assert (tmp_path / "checkpoint" / "meta.json").exists() and first["labels_used"] == 4
    meta = json.loads((tmp_path / "checkpoint" / "meta.json").read_text())
    assert meta["step"] == 1000 and meta["rounds_done"] == 2
    trial = OnlineTrial(tiny(), run_dir=tmp_path, resume=True)
    kept = {}
    trial.on_finish = lambda t: kept.setdefault("labelled", len(t.learner.labelled_set()))
    r = trial.run()
    assert r["env_steps"] == 1500 and r["labels_used"] == 6 and kept["labelled"] == 6
    assert [c["step"] for c in r["curve"]] == [500, 1000, 1500]
    assert json.dumps(r["curve"][:2]) == json.dumps(first["curve"])  # what finished stays finished (NaN-safe)
    with pytest.raises(ConfigError, match="method"):
        OnlineTrial(tiny(method="finetune"), run_dir=tmp_path, resume=True).run()


def test_config_errors_name_their_key():
    with pytest.raises(ConfigError, match="psi0.path"):
        tiny(**{"psi0.path": "scratch"})  # a fresh ensemble cannot take LoRA
    with pytest.raises(ConfigError, match="online.steps"):
        tiny(**{"online.steps": 400})
    with pytest.raises(ConfigError, match="online.reward"):
        tiny(**{"online.reward": "style"})
    with pytest.raises(ConfigError, match="agent.preset"):
        tiny(**{"agent.preset": "gpu"})


def _sets(d: dict, prefix: str = "") -> list[str]:
    out = []
    for k, v in d.items():
        if isinstance(v, dict):
            out += _sets(v, f"{prefix}{k}.")
        else:
            out += ["--set", f"{prefix}{k}={v}"]
    return out


@pytest.mark.e2e
def test_train_cli_runs_refuses_to_overwrite_and_names_bad_keys(tmp_path, capsys):
    cfg = copy.deepcopy(TINY)
    cfg["online"]["steps"] = 600
    path = tmp_path / "c.yaml"
    import yaml

    path.write_text(yaml.safe_dump(cfg))
    out = tmp_path / "run"
    assert main(["train", str(path), "--out", str(out)]) == 0
    result = json.loads((out / "result.json").read_text())
    lines = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert result["env_steps"] == 600 and [x["step"] for x in lines if "eval/original_return" in x] == [500, 600]
    assert "reward_state" not in result and (out / "reward" / "manifest.json").is_file()  # the learned reward
    assert main(["train", str(path), "--out", str(out)]) == 2
    assert "pass --resume" in capsys.readouterr().err
    assert main(["train", str(path), "--out", str(tmp_path / "x"), "--set", "online.stepz=3"]) == 2
    assert "online.stepz" in capsys.readouterr().err and not (tmp_path / "x").exists()
    bad = tmp_path / "offline.yaml"
    bad.write_text("mode: offline\n")
    assert main(["train", str(bad)]) == 2 and "flora adapt" in capsys.readouterr().err


@pytest.mark.e2e
def test_pretrain_online_writes_psi0_d_orig_and_a_bank(tmp_path):
    from flora.preferences.bank import SegmentBank
    from flora.rewards.checkpoint import load_preferences, load_psi0

    out = tmp_path / "psi0"
    argv = ["pretrain", "--online", "--env", "walker-walk", "--steps", "1200", "--queries", "6", "--out", str(out)]
    argv += _sets({"agent": {"hidden": 32, "batch": 32}, "query": {"rounds": 2},
                   "online": {"seed_steps": 200, "unsup_steps": 300, "eval_every": 1200, "eval_episodes": 1}})
    assert main(argv) == 0
    ens = load_psi0(out)
    assert ens.in_dim == 30
    assert len(load_preferences(out / "d_orig.npz")) == 6
    bank = SegmentBank.load(out / "bank.npz", env="walker-walk")
    assert len(bank) == 1000 and bank.n_episodes == 1  # the one complete episode of 1200 steps
    x = np.concatenate([bank.obs[:5], bank.act[:5]], 1)
    assert np.all(np.abs(ens.predict(x)) < 1.0)
    assert main(argv) == 2  # --out now exists and is not empty


@pytest.mark.e2e
def test_metaworld_trial_reports_success_rate():
    cfg = trial_config({"mode": "online", "env": {"name": "button-press"}, "agent": {"hidden": 32, "batch": 32},
                        "online": {"reward": "original", "steps": 700, "seed_steps": 300, "eval_every": 700,
                                   "eval_episodes": 2}})
    r = run_online_trial(cfg)
    assert r["metrics"]["eval/success_rate"] in (0.0, 50.0, 100.0)  # percent of episodes that ever succeeded
    assert [c["step"] for c in r["curve"]] == [700]


# ------------------------------------------------ what each feedback round does (Algorithm 1, steps 3-4)

class _Probe(OnlineTrial):
    """The real online loop with every part real; it only records, around each feedback round, what the
    round asked for and what it left behind (candidate draws and selector calls are observed by wrapping
    the buffer's and learner's own methods, which still run)."""

    def _build(self) -> None:
        super()._build()
        self.seen: list[dict] = []
        self._draws: list[tuple[int, set[int]]] = []
        self._probs_calls = 0
        draw, probs = self.buffer.sample_pairs, self.learner.member_probs

        def recorded_draw(n, length, rng, recent):
            pairs = draw(n, length, rng, recent)
            self._draws.append((n, set(pairs.first.episode.tolist()) | set(pairs.second.episode.tolist())))
            return pairs

        def recorded_probs(*args, **kwargs):
            self._probs_calls += 1
            return probs(*args, **kwargs)

        self.buffer.sample_pairs, self.learner.member_probs = recorded_draw, recorded_probs

    def _critic(self) -> dict:
        opt = self.agent.critic_opt
        steps = {int(s["step"]) for s in opt.state.values()} if opt.state else {0}
        return {"obj": self.agent.critic, "params": [p.detach().clone() for p in self.agent.critic.parameters()],
                "adam_steps": steps}

    def _feedback(self):
        self._draws, self._probs_calls = [], 0
        before = self._critic()
        metrics = super()._feedback()
        buf, n = self.buffer, self.buffer.size
        fresh = self._infer(torch.cat([buf.obs[:n], buf.act[:n]], 1).numpy())
        complete = buf.complete_episodes()
        if complete:  # the mean return the thresholds must come from, recomputed from the stored rows
            mean_ret = float(np.mean([float(buf.original[r:r + k].sum()) for _, r, k in complete]))
        else:
            mean_ret = float(buf.original[:n].mean()) * self.spec.episode_len
        self.seen.append({
            "step": self.step, "draws": self._draws, "probs_calls": self._probs_calls,
            "complete": [e[0] for e in complete], "running": self.episode,
            "stale": float(np.abs(buf.reward[:n].numpy() - fresh).max()), "ready": buf.ready, "size": n,
            "critic_before": before, "critic_after": self._critic(),
            "margin": self.oracle.margin, "thres": (self.oracle.thres_skip, self.oracle.thres_equal),
            "expected_margin": mean_ret * self.cfg.query.segment / self.spec.episode_len})
        return metrics


PROBE_EPS = {"eps_skip": 0.1, "eps_equal": 0.05}


@pytest.fixture(scope="module")
def probe():
    """1150 steps of the tiny trial, fp32, few reward epochs and a long seed phase (no SAC updates): the test
    needs the mechanics, not learning. Rounds at 500 and 800 (episode 0 still running) and at 1100 (episode
    0 complete, episode 1 running)."""
    cfg = tiny(**{"online.steps": 1150, "online.seed_steps": 400, "online.unsup_steps": 100,
                  "online.eval_every": 1150, "online.reset_updates": 5, "query.selector": "disagreement",
                  "agent.bf16": False, "reward.bf16": False, "reward.epochs": 5,
                  "oracle.eps_skip": PROBE_EPS["eps_skip"], "oracle.eps_equal": PROBE_EPS["eps_equal"]})
    trial = _Probe(cfg)
    result = trial.run()
    assert [r["step"] for r in trial.seen] == [500, 800, 1100] and result["labels_used"] == 6
    return trial


@pytest.mark.e2e
def test_query_candidates_default_to_b_prefs_100_complete_episodes(probe):
    from flora.config import OnlineConfig

    assert OnlineConfig().query_episodes == 100  # rll-research/BPref reward_model.py: max_size=100
    late = probe.seen[2]
    assert late["complete"] == [0] and late["running"] == 1  # episode 1 has 100 steps, enough for a segment
    assert all(eps == {0} for _, eps in late["draws"])  # never the running episode once one is complete
    # before any episode ended (a short config's first rounds) the running one serves rather than crashing
    assert all(r["complete"] == [] and all(eps == {0} for _, eps in r["draws"]) for r in probe.seen[:2])


def test_every_stored_reward_is_relabelled_after_each_reward_update(probe):
    for r in probe.seen:
        assert r["stale"] < 1e-6, f"round at {r['step']}: rewards of the previous model left in the buffer"
        assert r["ready"] == r["size"]  # every row labelled, not only the ones added since the last block


def test_critic_is_reset_after_the_first_round_only(probe):
    first, *later = probe.seen
    b, a = first["critic_before"], first["critic_after"]
    assert a["obj"] is not b["obj"] and not any(torch.equal(x, y) for x, y in zip(a["params"], b["params"]))
    # a fresh Adam that has taken exactly the reset_updates steps, where the old one had taken one per
    # unsupervised step (steps 401..499; step 500's update comes after the round)
    assert b["adam_steps"] == {99} and a["adam_steps"] == {5}
    for r in later:
        assert r["critic_after"]["obj"] is r["critic_before"]["obj"]
        assert r["critic_after"]["adam_steps"] == r["critic_before"]["adam_steps"]


def test_first_online_round_samples_uniformly(probe):
    first, *later = probe.seen
    assert first["draws"][0][0] == 2 and first["probs_calls"] == 0  # n candidates for n queries, no model
    for r in later:  # query.selector (disagreement) from then on: large_batch * n candidates, scored
        assert r["draws"][0][0] == 2 * 2 and r["probs_calls"] == 1


def test_skip_and_equal_thresholds_stay_margin_times_eps_every_round(probe):
    for r in probe.seen:
        assert r["margin"] == pytest.approx(r["expected_margin"], rel=1e-6) and r["margin"] > 0
        assert r["thres"] == pytest.approx((r["margin"] * PROBE_EPS["eps_skip"], r["margin"] * PROBE_EPS["eps_equal"]),
                                           rel=1e-9)


def test_fixed_reward_trains_sac_on_psi0_as_given_and_asks_nothing():
    """online.reward fixed: SAC on the learned reward psi0.path names (e.g. a composition of style adapters),
    labelled once at PEBBLE's first fit and never changed."""
    from flora.rewards.checkpoint import load_psi0
    from flora.trial import REWARD_STATE

    r = run_online_trial(tiny(**{"online.reward": "fixed", "online.steps": 1000}))
    assert r["labels_used"] == 0 and r["method"] == "sac/fixed"
    assert [h["step"] for h in r["rounds"]] == [500.0]  # one round of no queries at online.start
    assert "eval/learned_return" in r["metrics"]
    psi0 = load_psi0(TINY["psi0"]["path"]).psi0_state_dict()
    assert r[REWARD_STATE].keys() == psi0.keys()
    for k, w in psi0.items():
        assert (r[REWARD_STATE][k] == w.numpy()).all(), k  # the reward SAC trained on is ψ0, bitwise
    cfg = tiny(**{"online.reward": "fixed"})
    assert {"query.budget", "oracle.eps_mistake"} <= cfg.unread_fields()
    with pytest.raises(ConfigError, match="online.reward"):
        tiny(**{"online.reward": "fixed", "psi0.path": ""})
