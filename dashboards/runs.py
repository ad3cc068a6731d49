"""``flora report-runs RUN_DIR... --out DIR``: curves of `flora train` runs that are not in a sweep.

Each RUN_DIR holds the ``result.json`` written by ``flora train``. Runs are grouped by method (SAC on
the true reward shows as ``sac/original``); per group and evaluation metric the figure draws the mean
over runs with a ± standard-error band against env steps, and ``curves.md`` gives the same numbers
as a table. This is how the README's cheetah-run SAC curve is made.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

METRICS = ("eval/original_return", "eval/style_return", "eval/success_rate")


def load_runs(dirs: list[str]) -> dict[str, list[dict[str, Any]]]:
    groups: dict[str, list[dict[str, Any]]] = {}
    for d in dirs:
        path = Path(d) / "result.json"
        try:
            result = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise ValueError(f"{path}: not a finished `flora train` run ({exc})") from None
        groups.setdefault(f"{result['method']} on {result['config']['env']['name']}", []).append(result)
    return groups


def curve_stats(results: list[dict[str, Any]], key: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """(steps every run evaluated, mean, standard error, runs) of ``key``."""
    per = [{c["step"]: c[key] for c in r["curve"] if key in c} for r in results]
    steps = sorted(set.intersection(*(set(p) for p in per))) if per else []
    vals = np.array([[p[s] for s in steps] for p in per], float)
    n = len(per)
    se = vals.std(0, ddof=1) / math.sqrt(n) if n > 1 else np.zeros(len(steps))
    return np.array(steps), vals.mean(0), se, n


def report_runs(dirs: list[str], out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = load_runs(dirs)
    keys = [k for k in METRICS if any(k in c for rs in groups.values() for r in rs for c in r["curve"])]
    out.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, len(keys), figsize=(4.6 * len(keys), 3.4), squeeze=False)
    lines = ["# flora train runs", ""]
    for c, key in enumerate(keys):
        ax = axes[0][c]
        lines += [f"## {key}", "", "| run group | runs | " + " | ".join(["step", "mean ± s.e."]) + " |", "|---|---:|---:|---:|"]
        for name, results in sorted(groups.items()):
            steps, mean, se, n = curve_stats(results, key)
            if not len(steps):
                continue
            ax.plot(steps, mean, label=f"{name} (n={n})")
            ax.fill_between(steps, mean - se, mean + se, alpha=0.2, linewidth=0)
            lines += [f"| {name} | {n} | {int(s):,} | {m:.1f} ± {e:.1f} |" for s, m, e in zip(steps, mean, se)]
        ax.set_title(key, fontsize=10)
        ax.set_xlabel("env steps")
        ax.grid(alpha=0.3)
        lines.append("")
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    png = out / "curves.png"
    fig.savefig(png, dpi=110)
    plt.close(fig)
    (out / "curves.md").write_text("\n".join(lines) + "\n")
    return png


def add_runs_parser(subparsers) -> None:
    p = subparsers.add_parser("report-runs", help="curves (mean ± s.e.) of `flora train` run directories")
    p.add_argument("runs", nargs="+", metavar="RUN_DIR", help="directories written by `flora train --out`")
    p.add_argument("--out", required=True, metavar="DIR")
    p.set_defaults(func=cmd_report_runs)


def cmd_report_runs(args) -> int:
    try:
        png = report_runs(args.runs, Path(args.out))
    except ValueError as exc:
        print(f"flora: error: {exc}", file=sys.stderr)
        return 2
    print(f"report-runs: {png} and {png.with_name('curves.md')}")
    return 0
