"""``flora render``: an MP4 clip of a policy in a task, to watch what a reward taught (or what a bank holds)."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

from flora.errors import ConfigError
from flora.files import check_output, write_text


def cmd_render(args: argparse.Namespace) -> int:
    # MuJoCo picks its GL backend when imported: without a display, offscreen EGL (osmesa where EGL is missing)
    if not os.environ.get("DISPLAY"):
        os.environ.setdefault("MUJOCO_GL", "egl")
    if args.bank or args.segment:
        return _render_segments(args)
    from tqdm import tqdm

    from flora.envs import registry
    from flora.envs.video import RandomPolicy, load_policy, record, run_policy, snapshot_policy, write_mp4

    out = Path(check_output(args.out, "--out"))
    stats_out = Path(check_output(args.json, "--json")) if args.json else None
    if args.steps < 1:
        raise ConfigError("--steps", f"must be >= 1, got {args.steps}")
    if args.run and args.policy:
        raise ConfigError("--policy", "give --run or --policy, not both")
    if args.run or args.policy:
        key = "--run" if args.run else "--policy"
        policy, env, label = run_policy(args.run) if args.run else load_policy(args.policy)
        if args.env and registry.spec(args.env).name != env:
            raise ConfigError("--env", f"the policy of {key} {args.run or args.policy} is on {env}, not {args.env}")
    else:
        if not args.env:
            raise ConfigError("--env", "required unless --run or --policy names a trained policy")
        env = registry.spec(args.env).name
        if args.random:
            policy, label = RandomPolicy(registry.spec(env).act_dim, args.seed), "uniform random actions"
        else:
            policy, label = snapshot_policy(env, args.snapshots, args.snapshot)
    with tqdm(total=args.steps, desc=f"render {env}", unit="frame") as bar:
        frames, stats = record(env, policy, args.steps, args.seed, args.width, args.height,
                               on_frame=lambda _t: bar.update(1))
    write_mp4(out, frames, stats["fps"])
    if stats_out is not None:  # for callers that caption the clip (flora report)
        write_text(stats_out, json.dumps({**stats, "env": env, "label": label, "seed": args.seed,
                                          "width": args.width, "height": args.height}, sort_keys=True) + "\n")
    returns = ", ".join(f"{k} {v:.1f}" for k, v in stats["returns"].items())
    print(f"{out}: {args.steps} frames at {stats['fps']} fps of {env}, {label}; returns over the clip: {returns}")
    return 0


def _segment(text: str) -> tuple[int, int]:
    episode, sep, start = text.partition(":")
    try:
        if not sep:
            raise ValueError
        out = int(episode), int(start)
    except ValueError:
        raise ConfigError("--segment", f"expected EPISODE:START (e.g. 3:120), got {text!r}") from None
    if out[1] < 0:
        raise ConfigError("--segment", f"START must be >= 0, got {text!r}")
    return out


def _render_segments(args: argparse.Namespace) -> int:
    """``--bank B --segment EP:START [--segment EP:START]``: one segment, or a pair side by side (left the first),
    re-rendered from the bank's stored physics, as the labelling page shows a queued pair."""
    import numpy as np

    from flora.envs.video import render_env, render_segment, write_mp4
    from flora.preferences.bank import SegmentBank

    if not args.bank or not args.segment:
        raise ConfigError("--segment" if args.bank else "--bank", "--bank and --segment go together")
    if len(args.segment) > 2:
        raise ConfigError("--segment", f"one segment, or two side by side; got {len(args.segment)}")
    if args.steps < 1:
        raise ConfigError("--steps", f"must be >= 1, got {args.steps}")
    out = Path(check_output(args.out, "--out"))
    bank = SegmentBank.load(args.bank)
    if bank.physics is None:
        raise ConfigError("--bank", f"{args.bank} stores no physics states (collected by an older flora); collect it "
                                    "again to render its segments")
    wanted = [_segment(t) for t in args.segment]
    for episode, start in wanted:
        n = len(bank.episode_rows(episode))  # DataError for an unknown episode
        if start + args.steps > n:
            raise ConfigError("--segment", f"episode {episode} has {n} steps: {start}:{start + args.steps} runs past it")
    env = render_env(bank.env, args.width, args.height)
    try:
        clips = [render_segment(bank, e, st, args.steps, env) for e, st in wanted]
    finally:
        env.close()
    fps = clips[0][1]
    frames = [np.concatenate(row, axis=1) for row in zip(*(c[0] for c in clips))]
    write_mp4(out, frames, fps)
    print(f"{out}: {args.steps} frames at {fps} fps of {bank.env}, segment(s) {', '.join(args.segment)} of "
          f"{args.bank}")
    return 0


def add_parsers(sub: Any) -> None:
    r = sub.add_parser("render", help="an MP4 clip of a policy in a task (needs the render extra)",
                       description="Render a policy acting in a task to an MP4 (MuJoCo offscreen; MUJOCO_GL=egl is "
                                   "set when there is no display). The policy: --run (an online run's agent), "
                                   "--policy (a sweep trial's logged actor), --random, or a snapshot of a snapshot set "
                                   "(default: the last of the set shipped for --env). Or, with --bank, one segment "
                                   "of a bank or a pair side by side, re-rendered from its physics states.")
    r.add_argument("--env", help="the task (not needed with --run)")
    r.add_argument("--run", metavar="DIR", help="an online run directory (flora train --out DIR): its agent")
    r.add_argument("--policy", metavar="SRC",
                   help="a policy artifact: an online sweep trial's final actor, runs:/RUN_ID/policy/seed0 or its "
                        "downloaded folder")
    r.add_argument("--snapshots", metavar="DIR", help="a snapshot set (flora bank agents --out DIR); default: shipped")
    r.add_argument("--snapshot", type=int, metavar="STEP", help="the snapshot's env step (default: the last)")
    r.add_argument("--random", action="store_true", help="uniform random actions instead of a trained policy")
    r.add_argument("--bank", metavar="FILE", help="a segment bank (flora bank collect): render its --segment(s) "
                                                   "from the physics states it stores instead of a policy")
    r.add_argument("--segment", action="append", metavar="EP:START",
                   help="with --bank: episode id and start step of a segment of --steps steps; twice for a pair, "
                        "side by side (the first on the left)")
    r.add_argument("--steps", type=int, default=250, help="frames (= env steps) to render (default 250)")
    r.add_argument("--seed", type=int, default=0, help="physics seed of the episode (default 0)")
    r.add_argument("--width", type=int, default=320, help="frame width in pixels (default 320)")
    r.add_argument("--height", type=int, default=240, help="frame height in pixels (default 240)")
    r.add_argument("--out", required=True, help="the .mp4 file to write")
    r.add_argument("--json", metavar="FILE", help="also write the clip's returns (original and every style) as JSON")
    r.set_defaults(func=cmd_render)
