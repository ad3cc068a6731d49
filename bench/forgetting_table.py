"""The offline forgetting study of issue #3: methods x budgets x seeds on one task, as a table.

    python bench/forgetting_table.py --env walker --budgets 50,200 --seeds 0,1,2 --out forgetting.jsonl

Runs every trial inline in this process (bank and ψ0 are built once and cached), appends each result
to ``--out`` as it finishes (a crash keeps what finished; a rerun skips trials already in the file),
and prints mean ± standard error over seeds of retention, pref_acc/original, pref_acc/target,
epic/original and epic/target, with ψ0's values for reference. It measures; it tunes nothing.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

METHODS = ("flora", "finetune", "surf", "flora+surf", "cotrain")
KEYS = ("retention", "pref_acc/original", "pref_acc/target", "epic/original", "epic/target")


def mean_se(xs: list[float]) -> str:
    m = sum(xs) / len(xs)
    if len(xs) < 2:
        return f"{m:.3f}"
    se = math.sqrt(sum((x - m) ** 2 for x in xs) / (len(xs) - 1) / len(xs))
    return f"{m:.3f} ± {se:.3f}"


def table(rows: list[dict], budgets: list[int], methods: list[str]) -> str:
    lines = ["| method | budget | n | " + " | ".join(KEYS) + " |", "|---|---|---|" + "---|" * len(KEYS)]
    psi0 = rows[0]["psi0"]["metrics"] if rows else {}
    lines.append("| ψ0 (before) | – | – | 1 | " + " | ".join(f"{psi0.get(k, float('nan')):.3f}" for k in KEYS[1:]) + " |")
    for b in budgets:
        for m in methods:
            sel = [r for r in rows if r["method"] == m and r["config"]["query"]["budget"] == b]
            if not sel:
                continue
            cells = [mean_se([r["metrics"][k] for r in sel]) for k in KEYS]
            lines.append(f"| {m} | {b} | {len(sel)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", default="walker")
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--budgets", default="50,200")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--out", default="forgetting.jsonl")
    args = ap.parse_args(argv)

    import yaml

    from flora.config import trial_config
    from flora.trial import run_offline_trial

    methods = args.methods.split(",")
    budgets = [int(b) for b in args.budgets.split(",")]
    seeds = [int(s) for s in args.seeds.split(",")]
    sets = {k: yaml.safe_load(v) for k, v in (s.split("=", 1) for s in args.set)}
    out = Path(args.out)
    rows = [json.loads(line) for line in out.read_text().splitlines()] if out.exists() else []
    done = {(r["method"], r["config"]["query"]["budget"], r["config"]["seed"]) for r in rows}
    # Cheap methods first, so a partial run already holds a complete comparison of them.
    order = sorted(methods, key=lambda m: "surf" in m)
    for b in budgets:
        for m in order:
            for s in seeds:
                if (m, b, s) in done:
                    continue
                cfg = trial_config({"env": {"name": args.env}}, method=m, seed=s, **{"query.budget": b}, **sets)
                t0 = time.perf_counter()
                r = run_offline_trial(cfg)
                r.pop("probe", None)
                rows.append(r)
                with out.open("a") as fh:
                    fh.write(json.dumps(r, default=float) + "\n")
                print(f"{m:10s} b={b:<4d} seed={s}: retention {r['metrics']['retention']:.3f} "
                      f"target {r['metrics']['pref_acc/target']:.3f} ({time.perf_counter() - t0:.0f} s)", flush=True)
    print(table(rows, budgets, methods))
    return 0


if __name__ == "__main__":
    sys.exit(main())
