"""The composition section of a report: what each weight vector of style adapters buys on each style, what it
costs the original task, and how it compares with one adapter trained on the summed style (flora.compose).

A composition sweep's trials are points (``compose.train``, ``compose.weights``); every trial reports the summed
target's standard metrics and ``by_style/<style>/...`` per style. The table lists ψ0 first (a reference row),
then the summed-style baseline, then every weight vector; the figure draws, per style and for chance-normalised
retention, the composition at each weight vector (mean ± s.e. over seeds) against the baseline's band.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Sequence

from dashboards.figures import Figure, _panels, _save
from dashboards.tables import PSI0_LABEL, Column, RunLinks, Stat, Table, trial_cell

SUMMED = "summed style (one adapter)"


def _compose(t) -> dict[str, Any] | None:
    for r in t.results or []:
        c = r.get("compose")
        if isinstance(c, dict):
            return c
    return None


def _styles(trials) -> list[str]:
    names: list[str] = []
    for t in trials:
        for r in t.results or []:
            for k in r.get("metrics", {}):
                if k.startswith("by_style/") and k.endswith("/pref_acc_target"):
                    s = k[len("by_style/"):-len("/pref_acc_target")]
                    if s not in names:
                        names.append(s)
    return names


def _label(t) -> str:
    c = _compose(t) or {}
    if c.get("train") == "summed":
        return SUMMED
    w = c.get("weights") or {}
    return "w = (" + ", ".join(f"{float(v):g}" for v in w.values()) + ")"


def composition_trials(trials) -> list[Any]:
    """The trials of a composition sweep (their results carry ``compose``), one per distinct point: a reused grid
    point (the summed baseline at every weight vector) is the same computation and shown once."""
    seen, out = set(), []
    for t in sorted(trials, key=lambda t: t.number):
        if _compose(t) is None or "flora.reused_from" in t.tags:
            continue
        label = _label(t)
        if label not in seen:
            seen.add(label)
            out.append(t)
    return out


def _columns(styles: Sequence[str]) -> list[tuple[str, str]]:
    cols = [("retention", "retention"), ("pref_acc/original", "acc original"), ("pref_acc/target", "acc summed target")]
    for s in styles:
        cols += [(f"by_style/{s}/pref_acc_target", f"acc {s}"), (f"by_style/{s}/style_gain", f"gain {s}")]
    return cols


def compose_table(trials, links: RunLinks | None = None) -> Table | None:
    """ψ0, the summed-style baseline and each weight vector, with per-style accuracy and retention."""
    rows_t = composition_trials(trials)
    if not rows_t:
        return None
    styles = _styles(rows_t)
    cols = _columns(styles)
    # ψ0's accuracies (per style too: the composition at weights 0, which every trial measures); no retention or
    # gain, which are relative to ψ0
    psi0 = {k: rows_t[0].stat(k, psi0=True) for k, _ in cols if "gain" not in k and k != "retention"}
    rows: list[dict[str, Any]] = [{"point": PSI0_LABEL, "trial": "", "labels": "", **psi0}]
    order = sorted(rows_t, key=lambda t: (_label(t) != SUMMED, _label(t)))
    for t in order:
        labels = t.stat("labels_used")
        rows.append({"point": _label(t), "trial": trial_cell(t, links),
                     "labels": f"{labels.mean:.0f}" if labels.ok else "", **{k: t.stat(k) for k, _ in cols}})
    columns = [Column("point", "composition"), Column("trial", "trial"), Column("labels", "labels")]
    columns += [Column(k, label, "max") for k, label in cols]
    caption = ("Each style's adapter trained once per seed on its own teacher's labels; a weight vector w is only an "
               "evaluation of ψ0 + Σ w_k Δ_k. The summed-style row is one adapter trained on the sum of the styles "
               "with as many labels as all the style adapters together. Accuracies on held-out pairs: 'acc <style>' "
               "against original + style alone, 'acc summed target' against original + every style; retention is "
               "chance-normalised (docs/metrics.md). Mean ± s.e. over seeds.")
    return Table("Style composition", caption, columns, rows, reference=frozenset({0}))


def draw_compose(trials, out: Path) -> list[Figure] | str:
    """Per style (and retention): the composition at each weight vector vs the summed-style baseline."""
    rows_t = composition_trials(trials)
    if not rows_t:
        return []  # not a composition sweep: no figure, and nothing to say about it
    styles = _styles(rows_t)
    points = [t for t in rows_t if _label(t) != SUMMED]
    base = next((t for t in rows_t if _label(t) == SUMMED), None)
    if not points:
        return "no weight vectors among the finished trials"
    points.sort(key=lambda t: _label(t))
    keys = [("retention", "retention (chance-normalised)")] + \
        [(f"by_style/{s}/pref_acc_target", f"accuracy on {s}") for s in styles]
    fig, axes = _panels(1, len(keys), width=4.6, height=3.4)
    xs = list(range(len(points)))
    for ax, (key, title) in zip(axes[0], keys):
        stats = [t.stat(key) for t in points]
        mu = [s.mean for s in stats]
        se = [s.se if math.isfinite(s.se) else 0.0 for s in stats]
        ax.errorbar(xs, mu, yerr=se, fmt="o", capsize=3, color="tab:blue", label="composition")
        if base is not None:
            b: Stat = base.stat(key)
            if b.ok:
                ax.axhline(b.mean, color="tab:orange", linestyle="-", label="summed style")
                if math.isfinite(b.se):
                    ax.axhspan(b.mean - b.se, b.mean + b.se, color="tab:orange", alpha=0.15)
        psi0 = points[0].stat(key, psi0=True) if key != "retention" else Stat(1.0, math.nan, 1)
        if psi0.ok:
            ax.axhline(psi0.mean, color="grey", linestyle="--", linewidth=1, label="ψ0")
        ax.set_xticks(xs, [_label(t)[4:] for t in points], rotation=30, fontsize=8)
        ax.set_xlabel("weights (" + ", ".join(styles) + ")", fontsize=8)
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    path = _save(fig, out / "composition.png")
    caption = ("Composed style adapters at each weight vector (mean ± s.e. over seeds) against one adapter trained "
               "on the summed style with the same labels (orange line and band) and ψ0 (dashed; retention 1 by "
               "definition). Accuracy on a style is against original + that style alone.")
    return [Figure("compose", path, "Style composition: the weights' trade-off", caption)]
