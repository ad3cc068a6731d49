"""Sweep controller + logging overhead as a % of trial time, on quickstart-sized trials.

One run: the controller drives ``--trials`` real offline trials of a spec (default sweeps/quickstart.yaml)
through the InlineExecutor against fresh sqlite stores (Optuna + MLflow, the default deployment), and
reports, from the controller's own clocks:

  ask      study.ask (sampling)                       tell     study.tell
  storage  trial snapshots, user attrs, recovery      mlflow   MlflowClient calls on the controller's thread
  trial    trial wall time, minus the controller callbacks that ran inside it (inline progress: the
           per-round MLflow buffer and pruning checks)

MLflow writes nobody waits for (params at trial start, live metric flushes, the results/seed<k>.json
artifacts, flora.pareto tags) run on a background thread and are printed apart.

overhead % = (ask + tell + storage + mlflow) / trial; target <= 2 %. Grid points that only differ in
fields their method ignores are told from an identical earlier trial without running (tag
flora.reused_from); their bookkeeping is overhead with no trial time, so the % is also printed for the
trials that ran (their ask + the rest, minus the reused trials' own costs). Opening/migrating the stores is a
one-off per sweep and is printed separately, as is the bank/ψ0 build of the first trial (done before
timing starts, in a warm-up trial that is not counted). Everything else of the controller loop
(building configs, tqdm) is reported as "other" = controller wall - trial - listed costs - setup.

Run: ``.venv/bin/python bench/sweep_overhead.py [--spec sweeps/quickstart.yaml] [--trials 6]``
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import tempfile
import time
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spec", default=str(ROOT / "sweeps" / "quickstart.yaml"))
    ap.add_argument("--trials", type=int, default=6)
    ap.add_argument("--storage", default=None, help="Optuna storage URL (default: a fresh sqlite file)")
    ap.add_argument("--tracking-uri", default=None, help="MLflow URI (default: a fresh sqlite file)")
    args = ap.parse_args()

    from flora.config import trial_config
    from flora.trial import run_offline_trial
    from orchestration.executors import InlineExecutor
    from sweeps.controller import SweepController
    from sweeps.space import resolve
    from sweeps.spec import load_spec

    tmp = Path(tempfile.mkdtemp(prefix="flora-bench-"))
    os.environ.setdefault("FLORA_CACHE", str(tmp / "cache"))
    sweep = load_spec(args.spec)
    sweep = dataclasses.replace(sweep, name=f"bench-{uuid.uuid4().hex[:6]}", run_cap=args.trials, seeds=sweep.seeds[:1])

    t0 = time.perf_counter()
    run_offline_trial(trial_config(resolve(sweep.base, list(sweep.dims), {}, sweep.seeds[0])))  # builds bank + ψ0
    warm = time.perf_counter() - t0

    storage = args.storage or f"sqlite:///{tmp}/optuna.db"
    tracking = args.tracking_uri or f"sqlite:///{tmp}/mlflow.db"
    ctl = SweepController(sweep, storage, tracking, InlineExecutor(), progress=False)
    t0 = time.perf_counter()
    result = ctl.run()
    wall = time.perf_counter() - t0

    t = result.timings
    trial = t["trial_wall"] - t["progress"]  # inline: progress callbacks run inside the trial's clock
    costs = {k: t[k] for k in ("ask", "tell", "storage", "mlflow")}
    over = sum(costs.values())
    other = wall - t["setup_s"] - t["trial_wall"] - (over - (t["progress"]))
    n = result.complete + result.pruned
    print(f"spec {Path(args.spec).name}, {n} trials (method {sweep.method}), stores: {storage} | {tracking}")
    print(f"warm-up trial (bank + psi0 build, not counted): {warm:.1f} s")
    print(f"setup (open study, MLflow experiment + parent run): {t['setup_s']:.2f} s")
    print(f"trial time: {trial:.2f} s total, {trial / max(n, 1):.2f} s per trial")
    for k, v in costs.items():
        print(f"  {k:8s} {v * 1000:8.1f} ms total  {v * 1000 / max(n, 1):7.1f} ms/trial  {100 * v / trial:6.2f} %")
    print(f"  other    {max(other, 0) * 1000:8.1f} ms total  (config building, bookkeeping)")
    bg = t.get("mlflow_background", 0.0)
    print(f"  (off the controller's path: {bg * 1000:.1f} ms of MLflow writes on the background thread = "
          f"{100 * bg / trial:.2f} %, competing with the trial for the CPUs its threads use)")
    print(f"overhead (ask + tell + storage + mlflow) = {100 * over / trial:.2f} % of trial time (target <= 2 %)")
    ran = n - result.reused
    print(f"  of which {result.reused} reused trials (told without running): {t['reuse'] * 1000:.1f} ms; the {ran} trials "
          f"that ran: {100 * (over - t['reuse']) / trial:.2f} %, {(over - t['reuse']) * 1000 / max(ran, 1):.1f} ms each "
          f"(ask of the reused ones included) for {trial / max(ran, 1):.2f} s of trial each")
    print(f"controller wall {wall:.2f} s = setup {t['setup_s']:.2f} + trials {trial:.2f} + the rest")
    return 0


if __name__ == "__main__":
    sys.exit(main())
