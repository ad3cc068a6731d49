"""``flora report``: one sweep's MLflow runs (and its Optuna study) -> ``index.html`` + ``report.md`` + PNGs.

Reads the layout of orchestration/tracking.py (docs/reference-notes.md, 'MLflow layout'): the parent run
``sweep:<name>`` (tag ``flora.kind=sweep``, ``optuna.study_name``, ``flora.metrics``, ``flora.directions``,
``flora.run_cap``), its child runs (tags method/adapter/scheme/rank/alpha/budget/env/seed,
``optuna.trial_number``, ``flora.state``, ``flora.pareto``; ``final/*`` and ``psi0/*`` metrics), and each
replicate's full trial result, the child-run artifact ``results/seed<k>.json`` (flora/trial.py). Per-seed
statistics come from those results; a run without them (a reused trial's source is looked up first,
then the logged seed means and ``final/<k>/std``) still gets a row. An online sweep's report also embeds a short
clip per method, rendered from the final actor its best trial logged (``policy/seed<k>``; dashboards/clips.py).

The Optuna study is read when its storage exists: trial states (RUNNING and WAITING trials have no
MLflow run yet), directions and the Pareto set. Nothing is ever created: a missing sqlite file is
reported, not made. The report is then logged as artifacts ``report/`` of the parent run.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dashboards.tables import ONLINE_METRICS, TrialRecord, number
from flora.errors import FloraError
from orchestration import store_layout as layout

PARENT_TAG = "mlflow.parentRunId"  # what orchestration.tracking writes (MLflow's own nesting tag)
DEFAULT_TRACKING_URI, DEFAULT_STORAGE = layout.DEFAULT_TRACKING_URI, layout.DEFAULT_STORAGE
TRACKING_ENV, STORAGE_ENV = layout.TRACKING_ENV, layout.STORAGE_ENV
DIAL_KEYS = ("dial/pref_acc/original", "dial/pref_acc/target")


@dataclass
class SweepData:
    """Everything a report needs, loaded once."""

    name: str
    tracking_uri: str
    experiment_id: str | None = None
    experiment_name: str = ""
    parent: Any = None  # mlflow Run
    trials: list[TrialRecord] = field(default_factory=list)
    metric_names: list[str] = field(default_factory=list)
    directions: list[str] = field(default_factory=list)
    run_cap: int | None = None
    optuna_states: Counter | None = None
    pareto: set[int] = field(default_factory=set)
    spec: dict = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)  # what is missing or was worked around
    known: list[str] = field(default_factory=list)  # other sweeps in the store (unknown-sweep message)

    @property
    def complete(self) -> list[TrialRecord]:
        return [t for t in self.trials if t.state == "COMPLETE"]

    @property
    def objective(self) -> tuple[str, str]:
        """The first objective, the selection rule's key (dashboards.tables); a sensible default otherwise."""
        if self.metric_names:
            return self.metric_names[0], (self.directions or ["maximize"])[0]
        online = any(k in t.metrics for t in self.trials for k in ONLINE_METRICS)
        return ("eval/style_return" if online else "pref_acc/target"), "maximize"

    def status_line(self) -> str:
        """``3 of 12 trials finished; FAILED: 1`` (Optuna's states when the study was read, else the runs')."""
        if self.optuna_states is not None:
            states = Counter(self.optuna_states)
        else:
            states = Counter(t.state for t in self.trials)
        done = states.pop("COMPLETE", 0)
        total = self.run_cap if self.run_cap is not None else done + sum(states.values())
        names = {"FAIL": "FAILED", "KILLED": "FAILED"}
        rest: Counter[str] = Counter()
        for k, v in states.items():
            rest[names.get(k, k)] += v
        order = ["PRUNED", "RUNNING", "WAITING", "FAILED"]
        parts = [f"{k}: {rest[k]}" for k in order + sorted(set(rest) - set(order)) if rest.get(k)]
        return "; ".join([f"{done} of {total} trials finished"] + parts)


# ---------------------------------------------------------------------------------------------------- loading
def resolve(url: str | None, env_var: str, default: str) -> str:
    """Flag > environment variable > default; relative sqlite paths are made absolute (so messages and
    the server command printed in the report work from anywhere)."""
    url = url or os.environ.get(env_var) or default
    prefix = "sqlite:///"
    if url.startswith(prefix) and not url.startswith(prefix + "/") and ":memory:" not in url:
        url = prefix + str(Path(url[len(prefix):]).resolve())
    return url


def _missing_sqlite(url: str) -> bool:
    return url.startswith("sqlite:///") and not Path(url[len("sqlite:///"):]).exists()


def load_sweep(name: str, tracking_uri: str, storage: str | None, storage_explicit: bool = False) -> SweepData:
    """Read the sweep ``name``. Never raises for a missing/empty sweep: ``parent`` is None then, and
    ``notes``/``known`` say why."""
    data = SweepData(name, tracking_uri)
    study = _load_study(data, name, storage, storage_explicit)
    if _missing_sqlite(tracking_uri):  # MlflowClient would create an empty database here
        data.notes.append(f"no MLflow database at {tracking_uri}")
        return data
    from mlflow import MlflowClient

    client = MlflowClient(tracking_uri)
    data.parent = _find_parent(client, data, name, study)
    if data.parent is None:
        if data.optuna_states is not None:
            data.notes.append(f"the Optuna study {name!r} exists ({sum(data.optuna_states.values())} trials) but "
                              f"has no MLflow parent run in {tracking_uri}: pass the --tracking-uri the sweep used")
        return data
    tags = data.parent.data.tags
    data.experiment_id = data.parent.info.experiment_id
    data.experiment_name = client.get_experiment(data.experiment_id).name
    data.metric_names = data.metric_names or [m for m in tags.get(layout.METRICS, "").split(",") if m]
    data.directions = data.directions or [d for d in tags.get(layout.DIRECTIONS, "").split(",") if d]
    data.run_cap = number(tags.get(layout.RUN_CAP), int)
    data.spec = _parent_spec(client, data.parent.info.run_id)
    runs = _children(client, data.experiment_id, data.parent.info.run_id)
    data.trials = [_record(client, r) for r in runs]
    _fill_reused(data.trials)
    if study is None:
        data.pareto = {t.number for t in data.trials if t.tags.get(layout.PARETO) == "true"}
    lacking = [t.number for t in data.complete if not t.results]
    if lacking:
        data.notes.append(f"no per-seed result artifacts (results/seed<k>.json) for trial(s) "
                          f"{_numbers(lacking)}: their s.e. comes from final/<metric>/std (objectives only), "
                          "and they have no probe for the t-SNE map")
    return data


def _numbers(ns) -> str:
    ns = sorted(ns)
    return ", ".join(f"#{n}" for n in ns[:12]) + (f" and {len(ns) - 12} more" if len(ns) > 12 else "")


def _load_study(data: SweepData, name: str, storage: str | None, explicit: bool):
    """The Optuna study, or None (with a note) when the storage or the study is not there."""
    if not storage:
        return None
    if _missing_sqlite(storage):
        if explicit:
            data.notes.append(f"no Optuna database at {storage}: trial counts come from MLflow only")
        return None
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    st: optuna.storages.BaseStorage
    try:
        if storage.startswith("journal://"):
            from optuna.storages.journal import JournalFileBackend

            st = optuna.storages.JournalStorage(JournalFileBackend(storage[len("journal://"):]))
        else:
            st = optuna.storages.RDBStorage(storage, engine_kwargs={"connect_args": {"timeout": 30}}
                                            if storage.startswith("sqlite") else {})
        study = optuna.load_study(study_name=name, storage=st)
    except KeyError:
        data.notes.append(f"no Optuna study {name!r} in {storage}: trial counts come from MLflow only")
        return None
    except Exception as exc:  # noqa: BLE001 - an unreachable study only costs the RUNNING/WAITING counts
        data.notes.append(f"could not read the Optuna study from {storage} ({exc}): counts come from MLflow only")
        return None
    trials = study.get_trials(deepcopy=False)
    # Withdrawn trials (sweeps/controller.py) were never run: they are not failures.
    data.optuna_states = Counter(t.state.name for t in trials if not t.user_attrs.get(layout.WITHDRAWN))
    data.directions = [d.name.lower() for d in study.directions]
    data.metric_names = list(study.metric_names or [])
    if any(t.state.name == "COMPLETE" for t in trials):
        best = study.best_trials if len(study.directions) > 1 else [study.best_trial]
        data.pareto = {t.number for t in best}
    return study


def _find_parent(client, data: SweepData, name: str, study):
    """The parent run: the id the study stores, else the oldest ``sweep:<name>`` (the controller's rule)."""
    pid = study.user_attrs.get("mlflow.parent_run_id") if study is not None else None
    if pid:
        try:
            run = client.get_run(pid)
            if run.info.lifecycle_stage == "active":
                return run
        except Exception:  # noqa: BLE001 - the study may point at another tracking server
            data.notes.append(f"the Optuna study's parent run {pid} is not in {data.tracking_uri}")
    exps = [e.experiment_id for e in client.search_experiments()]
    parents = _search(client, exps, "tags.`flora.kind` = 'sweep'") if exps else []
    mine = [r for r in parents if r.data.tags.get("optuna.study_name") == name]
    if not mine:
        data.known = sorted({r.data.tags.get("optuna.study_name", "?") for r in parents})
        return None
    if len(mine) > 1:
        data.notes.append(f"{len(mine)} parent runs are named sweep:{name}; the oldest is reported")
    return min(mine, key=lambda r: (r.info.start_time, r.info.run_id))


def _search(client, experiment_ids: list[str], filter_string: str) -> list:
    out, token = [], None
    while True:
        page = client.search_runs(experiment_ids, filter_string, max_results=1000, page_token=token)
        out += list(page)
        token = page.token
        if not token:
            return out


def _children(client, experiment_id: str, parent_id: str) -> list:
    runs = _search(client, [experiment_id], f"tags.`{PARENT_TAG}` = '{parent_id}'")
    return [r for r in runs if r.data.tags.get("optuna.trial_number", "").isdigit()]


def _parent_spec(client, run_id: str) -> dict:
    """The sweep YAML the controller logged (description, mode); {} when absent."""
    import yaml

    try:
        with tempfile.TemporaryDirectory() as tmp:
            return yaml.safe_load(Path(client.download_artifacts(run_id, "sweep.yaml", tmp)).read_text()) or {}
    except Exception:  # noqa: BLE001 - the spec only adds the description
        return {}


def _record(client, run) -> TrialRecord:
    rec = TrialRecord(int(run.data.tags["optuna.trial_number"]), run.info.run_id, run.info.run_name or "",
                      run.info.status, dict(run.data.tags), dict(run.data.metrics))
    if rec.state == "COMPLETE":
        rec.results = _results(client, rec.run_id)
        wanted = [k for k in ONLINE_METRICS if k in rec.metrics]  # curves vs env steps (online tier)
        if not any(r.get("alpha_dial") for r in rec.results):
            wanted += [k for k in DIAL_KEYS if k in rec.metrics]  # the dial from its logged seed means
        for k in wanted:
            rec.histories[k] = sorted((m.step, m.value) for m in client.get_metric_history(rec.run_id, k))
    return rec


def _results(client, run_id: str) -> list[dict]:
    try:
        files = [f.path for f in client.list_artifacts(run_id, "results") if f.path.endswith(".json")]
    except Exception:  # noqa: BLE001 - no artifact store or no results: stats fall back to run metrics
        return []
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        for path in sorted(files):
            try:
                out.append(json.loads(Path(client.download_artifacts(run_id, path, tmp)).read_text()))
            except (OSError, ValueError):
                continue
    return out


def _fill_reused(trials: list[TrialRecord]) -> None:
    """A trial told from an identical earlier computation (tag ``flora.reused_from``) has no results of
    its own; it shares its source's (same seeds, same numbers)."""
    by_number = {t.number: t for t in trials}
    for t in trials:
        src = by_number.get(number(t.tags.get(layout.REUSED_FROM), int))
        if src is not None and not t.results:
            t.results = src.results


# ---------------------------------------------------------------------------------------------------- building
@dataclass
class Report:
    """What ``build_report`` wrote: the paths, the tables and figures, and why any piece is missing."""

    data: SweepData
    out_dir: Path
    tables: dict[str, Any] = field(default_factory=dict)  # key -> dashboards.tables.Table
    drawn: dict[str, Any] = field(default_factory=dict)  # key -> list[dashboards.figures.Figure] | reason
    clips: Any = None  # dashboards.clips.Clips of an online sweep; None: no clips section (offline)
    logged: bool = False

    index = property(lambda self: self.out_dir / "index.html")
    markdown = property(lambda self: self.out_dir / "report.md")

    @property
    def figures(self) -> list:
        return [f for made in self.drawn.values() if not isinstance(made, str) for f in made]

    @property
    def skipped(self) -> dict[str, str]:
        return {k: v for k, v in self.drawn.items() if isinstance(v, str)}


def build_report(name: str, out_dir: str | Path, tracking_uri: str | None = None, storage: str | None = None,
                 log_artifacts: bool = True) -> Report:
    """Load the sweep, draw every figure its data supports, write ``index.html`` and ``report.md`` into
    ``out_dir`` and (``log_artifacts``) log them as ``report/`` artifacts of the parent run."""
    from dashboards import figures, tables
    from dashboards.compose import compose_table

    tracking = resolve(tracking_uri, TRACKING_ENV, DEFAULT_TRACKING_URI)
    store = resolve(storage, STORAGE_ENV, DEFAULT_STORAGE)
    data = load_sweep(name, tracking, store, storage_explicit=bool(storage or os.environ.get(STORAGE_ENV)))
    if data.parent is None:  # before anything is written: a report of no sweep would only mislead
        there = f"sweeps there: {', '.join(data.known)}" if data.known else "no sweeps there"
        raise FloraError("; ".join([f"no sweep named {name!r} in {tracking}", *data.notes, there]))
    out = Path(out_dir)
    (out / "figures").mkdir(parents=True, exist_ok=True)
    rep = Report(data, out)
    done, obj = data.complete, data.objective
    links = tables.RunLinks.of(data.tracking_uri, data.experiment_id)  # trial cells link to their MLflow run
    if done:
        made = {"table_one": tables.table_one(done, obj, links), "epic": tables.epic_table(done, obj, links),
                "pareto": tables.pareto_table(done, data.pareto, data.metric_names, links)
                if len(data.metric_names) > 1 else None, "compose": compose_table(done, links)}
        rep.tables.update({k: v for k, v in made.items() if v is not None})
        rep.drawn = figures.draw_all(data, out / "figures")
        rep.clips = _clips(data, out)
    unfinished = tables.unfinished_table(data.trials, links)
    if unfinished is not None:
        rep.tables["unfinished"] = unfinished
    write_pages(rep)
    if log_artifacts and data.parent is not None:
        rep.logged = _log(rep)
        if not rep.logged:
            write_pages(rep)  # again, with the upload's failure in the status notes
    return rep


def _clips(data: SweepData, out: Path):
    """The clips section of an online sweep (None for offline ones); a failure becomes its one line."""
    from dashboards import clips

    if not clips.is_online(data):
        return None
    try:
        from mlflow import MlflowClient

        return clips.make_clips(data, out, MlflowClient(data.tracking_uri))
    except Exception as exc:  # noqa: BLE001 - the clips illustrate; the report stands without them
        return clips.Clips([], [f"no clips: {type(exc).__name__}: {str(exc).splitlines()[0][:300] if str(exc) else ''}"])


def _log(rep: Report) -> bool:
    """Log what this report wrote (never other files lying in ``out_dir``) as ``report/`` artifacts."""
    from mlflow import MlflowClient

    client = MlflowClient(rep.data.tracking_uri)
    rid = rep.data.parent.info.run_id
    try:
        client.log_artifact(rid, str(rep.index), "report")
        client.log_artifact(rid, str(rep.markdown), "report")
        for fig in rep.figures:
            client.log_artifact(rid, str(fig.path), "report/figures")
        from dashboards.clips import paths

        for clip in paths(rep.clips):
            client.log_artifact(rid, str(clip), "report/clips")
    except Exception as exc:  # noqa: BLE001 - the files on disk are the report; the upload is a copy
        rep.data.notes.append(f"could not log the report to the parent run: {exc}")
        return False
    return True


# ---------------------------------------------------------------------------------------------------- pages
# (section id, heading, figure keys of dashboards.figures.draw_all, table keys) in page order.
SECTIONS = (
    ("table-one", "Results", (), ("table_one",)),
    ("compose", "Style composition", ("compose",), ("compose",)),
    ("curves", "Curves", ("accuracy", "epic", "online"), ()),
    ("ablations", "Rank and alpha ablations", ("rank", "alpha", "dial"), ()),
    ("pareto", "Pareto front", ("pareto",), ("pareto",)),
    ("epic", "EPIC distances", (), ("epic",)),
    ("tsne", "Reward maps", ("tsne",), ()),
    ("unfinished", "Unfinished trials", (), ("unfinished",)),
)
STYLE = """body{font-family:system-ui,sans-serif;margin:2em auto;max-width:1200px;color:#222}
table{border-collapse:collapse;margin:.5em 0 1.5em}th,td{border:1px solid #ccc;padding:3px 8px;font-size:13px}
th{background:#f0f0f0}td.num,td.best,td.worst{text-align:right;font-variant-numeric:tabular-nums}
td.best{background:#d8f3dc;font-weight:bold}td.worst{background:#fde2e1;font-style:italic}
tr.ref td{background:#f4f6fb;color:#445}
.caption,.meta,figcaption{color:#555;font-size:13px}.status{font-size:17px;font-weight:bold}
.skip{color:#8a6d00}img{max-width:100%;border:1px solid #eee}figure{margin:1em 0}code{background:#f5f5f5}
figure.clip{display:inline-block;vertical-align:top;max-width:340px;margin:0 1em 1em 0}video{background:#000}"""


def _header(rep: Report) -> tuple[str, list[str], list[str]]:
    """(title, meta lines, status lines) shared by both pages."""
    d = rep.data
    assert d.parent is not None  # build_report refuses a sweep without one before writing
    meta = [d.spec.get("description", ""), f"experiment {d.experiment_name} (id {d.experiment_id}), parent run "
            f"sweep:{d.name} ({d.parent.info.run_id}), tracking URI {d.tracking_uri}",
            "objectives: " + ", ".join(f"{m} ({g})" for m, g in zip(d.metric_names, d.directions)),
            f"generated {time.strftime('%Y-%m-%d %H:%M:%S %Z')}"]
    status = [d.status_line()]
    if not d.complete:
        status.append("No finished trials yet: nothing to tabulate or plot.")
    return f"flora report: {d.name}", [m for m in meta if m], status


def write_pages(rep: Report) -> None:
    """``index.html`` (static: tables, <img> and <video> tags, no scripts) and ``report.md`` (the same tables)."""
    import html

    esc = html.escape
    title, meta, status = _header(rep)
    notes = rep.data.notes
    h = [f"<!doctype html><html lang=en><head><meta charset=utf-8><title>{esc(title)}</title>"
         f"<style>{STYLE}</style></head><body>", f"<h1>{esc(title)}</h1>"]
    h += [f"<p class=meta>{esc(m)}</p>" for m in meta]
    h += ["<section id=status><h2>Status</h2>"] + [f"<p class=status>{esc(s)}</p>" for s in status]
    if notes:
        h.append("<ul class=notes>" + "".join(f"<li>{esc(n)}</li>" for n in notes) + "</ul>")
    h.append("</section>")
    md = [f"# {title}", ""] + [f"{m}  " for m in meta] + ["", "## Status", ""] + [f"**{s}**" for s in status] + [""]
    md += [f"- {n}" for n in notes] + ([""] if notes else [])
    if rep.data.complete:
        for sid, heading, fig_keys, table_keys in SECTIONS:
            tables = [rep.tables[k] for k in table_keys if k in rep.tables]
            drawn = [(k, rep.drawn[k]) for k in fig_keys if k in rep.drawn]
            if sid in ("unfinished", "compose") and not tables:  # only sweeps that have them
                continue
            h.append(f"<section id={sid}><h2>{esc(heading)}</h2>")
            md += [f"## {heading}", ""]
            for k, made in drawn:
                if isinstance(made, str):
                    h.append(f"<p class=skip id=skip-{k}>{esc(made)}</p>")
                    md += [f"_{made}_", ""]
                    continue
                for f in made:
                    rel = f"figures/{f.path.name}"
                    h.append(f"<figure id=fig-{f.path.stem}><img src=\"{esc(rel)}\" alt=\"{esc(f.title)}\">"
                             f"<figcaption><b>{esc(f.title)}.</b> {esc(f.caption)}</figcaption></figure>")
                    md += [f"![{f.title}]({rel})", "", f"*{f.title}.* {f.caption}", ""]
            for t in tables:
                h.append(t.to_html())
                md += [t.to_markdown()]
            if not tables and not drawn:
                h.append("<p class=skip>nothing to show</p>")
            h.append("</section>")
            if sid == "curves" and rep.clips is not None:
                from dashboards.clips import clip_html, clip_markdown

                h += ["<section id=clips><h2>Policy clips</h2><p class=caption>The final deterministic policy of "
                      "each method's best trial, on one seeded episode (the same for every method).</p>",
                      *clip_html(rep.clips, esc), "</section>"]
                md += ["## Policy clips", "", *clip_markdown(rep.clips)]
    elif "unfinished" in rep.tables:
        h.append("<section id=unfinished>" + rep.tables["unfinished"].to_html() + "</section>")
        md.append(rep.tables["unfinished"].to_markdown())
    browse = [f"mlflow ui --backend-store-uri {rep.data.tracking_uri}"]
    h.append("<section id=browse><h2>Browse</h2>" + "".join(f"<p><code>{esc(b)}</code></p>" for b in browse)
             + "<p class=meta>See dashboards/README.md for optuna-dashboard, the Ray dashboard and run filters.</p>"
             "</section></body></html>")
    md += ["## Browse", ""] + [f"    {b}" for b in browse] + [""]
    rep.index.write_text("\n".join(h) + "\n", encoding="utf-8")
    rep.markdown.write_text("\n".join(md) + "\n", encoding="utf-8")
