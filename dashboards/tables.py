"""Trial records, seed statistics, config selection and the report's tables.

:class:`TrialRecord` is one child run as the report sees it (tags, latest metrics, the per-seed trial
results); ``stat(key)`` gives mean ± standard error over seeds. This module imports neither MLflow nor
Optuna (dashboards/report.py loads the records), so tables and figures can be tested on plain records.

Selection rule, used by the tables and by every figure that shows one line per method: when several
trials fall into one cell (e.g. two LoRA ranks for ``flora`` at budget 50), the cell shows the trial
with the best mean of the sweep's first objective, and names its config. That mirrors how the paper's
Table I reports each method at its chosen hyperparameters; the ablation figures show the rest.
"""

from __future__ import annotations

import html
import math
from dataclasses import dataclass, field
from itertools import groupby
from typing import Any, Callable, Iterable, Sequence
from urllib.parse import quote, urlsplit, urlunsplit

from orchestration import store_layout as layout

# The paper's order of methods (FLoRA first, then the baselines); anything else follows alphabetically.
METHOD_ORDER = ("flora", "finetune", "surf", "flora+surf", "cotrain")
OFFLINE_COLUMNS = (("pref_acc/original", "original acc."), ("pref_acc/target", "style acc."),
                   ("retention", "retention"))
ONLINE_COLUMNS = (("eval/original_return", "original return"), ("eval/style_return", "style return"),
                  ("eval/success_rate", "success rate"))
ONLINE_METRICS = tuple(k for k, _ in ONLINE_COLUMNS)  # the online tier's metrics, step = env steps
EPIC_KINDS = ("original", "target", "style")
# Metrics defined relative to ψ0 (flora.rewards.evaluation.relative_to_psi0): ψ0's own row leaves them empty.
RELATIVE = ("retention", "retention_raw", "style_gain", "style_gain_raw")
PSI0_LABEL = "ψ0 (before)"
LOCAL_UI = "http://127.0.0.1:5000"  # where `mlflow ui` serves by default


@dataclass(frozen=True)
class Stat:
    """Mean ± standard error over seeds; ``se`` is NaN with one seed (or when only a mean was logged)."""

    mean: float
    se: float
    n: int

    @classmethod
    def of(cls, values: Sequence[float]) -> "Stat":
        vals = [float(v) for v in values if v is not None and math.isfinite(float(v))]
        if not vals:
            return cls(math.nan, math.nan, 0)
        mu = sum(vals) / len(vals)
        if len(vals) < 2:
            return cls(mu, math.nan, 1)
        var = sum((v - mu) ** 2 for v in vals) / (len(vals) - 1)  # sample variance: s.e. = s / sqrt(n)
        return cls(mu, math.sqrt(var / len(vals)), len(vals))

    @property
    def ok(self) -> bool:
        return math.isfinite(self.mean)

    def fmt(self, digits: int | None = None) -> str:
        """``0.712 ± 0.013``; returns in the hundreds get fewer decimals (``812.4 ± 21.0``)."""
        if not self.ok:
            return "–"
        if digits is None:
            digits = 1 if abs(self.mean) >= 100 else 2 if abs(self.mean) >= 10 else 3
        if not math.isfinite(self.se):
            return f"{self.mean:.{digits}f}"
        return f"{self.mean:.{digits}f} ± {self.se:.{digits}f}"


MISSING = Stat(math.nan, math.nan, 0)


@dataclass
class TrialRecord:
    """One child run (one Optuna trial, all its seeds) as the tables and figures see it."""

    number: int
    run_id: str
    name: str
    status: str
    tags: dict[str, str]
    metrics: dict[str, float]
    results: list[dict] = field(default_factory=list)
    histories: dict[str, list[tuple[int, float]]] = field(default_factory=dict)

    state = property(lambda self: self.tags.get(layout.STATE) or self.status)
    method = property(lambda self: self.tags.get("method", "?"))
    env = property(lambda self: self.tags.get("env", "?"))
    error = property(lambda self: self.tags.get(layout.ERROR, "")[:300])
    lora = property(lambda self: self.tags.get("adapter") == "lora")

    @property
    def budget(self) -> int | None:
        return number(self.tags.get("budget"), int)

    @property
    def rank(self) -> int | None:
        return number(self.tags.get("rank"), int) if self.lora else None

    @property
    def alpha(self) -> float | None:
        return number(self.tags.get("alpha"), float) if self.lora else None

    @property
    def n_seeds(self) -> int:
        return len([s for s in self.tags.get("seed", "").split(",") if s.strip()]) or 1

    def config_label(self) -> str:
        """``r8 α16`` for LoRA, else the adapter kind (``full``)."""
        if self.lora and self.rank and self.alpha:
            return f"r{self.rank} α{self.alpha:g}"
        return self.tags.get("adapter", "")

    def stat(self, key: str, psi0: bool = False) -> Stat:
        """Mean ± s.e. over seeds of ``key`` (adapted model; ψ0's with ``psi0``)."""
        per_seed = []
        for r in self.results:
            src = (r.get("psi0") or {}).get("metrics", {}) if psi0 else r.get("metrics", {})
            if src.get(key) is not None:
                per_seed.append(float(src[key]))
        if per_seed:
            return Stat.of(per_seed)
        # No result artifacts: the controller's seed mean, and its population std for the objectives.
        mean = self.metrics.get(("psi0/" if psi0 else "final/") + key)
        if mean is None and not psi0:
            mean = self.metrics.get(key)  # e.g. an online eval/* metric's latest value
        if mean is None or not math.isfinite(mean):
            return MISSING
        std, n = self.metrics.get(f"final/{key}/std"), self.n_seeds
        se = std / math.sqrt(n - 1) if std is not None and n > 1 and not psi0 else math.nan
        return Stat(float(mean), se, n)


def number(text: str | None, kind):
    try:
        return kind(float(text)) if text not in (None, "") else None
    except ValueError:
        return None


def method_key(method: str) -> tuple[int, str]:
    return (METHOD_ORDER.index(method) if method in METHOD_ORDER else len(METHOD_ORDER), method)


def best_of(trials: Iterable[Any], objective: tuple[str, str]) -> Any:
    """The trial with the best mean ``objective = (metric, "maximize"|"minimize")``; NaN loses, ties go
    to the lower trial number (the earlier, usually the grid's first, point)."""
    name, direction = objective
    sign = -1.0 if direction == "maximize" else 1.0

    def key(t):
        m = t.stat(name).mean
        return (0 if math.isfinite(m) else 1, sign * m if math.isfinite(m) else 0.0, t.number)

    return min(trials, key=key)


def best_per(trials: Iterable[Any], group: Callable[[Any], tuple], objective: tuple[str, str]) -> dict[tuple, Any]:
    """``{group key: best trial}`` (see the module docstring for the rule)."""
    groups: dict[tuple, list] = {}
    for t in trials:
        groups.setdefault(group(t), []).append(t)
    return {k: best_of(v, objective) for k, v in groups.items()}


def cell_key(t) -> tuple:
    """Table I's cell: task, budget, method."""
    return (t.env, t.budget, t.method)


def _row_order(key: tuple) -> tuple:
    env, budget, method = key
    return (env, budget if budget is not None else -1, method_key(method))


# ------------------------------------------------------------------------------------------------ table model
@dataclass(frozen=True)
class Link:
    """A cell shown as ``text`` that links to ``url`` (a trial's MLflow run); each renderer writes its own link."""

    text: str
    url: str

    def __str__(self) -> str:  # plain-text renderings show the text
        return self.text


@dataclass(frozen=True)
class RunLinks:
    """The MLflow UI's run pages, ``{base}/#/experiments/{id}/runs/{run id}``, and a caption note saying where."""

    base: str
    experiment_id: str
    note: str

    @classmethod
    def of(cls, tracking_uri: str, experiment_id: str | None) -> "RunLinks | None":
        """An http(s) server serves the UI itself; a sqlite/file/database store is browsed with ``mlflow ui``,
        whose default address is the only one a static page can know. None for Databricks (other URLs)."""
        parts = urlsplit(tracking_uri)
        if not experiment_id or tracking_uri.startswith(("databricks", "uc:")):  # "databricks" has no "://"
            return None
        if parts.scheme in ("http", "https"):  # credentials are for the API client: no link carries them
            base = urlunsplit((parts.scheme, parts.netloc.rpartition("@")[2], parts.path.rstrip("/"), "", ""))
            return cls(base, experiment_id, f"Trial numbers link to their MLflow run at {base}.")
        return cls(LOCAL_UI, experiment_id, f"Trial links open in `mlflow ui --backend-store-uri {tracking_uri}` "
                                             f"(at its default address, {LOCAL_UI}).")

    def url(self, run_id: str) -> str:
        return f"{self.base}/#/experiments/{quote(self.experiment_id, safe='')}/runs/{quote(run_id, safe='')}"


def trial_cell(t: Any, links: RunLinks | None) -> str | Link:
    """``#7``, linked to the trial's run when the run pages are known."""
    return Link(f"#{t.number}", links.url(t.run_id)) if links is not None and t.run_id else f"#{t.number}"


def _with_note(caption: str, links: RunLinks | None) -> str:
    return " ".join(p for p in (caption, links.note if links is not None else "") if p)


@dataclass(frozen=True)
class Column:
    key: str
    label: str
    better: str | None = None  # "max" | "min" | None (not highlighted)


@dataclass
class Table:
    """A renderer-agnostic table: cells are ``str``, :class:`Stat` or :class:`Link`. Highlights (best/worst
    per column) are computed within blocks of rows sharing the ``block`` columns (task and budget: methods
    compete under the same labelling budget on the same task; returns of different tasks are not comparable).
    ``reference`` rows (indices; ψ0 before adaptation) are shown for comparison and never highlighted: the
    highlights rank the methods against each other, and a reference is not a contender."""

    title: str
    caption: str
    columns: list[Column]
    rows: list[dict[str, Any]]
    block: tuple[str, ...] = ()
    reference: frozenset[int] = frozenset()
    marks: dict[tuple[int, str], str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        blocks: dict[tuple, list[int]] = {}
        for i, r in enumerate(self.rows):
            if i not in self.reference:
                blocks.setdefault(tuple(r.get(c) for c in self.block), []).append(i)
        for col in self.columns:
            if col.better is None:
                continue
            for idx in blocks.values():
                vals = [(self.rows[i][col.key].mean, i) for i in idx
                        if isinstance(self.rows[i].get(col.key), Stat) and self.rows[i][col.key].ok]
                if len(vals) < 2 or min(vals)[0] == max(vals)[0]:
                    continue  # nothing to compare
                hi, lo = max(v for v, _ in vals), min(v for v, _ in vals)
                best, worst = (hi, lo) if col.better == "max" else (lo, hi)
                for v, i in vals:
                    if v == best:
                        self.marks[(i, col.key)] = "best"
                    elif v == worst:
                        self.marks[(i, col.key)] = "worst"

    def column(self, key: str) -> list[Any]:
        return [r.get(key) for r in self.rows]

    # ------------------------------------------------------------------------------------------ rendering
    def _text(self, value: Any) -> str:
        if isinstance(value, Stat):
            return value.fmt()
        return "" if value is None else str(value)

    def _markdown(self, value: Any) -> str:
        if isinstance(value, Link):  # link text and URL escaped so neither can end the link (or the cell)
            text = value.text.replace("[", "\\[").replace("]", "\\]").replace("|", "\\|")
            url = value.url.replace(" ", "%20").replace("(", "%28").replace(")", "%29").replace("|", "%7C")
            return f"[{text}]({url})"
        return self._text(value).replace("|", "\\|")

    def _html(self, value: Any) -> str:
        if isinstance(value, Link):
            return f'<a href="{html.escape(value.url, quote=True)}">{html.escape(value.text)}</a>'
        return html.escape(self._text(value))

    def to_markdown(self) -> str:
        lines = [f"### {self.title}", "", self.caption, ""] if self.caption else [f"### {self.title}", ""]
        lines.append("| " + " | ".join(c.label for c in self.columns) + " |")
        lines.append("|" + "|".join("---:" if c.better else "---" for c in self.columns) + "|")
        for i, r in enumerate(self.rows):
            cells = []
            for c in self.columns:
                text = self._markdown(r.get(c.key))
                mark = self.marks.get((i, c.key))
                cells.append(f"**{text}**" if mark == "best" else f"_{text}_" if mark == "worst" else text)
            lines.append("| " + " | ".join(cells) + " |")
        return "\n".join(lines) + "\n"

    def to_html(self) -> str:
        esc = html.escape
        out = [f"<h3>{esc(self.title)}</h3>"]
        if self.caption:
            out.append(f"<p class=caption>{esc(self.caption)}</p>")
        out.append("<table><thead><tr>" + "".join(f"<th>{esc(c.label)}</th>" for c in self.columns)
                   + "</tr></thead><tbody>")
        for i, r in enumerate(self.rows):
            tds = []
            for c in self.columns:
                mark = self.marks.get((i, c.key))
                cls = f" class={mark}" if mark else (" class=num" if c.better else "")
                tds.append(f"<td{cls}>{self._html(r.get(c.key))}</td>")
            out.append(("<tr class=ref>" if i in self.reference else "<tr>") + "".join(tds) + "</tr>")
        out.append("</tbody></table>")
        return "\n".join(out)


HIGHLIGHT_NOTE = ("Mean ± standard error over seeds. Best per column in bold, worst in italics, within each "
                  "task × budget block.")


# ------------------------------------------------------------------------------------------------ the tables
def _present(trials: Sequence[Any], columns: Sequence[tuple[str, str]]) -> list[tuple[str, str]]:
    return [(k, label) for k, label in columns if any(t.stat(k).ok for t in trials)]


def _cell_rows(trials: Sequence[Any], objective: tuple[str, str], links: RunLinks | None = None):
    """(trial, row) per method x task x budget cell, in table order: the cell's best trial by the objective
    and the identifying columns every per-cell table starts with."""
    chosen = best_per(trials, cell_key, objective)
    for key in sorted(chosen, key=_row_order):
        t = chosen[key]
        yield t, {"task": t.env, "budget": t.budget, "method": t.method, "config": t.config_label(),
                  "trial": trial_cell(t, links)}


def table_one(trials: Sequence[Any], objective: tuple[str, str], links: RunLinks | None = None) -> Table | None:
    """Table I: method × task × budget, original and style results (offline accuracies and retention,
    online returns), the chosen config per cell; first in each task × budget block, ψ0 before adaptation
    (a reference row). None when no trial has any of these metrics."""
    metrics = _present(trials, OFFLINE_COLUMNS) + _present(trials, ONLINE_COLUMNS)
    if not metrics:
        return None
    rows: list[dict[str, Any]] = []
    reference, mixed = set(), []
    for (env, budget), block in groupby(_cell_rows(trials, objective, links), key=lambda tr: (tr[0].env, tr[0].budget)):
        members = list(block)
        psi0: dict[str, Stat] = {}
        for m, _ in metrics:  # ψ0's own results, from the first shown trial that has each (none relative to ψ0)
            stats = [s for t, _ in members for s in [t.stat(m, psi0=True)] if s.ok and m not in RELATIVE]
            if stats:
                psi0[m] = stats[0]
                if any(not math.isclose(s.mean, stats[0].mean, rel_tol=1e-6, abs_tol=1e-9) for s in stats):
                    mixed.append(f"{env} at budget {budget}")  # a sweep that varies ψ0 itself
        if psi0:
            reference.add(len(rows))
            rows.append({"task": env, "budget": budget, "method": PSI0_LABEL, "config": "", "trial": "", "seeds": "",
                         **psi0})
        for t, row in members:
            row["seeds"] = max(t.stat(m).n for m, _ in metrics)
            row.update({m: t.stat(m) for m, _ in metrics})
            rows.append(row)
    cols = [Column("task", "task"), Column("budget", "budget"), Column("method", "method"),
            Column("config", "config"), Column("trial", "trial"), Column("seeds", "seeds")]
    cols += [Column(m, label, "max") for m, label in metrics]  # accuracies, retention and returns: higher is better
    caption = (f"{HIGHLIGHT_NOTE} Where a cell has several trials, the one with the best mean "
               f"{objective[0]} ({objective[1]}) is shown.")
    if reference:
        caption += (f" The {PSI0_LABEL} row of a block is the pretrained reward ψ0 before any adaptation (one model "
                    "per task, read from the block's trials): a reference, never highlighted, with empty retention "
                    "and style-gain cells (they are measured relative to ψ0).")
    if mixed:
        caption += f" The trials disagree on ψ0 for {', '.join(dict.fromkeys(mixed))}: the row shows the first method's."
    return Table("Table I: methods × tasks × budgets", _with_note(caption, links), cols, rows,
                 block=("task", "budget"), reference=frozenset(reference))


def epic_table(trials: Sequence[Any], objective: tuple[str, str], links: RunLinks | None = None) -> Table | None:
    """EPIC distance of ψ0 and of the adapted reward to the original, target and style rewards
    (lower = closer), for the trials of Table I. None without EPIC metrics."""
    kinds = [k for k in EPIC_KINDS if any(t.stat(f"epic/{k}").ok for t in trials)]
    if not kinds:
        return None
    rows = []
    for t, row in _cell_rows(trials, objective, links):
        for k in kinds:
            row[f"psi0/{k}"] = t.stat(f"epic/{k}", psi0=True)
            row[f"adapted/{k}"] = t.stat(f"epic/{k}")
        rows.append(row)
    cols = [Column("task", "task"), Column("budget", "budget"), Column("method", "method"),
            Column("config", "config"), Column("trial", "trial")]
    for k in kinds:  # only the adapted columns compete; ψ0 is the same model in every row of a task
        cols += [Column(f"psi0/{k}", f"ψ0 vs {k}"), Column(f"adapted/{k}", f"adapted vs {k}", "min")]
    caption = ("EPIC pseudometric (0 = equivalent rewards, 1 = opposite) between a learned reward and the "
               "ground-truth original, target (original + style) and style rewards, on held-out transitions. "
               + HIGHLIGHT_NOTE.replace("Best", "Best (lowest)"))
    return Table("EPIC distances: ψ0 vs adapted", _with_note(caption, links), cols, rows, block=("task", "budget"))


def pareto_table(trials: Sequence[Any], pareto: set[int], metric_names: Sequence[str],
                 links: RunLinks | None = None) -> Table | None:
    """The Pareto set: one row per member, with its objectives."""
    members = sorted((t for t in trials if t.number in pareto), key=lambda t: t.number)
    if not members:
        return None
    cols = [Column("trial", "trial"), Column("task", "task"), Column("method", "method"),
            Column("budget", "budget"), Column("config", "config")]
    cols += [Column(m, m) for m in metric_names]
    rows = [{"trial": trial_cell(t, links), "task": t.env, "method": t.method, "budget": t.budget,
             "config": t.config_label(), **{m: t.stat(m) for m in metric_names}} for t in members]
    caption = "Non-dominated trials over the sweep's objectives (mean ± s.e. over seeds)."
    return Table("Pareto set", _with_note(caption, links), cols, rows)


def unfinished_table(trials: Sequence[Any], links: RunLinks | None = None) -> Table | None:
    """Trials whose run did not complete: state and error, so a partial sweep says what is missing (the
    linked run has the rest of the error)."""
    retried = {number(t.tags.get("retry_of"), int): t.number for t in trials if t.tags.get("retry_of")}
    rows = [{"trial": trial_cell(t, links), "run": t.name, "state": t.state, "error": t.error,
             "retry": f"#{retried[t.number]}" if t.number in retried else ""}
            for t in sorted(trials, key=lambda t: t.number) if t.state != "COMPLETE"]
    if not rows:
        return None
    cols = [Column("trial", "trial"), Column("run", "run"), Column("state", "state"), Column("error", "error"),
            Column("retry", "retried as")]
    return Table("Trials that did not complete", _with_note("", links), cols, rows)
