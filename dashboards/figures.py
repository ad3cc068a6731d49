"""The report's PNG figures, drawn with matplotlib (Agg) from :class:`dashboards.tables.TrialRecord` s.

Each ``draw_*`` function returns a list of :class:`Figure` or, when the sweep's data cannot support it, a
one-line reason that the report prints instead ("the sweep does not vary adapter.rank"). Lines that
stand for a method use the selection rule of dashboards/tables.py (best mean first objective per cell).
Error bars and bands are ± one standard error over seeds.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from dashboards.tables import METHOD_ORDER, ONLINE_METRICS, Stat, best_per, method_key

ACC = ("pref_acc/original", "pref_acc/target")
EPIC = ("epic/original", "epic/target", "epic/style")
ABLATION_OFFLINE = ("pref_acc/original", "pref_acc/target", "retention")
ABLATION_ONLINE = ONLINE_METRICS[:2]  # the two returns
NO_ONLINE = "no online metrics in this sweep"


@dataclass(frozen=True)
class Figure:
    section: str
    path: Path
    title: str
    caption: str


def _plt():
    import matplotlib

    matplotlib.use("Agg")  # headless: CI and report servers have no display
    import matplotlib.pyplot as plt

    return plt


def color(method: str):
    """A fixed colour per method, so every figure of a report (and every report) agrees."""
    import matplotlib

    cmap = matplotlib.colormaps["tab10"]
    i = METHOD_ORDER.index(method) if method in METHOD_ORDER else len(METHOD_ORDER) + sum(map(ord, method)) % 5
    return cmap(i % 10)


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    _plt().close(fig)
    return path


def _slug(text: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in text)


def _errorline(ax, xs, stats: Sequence[Stat], **kw) -> None:
    """A line with ± s.e. error bars and a band (where the s.e. is known)."""
    x = np.asarray(xs, dtype=float)
    mu = np.array([s.mean for s in stats])
    se = np.array([s.se if math.isfinite(s.se) else 0.0 for s in stats])
    ax.errorbar(x, mu, yerr=se, marker="o", capsize=3, **kw)
    if np.any(se > 0) and len(x) > 1:
        ax.fill_between(x, mu - se, mu + se, alpha=0.15, color=kw.get("color"))


def _panels(n_rows: int, n_cols: int, width: float = 4.2, height: float = 3.2):
    plt = _plt()
    fig, axes = plt.subplots(n_rows, n_cols, figsize=(width * n_cols, height * n_rows), squeeze=False)
    return fig, axes


def _metrics_present(trials, keys) -> list[str]:
    return [k for k in keys if any(t.stat(k).ok for t in trials)]


# ------------------------------------------------------------------------------------------------ budget curves
def draw_budget(trials, objective, out: Path, keys: Sequence[str], name: str, title: str) -> list[Figure] | str:
    """``keys`` vs preference budget, one line per method (rows: tasks), ψ0 as a dashed reference."""
    wanted, keys = keys, _metrics_present(trials, keys)
    if not keys:
        return f"no {', '.join(wanted)} metrics in this sweep"
    cells = best_per(trials, lambda t: (t.env, t.method, t.budget), objective)
    per_line = Counter((e, m) for e, m, b in cells if b is not None)
    if not per_line or max(per_line.values()) < 2:  # a single point per method is no curve
        budgets = sorted({b for _, _, b in cells if b is not None})
        listed = ", ".join(map(str, budgets)) or "none"
        return f"the sweep uses one budget per method ({listed}): no {title} figure (Table I has the values)"
    envs = sorted({t.env for t in trials})
    fig, axes = _panels(len(envs), len(keys))
    for r, env in enumerate(envs):
        methods = sorted({m for e, m, _ in cells if e == env}, key=method_key)
        for c, key in enumerate(keys):
            ax = axes[r][c]
            for m in methods:
                pts = sorted((b, t) for (e, mm, b), t in cells.items() if e == env and mm == m and b is not None)
                _errorline(ax, [b for b, _ in pts], [t.stat(key) for _, t in pts], color=color(m), label=m)
            psi0 = next((t.stat(key, psi0=True) for t in trials if t.env == env and t.stat(key, psi0=True).ok), None)
            if psi0 is not None:
                ax.axhline(psi0.mean, color="grey", linestyle="--", linewidth=1, label="ψ0")
            ax.set_title(f"{env}: {key}", fontsize=10)
            ax.set_xlabel("preference budget (labels)")
            ax.grid(alpha=0.3)
        axes[r][0].legend(fontsize=8)
    path = _save(fig, out / f"{name}.png")
    caption = (f"{', '.join(keys)} of the adapted reward vs the number of style labels, mean ± s.e. over seeds; "
               "the dashed line is ψ0. Per method and budget, the trial with the best first objective is drawn.")
    return [Figure("curves", path, title, caption)]


def _seed_curve(t, key: str):
    """(steps, mean, s.e.) over the seeds' ``curve`` records that all have ``key`` at a step, else None."""
    curves = [r["curve"] for r in (t.results or []) if r.get("curve")]
    if not curves:
        return None
    per_seed = [{c["step"]: c[key] for c in cv if key in c} for cv in curves]
    steps = sorted(set.intersection(*(set(p) for p in per_seed)))
    if not steps:
        return None
    vals = np.array([[p[s] for s in steps] for p in per_seed], dtype=float)
    n = len(per_seed)
    se = vals.std(0, ddof=1) / np.sqrt(n) if n > 1 else np.zeros(len(steps))
    return np.array(steps), vals.mean(0), se


def draw_online(trials, objective, out: Path) -> list[Figure] | str:
    """Online tier: eval returns vs env steps, from the runs' metric histories (seed means)."""
    def has(t, k: str) -> bool:  # a logged history, or per-seed curves in the result artifacts
        return bool(t.histories.get(k)) or _seed_curve(t, k) is not None

    keys = [k for k in ONLINE_METRICS if any(has(t, k) for t in trials)]
    if not keys:
        return NO_ONLINE
    cells = best_per([t for t in trials if any(has(t, k) for k in keys)],
                     lambda t: (t.env, t.method, t.budget), objective)
    envs = sorted({e for e, _, _ in cells})
    budgets = sorted({b or 0 for _, _, b in cells})
    fig, axes = _panels(len(envs), len(keys))
    for r, env in enumerate(envs):
        for c, key in enumerate(keys):
            ax = axes[r][c]
            for (e, m, b), t in sorted(cells.items(), key=lambda kv: (method_key(kv[0][1]), kv[0][2] or 0)):
                if e != env:
                    continue
                style = dict(color=color(m), label=f"{m} b{b}", linestyle=("-", "--", ":", "-.")[budgets.index(b or 0) % 4])
                band = _seed_curve(t, key)
                if band is not None:  # per-seed curves from the result artifacts: mean ± s.e.
                    steps, mean, se = band
                    ax.plot(steps, mean, **style)
                    ax.fill_between(steps, mean - se, mean + se, color=color(m), alpha=0.15, linewidth=0)
                elif t.histories.get(key):  # no artifacts: the seed means the sweep logged per step
                    hist = t.histories[key]
                    ax.plot([s for s, _ in hist], [v for _, v in hist], **style)
            ax.set_title(f"{env}: {key}", fontsize=10)
            ax.set_xlabel("env steps")
            ax.grid(alpha=0.3)
        axes[r][0].legend(fontsize=8)
    path = _save(fig, out / "online_returns.png")
    caption = ("Evaluation returns (deterministic policy, separate eval env) of SAC trained on the adapted reward "
               "vs environment steps: mean ± s.e. over seeds (band) from each seed's curve; paper Figs. 4 and 8. "
               "One line per method and budget.")
    return [Figure("curves", path, "Online returns vs env steps", caption)]


# ------------------------------------------------------------------------------------------------ ablations
def _ablation(trials, objective, out: Path, name: str, x_of: Callable[[Any], float | None],
              line_of: Callable[[Any], tuple], xlabel: str, title: str, what: str, log2: bool) -> list[Figure] | str:
    """One line per ``line_of`` group with >= 2 distinct x values; at each x the best trial of the group."""
    lora = [t for t in trials if t.lora and x_of(t) is not None]
    cells = best_per(lora, lambda t: (*line_of(t), x_of(t)), objective)
    lines: dict[tuple, list] = {}
    key: Any  # a cell's key tuple in this loop, a metric name further down
    for key, t in cells.items():
        lines.setdefault(key[:-1], []).append((key[-1], t))
    lines = {k: sorted(v) for k, v in lines.items() if len(v) >= 2}
    if not lines:
        seen = sorted({t.config_label() for t in trials if t.lora})
        return f"the sweep does not vary {what} (LoRA trials: {', '.join(seen) or 'none'})"
    keys = _metrics_present(lora, ABLATION_OFFLINE) or _metrics_present(lora, ABLATION_ONLINE)
    fig, axes = _panels(1, len(keys))
    for c, key in enumerate(keys):
        ax = axes[0][c]
        for i, (lk, pts) in enumerate(sorted(lines.items(), key=lambda kv: (kv[0][0], method_key(kv[0][1])))):
            label = " ".join([lk[0], lk[1], f"b{lk[2]}", *lk[3:]])
            _errorline(ax, [x for x, _ in pts], [t.stat(key) for _, t in pts], color=color(lk[1]),
                       label=label, linestyle=("-", "--", ":", "-.")[i % 4])
        psi0 = next((t.stat(key, psi0=True) for t in lora if t.stat(key, psi0=True).ok), None)
        if psi0 is not None:  # α/r = 0 is ψ0 itself (the adapter switched off)
            ax.axhline(psi0.mean, color="grey", linestyle="--", linewidth=1, label="ψ0")
        if log2:
            ax.set_xscale("log", base=2)
            xs = sorted({x for pts in lines.values() for x, _ in pts})
            ax.set_xticks(xs, [f"{x:g}" for x in xs])
        ax.set_title(key, fontsize=10)
        ax.set_xlabel(xlabel)
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    path = _save(fig, out / f"{name}.png")
    caption = (f"{', '.join(keys)} vs {xlabel}, mean ± s.e. over seeds; one line per "
               f"({', '.join(('task', 'method', 'budget', 'rank')[:len(next(iter(lines)))])}); other searched "
               "parameters at their best value.")
    return [Figure("ablation", path, title, caption)]


def draw_rank(trials, objective, out: Path) -> list[Figure] | str:
    return _ablation(trials, objective, out, "rank_ablation", lambda t: t.rank, lambda t: (t.env, t.method, t.budget),
                     "LoRA rank r", "Rank ablation (paper Fig. 6)", "adapter.rank", log2=True)


def draw_alpha(trials, objective, out: Path) -> list[Figure] | str:
    return _ablation(trials, objective, out, "alpha_ablation",
                     lambda t: t.alpha / t.rank if t.alpha and t.rank else None,
                     lambda t: (t.env, t.method, t.budget, f"r{t.rank}"),
                     "trained α/r", "Alpha ablation (paper Fig. 7)", "adapter.alpha", log2=False)


def _dial_points(t, key: str) -> list[tuple[float, Stat]]:
    """(effective α/r, stat) of the alpha dial: per-seed results, else the logged seed means (step = % of α)."""
    scale = (t.alpha or 0) / (t.rank or 1)
    per: dict[float, list[float]] = {}
    for r in t.results:
        for p in r.get("alpha_dial") or []:
            if p.get(key) is not None:
                per.setdefault(float(p["scale"]), []).append(float(p[key]))
    if per:
        return [(s * scale, Stat.of(v)) for s, v in sorted(per.items())]
    hist = t.histories.get(f"dial/{key}") or []
    return [(step / 100 * scale, Stat(v, math.nan, 1)) for step, v in hist]


def draw_dial(trials, objective, out: Path, max_lines: int = 8) -> list[Figure] | str:
    """The alpha dial: one trained adapter evaluated at several scales (``eval.alphas``), x = scale·α/r."""
    dialled = [t for t in trials if t.lora and _dial_points(t, ACC[1])]
    if not dialled:
        return "no alpha dial in this sweep (set eval.alphas on a LoRA method)"
    if len(dialled) > max_lines:  # keep the figure readable: one line per task, method and budget
        dialled = list(best_per(dialled, lambda t: (t.env, t.method, t.budget), objective).values())
    dialled.sort(key=lambda t: (t.env, method_key(t.method), t.budget or 0, t.rank or 0, t.alpha or 0))
    fig, axes = _panels(1, len(ACC))
    for c, key in enumerate(ACC):
        ax = axes[0][c]
        for i, t in enumerate(dialled):
            pts = _dial_points(t, key)
            _errorline(ax, [x for x, _ in pts], [s for _, s in pts], color=color(t.method),
                       linestyle=("-", "--", ":", "-.")[i % 4],
                       label=f"#{t.number} {t.method} {t.config_label()} b{t.budget}")
        ax.set_title(key, fontsize=10)
        ax.set_xlabel("effective α/r (dial scale × trained α / r)")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    path = _save(fig, out / "alpha_dial.png")
    caption = ("Each trained LoRA adapter evaluated at several scales of its α without retraining; scale 0 is ψ0. "
               "Mean ± s.e. over seeds.")
    return [Figure("ablation", path, "Alpha dial", caption)]


# ------------------------------------------------------------------------------------------------ Pareto front
def draw_pareto(trials, metric_names: Sequence[str], directions: Sequence[str], pareto: set[int],
                out: Path) -> list[Figure] | str:
    """All finished trials in the plane of the first two objectives; the Pareto set joined as a staircase."""
    if len(metric_names) < 2:
        return "single-objective sweep: no Pareto front"
    mx, my = metric_names[0], metric_names[1]
    pts = [(t, t.stat(mx), t.stat(my)) for t in trials if t.stat(mx).ok and t.stat(my).ok]
    if not pts:
        return f"no trial has both {mx} and {my}"
    fig, axes = _panels(1, 1, 6.0, 4.6)
    ax = axes[0][0]
    for m in sorted({t.method for t, _, _ in pts}, key=method_key):
        sel = [(t, x, y) for t, x, y in pts if t.method == m]
        ax.scatter([x.mean for _, x, _ in sel], [y.mean for _, _, y in sel], color=color(m), label=m, s=30, alpha=0.7)
    front = sorted(((x.mean, y.mean, t, x, y) for t, x, y in pts if t.number in pareto), key=lambda p: p[0])
    if front:
        xs, ys = [p[0] for p in front], [p[1] for p in front]
        # The attained region's boundary: sorted by x, a maximised x takes each point's y on the interval
        # ending at that point ("pre"), a minimised x on the interval starting there ("post").
        ax.step(xs, ys, where="pre" if directions[0] == "maximize" else "post", color="black", linewidth=1,
                label="Pareto front")
        ax.errorbar(xs, ys, xerr=[np.nan_to_num(p[3].se) for p in front], yerr=[np.nan_to_num(p[4].se) for p in front],
                    fmt="none", ecolor="black", elinewidth=0.8, capsize=2)
        ax.scatter(xs, ys, facecolors="none", edgecolors="black", s=90, linewidths=1.2)
        for x, y, t, _, _ in front:
            ax.annotate(f"#{t.number}", (x, y), textcoords="offset points", xytext=(4, 4), fontsize=7)
    arrow = {"maximize": "↑ better", "minimize": "↓ better"}
    ax.set_xlabel(f"{mx} ({arrow.get(directions[0], '')})")
    ax.set_ylabel(f"{my} ({arrow.get(directions[1], '')})")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    path = _save(fig, out / "pareto_front.png")
    extra = f" Only the first two of {len(metric_names)} objectives are drawn." if len(metric_names) > 2 else ""
    caption = (f"Every finished trial (mean over seeds); circled: the Pareto set ({len(front)} trials), "
               f"error bars ± s.e.{extra}")
    return [Figure("pareto", path, "Pareto front", caption)]


# ------------------------------------------------------------------------------------------------ t-SNE
# Colour scales of the reward maps, by what a panel shows (scale key -> colourbar label, colour map). The
# true original and target rewards are in the same units (the target adds w × style to the original), so
# they share one scale: the map then shows where the style term moves the reward. The style term alone gets
# its own (on the reward's scale a small term would be a flat colour). ψ0 and every adapted reward are
# outputs of the same tanh-bounded network, fitted to preferences, which fix neither their offset nor their
# units relative to the true reward: they share a scale with each other, never with the true rewards.
# Different colour maps per scale keep panels that are not comparable from looking comparable.
TSNE_SCALES = {"true": ("true reward (shared: original, target)", "viridis"),
               "style": ("style term (own scale)", "cividis"),
               "learned": ("learned reward (shared: ψ0, adapted)", "plasma")}


def tsne_panels(best: dict[tuple, Any], x: np.ndarray, first: dict, weight: float) -> list[tuple[str, np.ndarray, str]]:
    """(title, values, scale key) per panel: the true rewards, then ψ0 and each method's adapted reward."""
    original, style = np.asarray(first["original"], dtype=float), np.asarray(first["style"], dtype=float)
    panels = [("original reward", original, "true"), (f"target = original + {weight:g} × style",
                                                      original + weight * style, "true"),
              ("style reward", style, "style"), ("ψ0", np.asarray(first["psi0"], dtype=float), "learned")]
    for (m,), t in sorted(best.items(), key=lambda kv: method_key(kv[0][0])):
        # Average only replicates that probed the same inputs (the probe depends on the bank alone).
        same = [np.asarray(r["probe"]["adapted"], dtype=float) for r in t.results if r.get("probe")
                and np.shape(r["probe"]["inputs"]) == x.shape and np.allclose(r["probe"]["inputs"], x, atol=1e-4)]
        if same:
            panels.append((f"{m} (#{t.number} {t.config_label()})", np.mean(same, axis=0), "learned"))
    return panels


def tsne_norms(panels: Sequence[tuple[str, np.ndarray, str]]) -> dict[str, tuple[float, float] | None]:
    """Per scale key, the colour range of all its panels together: their pooled 2nd..98th percentile (a few
    extreme rewards would otherwise flatten the map); None for a constant quantity."""
    out: dict[str, tuple[float, float] | None] = {}
    for key in dict.fromkeys(k for _, _, k in panels):
        pooled = np.concatenate([v for _, v, k in panels if k == key])
        lo, hi = (float(q) for q in np.percentile(pooled, [2, 98]))
        out[key] = (lo, hi) if hi > lo else None
    return out


def draw_tsne(trials, objective, out: Path, seed: int = 0) -> list[Figure] | str:
    """Paper Fig. 2: a t-SNE map of the probe state-action pairs (shared by all trials of a bank),
    coloured by the true original, target and style rewards (first row), ψ0 and each method's adapted
    reward (seed mean; next rows), on the colour scales of ``TSNE_SCALES``."""
    from sklearn.manifold import TSNE
    from sklearn.preprocessing import StandardScaler

    with_probe = [t for t in trials if any(r.get("probe") for r in t.results)]
    if not with_probe:
        return "no probe arrays in the trial results (results/seed<k>.json)"
    figs = []
    for env in sorted({t.env for t in with_probe}):
        best = best_per([t for t in with_probe if t.env == env], lambda t: (t.method,), objective)
        result = next(r for t in best.values() for r in t.results if r.get("probe"))
        first = result["probe"]
        x = np.asarray(first["inputs"], dtype=float)
        weight = float(((result.get("config") or {}).get("env") or {}).get("style_weight", 1.0))
        panels = tsne_panels(best, x, first, weight)
        norms = tsne_norms(panels)
        # Standardise first: observation features in different units would otherwise decide the distances.
        z = StandardScaler().fit_transform(x)
        perplexity = float(min(30.0, max(2.0, (len(z) - 1) / 3)))
        emb = TSNE(n_components=2, perplexity=perplexity, init="pca", random_state=seed).fit_transform(z)
        learned = panels[3:]
        cols = max(3, min(4, len(learned)))
        fig, axes = _panels(1 + math.ceil(len(learned) / cols), cols, 3.6, 3.2)
        slots = [axes[0][c] for c in range(cols)][:3] + [ax for row in axes[1:] for ax in row]
        for ax in axes.flat:
            ax.axis("off")
        for ax, (label, values, key) in zip(slots, panels):
            ax.axis("on")
            lo, hi = norms[key] or (None, None)
            sc = ax.scatter(emb[:, 0], emb[:, 1], c=values, cmap=TSNE_SCALES[key][1], s=8, vmin=lo, vmax=hi)
            fig.colorbar(sc, ax=ax, fraction=0.046).set_label(TSNE_SCALES[key][0], fontsize=7)
            ax.set_title(label, fontsize=9)
            ax.set_xticks([])
            ax.set_yticks([])
        path = _save(fig, out / f"tsne_{_slug(env)}.png")
        caption = (f"t-SNE (seed {seed}, perplexity {perplexity:g}) of {len(z)} held-out state-action pairs of "
                   f"{env}. Top row: the true rewards, original and target (original + {weight:g} × style) on one "
                   "colour scale, the style term on its own. Below: ψ0 and the adapted rewards on one shared scale "
                   "of the learned reward (not comparable with the true rewards' units). Each range is the pooled "
                   "2nd-98th percentile of its panels. Methods: the trial with the best first objective; adapted "
                   "rewards averaged over seeds.")
        figs.append(Figure("tsne", path, f"t-SNE map of rewards: {env} (paper Fig. 2)", caption))
    return figs


def draw_all(data, out: Path) -> dict[str, list[Figure] | str]:
    """Every figure of the report for the finished trials of ``data`` (a dashboards.report.SweepData)."""
    from dashboards.compose import draw_compose

    done, obj = data.complete, data.objective
    return {
        "compose": draw_compose(done, out),
        "accuracy": draw_budget(done, obj, out, ACC, "accuracy_vs_budget", "Preference accuracy vs budget"),
        "epic": draw_budget(done, obj, out, EPIC, "epic_vs_budget", "EPIC distance vs budget"),
        "online": draw_online(done, obj, out),
        "rank": draw_rank(done, obj, out),
        "alpha": draw_alpha(done, obj, out),
        "dial": draw_dial(done, obj, out),
        "pareto": draw_pareto(done, data.metric_names, data.directions, data.pareto, out),
        "tsne": draw_tsne(done, obj, out),
    }
