"""Sweep summaries: the best trials or Pareto set as rows, CSV text, hypervolume history, and the
text the CLI prints (docs/reference-notes.md, 'MLflow layout').
Used by the controller (parent-run artifacts) and by ``flora sweep status|pareto``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from statistics import fmean as _mean
from orchestration import store_layout as layout


@dataclass
class SweepResult:
    """What a finished (or stopped) run of the controller reports."""

    study_name: str
    storage: str
    tracking_uri: str
    experiment_id: str
    parent_run_id: str
    complete: int
    pruned: int
    failed: int
    best: list[dict]
    wall_s: float
    timings: dict[str, float]
    reused: int = 0  # trials told from an identical earlier computation (sweeps.space.effective_key)
    interrupted: int = 0  # FAIL trials whose controller stopped (or that were withdrawn): rerun, not failures
    run_cap: int = 0
    missing: int = 0  # run_cap - (COMPLETE + PRUNED) when the sweep ended; > 0: flora sweep run exits 3
    given_up: list[dict] = field(default_factory=list)  # grid points whose retries are used up (sweeps.recovery)
    unit: str = "trials"  # what run_cap counts: "grid points" for grid/bruteforce sweeps


def aggregate(results: list[dict], metric_names: list[str]) -> tuple[list[float], dict[str, float]]:
    """Replicate results -> (objective values = mean over seeds, the ``final/*``, ``psi0/*`` metrics to log).

    With several seeds each objective also gets ``final/<name>/std``.
    """
    from flora.trial import final_metrics

    per_seed = [final_metrics(r) for r in results]
    names = set.intersection(*(set(m) for m in per_seed))
    finals = {f"final/{k}": _mean([m[k] for m in per_seed]) for k in sorted(names)}
    if len(per_seed) > 1:
        for k in metric_names:
            if f"final/{k}" in finals:
                mu = finals[f"final/{k}"]
                finals[f"final/{k}/std"] = math.sqrt(_mean([(m[k] - mu) ** 2 for m in per_seed]))
    psi0 = [r.get("psi0", {}).get("metrics", {}) for r in results]
    for k in sorted(set.intersection(*(set(p) for p in psi0))):
        finals[f"psi0/{k}"] = _mean([float(p[k]) for p in psi0])
    finals["adapter/trainable_params"] = float(results[0].get("trainable_params", 0))
    return [finals.get(f"final/{k}", math.nan) for k in metric_names], finals


class StepMeans:
    """Per-round metrics of a trial's replicates -> one mean dict per step, once every seed reported it.

    ``add(key, step, metrics)`` returns the mean over the ``n`` replicates (metrics all of them have)
    when ``key`` was the last one missing at ``step``, else None. Contract: a replicate reports at most
    one record per step (the online trial merges its feedback, eval and episode metrics of a step).
    """

    def __init__(self, n: int):
        self.n = n
        self._at: dict[int, dict[str, dict]] = {}

    def add(self, key: str, step: int, metrics: dict) -> dict[str, float] | None:
        bucket = self._at.setdefault(step, {})
        bucket[key] = metrics
        if len(bucket) < self.n:
            return None
        del self._at[step]
        names = set.intersection(*(set(m) for m in bucket.values()))
        return {k: _mean([float(m[k]) for m in bucket.values()]) for k in names}


def nondominated(values: dict[int, list[float]], directions: list[str]) -> set[int]:
    """Trial numbers whose values no other trial dominates (one objective: every trial tied for best)."""
    import numpy as np

    if not values:
        return set()
    numbers = list(values)
    sign = np.array([-1.0 if d == "maximize" else 1.0 for d in directions])
    loss = np.array([values[n] for n in numbers], dtype=float) * sign
    le = (loss[:, None, :] <= loss[None, :, :]).all(-1)
    lt = (loss[:, None, :] < loss[None, :, :]).any(-1)
    dominated = (le & lt).any(0)  # dominated[i]: some j is no worse everywhere and better somewhere
    return {n for n, d in zip(numbers, dominated) if not d}


def dial_series(results: list[dict]) -> dict[int, dict[str, float]]:
    """The alpha dial (``eval.alphas``) as ``dial/<metric>`` per step = scale in percent of alpha, mean over seeds.

    This is how the alpha ablation reaches alpha/r = 0 (AdapterConfig needs alpha > 0): one adapter trained
    at alpha, evaluated at scales 0, 0.25, ... (scale 0 = ψ0 itself).
    """
    series: dict[int, dict[str, list[float]]] = {}
    for r in results:
        for point in r.get("alpha_dial") or []:
            at = series.setdefault(int(round(float(point["scale"]) * 100)), {})
            for k, v in point.items():
                if k != "scale":
                    at.setdefault(f"dial/{k}", []).append(float(v))
    return {step: {k: _mean(v) for k, v in m.items()} for step, m in series.items()}


def parent_params(sweep) -> dict[str, str]:
    """The sweep's own settings as MLflow params of its parent run, so the compare view lines sweeps up by how
    they searched: the method, seeds, objectives and one ``space.<name>`` per parameter (the run cap, which a
    resumed sweep may raise, is the metric ``sweep/run_cap``: MLflow params never change once written)."""
    out = {"sweep.method": sweep.method, "sweep.mode": sweep.mode, "sweep.seeds": ",".join(map(str, sweep.seeds)),
           "sweep.sampler_seed": str(sweep.seed),
           "sweep.objectives": ", ".join(f"{n}:{g}" for n, g in sweep.objectives)}
    for d in sweep.dims:
        if d.kind == "constant":
            text = repr(d.value)
        elif d.kind == "categorical":
            text = "{" + ", ".join(map(str, d.choices)) + "}"
        else:
            text = f"[{d.low}, {d.high}]" + (" log" if d.log else "") + (f" step {d.step}" if d.step else "")
        out[f"space.{d.name}"] = text[:500]  # MLflow's param value limit is far above any real space
    return out


def parent_metrics(study, metric_names: list[str], directions: list[str]) -> dict[str, float]:
    """Summary metrics of the parent run: trial counts by state, the best value of each objective (over the
    Pareto set for several), and the single-objective best trial's headline metrics (its user attributes)."""
    from optuna.trial import TrialState

    trials = study.get_trials(deepcopy=False)
    out = {f"sweep/trials_{s.name.lower()}": float(sum(t.state == s for t in trials))
           for s in (TrialState.COMPLETE, TrialState.PRUNED, TrialState.FAIL)}
    done = [t for t in trials if t.state == TrialState.COMPLETE and t.values]
    if not done:
        return out
    chosen = study.best_trials if len(directions) > 1 else [study.best_trial]
    for i, (name, goal) in enumerate(zip(metric_names, directions)):
        values = [t.values[i] for t in chosen if math.isfinite(t.values[i])]
        if values:
            out[f"best/{name}"] = max(values) if goal == "maximize" else min(values)
    if len(directions) == 1:
        for k in layout.HEADLINE_METRICS:
            v = study.best_trial.user_attrs.get(k)
            if isinstance(v, (int, float)) and math.isfinite(v):
                out[f"best_trial/{k}"] = float(v)
    return out


def log_parent_summary(tracker, parent_id: str, study, metric_names: list[str], directions: list[str],
                       best: list[dict], sweep=None) -> None:
    """Parent run: the sweep's settings as params (:func:`parent_params`), summary metrics
    (:func:`parent_metrics`), ``pareto.csv`` (MO) or ``best.csv`` (SO), and the ``sweep/hypervolume`` history (MO)."""
    from mlflow.entities import Metric, Param
    from optuna.trial import TrialState

    now = int(time.time() * 1000)
    summary = parent_metrics(study, metric_names, directions)
    params = []
    if sweep is not None:
        summary["sweep/run_cap"] = float(sweep.run_cap)
        with tracker.timed():
            have = tracker.client.get_run(parent_id).data.params
        # MLflow refuses to change a param: a resumed sweep writes only the ones its parent does not hold yet
        params = [Param(k, v) for k, v in parent_params(sweep).items() if k not in have]
    metrics = [Metric(k, v, now, 0) for k, v in summary.items()]
    with tracker.timed():
        tracker.client.log_batch(parent_id, metrics=metrics, params=params)
    if not best:
        return
    mo = len(directions) > 1
    tracker.log_text(parent_id, rows_to_csv(best, metric_names), "pareto.csv" if mo else "best.csv")
    if mo:
        done = sorted(study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)),
                      key=lambda t: (t.datetime_complete or t.datetime_start, t.number))
        hv = hypervolume_history([t.values for t in done], directions)
        tracker.log_series(parent_id, "sweep/hypervolume", list(enumerate(hv, start=1)))


def best_rows(study, metric_names: list[str], top: int = 10) -> list[dict]:
    """The Pareto set (multi-objective) or the ``top`` best trials, as flat rows for printing and CSV."""
    from optuna.trial import TrialState

    done = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    if not done:
        return []
    if len(study.directions) > 1:
        chosen = sorted(study.best_trials, key=lambda t: t.number)
    else:
        sign = -1.0 if study.direction.name == "MAXIMIZE" else 1.0
        fresh = [t for t in done if layout.REUSED_FROM not in t.user_attrs]
        chosen = sorted(fresh, key=lambda t: (sign * t.value, t.number))[:top]
    rows = []
    for t in chosen:
        if layout.REUSED_FROM in t.user_attrs:  # the same computation as an earlier trial: list that one
            continue
        row = {"number": t.number, **dict(zip(metric_names, t.values))}
        row.update({f"params.{k}": v for k, v in sorted(t.params.items())})
        row["retry_of"] = t.user_attrs.get("retry_of", "")
        row["mlflow_run_id"] = t.user_attrs.get("mlflow_run_id", "")
        rows.append(row)
    return rows


def tradeoff_lines(study) -> list[str]:
    """Per method: chance-normalised retention of the original task against the style gain (docs/metrics.md),
    medians and ranges over the study's COMPLETE trials (reused grid points counted once), from the headline
    user attributes the controller stores."""
    import statistics

    from optuna.trial import TrialState

    by: dict[str, list] = {}
    for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)):
        if layout.REUSED_FROM not in t.user_attrs and "retention" in t.user_attrs and "style_gain" in t.user_attrs:
            by.setdefault(str(t.params.get("method", "all")), []).append(t)
    if not by:
        return ["no COMPLETE trial has both retention and style_gain (retention is undefined where ψ0 is at chance)"]

    def cell(values: list[float]) -> str:
        return f"{statistics.median(values):+.3f} ({min(values):+.3f} .. {max(values):+.3f})"

    width = max(len(m) for m in by)
    out = [f"{'method':<{width}}  trials  retention (1 = ψ0's task kept, 0 = chance)  style gain (0 = none, 1 = all)"]
    for method, trials in sorted(by.items()):
        out.append(f"{method:<{width}}  {len(trials):>6}  {cell([t.user_attrs['retention'] for t in trials]):<43}  "
                   f"{cell([t.user_attrs['style_gain'] for t in trials])}")
    return out


def rows_to_csv(rows: list[dict], metric_names: list[str]) -> str:
    import csv
    import io

    cols: list[str] = []
    for r in rows:
        cols += [c for c in r if c not in cols]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    return buf.getvalue()


def hypervolume_history(values: list[list[float]], directions: list[str]) -> list[float]:
    """Hypervolume of the first k points, k = 1..n (completion order), against the worst point seen.

    Values are turned into losses (maximised objectives negated); the reference point is the worst loss
    per objective over all points plus a small margin, so the history is monotone and comparable.
    """
    import numpy as np

    if not values:
        return []
    sign = np.array([-1.0 if d == "maximize" else 1.0 for d in directions])
    loss = np.asarray(values, dtype=float) * sign
    span = loss.max(axis=0) - loss.min(axis=0)
    ref = loss.max(axis=0) + np.where(span > 0, 0.01 * span, 1e-6)
    return [_hypervolume(loss[: k + 1], ref) for k in range(len(loss))]


def _hypervolume(loss, ref) -> float:
    import numpy as np

    if loss.shape[1] == 2:  # exact sweep over the non-dominated staircase
        pts = loss[np.lexsort((loss[:, 1], loss[:, 0]))]
        hv, best_y = 0.0, ref[1]
        for x, y in pts:
            if y < best_y:
                hv += (ref[0] - x) * (best_y - y)
                best_y = y
        return float(hv)
    from optuna._hypervolume import compute_hypervolume  # >2 objectives: Optuna's WFG (private, optuna<6 pinned)

    return float(compute_hypervolume(loss, ref))


# ----------------------------------------------------------------------------------------------------- printing

def format_table(rows: list[dict], metric_names: list[str]) -> str:
    """Fixed-width text table of best_rows output (number, metrics, params)."""
    if not rows:
        return "  (no COMPLETE trials yet)"
    cols = ["number", *metric_names] + sorted({c for r in rows for c in r if c.startswith("params.")})
    if any(r.get("retry_of") not in ("", None) for r in rows):
        cols.append("retry_of")

    def cell(v) -> str:
        if isinstance(v, float):
            return f"{v:.4g}"
        return "" if v is None else str(v)

    head = [c.removeprefix("params.") for c in cols]
    body = [[cell(r.get(c, "")) for c in cols] for r in rows]
    widths = [max(len(h), *(len(b[i]) for b in body)) for i, h in enumerate(head)]
    lines = ["  " + "  ".join(h.ljust(w) for h, w in zip(head, widths))]
    lines += ["  " + "  ".join(v.ljust(w) for v, w in zip(b, widths)) for b in body]
    return "\n".join(lines)


def dashboard_commands(storage_url: str, tracking_uri: str, study: str = "") -> str:
    """The exact commands to browse this sweep (and, given its study name, to write its report)."""
    lines = [f"  flora report {study} --out reports/{study} --tracking-uri {tracking_uri} --storage {storage_url}"]
    lines = (lines if study else []) + [f"  mlflow ui --backend-store-uri {tracking_uri}"]
    if storage_url.startswith("journal://"):
        lines.append(f"  optuna-dashboard {storage_url[len('journal://'):]}")
    else:
        lines.append(f"  optuna-dashboard {storage_url}")
    return "\n".join(lines)


def missing_line(result) -> str:
    """``INCOMPLETE: 1 of 8 grid points missing ...`` for a sweep that ended short of run_cap."""
    line = f"INCOMPLETE: {result.missing} of {result.run_cap} {result.unit} missing"
    gone = result.given_up
    if gone:
        named = "; ".join(", ".join(f"{k}={v}" for k, v in p["params"].items()) + f" (failed {p['failed']}x)"
                          for p in gone[:5]) + (f"; {len(gone) - 5} more" if len(gone) > 5 else "")
        line += (f". Given up (see flora.error of their trials): {named}. Fix the cause, raise max_retries in "
                 "the spec and rerun to run them")
    if result.missing > len(gone):
        line += f". Rerun the same command to run the other {result.missing - len(gone)}"
    return line


def format_summary(result, directions: list[str], metric_names: list[str]) -> str:
    """End-of-run text: counts, overhead, the best trials (or Pareto set), and the dashboard commands."""
    t = result.timings
    over = t.get("ask", 0) + t.get("tell", 0) + t.get("storage", 0) + t.get("mlflow", 0)
    pure = max(t.get("trial_wall", 0) - t.get("progress", 0), 1e-9)
    mins, secs = divmod(int(round(result.wall_s)), 60)
    rerun = f" ({result.interrupted} interrupted and rerun)" if result.interrupted else ""
    lines = [f"sweep {result.study_name}: {result.complete} COMPLETE, {result.pruned} PRUNED, {result.failed} FAIL"
             f"{rerun} in {mins}m{secs:02d}s (controller + logging: {over:.1f} s = {100 * over / pure:.1f}% of trial "
             f"time, plus {t.get('setup_s', 0):.1f} s opening the stores)"]
    if result.missing:
        lines.append(missing_line(result))
    if result.reused:
        lines.append(f"{result.reused} trial(s) matched an earlier trial's computation exactly (e.g. the rank of a "
                     "full fine-tune) and reused its result: tag flora.reused_from")
    goals = ", ".join(f"{n} ({d})" for n, d in zip(metric_names, directions))
    if len(directions) > 1:
        lines.append(f"Pareto set over {goals}: {len(result.best)} trial(s)")
    else:
        lines.append(f"Best trials by {goals}:")
    lines.append(format_table(result.best, metric_names))
    lines.append("Browse the results:")
    lines.append(dashboard_commands(result.storage, result.tracking_uri, result.study_name))
    return "\n".join(lines)
