"""Online-agent benchmarks: every ratio is against a baseline measured in the SAME run.

  (a) full training loop, env steps/s after the seed phase, on cheetah-run: flora's own loop
      (``OnlineTrial``, ``online.reward: original``, CPU preset 256x2 nets, batch 256, one SAC update per
      env step, 1 torch thread) with ``agent.bf16`` false and true, vs stable-baselines3 SAC on the same
      ``FloraEnv`` (net_arch [256, 256], batch 256, same learning_starts, train_freq 1, gradient_steps 1,
      lr 5e-4). Only the steps after the seed phase are timed (flora: from the last seed step to the end,
      evaluation stubbed out; SB3: from the callback at ``num_timesteps == learning_starts`` to the end of
      ``learn``). Variants are interleaved for ``--repeats`` rounds; the median is reported.
      ``--paper-nets`` adds the paper preset (1024x2 nets, batch 1024; a tenth of the steps) for both.
  (b) PEBBLE's k-NN state-entropy reward: ``knn_distance`` (centred GEMM + grouped selection of candidates,
      exact re-measurement) vs ``knn_distance_reference`` (norm of broadcast differences per 500 rows, then
      kthvalue), k = 5, queries drawn from the buffer as PEBBLE does. Speed on walker-sized obs (24-D
      N(0, 1)), target >= 10x; then accuracy on every task's own observations (``--knn-obs-steps``
      random-action steps per task, in the first 10k rows and in all of them): max relative error of both
      against a float64 brute force (direct differences), target <= 1e-4.
  (c) relabel time per feedback round: ``ReplayBuffer.relabel`` (chunk 50k) of a full buffer with the
      reference walker ψ0 (3 members, 256x3), fp32 vs bf16 ``RewardEnsemble.predict``.

Timings use process CPU time (one torch thread: robust to other jobs on the shared 2-core machine; wall
time swings 2-3x) unless ``--clock wall``. (b) and (c) report the fastest of ``--micro-repeats`` rounds.

Run: ``.venv/bin/python bench/agent.py [--quick] [--paper-nets] [--only a,b,c] [--steps N] [--repeats R]
[--knn-tasks T1,T2] [--knn-obs-steps N]``
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
# These benchmarks compare bf16 with fp32 on purpose: run bf16 even where the CPU emulates it (flora.hardware
# would fall back to fp32 there) and say which kind of CPU this is.
os.environ.setdefault("FLORA_BF16", "force")

from flora.agents.entropy import knn_distance, knn_distance_reference  # noqa: E402
from flora.agents.replay import ReplayBuffer  # noqa: E402
from flora.config import AGENT_PRESETS, trial_config  # noqa: E402
from flora.envs import registry  # noqa: E402
from flora.online.trial import OnlineTrial  # noqa: E402

WALKER_OBS, WALKER_ACT = 24, 6
CLOCK: Callable[[], float] = time.process_time  # set in main()


def table(header: list[str], rows: list[list[str]]) -> None:
    print("| " + " | ".join(header) + " |")
    print("|" + "|".join("---:" if i else "---" for i in range(len(header))) + "|")
    for r in rows:
        print("| " + " | ".join(r) + " |")
    print(flush=True)


# ---------------------------------------------------------------------------------------------- (a)

class TimedTrial(OnlineTrial):
    """flora's online loop unchanged, with a clock around the post-seed steps and evaluation stubbed out."""

    t_start = t_end = math.nan

    def _update(self):
        if self.step == self.cfg.online.seed_steps:  # env step `seed_steps` done; every later step updates
            self.t_start = CLOCK()
        return super()._update()

    def _evaluate(self):  # only called at the last step (eval_every is beyond the run)
        self.t_end = CLOCK()
        return {"eval/original_return": 0.0, "eval/style_return": 0.0}


def flora_loop(env: str, seed_steps: int, steps: int, preset: str, bf16: bool) -> float:
    cfg = trial_config({"mode": "online", "env": {"name": env}}, **{
        "online.reward": "original", "online.steps": seed_steps + steps, "online.seed_steps": seed_steps,
        "online.eval_every": 10 * (seed_steps + steps), "online.eval_episodes": 1, "agent.preset": preset,
        "agent.bf16": bf16, "resources.learner_threads": 1, "resources.env_workers": 1})
    trial = TimedTrial(cfg)
    r = trial.run()
    assert r["env_steps"] == seed_steps + steps
    return steps / (trial.t_end - trial.t_start)


def sb3_loop(env_name: str, seed_steps: int, steps: int, hidden: int, batch: int, lr: float) -> float:
    from stable_baselines3 import SAC as SB3SAC
    from stable_baselines3.common.callbacks import BaseCallback

    class Clock(BaseCallback):
        t_start = math.nan

        def _on_step(self) -> bool:
            if self.num_timesteps == seed_steps:  # SB3 trains once num_timesteps > learning_starts
                self.t_start = CLOCK()
            return True

    torch.set_num_threads(1)
    env = registry.make(env_name, 0)
    model = SB3SAC("MlpPolicy", env, learning_rate=lr, buffer_size=seed_steps + steps, learning_starts=seed_steps,
                   batch_size=batch, train_freq=1, gradient_steps=1, policy_kwargs=dict(net_arch=[hidden, hidden]),
                   device="cpu", seed=0, verbose=0)
    cb = Clock()
    model.learn(total_timesteps=seed_steps + steps, callback=cb, progress_bar=False)
    t_end = CLOCK()
    env.close()
    return steps / (t_end - cb.t_start)


def bench_loop(args: argparse.Namespace) -> None:
    presets = ["cpu"] + (["paper"] if args.paper_nets else [])
    for preset in presets:
        p = AGENT_PRESETS[(preset, "dm_control")]
        steps = args.steps if preset == "cpu" else max(100, args.steps // 10)  # ~0.4 s per update
        print(f"(a) training loop, {args.env}, {p['hidden']}x{p['layers']} nets, batch {p['batch']}: "
              f"{args.seed_steps} seed steps, then {steps} timed steps (1 update each), median of {args.repeats}")
        runs = {"sb3": lambda: sb3_loop(args.env, args.seed_steps, steps, p["hidden"], p["batch"], p["lr"]),
                "flora fp32": lambda: flora_loop(args.env, args.seed_steps, steps, preset, False),
                "flora bf16": lambda: flora_loop(args.env, args.seed_steps, steps, preset, True)}
        rates: dict[str, list[float]] = {k: [] for k in runs}
        for _ in range(args.repeats):
            for k, fn in runs.items():
                rates[k].append(fn())
        med = {k: statistics.median(v) for k, v in rates.items()}
        rows = [[k if k != "sb3" else "stable-baselines3 SAC", f"{med[k]:.1f}",
                 " / ".join(f"{x:.1f}" for x in rates[k]), f"{med[k] / med['sb3']:.2f}x"] for k in runs]
        table([f"{p['hidden']}x{p['layers']}, batch {p['batch']}", "env steps/s (median)", "runs", "vs SB3"], rows)


# ---------------------------------------------------------------------------------------------- (b)

def bench_knn(args: argparse.Namespace) -> None:
    print(f"(b) k-NN state entropy, k=5, {WALKER_OBS}-D obs, queries sampled from the buffer, "
          f"best of {args.micro_repeats}")
    g = torch.Generator().manual_seed(0)
    rows = []
    for n in args.knn_buffers:
        buf = torch.randn(n, WALKER_OBS, generator=g)
        for b in args.knn_queries:
            x = buf[torch.randint(0, n, (b,), generator=g)]
            best = {"ours": math.inf, "ref": math.inf}
            fns = {"ours": lambda: knn_distance(x, buf, k=5), "ref": lambda: knn_distance_reference(x, buf, k=5)}
            for _ in range(args.micro_repeats):
                for k, fn in fns.items():
                    t = CLOCK()
                    fn()
                    best[k] = min(best[k], CLOCK() - t)
            ours, ref = knn_distance(x, buf, k=5), knn_distance_reference(x, buf, k=5)
            diff = float((ours - ref).abs().max())
            rows.append([f"{n:,}", f"{b:,}", f"{best['ref'] * 1e3:.1f}", f"{best['ours'] * 1e3:.2f}",
                         f"{best['ref'] / best['ours']:.1f}x", f"{diff:.1e}", f"{float(ref.mean()):.2f}"])
    table(["buffer rows", "queries", "reference ms", "ours ms", "speedup (target >= 10x)", "max abs diff",
           "mean distance"], rows)
    if args.knn_obs_steps > 0:
        knn_accuracy(args)


def random_observations(env_name: str, steps: int, seed: int = 0) -> torch.Tensor:
    """(steps, D_o) observations of ``env_name`` under uniform random actions, episodes back to back."""
    from flora.seeding import make_rng

    spec = registry.spec(env_name)
    env = registry.make(env_name, seed)
    rng = make_rng(seed, "bench-knn-actions", env_name)
    out = np.empty((steps, spec.obs_dim), np.float32)
    obs, _ = env.reset(seed=seed)
    episode = 0
    for i in range(steps):
        out[i] = obs
        obs, _, terminated, truncated, _ = env.step(rng.uniform(-1.0, 1.0, spec.act_dim).astype(np.float32))
        if terminated or truncated:
            episode += 1
            obs, _ = env.reset(seed=seed + episode)
    env.close()
    return torch.from_numpy(out)


def knn_float64(x: torch.Tensor, buf: torch.Tensor, k: int = 5, chunk: int = 10_000) -> torch.Tensor:
    """The (k+1)-th smallest distance in float64 from direct differences (the ground truth)."""
    x = x.double()
    best = None
    for s in range(0, buf.shape[0], chunk):
        d = torch.cdist(x, buf[s:s + chunk].double(), compute_mode="donot_use_mm_for_euclid_dist")
        part = torch.topk(d, min(k + 1, d.shape[1]), dim=1, largest=False).values
        best = part if best is None else torch.topk(torch.cat([best, part], 1), k + 1, dim=1, largest=False).values
    return best.kthvalue(k + 1, dim=1).values


def knn_accuracy(args: argparse.Namespace) -> None:
    sizes = sorted({min(10_000, args.knn_obs_steps), args.knn_obs_steps})
    print(f"(b) k-NN accuracy on each task's observations ({args.knn_obs_steps:,} random-action steps), "
          "max relative error vs float64 brute force")
    rows = []
    for env_name in args.knn_tasks:
        obs = random_observations(env_name, args.knn_obs_steps)
        for n in sizes:
            buf = obs[:n]
            b = 256 if n <= 10_000 else 1024
            x = buf[torch.randint(0, n, (b,), generator=torch.Generator().manual_seed(0))]
            exact = knn_float64(x, buf)
            errs = [float(((f(x, buf, k=5).double() - exact).abs() / exact).max())
                    for f in (knn_distance, knn_distance_reference)]
            rows.append([env_name, f"{n:,}", f"{b:,}", f"{float(exact.min()):.1e}", f"{float(exact.median()):.1e}",
                         f"{errs[0]:.1e}", f"{errs[1]:.1e}"])
    table(["task", "buffer rows", "queries", "min distance", "median distance", "ours max rel err (target <= 1e-4)",
           "reference max rel err"], rows)


# ---------------------------------------------------------------------------------------------- (c)

def psi0():
    from flora.rewards.checkpoint import load_psi0

    return load_psi0("authors/walker"), "the authors' walker ψ0 (bundled)"


def filled_buffer(n: int, seed: int = 0) -> ReplayBuffer:
    """A full walker-sized buffer of synthetic rows (obs ~ N(0,1), act ~ U[-1,1]), written in bulk."""
    buf = ReplayBuffer(n, WALKER_OBS, WALKER_ACT)
    g = torch.Generator().manual_seed(seed)
    buf.obs.copy_(torch.randn(n, WALKER_OBS, generator=g))
    buf.act.copy_(torch.rand(n, WALKER_ACT, generator=g) * 2 - 1)
    buf.total = buf.labelled = n
    return buf


def bench_relabel(args: argparse.Namespace) -> None:
    ens, what = psi0()
    print(f"(c) relabel a full buffer with the {what} ({ens.num_members} members), chunk 50k, "
          f"best of {args.micro_repeats}")
    rows = []
    for n in args.relabel_rows:
        buf = filled_buffer(n)
        best = {False: math.inf, True: math.inf}
        rewards = {}
        for _ in range(args.micro_repeats):
            for bf16 in (False, True):
                t = CLOCK()
                buf.relabel(lambda x, b=bf16: ens.predict(x, bf16=b), chunk=50_000)
                best[bf16] = min(best[bf16], CLOCK() - t)
                rewards[bf16] = buf.reward[:n].clone()
        diff = float((rewards[True] - rewards[False]).abs().max())
        for bf16 in (False, True):
            rows.append([f"{n:,}", "bf16" if bf16 else "fp32", f"{best[bf16]:.2f}", f"{n / best[bf16] / 1e3:.0f}k",
                         f"{best[False] / best[bf16]:.2f}x", f"{diff:.1e}" if bf16 else ""])
        del buf
    table(["rows", "precision", "seconds", "rows/s", "speedup vs fp32", "max abs diff vs fp32"], rows)


SECTIONS = {"a": bench_loop, "b": bench_knn, "c": bench_relabel}


def main(argv: list[str] | None = None) -> int:
    from flora.hardware import cpu_has_fast_bf16

    print(f"CPU bf16 in hardware (AMX / AVX-512 BF16): {cpu_has_fast_bf16()}; bf16 rows run bf16 either way")
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sizes (smoke run)")
    ap.add_argument("--paper-nets", action="store_true",
                    help="(a) also the paper preset, 1024x2 nets, batch 1024, steps/10 (slow: ~10 min more)")
    ap.add_argument("--only", default="a,b,c", help="comma-separated sections")
    ap.add_argument("--env", default="cheetah-run", help="(a) task")
    ap.add_argument("--steps", type=int, default=2000, help="(a) timed env steps per run (quick: 300)")
    ap.add_argument("--seed-steps", type=int, default=1000, help="(a) random-action steps before learning")
    ap.add_argument("--repeats", type=int, default=0, help="(a) interleaved rounds (default 3; quick 2)")
    ap.add_argument("--micro-repeats", type=int, default=2, help="(b, c) interleaved rounds, fastest kept")
    ap.add_argument("--knn-tasks", default="", help="(b) tasks for the accuracy table (default: all six)")
    ap.add_argument("--knn-obs-steps", type=int, default=100_000,
                    help="(b) random-action steps rolled out per task for the accuracy table (quick: 10k; 0: skip it)")
    ap.add_argument("--clock", choices=("cpu", "wall"), default="cpu", help="process CPU time or wall time")
    args = ap.parse_args(argv)
    if args.quick:
        args.steps = min(args.steps, 300)
    args.repeats = args.repeats or (2 if args.quick else 3)
    args.knn_buffers = [10_000, 100_000]
    args.knn_queries = [256] if args.quick else [256, 1024]
    args.knn_tasks = [t.strip() for t in args.knn_tasks.split(",")] if args.knn_tasks else registry.names()
    if args.quick:
        args.knn_obs_steps = min(args.knn_obs_steps, 10_000)
    args.relabel_rows = [100_000] if args.quick else [100_000, 1_000_000]
    global CLOCK
    CLOCK = time.process_time if args.clock == "cpu" else time.perf_counter
    torch.set_num_threads(1)
    print("$ " + " ".join([os.path.basename(sys.executable), "bench/agent.py", *argv]))
    print(f"python {platform.python_version()}, torch {torch.__version__}, threads {torch.get_num_threads()}, "
          f"{os.cpu_count()} cpus, {platform.machine()}; clock: {'process CPU' if args.clock == 'cpu' else 'wall'} "
          "time\n")
    t0 = time.perf_counter()
    for key in args.only.split(","):
        SECTIONS[key.strip()](args)
    print(f"total {time.perf_counter() - t0:.0f} s wall")
    return 0


if __name__ == "__main__":
    sys.exit(main())
