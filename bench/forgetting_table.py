"""The offline forgetting study: methods x the paper's two budgets per task x seeds, on agent banks, as tables.

    python bench/forgetting_table.py --tasks walker-walk,cheetah-run --methods flora,finetune,cotrain \
        --seeds 0,1,2,3,4 --out bench/results/forgetting

Per-task settings come from ``sweeps/paper_table.yaml`` (its ``cases``: the two budgets, ψ0's labels, rounds,
reward epochs and style) with the spec's ``base`` reward settings (200 initial epochs); everything else is the
offline defaults (agent bank of 30k steps, 1000 held-out pairs, EPIC on 2048 transitions). So the study runs
the paper's protocol on the offline tier, and every setting is printed with the table.

Every trial runs inline in this process (bank and ψ0 are built once per task and cached); each result is
appended to ``OUT/<task>.jsonl`` as it finishes (a crash keeps what finished; a rerun skips trials already
there). The table gives mean ± s.e. over seeds of chance-normalised retention, pref_acc/target, style_gain,
epic/original and epic/psi0, and per task and budget the paired differences flora - finetune in retention and
in epic/psi0 (same seed = same bank, ψ0 and labels) with their 95 % t-intervals. It measures; it tunes nothing.
``--table-only`` reprints the tables from the files.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
METHODS = ("flora", "finetune", "cotrain", "surf", "flora+surf")
KEYS = ("retention", "pref_acc/target", "style_gain", "epic/original", "epic/psi0")
# two-sided 95 % Student t quantiles by degrees of freedom (n - 1)
T95 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262}


def paper_cases(spec: Path = ROOT / "sweeps" / "paper_table.yaml") -> tuple[dict, dict]:
    """(per-task overrides with the budget symbols kept as {low, high}, the spec's base reward settings)."""
    import yaml

    data = yaml.safe_load(spec.read_text())
    return data["cases"]["env.name"], {"reward": data["base"].get("reward", {})}


def task_settings(task: str, cases: dict) -> tuple[list[int], dict]:
    """The paper's two budgets for ``task`` and the other per-task overrides (dotted keys)."""
    case = dict(cases[task])
    budgets = case.pop("query.budget")
    return [int(budgets["low"]), int(budgets["high"])], case


def mean_se(xs: list[float]) -> str:
    xs = [x for x in xs if math.isfinite(x)]
    if not xs:
        return "nan"
    m = statistics.fmean(xs)
    if len(xs) < 2:
        return f"{m:.3f}"
    return f"{m:.3f} ± {statistics.stdev(xs) / math.sqrt(len(xs)):.3f}"


def paired(rows: list[dict], budget: int, a: str = "flora", b: str = "finetune", key: str = "retention") -> str:
    """Mean of (a - b) over seeds that ran both, with its 95 % t-interval."""
    by = {(r["method"], r["config"]["seed"]): r["metrics"][key] for r in rows
          if r["config"]["query"]["budget"] == budget}
    diffs = [by[(a, s)] - by[(b, s)] for (m, s) in by if m == a and (b, s) in by]
    diffs = [d for d in diffs if math.isfinite(d)]
    if len(diffs) < 2:
        return f"n={len(diffs)}: too few paired seeds"
    m, se = statistics.fmean(diffs), statistics.stdev(diffs) / math.sqrt(len(diffs))
    h = T95.get(len(diffs) - 1, 1.96) * se
    verdict = f"{a} higher" if m - h > 0 else f"{b} higher" if m + h < 0 else "cannot tell"
    return f"{m:+.3f} [{m - h:+.3f}, {m + h:+.3f}] (n={len(diffs)}; {verdict})"


def table(task: str, rows: list[dict], budgets: list[int], methods: list[str]) -> str:
    lines = [f"### {task}", "", "| method | budget | n | " + " | ".join(KEYS) + " |",
             "|---|---|---|" + "---|" * len(KEYS)]
    if rows:
        psi0 = rows[0]["psi0"]["metrics"]
        lines.append(f"| ψ0 (before; pref_acc/original {psi0['pref_acc/original']:.3f}) | – | – | 1 | "
                     f"{psi0['pref_acc/target']:.3f} | 0 | {psi0['epic/original']:.3f} | 0 |")
    for b in budgets:
        for m in methods:
            sel = [r for r in rows if r["method"] == m and r["config"]["query"]["budget"] == b]
            if sel:
                lines.append(f"| {m} | {b} | {len(sel)} | " + " | ".join(mean_se([r["metrics"][k] for r in sel])
                                                                          for k in KEYS) + " |")
    lines.append("")
    for b in budgets:
        lines.append(f"- budget {b}: retention flora − finetune = {paired(rows, b)}; epic/psi0 flora − finetune = "
                     f"{paired(rows, b, key='epic/psi0')}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", default="walker-walk,cheetah-run,quadruped-walk,button-press,button-press-wall,"
                                       "drawer-close")
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--seeds", default="0,1,2,3,4")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="applied to every trial")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "forgetting"))
    ap.add_argument("--table-only", action="store_true")
    args = ap.parse_args(argv)

    import yaml

    from flora.config import trial_config, to_dict

    cases, base = paper_cases()
    tasks, methods = args.tasks.split(","), args.methods.split(",")
    seeds = [int(s) for s in args.seeds.split(",")]
    sets = {k: yaml.safe_load(v) for k, v in (s.split("=", 1) for s in args.set)}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for task in tasks:
        budgets, case = task_settings(task, cases)
        path = out / f"{task}.jsonl"
        rows = [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []
        done = {(r["method"], r["config"]["query"]["budget"], r["config"]["seed"]) for r in rows}
        order = sorted(methods, key=lambda m: "surf" in m)  # cheap methods first: a partial run still compares
        for m in ([] if args.table_only else order):
            for b in budgets:
                for s in seeds:
                    if (m, b, s) in done:
                        continue
                    cfg = trial_config({"env": {"name": task}, **base}, method=m, seed=s,
                                       **{"query.budget": b, **case, **sets})
                    if not rows:
                        print(f"{task}: {json.dumps(to_dict(cfg), default=str)}", flush=True)
                    t0 = time.perf_counter()
                    from flora.trial import run_offline_trial

                    r = run_offline_trial(cfg)
                    r.pop("probe", None)
                    r.pop("reward_state", None)  # the adapted weights: not part of the table's record
                    r["wall_s"] = time.perf_counter() - t0
                    rows.append(r)
                    with path.open("a") as fh:
                        fh.write(json.dumps(r, default=float) + "\n")
                    print(f"{task} {m:10s} b={b:<4d} seed={s}: retention {r['metrics']['retention']:.3f} "
                          f"target {r['metrics']['pref_acc/target']:.3f} ({r['wall_s']:.0f} s)", flush=True)
        print(table(task, rows, budgets, methods) + "\n", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
