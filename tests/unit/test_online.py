"""The online trial (flora/online): Algorithm 1's schedule and budget, evaluation, determinism,
checkpoints and --resume, ψ0 pretraining, and the `flora train` CLI (issue #6). Inline roles, no Ray."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest

from flora.cli import main
from flora.config import trial_config
from flora.errors import ConfigError
from flora.metrics import MemorySink
from flora.online.trial import OnlineTrial, feedback_schedule, run_online_trial

from tests.conftest import REFERENCE_WALKER as REFERENCE, TINY_ONLINE as TINY

@pytest.fixture(scope="module", autouse=True)
def _reference_present():
    if not (REFERENCE / "walker_reward_model_0.pt").is_file():
        pytest.fail(f"the paper authors' walker checkpoint is missing at {REFERENCE} (the brief's shared/ folder)")


def tiny(**overrides):
    return trial_config(copy.deepcopy(TINY), **overrides)


def test_feedback_schedule_paper_cpu_and_explicit():
    paper = tiny(**{"agent.preset": "paper", "online.feedback_every": 0, "online.steps": 1_000_000,
                    "online.seed_steps": 1000, "online.unsup_steps": 9000, "query.rounds": 10,
                    "query.budget": 50})
    assert feedback_schedule(paper, "dm_control") == [10_000 + 20_000 * i for i in range(10)]  # algorithms.md §3
    cpu = tiny(**{"online.feedback_every": 0})
    assert feedback_schedule(cpu, "dm_control") == [500, 833, 1166]  # evenly, the last leaves as much after it
    assert feedback_schedule(tiny(), "dm_control") == [500, 800, 1100]
    assert feedback_schedule(tiny(**{"online.feedback_every": 600}), "dm_control") == [500, 1100]  # 1700 > steps


def test_online_trial_spends_the_budget_and_logs_curves():
    sink = MemorySink()
    r = run_online_trial(tiny(), sink=sink)
    assert r["labels_used"] == 6 and [h["step"] for h in r["rounds"]] == [500, 800, 1100]
    assert [c["step"] for c in r["curve"]] == [500, 1000, 1500]
    assert set(r["metrics"]) == {"eval/original_return", "eval/style_return", "eval/learned_return"}
    assert r["trainable_params"] == 20_960  # LoRA r=16 on the authors' 256x3 walker net (algorithms.md §5)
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


def test_two_runs_are_identical():
    a, b = run_online_trial(tiny(seed=3)), run_online_trial(tiny(seed=3))

    def untimed(rounds):
        return [{k: v for k, v in r.items() if not k.endswith("_s")} for r in rounds]

    assert a["curve"] == b["curve"] and untimed(a["rounds"]) == untimed(b["rounds"])
    c = run_online_trial(tiny(seed=4))
    assert c["curve"] != a["curve"]


def test_true_reward_mode_uses_no_oracle():
    r = run_online_trial(tiny(**{"online.reward": "original", "online.steps": 600}))
    assert r["labels_used"] == 0 and r["rounds"] == [] and r["method"] == "sac/original"
    assert "eval/learned_return" not in r["metrics"] and [c["step"] for c in r["curve"]] == [500, 600]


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
    assert r["curve"][:2] == first["curve"]  # what finished stays finished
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
    assert main(["train", str(path), "--out", str(out)]) == 2
    assert "pass --resume" in capsys.readouterr().err
    assert main(["train", str(path), "--out", str(tmp_path / "x"), "--set", "online.stepz=3"]) == 2
    assert "online.stepz" in capsys.readouterr().err and not (tmp_path / "x").exists()
    bad = tmp_path / "offline.yaml"
    bad.write_text("mode: offline\n")
    assert main(["train", str(bad)]) == 2 and "flora adapt" in capsys.readouterr().err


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


def test_metaworld_trial_reports_success_rate():
    cfg = trial_config({"mode": "online", "env": {"name": "button-press"}, "agent": {"hidden": 32, "batch": 32},
                        "online": {"reward": "original", "steps": 700, "seed_steps": 300, "eval_every": 700,
                                   "eval_episodes": 2}})
    r = run_online_trial(cfg)
    assert r["metrics"]["eval/success_rate"] in (0.0, 50.0, 100.0)  # percent of episodes that ever succeeded
    assert [c["step"] for c in r["curve"]] == [700]
