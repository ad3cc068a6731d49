"""``flora render``: an MP4 clip of a policy in a task, to watch what a reward taught (or what a bank holds)."""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any

from flora.errors import ConfigError
from flora.files import check_output


def cmd_render(args: argparse.Namespace) -> int:
    # MuJoCo picks its GL backend when imported: without a display, offscreen EGL (osmesa where EGL is missing)
    if not os.environ.get("DISPLAY"):
        os.environ.setdefault("MUJOCO_GL", "egl")
    from tqdm import tqdm

    from flora.envs import registry
    from flora.envs.video import RandomPolicy, record, run_policy, snapshot_policy, write_mp4

    out = Path(check_output(args.out, "--out"))
    if args.steps < 1:
        raise ConfigError("--steps", f"must be >= 1, got {args.steps}")
    if args.run:
        policy, env, label = run_policy(args.run)
        if args.env and registry.spec(args.env).name != env:
            raise ConfigError("--env", f"the run in {args.run} is on {env}, not {args.env}")
    else:
        if not args.env:
            raise ConfigError("--env", "required unless --run names an online run")
        env = registry.spec(args.env).name
        if args.random:
            policy, label = RandomPolicy(registry.spec(env).act_dim, args.seed), "uniform random actions"
        else:
            policy, label = snapshot_policy(env, args.snapshots, args.snapshot)
    with tqdm(total=args.steps, desc=f"render {env}", unit="frame") as bar:
        frames, stats = record(env, policy, args.steps, args.seed, args.width, args.height,
                               on_frame=lambda _t: bar.update(1))
    write_mp4(out, frames, stats["fps"])
    returns = ", ".join(f"{k} {v:.1f}" for k, v in stats["returns"].items())
    print(f"{out}: {args.steps} frames at {stats['fps']} fps of {env}, {label}; returns over the clip: {returns}")
    return 0


def add_parsers(sub: Any) -> None:
    r = sub.add_parser("render", help="an MP4 clip of a policy in a task (needs the render extra)",
                       description="Render a policy acting in a task to an MP4 (MuJoCo offscreen; MUJOCO_GL=egl is "
                                   "set when there is no display). The policy: --run (an online run's agent), "
                                   "--random, or a snapshot of a snapshot set (default: the last of the set shipped "
                                   "for --env).")
    r.add_argument("--env", help="the task (not needed with --run)")
    r.add_argument("--run", metavar="DIR", help="an online run directory (flora train --out DIR): its agent")
    r.add_argument("--snapshots", metavar="DIR", help="a snapshot set (flora bank agents --out DIR); default: shipped")
    r.add_argument("--snapshot", type=int, metavar="STEP", help="the snapshot's env step (default: the last)")
    r.add_argument("--random", action="store_true", help="uniform random actions instead of a trained policy")
    r.add_argument("--steps", type=int, default=250, help="frames (= env steps) to render (default 250)")
    r.add_argument("--seed", type=int, default=0, help="physics seed of the episode (default 0)")
    r.add_argument("--width", type=int, default=320, help="frame width in pixels (default 320)")
    r.add_argument("--height", type=int, default=240, help="frame height in pixels (default 240)")
    r.add_argument("--out", required=True, help="the .mp4 file to write")
    r.set_defaults(func=cmd_render)
