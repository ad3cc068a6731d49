"""Ray orchestration overhead, in one run.

1. **Ray vs inline**: the same offline trial (default sizes, ``--budget`` 100) with bank and ψ0
   already cached, once inline and once through :class:`orchestration.ray_executor.RayExecutor`.
   Prints the ratio (target <= 1.2x) and the fixed costs that make the difference: ``ray.init``,
   placement-group creation, actor start-up (process + ``import torch`` + loading ψ0 in the learner),
   and remote-call / object-transfer time.
1b. **Warm hosts**: ``--warm-trials`` trials in a row on ONE RayExecutor (the first on a fresh host, the rest on
   the host it leaves: no placement group, no process start), each next to an inline run of the same trial;
   prints the fresh and the warm ratio (target <= 1.1x) and whether every Ray trial matched inline bitwise.
2. **Collection speed-up**: ``collect_bank`` on ``--collect-env`` (drawer-close, the slowest task)
   with 1 vs 2 env-worker actors, workers already started (start-up is printed apart).

Run from the repo root::

    python bench/orchestration.py                      # defaults below
    python bench/orchestration.py --budget 100 --bank-steps 30000 --collect-steps 20000 --repeats 3

Ray: a local one is started (``num_cpus`` = ``--num-cpus``) unless ``RAY_ADDRESS`` is set. The
cache goes to ``--cache`` (default: a temporary directory, filled by an untimed warm-up trial).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default="walker-walk", help="task of the trial benchmark")
    p.add_argument("--budget", type=int, default=100)
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--bank-steps", type=int, default=30_000)
    p.add_argument("--psi0-queries", type=int, default=500)
    p.add_argument("--eval-pairs", type=int, default=2000)
    p.add_argument("--epic-transitions", type=int, default=2048)
    p.add_argument("--repeats", type=int, default=1, help="timed trials per executor (median reported)")
    p.add_argument("--collect-env", default="drawer-close")
    p.add_argument("--collect-steps", type=int, default=20_000)
    p.add_argument("--num-cpus", type=int, default=2, help="CPUs of the local Ray (ignored with RAY_ADDRESS)")
    p.add_argument("--niceness", type=int, default=0,
                   help="nice value of Ray worker processes (Ray's own default is 15, which starves them on a "
                        "shared machine and measures the neighbours, not Ray); -1 keeps Ray's default")
    p.add_argument("--cache", default="", help="FLORA_CACHE to use (default: a fresh temporary directory)")
    p.add_argument("--warm-trials", type=int, default=4, help="trials in a row on one executor (warm hosts)")
    p.add_argument("--skip-trial", action="store_true")
    p.add_argument("--skip-warm", action="store_true")
    p.add_argument("--skip-collect", action="store_true")
    p.add_argument("--json", default="", help="also write the numbers to this file")
    return p.parse_args(argv)


def trial_dict(a: argparse.Namespace) -> dict:
    return {"env": {"name": a.env}, "bank": {"steps": a.bank_steps}, "psi0": {"queries": a.psi0_queries},
            "query": {"budget": a.budget, "rounds": a.rounds},
            "eval": {"pairs": a.eval_pairs, "epic_transitions": a.epic_transitions},
            # one thread on both sides: auto would give the inline trial every core and the Ray learner the one
            # CPU it reserves, and the ratio would measure threads, not orchestration
            "resources": {"learner_threads": 1}}


def timed_ray_trial(ex, key: str, cfg: dict) -> tuple[float, dict]:
    """(wall seconds from submit to outcome, result) of one trial on executor ``ex``."""
    from orchestration.executors import TrialRequest

    t = time.perf_counter()
    ex.submit(TrialRequest(key, cfg))
    out: list = []
    while not out:
        out = ex.poll(1.0)
    wall = time.perf_counter() - t
    if not out[0].ok:
        raise SystemExit(f"Ray trial failed: {out[0].error}")
    return wall, out[0].result


def bench_trial(a: argparse.Namespace, ray_init_s: float) -> dict:
    from flora.config import trial_config
    from flora.trial import run_offline_trial
    from orchestration.ray_executor import RayExecutor

    cfg = trial_dict(a)
    t = time.perf_counter()
    run_offline_trial(trial_config(cfg))  # warm-up: builds (or finds) the cached bank and ψ0; untimed
    print(f"warm-up (cache build) {time.perf_counter() - t:.1f} s")

    inline, ray_walls, r_inline, r_ray = [], [], None, None
    for i in range(a.repeats):  # interleaved, so drifting machine load hits both executors alike
        roles = TimedInlineRoles()
        t = time.perf_counter()
        r_inline = run_offline_trial(trial_config(cfg), roles=roles)
        inline.append(time.perf_counter() - t)
        with RayExecutor(1) as ex:
            wall, r_ray = timed_ray_trial(ex, f"bench{i}", cfg)
            ray_walls.append(wall)
    assert r_ray is not None and r_inline is not None
    same = r_ray["metrics"] == r_inline["metrics"]

    orch = r_ray["orchestration"]
    calls = orch["calls"]
    n_calls = sum(c["n"] for c in calls.values())
    tiny = calls.get("oracle.get_attr", {"n": 0, "s": 0.0})
    per_call = tiny["s"] / tiny["n"] if tiny["n"] else float("nan")
    t_in, t_ray = statistics.median(inline), statistics.median(ray_walls)
    starts = {k: v["s"] for k, v in orch["start"].items()}
    return {
        "inline_s": t_in, "ray_s": t_ray, "ratio": t_ray / t_in, "ratio_with_init": (t_ray + ray_init_s) / t_in,
        "ray_init_s": ray_init_s, "pg_wait_s": orch["pg_wait_s"], "coordinator_start_s": orch["coordinator_start_s"],
        "role_start_s": starts, "remote_calls": n_calls, "small_call_latency_ms": 1000 * per_call,
        "call_latency_total_s": n_calls * per_call,
        "learner_update_s": {"inline": roles.seconds.get("update", 0.0), "ray": calls["learner.update"]["s"]},
        "learner_reward_s": {"inline": roles.seconds.get("reward", 0.0), "ray": calls["learner.reward"]["s"]},
        "setup_s": {"inline": r_inline["setup_s"], "ray": r_ray["setup_s"]}, "identical_metrics": same,
        "transfer_mb_per_s": transfer_rate(),
    }


def bench_warm(a: argparse.Namespace) -> dict:
    """Trials in a row on one executor, each interleaved with the same trial inline (bank and ψ0 cached)."""
    from flora.config import trial_config
    from flora.trial import run_offline_trial
    from orchestration.ray_executor import RayExecutor

    cfg = trial_dict(a)
    run_offline_trial(trial_config(cfg))  # warm-up: bank and ψ0 cached; untimed
    inline, ray_walls, identical, reused = [], [], [], []
    with RayExecutor(1, reuse_hosts=True) as ex:
        for i in range(a.warm_trials):
            t = time.perf_counter()
            r_inline = run_offline_trial(trial_config(cfg))
            inline.append(time.perf_counter() - t)
            wall, result = timed_ray_trial(ex, f"warm{i}", cfg)
            ray_walls.append(wall)
            identical.append(result["metrics"] == r_inline["metrics"])
            reused.append(bool(result["orchestration"].get("reused_host")))
    warm = [r / i for r, i, w in zip(ray_walls, inline, reused) if w]
    return {"inline_s": inline, "ray_s": ray_walls, "reused": reused, "identical_metrics": all(identical),
            "fresh_ratio": ray_walls[0] / inline[0],
            "warm_ratio_median": statistics.median(warm) if warm else float("nan"),
            "warm_ratio_range": [min(warm), max(warm)] if warm else []}


class _TimedLearner:
    """Inline learner wrapper that adds up the time spent in each method (to compare with Ray's)."""

    def __init__(self, inner, seconds: dict):
        self._inner, self._seconds = inner, seconds

    def __getattr__(self, name):
        attr = getattr(self._inner, name)
        if not callable(attr):
            return attr

        def timed(*args, **kwargs):
            t = time.perf_counter()
            try:
                return attr(*args, **kwargs)
            finally:
                self._seconds[name] = self._seconds.get(name, 0.0) + time.perf_counter() - t
        return timed


class TimedInlineRoles:
    """InlineRoles whose learner is timed per method."""

    def __init__(self):
        from flora.roles import InlineRoles

        self._inline, self.seconds = InlineRoles(), {}

    def env_workers(self, specs):
        return self._inline.env_workers(specs)

    def learner(self, spec):
        return _TimedLearner(self._inline.learner(spec), self.seconds)

    def oracle(self, spec):
        return self._inline.oracle(spec)

    def release(self, role):
        return None


def transfer_rate(mb: int = 64) -> float:
    """Object-store put+get of an ``mb`` MB float32 array (one copy each way), in MB/s."""
    import numpy as np
    import ray

    x = np.random.default_rng(0).standard_normal(mb * 2**20 // 4).astype(np.float32)
    t = time.perf_counter()
    ref = ray.put(x)
    y = ray.get(ref)
    dt = time.perf_counter() - t
    assert y.shape == x.shape
    del ref
    return mb / dt


def bench_collect(a: argparse.Namespace) -> dict:
    import ray
    from ray.util.placement_group import placement_group, remove_placement_group

    from flora.config import ResourcesConfig
    from flora.preferences.bank import collect_bank
    from flora.roles import WorkerSpec
    from orchestration.ray_roles import RayRoles, trial_bundles

    out = {}
    for n in (1, 2):
        # Only the env-worker bundles matter here; the others are kept tiny so 2 x 0.9 CPU fit 2 cores.
        res = ResourcesConfig(env_workers=n, cpus_per_env_worker=0.9 if a.num_cpus <= 2 else 1.0,
                              learner_cpus=0.01, oracle_cpus=0.01, coordinator_cpus=0.01)
        pg = placement_group(trial_bundles(res), strategy="PACK", name=f"flora-bench-collect{n}")
        try:
            ray.get(pg.ready(), timeout=120)
            roles = RayRoles(pg, res, f"flora-bench-collect{n}", start_timeout_s=120, call_timeout_s=3600)
            t = time.perf_counter()
            workers = roles.env_workers([WorkerSpec(a.collect_env, 0, i) for i in range(n)])
            for w in workers:
                w._wait_ready()
            start = time.perf_counter() - t
            t = time.perf_counter()
            bank = collect_bank(a.collect_env, a.collect_steps, "noisy", 0, workers=workers, progress=False)
            out[n] = {"start_s": start, "collect_s": time.perf_counter() - t, "steps": len(bank)}
            for w in workers:
                roles.release(w)
        finally:
            remove_placement_group(pg)
    out["speedup"] = out[1]["collect_s"] / out[2]["collect_s"]
    return out


def main(argv=None) -> int:
    a = parse_args(argv)
    os.environ["FLORA_CACHE"] = a.cache or tempfile.mkdtemp(prefix="flora-bench-")
    import ray

    t = time.perf_counter()
    if os.environ.get("RAY_ADDRESS"):
        ray.init(address=os.environ["RAY_ADDRESS"])
    else:
        extra = {} if a.niceness < 0 else {"_system_config": {"worker_niceness": a.niceness}}
        ray.init(num_cpus=a.num_cpus, include_dashboard=False, log_to_driver=False, **extra)
    ray_init_s = time.perf_counter() - t
    results: dict = {"ray_init_s": ray_init_s, "cpus": ray.cluster_resources().get("CPU"), "niceness": a.niceness,
                     "load_before": os.getloadavg()[0]}
    try:
        if not a.skip_trial:
            r = results["trial"] = bench_trial(a, ray_init_s)
            print(f"\n== offline trial, {a.env}, budget {a.budget}, bank+ψ0 cached ({a.repeats} run(s), median) ==")
            print(f"inline {r['inline_s']:.2f} s | ray {r['ray_s']:.2f} s | ratio {r['ratio']:.2f}x "
                  f"(target <= 1.2x) | with ray.init {r['ratio_with_init']:.2f}x | identical metrics: "
                  f"{r['identical_metrics']}")
            print("fixed costs of the Ray trial:")
            print(f"  ray.init (once per process)     {r['ray_init_s']:.2f} s")
            print(f"  placement group created+ready   {r['pg_wait_s']:.2f} s")
            print(f"  coordinator actor start         {r['coordinator_start_s']:.2f} s")
            for k, v in r["role_start_s"].items():
                print(f"  {k} actor start (incl. imports) {v:.2f} s")
            print(f"  remote calls                    {r['remote_calls']} x {r['small_call_latency_ms']:.1f} ms "
                  f"= {r['call_latency_total_s']:.2f} s latency")
            print(f"  object transfer                 {r['transfer_mb_per_s']:.0f} MB/s put+get")
            print(f"  learner.update (compute)        inline {r['learner_update_s']['inline']:.2f} s | "
                  f"ray {r['learner_update_s']['ray']:.2f} s")
            print(f"  learner.reward (eval calls)     inline {r['learner_reward_s']['inline']:.2f} s | "
                  f"ray {r['learner_reward_s']['ray']:.2f} s")
            print(f"  setup (bank load, ψ0 lookup)    inline {r['setup_s']['inline']:.2f} s | "
                  f"ray {r['setup_s']['ray']:.2f} s")
        if not a.skip_warm:
            w = results["warm"] = bench_warm(a)
            print(f"\n== warm hosts: {a.warm_trials} trials in a row on one executor, each next to an inline run ==")
            for i, (ti, tr, re) in enumerate(zip(w["inline_s"], w["ray_s"], w["reused"])):
                print(f"  trial {i}: inline {ti:.2f} s | ray {tr:.2f} s ({tr / ti:.2f}x, "
                      f"{'warm host' if re else 'fresh host'})")
            rng = w["warm_ratio_range"]
            print(f"fresh {w['fresh_ratio']:.2f}x | warm median {w['warm_ratio_median']:.2f}x"
                  + (f" (range {rng[0]:.2f}-{rng[1]:.2f})" if rng else "")
                  + f" (target <= 1.1x) | identical metrics: {w['identical_metrics']}")
        if not a.skip_collect:
            c = results["collect"] = bench_collect(a)
            print(f"\n== bank collection, {a.collect_env}, {a.collect_steps} steps, env-worker actors ==")
            for n in (1, 2):
                print(f"  {n} worker(s): collect {c[n]['collect_s']:.2f} s (start-up {c[n]['start_s']:.2f} s)")
            print(f"  speed-up 2 vs 1 workers: {c['speedup']:.2f}x")
    finally:
        ray.shutdown()
    results["load_after"] = os.getloadavg()[0]
    print(f"\nmachine: {os.cpu_count()} cores, 1-min load {results['load_before']:.1f} before / "
          f"{results['load_after']:.1f} after (load above the core count means other processes share the "
          f"CPUs: both ratios then measure the neighbours too)")
    if a.json:
        Path(a.json).write_text(json.dumps(results, indent=2, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
