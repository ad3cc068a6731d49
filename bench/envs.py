"""Env step throughput: flora's wrapper vs the library's own step vs raw ``mujoco.mj_step``.

For each task, three loops over the same pre-drawn uniform actions in [-1, 1]:

  (a) flora   ``FloraEnv.step`` (action map, obs float32, styles, info dict)
  (b) library the suite's own step on the very env flora wraps: dm_control ``Environment.step``,
              Meta-World ``SawyerXYZEnv.step`` (reward, observation, task logic included)
  (c) raw     ``mujoco.mj_step`` x n_sub_steps per control step on the same model, on a copy of the
              data at the same state, setting ``ctrl`` each control step (dm_control: n_sub_steps;
              Meta-World: frame_skip)

Only steps are timed (episode resets happen outside the clock). Block k of every phase starts
from ``reset(seed=k)``, so (a) and (b) integrate the very same trajectories (contacts, and thus
solver cost, depend on the state) and (c) starts from the same states. Phases are interleaved for
``--repeats`` rounds and the fastest round of each is reported, which is the least noisy
statistic on a shared machine. Target: flora / library <= 1.3 (the wrapper must stay cheap next to the physics).

Run: ``.venv/bin/python bench/envs.py [--steps N] [--repeats R] [--envs a,b]``
"""

from __future__ import annotations

import argparse
import copy
import os
import platform
import sys
import time

import mujoco
import numpy as np

from flora.envs import registry


def _blocks(total: int, episode_len: int) -> list[int]:
    """Split ``total`` steps into within-episode blocks (no block crosses a time limit)."""
    out = []
    while total > 0:
        out.append(min(total, episode_len))
        total -= out[-1]
    return out


def time_flora(env, actions: np.ndarray) -> float:
    spent, i = 0.0, 0
    for block, n in enumerate(_blocks(len(actions), env.task.episode_len)):
        env.reset(seed=block)
        step = env.step
        t0 = time.perf_counter()
        for a in actions[i:i + n]:
            step(a)
        spent += time.perf_counter() - t0
        i += n
    return spent / len(actions)


def time_library(env, actions: np.ndarray) -> float:
    """The suite's own step on the wrapped env; actions mapped to true bounds beforehand (untimed)."""
    mapped = np.stack([env.map_action(a) for a in actions])
    lib = env.suite_env if hasattr(env, "suite_env") else env.mw_env
    spent, i = 0.0, 0
    for block, n in enumerate(_blocks(len(actions), env.task.episode_len)):
        env.reset(seed=block)  # resets the library env underneath; flora's step counter is not touched below
        step = lib.step
        t0 = time.perf_counter()
        for a in mapped[i:i + n]:
            step(a)
        spent += time.perf_counter() - t0
        i += n
    return spent / len(actions)


def time_raw(env, actions: np.ndarray) -> float:
    """mj_step x n_sub_steps per control step, ctrl set each control step, on a data copy."""
    model, data = env.mj()
    nu, n_sub = model.nu, env.n_sub_steps
    if nu == env.task.act_dim:  # dm_control: one actuator per action
        ctrl = np.stack([env.map_action(a) for a in actions])
    else:  # Meta-World: xyz drive the mocap (not ctrl); the gripper pair gets (a[3], -a[3]) as metaworld does
        ctrl = np.stack([actions[:, -1], -actions[:, -1]], axis=1).astype(np.float64)
    step = mujoco.mj_step
    spent, i = 0.0, 0
    for block, n in enumerate(_blocks(len(actions), env.task.episode_len)):
        env.reset(seed=block)
        d = copy.copy(data)  # the same start state as (a) and (b)
        t0 = time.perf_counter()
        for c in ctrl[i:i + n]:
            d.ctrl[:] = c
            for _ in range(n_sub):
                step(model, d)
        spent += time.perf_counter() - t0
        i += n
    return spent / len(actions)


def bench(name: str, steps: int, repeats: int, seed: int) -> dict[str, float]:
    env = registry.make(name, seed)
    actions = np.random.default_rng(seed).uniform(-1, 1, (steps, env.task.act_dim)).astype(np.float32)
    best = {"flora": np.inf, "library": np.inf, "raw": np.inf}
    for _ in range(repeats):
        best["flora"] = min(best["flora"], time_flora(env, actions))
        best["library"] = min(best["library"], time_library(env, actions))
        best["raw"] = min(best["raw"], time_raw(env, actions))
    best["n_sub"] = env.n_sub_steps
    env.close()
    return best


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=2000, help="timed control steps per phase and round (default 2000)")
    p.add_argument("--repeats", type=int, default=5, help="interleaved rounds; the fastest is reported (default 5)")
    p.add_argument("--envs", default=",".join(registry.names()), help="comma-separated task names")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    print("$ " + " ".join([os.path.basename(sys.executable), "bench/envs.py", *(argv if argv is not None else sys.argv[1:])]))
    print(f"python {platform.python_version()}, mujoco {mujoco.__version__}, numpy {np.__version__}, "
          f"{os.cpu_count()} cpus, {platform.machine()}; {args.steps} steps x {args.repeats} rounds, best round")
    header = f"{'env':<18} {'sub':>3} {'flora us':>9} {'lib us':>8} {'raw us':>8} {'flora k/s':>9} {'lib k/s':>8} " \
             f"{'raw k/s':>8} {'flora/lib':>9} {'lib/raw':>8}"
    print(header)
    print("-" * len(header))
    worst = 0.0
    for name in args.envs.split(","):
        r = bench(registry.spec(name).name, args.steps, args.repeats, args.seed)
        ratio = r["flora"] / r["library"]
        worst = max(worst, ratio)
        print(f"{name:<18} {r['n_sub']:>3} {r['flora'] * 1e6:>9.1f} {r['library'] * 1e6:>8.1f} {r['raw'] * 1e6:>8.1f} "
              f"{1e-3 / r['flora']:>9.2f} {1e-3 / r['library']:>8.2f} {1e-3 / r['raw']:>8.2f} "
              f"{ratio:>9.3f} {r['library'] / r['raw']:>8.2f}", flush=True)
    print(f"worst flora/library cost ratio: {worst:.3f} (target <= 1.3)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
