"""The online tier's command, ``flora train`` (and the configuration ``flora pretrain --online`` shares).

``flora train CONFIG.yaml [--set key=value ...] [--out DIR] [--resume] [--executor inline|ray]``
runs one online trial with a progress bar. DIR (default ``runs/<env>-<method>-seed<N>``) receives
``metrics.jsonl`` (every logged record, x = env step), ``checkpoint/`` on the schedule and
``result.json`` at the end. ``--resume`` continues DIR's last checkpoint; records logged after it
by the interrupted run are dropped from ``metrics.jsonl`` so the curve has no duplicates.
``--tracking-uri URI`` (default ``$MLFLOW_TRACKING_URI``) also logs the trial as one MLflow run
(flora_cli.tracked.TrackedRun); a resumed run logs its records from the checkpoint on.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path
from typing import Any

from flora.config import parse_sets
from flora.errors import ConfigError
from flora.files import build_dir, check_output, write_json, write_text
from flora.safe_yaml import read_mapping


def online_config(path: str | None, sets: list[str], extra: dict[str, Any] | None = None):
    from flora.config import trial_config

    data = read_mapping(path, "CONFIG") if path else {}
    if data.get("mode", "online") != "online":
        raise ConfigError("mode", f"`flora train` runs online trials; {path} sets mode {data['mode']!r} "
                                  f"(use `flora adapt` for offline ones)")
    overrides = {"mode": "online", **(extra or {}), **parse_sets(sets)}
    return trial_config(data, **overrides)


def _trim_metrics(path: Path, step: int) -> None:
    """Drop records past ``step`` (logged by the interrupted run after its last checkpoint)."""
    if not path.exists():
        return
    keep = [ln for ln in path.read_text().splitlines() if ln.strip() and json.loads(ln)["step"] <= step]
    write_text(path, "".join(ln + "\n" for ln in keep))


def run_train(cfg, out: Path, resume: bool, executor: str = "inline", tracked: Any = None) -> dict[str, Any]:
    """One online trial into ``out``; with ``tracked`` (flora_cli.tracked.TrackedRun) also one MLflow run, created
    once the inputs are checked, that ends FINISHED only after everything reached it."""
    from flora.online.checkpoint import CKPT
    from flora.rewards.identity import check_psi0

    # before anything is created: the run dir must be writable, and a named ψ0 must be this trial's
    check_output(out / "result.json", "--out")
    if not resume and (out / CKPT).exists():
        raise ConfigError("--out", f"{out} already holds a run; pass --resume to continue it or choose another --out")
    if executor == "ray" and resume:
        raise ConfigError("--resume", "resume runs inline (the checkpoint lives on this machine's disk)")
    check_psi0(cfg)
    if resume:
        meta = out / CKPT / "meta.json"
        if meta.exists():
            _trim_metrics(out / "metrics.jsonl", int(json.loads(meta.read_text())["step"]))
    if tracked is None:
        return _train(cfg, out, resume, executor, None)
    with tracked.active():
        tracked.start()
        return _train(cfg, out, resume, executor, tracked)


def _train(cfg, out: Path, resume: bool, executor: str, tracked: Any) -> dict[str, Any]:
    from flora.metrics import FanoutSink, JsonlSink

    if executor == "ray":
        from flora.config import to_dict
        from orchestration.cluster import run_trial

        result = run_trial(to_dict(cfg), executor="ray")  # per-round metrics stay on the trial host
    else:
        from flora.online.trial import run_online_trial

        out.mkdir(parents=True, exist_ok=True)
        with JsonlSink(out / "metrics.jsonl") as jsonl:
            # a resumed run's MLflow run gets the records from its checkpoint on (metrics.jsonl has them all)
            sink = jsonl if tracked is None else FanoutSink(jsonl, tracked.sink)
            result = run_online_trial(cfg, sink=sink, progress=True, run_dir=out, resume=resume)
    from flora.trial import save_adapted_reward, split_reward_state

    record, reward = split_reward_state(result)
    if reward is not None:  # the learned reward SAC trained on, next to the run (psi0.path / flora reward score)
        if (out / "reward").exists():
            shutil.rmtree(out / "reward")
        build_dir(out / "reward", lambda tmp: save_adapted_reward(tmp, result))
    write_json(out / "result.json", record)
    if tracked is not None:
        tracked.finish(result)
    return record


def cmd_train(args: argparse.Namespace) -> int:
    from flora_cli.tracked import TrackedRun

    cfg = online_config(args.config, args.set)
    out = Path(args.out or f"runs/{cfg.env.name}-{cfg.method_name if cfg.online.reward == 'learned' else cfg.online.reward}"
                            f"-seed{cfg.seed}")
    tracked = TrackedRun.resolve(args, cfg, "train")
    result = run_train(cfg, out, args.resume, args.executor, tracked)
    m = result["metrics"]
    print(f"{result['method']} on {cfg.env.name} ({result['style']}), {result['env_steps']} steps, "
          f"{result['labels_used']} labels, {result['wall_s']:.0f} s ({result['steps_per_s']:.0f} steps/s)")
    for k, v in m.items():
        print(f"  {k:24s} {v:.1f}")
    print(f"  run dir                  {out}")
    if tracked is not None:
        tracked.report()
    return 0


def add_parsers(sub: Any) -> None:
    """``train``."""
    from flora_cli.tracked import add_tracking_args

    tr = sub.add_parser("train", help="one online trial: SAC + PEBBLE + FLoRA's Algorithm 1")
    tr.add_argument("config", nargs="?", help="a YAML TrialConfig (mode online is implied)")
    tr.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="any TrialConfig field by dotted path")
    tr.add_argument("--out", help="run directory (default runs/<env>-<method>-seed<N>)")
    tr.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    tr.add_argument("--executor", choices=["inline", "ray"], default="inline",
                    help="inline (default: in this process) or ray (the trial's roles as Ray actors)")
    add_tracking_args(tr, "train")
    tr.set_defaults(func=cmd_train)
