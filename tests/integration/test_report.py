"""``flora report`` on a real small sweep, a partial one, an empty one and an unknown one.

One module-scoped sweep: a tiny spec of two methods × two budgets × two seeds (4 trials, 8 trial runs of
flora's real offline trial), multi-objective so the Pareto front is drawn. The partial and empty cases
work on copies of its stores, changed the way a crashed or just-started sweep leaves them, so the
module runs only that one sweep (about 40 s on 2 cores).
"""

from __future__ import annotations

import html
import json
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

optuna = pytest.importorskip("optuna")
pytest.importorskip("mlflow")
pytest.importorskip("sklearn")

from mlflow import MlflowClient  # noqa: E402

from dashboards.cli import main as report_main  # noqa: E402
from sweeps.cli import main as sweep_main  # noqa: E402

NAME = "report-test"
SPEC = f"""
name: {NAME}
mode: offline
method: grid
seed: 0
metrics:
  - {{name: pref_acc/target, goal: maximize}}
  - {{name: retention, goal: maximize}}
parameters:
  method: {{values: [flora, finetune]}}
  query.budget: {{values: [10, 20]}}
base:
  env: {{name: walker-walk}}
  bank: {{steps: 10000}}
  psi0: {{queries: 100}}
  query: {{rounds: 2}}
  eval: {{pairs: 100, epic_transitions: 100}}
seeds: 2
"""
PNG = b"\x89PNG\r\n\x1a\n"


@dataclass
class Stores:
    root: Path
    tracking: str
    storage: str


def report_cache(tmp_path_factory) -> Path:
    """FLORA_CACHE shared with test_report_browser.py: the same bank/ψ0 sizes are built once per session."""
    return tmp_path_factory.getbasetemp() / "flora-report-cache"


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    root = tmp_path_factory.mktemp("report-sweep")
    mp = pytest.MonkeyPatch()
    mp.setenv("FLORA_CACHE", str(report_cache(tmp_path_factory)))
    mp.chdir(root)
    (root / "spec.yaml").write_text(SPEC)
    stores = Stores(root, f"sqlite:///{root}/mlflow.db", f"sqlite:///{root}/optuna.db")
    try:
        rc = sweep_main(["sweep", "run", str(root / "spec.yaml"), "--inline", "--storage", stores.storage,
                         "--tracking-uri", stores.tracking])
        assert rc == 0
        yield stores
    finally:
        mp.undo()


def _copy(stores: Stores, dst: Path) -> Stores:
    """Copies of both databases (artifact URIs still point at the original run artifacts: read-only use)."""
    import sqlite3

    dst.mkdir(parents=True, exist_ok=True)
    for name in ("mlflow.db", "optuna.db"):  # the backup API: a plain file copy can miss a live WAL
        with sqlite3.connect(stores.root / name) as src, sqlite3.connect(dst / name) as out:
            src.backup(out)
    return Stores(dst, f"sqlite:///{dst}/mlflow.db", f"sqlite:///{dst}/optuna.db")


def _report(stores: Stores, out: Path, *extra: str, name: str = NAME) -> int:
    return report_main(["report", name, "--out", str(out), "--tracking-uri", stores.tracking, *extra])


def _table(md: str, title: str, header: bool = False):
    """The body rows of the markdown table under ``### title`` as cell lists (with ``header``: also the labels)."""
    block = md.split(f"### {title}", 1)[1].split("\n### ", 1)[0].split("\n## ", 1)[0]
    lines = [[c.strip() for c in ln.strip().strip("|").split("|")] for ln in block.splitlines() if ln.startswith("|")]
    return (lines[0], lines[2:]) if header else lines[2:]


def _link(text: str) -> tuple[str, str]:
    """``[#7](http://…)`` -> ("#7", "http://…")."""
    m = re.fullmatch(r"\[([^\]]*)\]\(([^)\s]*)\)", text)
    assert m, f"not a markdown link: {text!r}"
    return m.group(1), m.group(2)


def _run_url(exp_id: str, run_id: str) -> str:
    """Where a trial link of a sqlite-backed sweep leads: ``mlflow ui``'s default address."""
    return f"http://127.0.0.1:5000/#/experiments/{exp_id}/runs/{run_id}"


def _cell(text: str) -> tuple[float, float, str]:
    """``**0.620 ± 0.050**`` -> (0.62, 0.05, "best"); italics -> "worst"."""
    mark = "best" if text.startswith("**") else "worst" if text.startswith("_") else ""
    mean, _, se = text.strip("*_").partition(" ± ")
    return float(mean), float(se) if se else math.nan, mark


def _per_seed(client: MlflowClient, run_id: str, tmp: Path) -> list[dict]:
    """The trial results the controller logged, read independently of dashboards/."""
    paths = [f.path for f in client.list_artifacts(run_id, "results")]
    return [json.loads(Path(client.download_artifacts(run_id, p, str(tmp))).read_text()) for p in paths]


def _assert_png(path: Path) -> None:
    import matplotlib.image

    assert path.read_bytes()[:8] == PNG, f"{path} is not a PNG"
    img = matplotlib.image.imread(path)
    assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100, (path, img.shape)
    assert float(np.std(img[..., :3])) > 0.01, f"{path} is blank"


# ------------------------------------------------------------------------------------------------ complete
def test_report_of_a_finished_sweep(sweep, tmp_path, capsys):
    out = tmp_path / "report"
    assert _report(sweep, out, "--storage", sweep.storage) == 0
    printed = capsys.readouterr().out
    assert f"sweep {NAME}: 4 of 4 trials finished" in printed
    md, page = (out / "report.md").read_text(), (out / "index.html").read_text()

    # Table I: one row per task × budget × method, mean ± s.e. over the two seeds, from the logged results.
    client = MlflowClient(sweep.tracking)
    exp = client.get_experiment_by_name(f"flora/walker-walk/{NAME}")
    (parent,) = client.search_runs([exp.experiment_id], "tags.`flora.kind` = 'sweep'")
    children = client.search_runs([exp.experiment_id], f"tags.`mlflow.parentRunId` = '{parent.info.run_id}'")
    by_cell = {(r.data.tags["budget"], r.data.tags["method"]): r for r in children}
    names, all_rows = _table(md, "Table I: methods × tasks × budgets", header=True)
    # Each budget block starts with ψ0's row (a reference), then the methods.
    assert [(r[0], r[1], r[2]) for r in all_rows] == [("walker-walk", b, m) for b in ("10", "20")
                                                      for m in ("ψ0 (before)", "flora", "finetune")]
    rows = [r for r in all_rows if r[2] != "ψ0 (before)"]
    columns = {"original acc.": "pref_acc/original", "style acc.": "pref_acc/target", "retention": "retention"}
    for row in rows:
        run = by_cell[(row[1], row[2])]
        assert _link(row[4]) == (f"#{run.data.tags['optuna.trial_number']}", _run_url(exp.experiment_id, run.info.run_id))
        assert row[5] == "2"
        seeds = _per_seed(client, run.info.run_id, tmp_path / run.info.run_id)
        assert len(seeds) == 2
        for label, key in columns.items():
            vals = np.array([s["metrics"][key] for s in seeds])
            mean, se, _ = _cell(row[names.index(label)])
            assert mean == pytest.approx(vals.mean(), abs=6e-4), (row, key)
            assert se == pytest.approx(vals.std(ddof=1) / np.sqrt(2), abs=6e-4), (row, key)
            assert mean == pytest.approx(run.data.metrics[f"final/{key}"], abs=6e-4)  # the controller's seed mean
    # ψ0's row: its own accuracies (what the runs of its block logged as psi0/*), no config, trial, seeds or
    # retention (relative to ψ0 itself), and never highlighted.
    for row in (r for r in all_rows if r[2] == "ψ0 (before)"):
        assert row[3:6] == ["", "", ""] and row[names.index("retention")] == "", row
        for label in ("original acc.", "style acc."):
            text = row[names.index(label)]
            assert not text.startswith(("**", "_")), f"ψ0's {label} is highlighted: {text}"
            mean, _, _ = _cell(text)
            for m in ("flora", "finetune"):
                assert mean == pytest.approx(by_cell[(row[1], m)].data.metrics[f"psi0/{columns[label]}"], abs=6e-4)
    assert page.count("<tr class=ref>") == 2
    assert f"links open in `mlflow ui --backend-store-uri {sweep.tracking}`" in md
    for row in rows:  # the page links the same runs, escaped as HTML attributes
        run = by_cell[(row[1], row[2])]
        href = html.escape(_run_url(exp.experiment_id, run.info.run_id), quote=True)
        assert f'<a href="{href}">#{run.data.tags["optuna.trial_number"]}</a>' in page
    # Best (bold) and worst (italics) per column within each budget block, among the methods only.
    for block in (rows[:2], rows[2:]):
        for label in columns:
            a, b = (_cell(r[names.index(label)]) for r in block)
            if a[0] != b[0]:
                hi, lo = (a, b) if a[0] > b[0] else (b, a)
                assert (hi[2], lo[2]) == ("best", "worst"), (label, block)

    # The EPIC table compares ψ0 with the adapted reward against original, target and style.
    epic = _table(md, "EPIC distances: ψ0 vs adapted")
    assert len(epic) == 4 and all(len(r) == 11 for r in epic)
    psi0 = {r[5] for r in epic}
    assert len(psi0) == 1, "one ψ0 for the whole bank"
    for r in epic:
        assert _link(r[4])[1] == _run_url(exp.experiment_id, by_cell[(r[1], r[2])].info.run_id)

    # Figures: every one the data supports exists, is a real PNG and is on the page; the rest say why not.
    figs = {p.name for p in (out / "figures").glob("*.png")}
    assert figs == {"accuracy_vs_budget.png", "epic_vs_budget.png", "pareto_front.png", "tsne_walker-walk.png"}
    for name in figs:
        _assert_png(out / "figures" / name)
    srcs = re.findall(r'<img src="([^"]+)"', page)
    assert sorted(srcs) == sorted(f"figures/{n}" for n in figs)
    assert all(f"](figures/{n})" in md for n in figs)
    for reason in ("no online metrics in this sweep", "the sweep does not vary adapter.rank",
                   "the sweep does not vary adapter.alpha", "no alpha dial in this sweep"):
        assert reason in page and reason in md
    assert "id=clips" not in page and "Policy clips" not in md and not (out / "clips").exists()  # offline
    pareto = _table(md, "Pareto set")
    assert {_link(r[0])[0] for r in pareto} == {f"#{t.number}" for t in optuna.load_study(
        study_name=NAME, storage=sweep.storage).best_trials}
    by_number = {f"#{r.data.tags['optuna.trial_number']}": r for r in children}
    for r in pareto:
        text, url = _link(r[0])
        assert url == _run_url(exp.experiment_id, by_number[text].info.run_id)

    # The same files are artifacts of the parent run.
    logged = {a.path for a in client.list_artifacts(parent.info.run_id, "report")}
    assert {"report/index.html", "report/report.md", "report/figures"} <= logged
    assert {a.path.rsplit("/", 1)[1] for a in client.list_artifacts(parent.info.run_id, "report/figures")} == figs


def test_rank_ablation_figure_from_records(tmp_path):
    """The rank ablation (paper Fig. 6) appears when LoRA ranks vary; checked on in-memory records, so
    this module still runs one sweep only."""
    from dashboards import figures
    from dashboards.tables import TrialRecord

    trials = []
    for i, rank in enumerate((2, 8, 32)):
        tags = {"method": "flora", "adapter": "lora", "env": "walker-walk", "budget": "50", "rank": str(rank),
                "alpha": "16", "seed": "0,1", "flora.state": "COMPLETE"}
        results = [{"metrics": {"pref_acc/original": 0.8 - rank / 800 + s / 100, "pref_acc/target": 0.6 + rank / 100,
                                "retention": 0.95},
                    "psi0": {"metrics": {"pref_acc/original": 0.82}}} for s in (0, 1)]
        trials.append(TrialRecord(i, f"run{i}", f"t{i}", "FINISHED", tags, {}, results))
    (fig,) = figures.draw_rank(trials, ("pref_acc/target", "maximize"), tmp_path)
    _assert_png(fig.path)
    assert figures.draw_alpha(trials, ("pref_acc/target", "maximize"), tmp_path).startswith("the sweep does not vary")


def test_run_links_reference_rows_and_escaping():
    """Trial links for a tracking server (credentials stripped) and a local store; reference rows are not
    highlighted; link text and URLs are escaped in both renderings. In-memory, no sweep."""
    from dashboards.tables import Column, Link, RunLinks, Stat, Table

    served = RunLinks.of("https://bob:secret@mlflow.example.org/ml/", "3")
    assert served is not None and served.url("ab12") == "https://mlflow.example.org/ml/#/experiments/3/runs/ab12"
    assert "secret" not in served.url("ab12") + served.note
    local = RunLinks.of("sqlite:////data/mlflow.db", "7")
    assert local is not None and local.url("r1") == "http://127.0.0.1:5000/#/experiments/7/runs/r1"
    assert "`mlflow ui --backend-store-uri sqlite:////data/mlflow.db`" in local.note
    assert RunLinks.of("databricks", "1") is None and RunLinks.of("sqlite:////x.db", None) is None

    rows = [{"m": "ref", "v": Stat(0.9, math.nan, 1), "t": ""},
            {"m": "a", "v": Stat(0.5, math.nan, 1), "t": Link("#1", 'http://h/?a=1&b="x" (y)|z')},
            {"m": "b", "v": Stat(0.7, math.nan, 1), "t": Link("#2", "http://h/2")}]
    table = Table("T", "", [Column("m", "m"), Column("t", "trial"), Column("v", "v", "max")], rows,
                  reference=frozenset({0}))
    assert table.marks == {(2, "v"): "best", (1, "v"): "worst"}, "the reference row (best value) does not compete"
    body = _table(table.to_markdown(), "T")
    assert body[0] == ["ref", "", "0.900"]
    assert body[1][1] == "[#1](http://h/?a=1&b=\"x\"%20%28y%29%7Cz)" and body[2][1] == "[#2](http://h/2)"
    page = table.to_html()
    assert '<a href="http://h/?a=1&amp;b=&quot;x&quot; (y)|z">#1</a>' in page and page.count("<tr class=ref>") == 1


def test_tsne_scales_and_target_panel_from_records(tmp_path):
    """The reward map has a target panel (original + style_weight × style); the true rewards share one colour
    range, ψ0 and the adapted rewards another, the style term its own."""
    from dashboards import figures
    from dashboards.tables import TrialRecord

    rng = np.random.default_rng(0)
    x = rng.normal(size=(60, 5)).round(5)
    original, style = x[:, 0], 0.3 * x[:, 1]
    trials = []
    for i, method in enumerate(("flora", "finetune")):
        tags = {"method": method, "adapter": "full", "env": "walker-walk", "budget": "10", "seed": "0,1",
                "flora.state": "COMPLETE"}
        results = [{"config": {"env": {"style_weight": 2.0}}, "metrics": {"pref_acc/target": 0.6 + i / 10},
                    "probe": {"inputs": x.tolist(), "original": original.tolist(), "style": style.tolist(),
                              "psi0": np.tanh(original).tolist(),
                              "adapted": np.tanh(original + 2 * style + s + i).tolist()}} for s in (0, 1)]
        trials.append(TrialRecord(i, f"run{i}", f"t{i}", "FINISHED", tags, {}, results))
    (fig,) = figures.draw_tsne(trials, ("pref_acc/target", "maximize"), tmp_path)
    _assert_png(fig.path)
    assert "original + 2 × style" in fig.caption

    best = {(t.method,): t for t in trials}
    panels = figures.tsne_panels(best, x, trials[0].results[0]["probe"], 2.0)
    by_title = {title: (values, key) for title, values, key in panels}
    target, key = by_title["target = original + 2 × style"]
    assert key == "true" and np.allclose(target, original + 2 * style)
    assert [k for _, _, k in panels] == ["true", "true", "style", "learned", "learned", "learned"]
    norms = figures.tsne_norms(panels)
    pooled = np.concatenate([original, target])
    assert norms["true"] == pytest.approx(tuple(np.percentile(pooled, [2, 98])))
    learned = np.concatenate([v for _, v, k in panels if k == "learned"])
    assert norms["learned"] == pytest.approx(tuple(np.percentile(learned, [2, 98])))
    assert norms["style"] == pytest.approx(tuple(np.percentile(style, [2, 98])))


# ------------------------------------------------------------------------------------------------ partial
def test_partial_sweep_says_what_is_missing(sweep, tmp_path, capsys, monkeypatch):
    """A resumed sweep (run_cap raised to 8) with one trial in flight and one failed trial."""
    monkeypatch.chdir(tmp_path)  # no .flora/optuna.db here: the MLflow-only run below reads no study
    part = _copy(sweep, tmp_path / "stores")
    study = optuna.load_study(study_name=NAME, storage=part.storage)
    study.ask()  # RUNNING: asked, not yet reported (it has no MLflow run)
    failed = study.ask()
    study.tell(failed, state=optuna.trial.TrialState.FAIL)
    client = MlflowClient(part.tracking)
    exp = client.get_experiment_by_name(f"flora/walker-walk/{NAME}")
    (parent,) = client.search_runs([exp.experiment_id], "tags.`flora.kind` = 'sweep'")
    client.set_tag(parent.info.run_id, "flora.run_cap", "8")
    run = client.create_run(exp.experiment_id, run_name=f"t{failed.number:04d}-lora-r16-a16-b10", tags={
        "mlflow.parentRunId": parent.info.run_id, "flora.kind": "trial", "optuna.trial_number": str(failed.number),
        "method": "flora", "adapter": "lora", "env": "walker-walk", "budget": "10", "seed": "0,1",
        "flora.state": "FAIL", "flora.error": "RuntimeError: worker died (test)"})
    client.set_terminated(run.info.run_id, "FAILED")

    out = tmp_path / "with-study"
    assert _report(part, out, "--storage", part.storage, "--no-log") == 0
    status = "4 of 8 trials finished; RUNNING: 1; FAILED: 1"
    printed = capsys.readouterr().out
    assert status in printed and "logged to the parent run" not in printed, "--no-log logs nothing"
    md, page = (out / "report.md").read_text(), (out / "index.html").read_text()
    assert status in md and status in page
    ((trial, *rest),) = _table(md, "Trials that did not complete")
    assert rest == [f"t{failed.number:04d}-lora-r16-a16-b10", "FAIL", "RuntimeError: worker died (test)", ""]
    assert _link(trial) == (f"#{failed.number}", _run_url(exp.experiment_id, run.info.run_id)), "links the failed run"
    table_one = _table(md, "Table I: methods × tasks × budgets")
    assert len([r for r in table_one if r[2] != "ψ0 (before)"]) == 4, "the finished trials are still reported"

    out = tmp_path / "mlflow-only"  # without the study the RUNNING trial is invisible: MLflow has no run for it
    assert _report(part, out, "--no-log") == 0
    assert "4 of 8 trials finished; FAILED: 1" in (out / "report.md").read_text()


# ------------------------------------------------------------------------------------------------ empty / unknown
def test_empty_and_unknown_sweeps_say_so(sweep, tmp_path, capsys, monkeypatch):
    from orchestration.tracking import Tracker

    monkeypatch.chdir(tmp_path)
    stores = _copy(sweep, tmp_path / "stores")
    tracker = Tracker(stores.tracking)  # a sweep that has just started: its parent run, no trial yet
    tracker.open_parent(tracker.experiment_id("flora/walker-walk/just-started"), "just-started", None,
                        {"optuna.study_name": "just-started", "flora.run_cap": "6",
                         "flora.metrics": "pref_acc/target", "flora.directions": "maximize"})
    out = tmp_path / "empty"
    assert _report(stores, out, "--no-log", name="just-started") == 0
    md = (out / "report.md").read_text()
    assert "0 of 6 trials finished" in md and "No finished trials yet" in md
    assert not list((out / "figures").glob("*.png"))

    out = tmp_path / "unknown"  # exit 2 naming the sweeps that exist, and no page that could be taken for a report
    capsys.readouterr()
    assert _report(stores, out, name="no-such-sweep") == 2
    err = capsys.readouterr().err
    assert "no sweep named 'no-such-sweep'" in err and "just-started" in err and NAME in err
    assert len(err.strip().splitlines()) == 1 and not out.exists()

    spec = tmp_path / "just-started.yaml"  # a spec file names its study (here by its stem: it has no name key)
    spec.write_text("metric: {name: pref_acc/target, goal: maximize}\nparameters: {adapter.rank: {values: [4]}}\n")
    assert _report(stores, tmp_path / "by-spec", "--no-log", name=str(spec)) == 0
    assert "0 of 6 trials finished" in (tmp_path / "by-spec" / "report.md").read_text()

    missing = tmp_path / "nowhere" / "mlflow.db"
    out = tmp_path / "no-db"
    assert report_main(["report", NAME, "--out", str(out), "--tracking-uri", f"sqlite:///{missing}"]) == 2
    assert f"no MLflow database at sqlite:///{missing}" in capsys.readouterr().err and not out.exists()
    assert not missing.exists(), "reading must not create a database"

    (tmp_path / "a-file").write_text("")
    assert _report(stores, tmp_path / "a-file") == 2


# ---------------------------------------------------------------------------------------------------- clips
class _Artifact:
    def __init__(self, path: str, is_dir: bool):
        self.path, self.is_dir = path, is_dir


class _PolicyStore:
    """The two MLflow calls dashboards/clips.py makes: which policy/seed<k> a run logged, and a download."""

    def __init__(self, seeds: dict[str, list[int]]):
        self.seeds, self.downloads = seeds, []

    def list_artifacts(self, run_id, path):
        assert path == "policy"
        return [_Artifact(f"policy/seed{k}", True) for k in self.seeds.get(run_id, [])] + [_Artifact("policy/x", False)]

    def download_artifacts(self, run_id, path, dst):
        self.downloads.append((run_id, path))
        folder = Path(dst) / path.rsplit("/", 1)[1]
        folder.mkdir(parents=True)
        return str(folder)


def _online_trial(number: int, run_id: str, method: str, style_return: float):
    from dashboards.tables import TrialRecord

    result = {"mode": "online", "style": "walker/upright", "metrics": {"eval/style_return": style_return}}
    return TrialRecord(number, run_id, f"t{number:04d}", "FINISHED", {"method": method, "env": "walker-walk",
                                                                        "flora.state": "COMPLETE"}, {}, [result])


def _online_data(trials):
    from types import SimpleNamespace

    from dashboards.report import SweepData

    parent = SimpleNamespace(info=SimpleNamespace(run_id="parent"))
    return SweepData("online-test", "sqlite:///x.db", "1", "flora/walker-walk/online-test", parent, list(trials),
                     ["eval/style_return"], ["maximize"], spec={"mode": "online"})


def _fake_render(calls):
    def render(policy_dir, mp4, stats):
        calls.append(policy_dir.name)
        mp4.write_bytes(b"\x00\x00\x00\x18ftypmp42")  # never decoded here: the browser test plays real ones
        stats.write_text(json.dumps({"returns": {"original": 12.25, "walker/upright": 30.5, "walker/height": 1.0},
                                     "fps": 40, "steps": 80}))
        return None
    return render


def test_clips_best_trial_per_method_cached_by_run_id(tmp_path, monkeypatch):
    from dashboards import clips

    monkeypatch.setattr(clips, "unavailable", lambda: None)
    trials = [_online_trial(0, "run-a", "flora", 5.0), _online_trial(1, "run-b", "flora", 9.0),
              _online_trial(2, "run-c", "finetune", 1.0)]
    store, calls = _PolicyStore({"run-a": [0], "run-b": [2, 1], "run-c": [0]}), []
    made = clips.make_clips(_online_data(trials), tmp_path, store, _fake_render(calls))
    # flora's best trial is #1 (higher style return), rendered from its lowest logged seed; finetune's only trial
    assert [(c.method, c.trial, c.seed) for c in made.clips] == [("flora", 1, 1), ("finetune", 2, 0)]
    assert calls == ["seed1", "seed0"] and not made.missing
    assert made.clips[0].path == tmp_path / "clips" / "run-b-seed1.mp4"
    assert made.clips[0].caption == ("walker-walk, trial #1 seed 1: original return 12.2, walker/upright return 30.5 "
                                     "over 80 steps (2.0 s; episode seed 0)")
    # a second report renders nothing (nor downloads): the clips and their returns come from the cache
    again = clips.make_clips(_online_data(trials), tmp_path, store, lambda *a: pytest.fail("rendered again"))
    assert again.clips == made.clips and len(store.downloads) == 2
    # a clip whose sidecar is gone (an interrupted report) is rendered again, and only that one
    (tmp_path / "clips" / "run-c-seed0.json").unlink()
    clips.make_clips(_online_data(trials), tmp_path, store, _fake_render(calls))
    assert calls == ["seed1", "seed0", "seed0"]


def test_clips_say_why_they_are_missing_and_the_page_still_builds(tmp_path, monkeypatch):
    from dashboards import clips
    from dashboards.report import Report, write_pages

    monkeypatch.chdir(tmp_path)  # report._clips opens an MlflowClient on the data's (relative) sqlite URI
    trials = [_online_trial(0, "run-a", "flora", 5.0), _online_trial(1, "run-b", "finetune", 1.0)]
    data = _online_data(trials)
    monkeypatch.setattr(clips, "unavailable", lambda: "no clips: rendering needs imageio-ffmpeg (pip install x)")
    made = clips.make_clips(data, tmp_path, _PolicyStore({"run-a": [0], "run-b": [0]}), _fake_render([]))
    assert made.clips == [] and made.missing == ["no clips: rendering needs imageio-ffmpeg (pip install x)"]
    rep = Report(data, tmp_path, clips=made)
    write_pages(rep)
    page, md = (tmp_path / "index.html").read_text(), (tmp_path / "report.md").read_text()
    assert "<section id=clips>" in page and "<video" not in page
    assert page.count("rendering needs imageio-ffmpeg") == 1 and "rendering needs imageio-ffmpeg" in md

    monkeypatch.setattr(clips, "unavailable", lambda: None)
    failing = clips.make_clips(data, tmp_path, _PolicyStore({"run-a": [0]}), lambda *a: "EGL: no display")
    assert failing.missing == ["flora on walker-walk: no clip (EGL: no display)",
                               "finetune on walker-walk: trial #1 logged no policy (policy/seed<k>)"]
    assert not list((tmp_path / "clips").glob("*.json"))  # nothing cached for a failed render

    def broken(*_a, **_k):
        raise RuntimeError("the tracking server went away")

    monkeypatch.setattr(clips, "make_clips", broken)
    from dashboards.report import _clips

    assert _clips(data, tmp_path).missing == ["no clips: RuntimeError: the tracking server went away"]
    data.spec, data.trials[0].results[0]["mode"], data.trials[1].results[0]["mode"] = {}, "offline", "offline"
    assert _clips(data, tmp_path) is None  # an offline sweep has no clips section
