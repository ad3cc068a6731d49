"""MLflow run layout for sweeps, and a batched MetricSink (docs/reference-notes.md, 'MLflow layout').

Layout:

* experiment ``flora/<env>/<sweep-name>`` (``multi`` when env.name is swept);
* a parent run ``sweep:<name>`` per sweep: the spec as ``sweep.yaml``; tags ``flora.kind=sweep``,
  ``optuna.study_name``, ``flora.spec_sha``, ``flora.method``, ``flora.directions``; at the end a
  best/Pareto CSV and, for multi-objective sweeps, the ``sweep/hypervolume`` history;
* a child run per Optuna trial (a retry gets a NEW run tagged ``retry_of``: params are immutable),
  named ``t0007-lora-r8-a16-b100``; curated searchable tags; the resolved config flattened with dots
  as params; per-round metrics with step = labels used; ``final/*`` copies.

``flora adapt`` and ``flora train`` (with ``--tracking-uri``) open one top-level run of the same shape
(:meth:`Tracker.start_run`) in ``flora/<env>/adapt`` or ``flora/<env>/train``, tagged ``flora.kind=adapt|train``.

In a sweep the controller alone opens and closes runs and sets their status with ``set_terminated``
(FINISHED / FAILED / KILLED from the Optuna state), never through atexit (a killed process's fluent run
ends up FINISHED; docs/reference-notes.md, 'MLflow'). All calls go through ``MlflowClient`` with explicit
run ids, because several trials are in flight at once and the fluent API keeps one global active run.
mlflow is imported lazily, so importing this module stays cheap.
"""

from __future__ import annotations

import math
import re
import threading
import time
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterator, Mapping, Sequence

from orchestration.locks import first_contact
from orchestration import store_layout as layout
from orchestration.provenance import provenance_tags

if TYPE_CHECKING:
    from concurrent.futures import ThreadPoolExecutor

# MLflow's own tag for nesting: what start_run(parent_run_id=...) writes.
PARENT_TAG = "mlflow.parentRunId"
MAX_PARAMS_PER_BATCH = 100  # MlflowClient.log_batch limits (docs/reference-notes.md, 'MLflow')
MAX_METRICS_PER_BATCH = 1000
FINISHED, FAILED, KILLED = layout.FINISHED, layout.FAILED, layout.KILLED


def experiment_name(env_label: str, sweep_name: str) -> str:
    return f"flora/{env_label}/{sweep_name}"


def command_experiment(cfg: Any, kind: str) -> str:
    """``flora/<env>/adapt`` or ``flora/<env>/train``: a command's runs sit next to the sweeps of their task."""
    return experiment_name(_canonical_env(cfg.env.name), kind)


def run_label(cfg: Any) -> str:
    """``lora-r8-a16-b100``; the scheme joins the adapter when it is not plain supervised (``lora+surf``,
    ``full+cotrain``); rank/alpha only for LoRA."""
    label = cfg.adapter_kind + ("" if cfg.scheme_kind == "supervised" else f"+{cfg.scheme_kind}")
    parts = [label]
    if cfg.adapter_kind == "lora":
        parts += [f"r{cfg.adapter.rank}", f"a{cfg.adapter.alpha:g}"]
    parts.append(f"b{cfg.query.budget}")
    return "-".join(parts)


def trial_run_name(number: int, cfg: Any) -> str:
    """``t0007-lora-r8-a16-b100`` (:func:`run_label` after the trial number)."""
    return f"t{number:04d}-{run_label(cfg)}"


def trial_params(configs: Sequence[Any]) -> dict[str, Any]:
    """A run's params: the resolved config of its replicates (one TrialConfig per seed, equal but for the seed)
    flattened with dots, less the fields the trial never reads (:meth:`TrialConfig.unread_fields`), and ``seed``
    = the replicate seeds. Exactly what the trial reads, so runs that differ only in ignored fields compare
    equal in the UI."""
    from flora.config import flatten, to_dict

    cfg = configs[0]
    unread = cfg.unread_fields()
    flat = {k: v for k, v in flatten(to_dict(cfg)).items() if k not in unread}
    flat["seed"] = ",".join(str(c.seed) for c in configs)
    if flat.get("oracle.queue"):  # a postgresql:// label queue may carry a password: never an MLflow param
        from flora.preferences.label_queue import redact

        flat["oracle.queue"] = redact(str(flat["oracle.queue"]))
    return flat


def config_tags(cfg: Any, seeds: Sequence[int]) -> dict[str, str]:
    """The searchable tags of what a run computes (UI filter ``tags.adapter = 'lora' and tags.rank = '8'``)."""
    tags = {
        "method": cfg.method_name,
        "adapter": cfg.adapter_kind,
        "scheme": cfg.scheme_kind,
        "budget": str(cfg.query.budget),
        "env": _canonical_env(cfg.env.name),
        "seed": ",".join(str(s) for s in seeds),
    }
    if "adapter.rank" not in cfg.unread_fields():  # rank/alpha mean nothing for a full fine-tune
        tags["rank"], tags["alpha"] = str(cfg.adapter.rank), f"{cfg.adapter.alpha:g}"
    return tags


def trial_tags(number: int, study_name: str, cfg: Any, seeds: list, retry_of: int | None = None) -> dict[str, str]:
    """A sweep trial's tags: :func:`config_tags` plus its study, number and state."""
    tags = {
        layout.KIND: "trial",
        "optuna.study_name": study_name,
        "optuna.trial_number": str(number),
        **config_tags(cfg, seeds),
        layout.STATE: "RUNNING",
        layout.PARETO: "false",
    }
    if retry_of is not None:
        tags["retry_of"] = str(retry_of)
    return tags


_TUNED: set[str] = set()


def tune_sqlite(db_path: str | Path) -> None:
    """Make a local sqlite store cheap to commit to: WAL journal (persistent in the file) and, on every
    connection this process opens to it, ``synchronous=NORMAL``.

    Without this each small commit (a param, a tag, a user attr) pays an fsync, which alone costs the
    controller several % of trial time (bench/sweep_overhead.py). WAL + NORMAL survives a killed process
    (the SIGKILL resume test); only an OS crash or power cut can lose the last commits, never corrupt the
    file. WAL also lets optuna-dashboard / mlflow ui read while a sweep writes (docs/reference-notes.md,
    'Optuna'). Not for network filesystems: use Postgres there.
    """
    import sqlite3

    from sqlalchemy import event
    from sqlalchemy.engine import Engine

    path = str(Path(db_path).resolve())
    if path in _TUNED:
        return
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    con = sqlite3.connect(path, timeout=30)
    try:
        con.execute("PRAGMA journal_mode=WAL")
    finally:
        con.close()
    if not _TUNED:
        event.listen(Engine, "connect", _on_connect)
    _TUNED.add(path)


def _on_connect(dbapi_connection, connection_record) -> None:
    import sqlite3

    if not isinstance(dbapi_connection, sqlite3.Connection):
        return
    rows = dbapi_connection.execute("PRAGMA database_list").fetchall()
    if any(str(r[2]) in _TUNED for r in rows):
        dbapi_connection.execute("PRAGMA synchronous=NORMAL")


def _canonical_env(name: str) -> str:
    from flora.envs import registry

    try:
        return registry.spec(name).name
    except KeyError:
        return name


def _slug(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("_") or "experiment"


class MLflowSink:
    """flora.metrics.MetricSink that buffers metrics and sends them with ``MlflowClient.log_batch``.

    ``log(metrics, step)`` only buffers; a batch goes out when ``flush_s`` seconds passed since the last
    one, when ``max_buffer`` points are waiting, and on ``close()``. One batch of 200 points costs about
    what one ``log_metric`` call does (measured; docs/reference-notes.md, 'MLflow'). Non-finite and
    non-numeric values are dropped.
    """

    def __init__(self, tracker: "Tracker", run_id: str, flush_s: float = 10.0, max_buffer: int = MAX_METRICS_PER_BATCH):
        self.tracker, self.run_id = tracker, run_id
        self.flush_s, self.max_buffer = flush_s, max_buffer
        self._buf: list = []
        self._last = time.monotonic()

    def log(self, metrics: Mapping[str, float], step: int) -> None:
        from mlflow.entities import Metric

        ts = int(time.time() * 1000)
        for k, v in metrics.items():
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                continue
            self._buf.append(Metric(k, float(v), ts, int(step)))
        if len(self._buf) >= self.max_buffer or time.monotonic() - self._last >= self.flush_s:
            self.flush(background=True)  # a live curve for the UI; the final points go with Tracker.end

    def flush(self, background: bool = False) -> None:
        while self._buf:
            chunk, self._buf = self._buf[:MAX_METRICS_PER_BATCH], self._buf[MAX_METRICS_PER_BATCH:]
            if background:
                self.tracker.defer(self.tracker.client.log_batch, self.run_id, metrics=chunk)
            else:
                with self.tracker.timed():
                    self.tracker.client.log_batch(self.run_id, metrics=chunk)
        self._last = time.monotonic()

    def drain(self) -> list:
        """Hand over the buffered points without sending them (Tracker.end sends them with the tags)."""
        out, self._buf = self._buf, []
        return out

    def close(self) -> None:
        self.flush()


class Tracker:
    """Thin MlflowClient wrapper for the sweep layout.

    ``seconds`` = time the creating thread spent in MLflow calls. Writes nobody waits for (params at
    trial start, live metric flushes, result artifacts, display tags) go to one background thread, in
    order (``defer``), off the caller's path; ``background_seconds`` is their time. Final metrics and
    run status (``end``) stay synchronous: the controller ends a run before it tells Optuna, so a
    COMPLETE trial never lacks its MLflow results. ``drain()`` waits for the queue; ``close()`` also
    stops the thread.
    """

    def __init__(self, tracking_uri: str):
        from mlflow import MlflowClient

        self.uri = tracking_uri
        if tracking_uri.startswith("sqlite:///") and ":memory:" not in tracking_uri:
            tune_sqlite(tracking_uri[len("sqlite:///"):])
        self.client = first_contact(lambda: MlflowClient(tracking_uri), tracking_uri)  # builds the schema if new
        self.seconds = 0.0
        self.background_seconds = 0.0
        self._thread = threading.get_ident()
        self._pool: ThreadPoolExecutor | None = None
        self._pending: list = []

    def defer(self, fn, *args, **kwargs) -> None:
        """Run ``fn`` on the background writer thread (FIFO). Errors are printed at ``close``, never raised."""
        from concurrent.futures import ThreadPoolExecutor

        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="flora-mlflow")

        def job():
            t0 = time.perf_counter()
            try:
                fn(*args, **kwargs)
            finally:
                self.background_seconds += time.perf_counter() - t0

        self._pending = [f for f in self._pending if not f.done() or f.exception() is not None]
        self._pending.append(self._pool.submit(job))

    def drain(self, strict: bool = False) -> None:
        """Wait for the background writes; report their errors, and with ``strict`` raise the first one (a run
        whose params or artifacts did not all arrive must not end FINISHED)."""
        import sys

        first: BaseException | None = None
        for f in self._pending:
            exc = f.exception()
            if exc is not None:
                print(f"flora: warning: a background write failed: {exc}", file=sys.stderr)
                first = first or exc
        self._pending = []
        if strict and first is not None:
            raise first

    def close(self) -> None:
        self.drain()
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    @contextmanager
    def timed(self) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            if threading.get_ident() == self._thread:  # background time is counted by defer
                self.seconds += time.perf_counter() - t0

    # -------------------------------------------------------------------------------------------- experiments
    def experiment_id(self, name: str) -> str:
        """Get or create; for a local sqlite store, artifacts go next to the database file."""
        from mlflow.exceptions import MlflowException

        with self.timed():
            exp = self.client.get_experiment_by_name(name)
            if exp is not None:
                if exp.lifecycle_stage == "deleted":
                    self.client.restore_experiment(exp.experiment_id)
                return exp.experiment_id
            location = None
            if self.uri.startswith("sqlite:///"):
                db = Path(self.uri[len("sqlite:///"):])
                location = (db.parent / "mlartifacts" / _slug(name)).resolve().as_uri()
            try:
                return self.client.create_experiment(name, artifact_location=location)
            except MlflowException:  # another controller created it first
                exp = self.client.get_experiment_by_name(name)
                if exp is None:
                    raise
                return exp.experiment_id

    # -------------------------------------------------------------------------------------------- runs
    def open_parent(self, experiment_id: str, study_name: str, run_id: str | None, tags: Mapping[str, str]) -> str:
        """The sweep's parent run: reuse ``run_id`` (stored in the study) or the tagged one, else create.

        Two controllers starting together may both create one; each then keeps the oldest (ties: the
        smaller run id) and deletes its own if it lost, so they converge on one parent.
        """
        with self.timed():
            if run_id is None:
                run_id = self._oldest_parent(experiment_id, study_name)
            if run_id is None:
                mine = self.client.create_run(experiment_id, run_name=f"sweep:{study_name}",
                                              tags={**provenance_tags(), layout.KIND: "sweep", **tags}).info.run_id
                run_id = self._oldest_parent(experiment_id, study_name) or mine
                if run_id != mine:
                    self.client.delete_run(mine)
                return run_id
            self.client.update_run(run_id, status="RUNNING")
            self.client.log_batch(run_id, tags=_tags({**provenance_tags(), **tags}))  # this run's code and packages
            return run_id

    def _oldest_parent(self, experiment_id: str, study_name: str) -> str | None:
        found = self.client.search_runs(
            [experiment_id], f"tags.`flora.kind` = 'sweep' and tags.`optuna.study_name` = '{study_name}'",
            max_results=50)
        if not found:
            return None
        return min(found, key=lambda r: (r.info.start_time, r.info.run_id)).info.run_id

    def start_trial(self, experiment_id: str, parent_id: str, name: str, tags: Mapping[str, str],
                    params: Mapping[str, Any]) -> str:
        """A child run under ``parent_id`` with its tags and (batched) params."""
        return self._create_run(experiment_id, name, {PARENT_TAG: parent_id, **tags}, params)

    def start_run(self, experiment_id: str, name: str, tags: Mapping[str, str], params: Mapping[str, Any]) -> str:
        """A top-level run (no parent) with provenance tags, ``tags`` and (batched) params; the params are
        written on the background writer, so ``drain(strict=True)`` before ending it."""
        return self._create_run(experiment_id, name, tags, params)

    def _create_run(self, experiment_id: str, name: str, tags: Mapping[str, str], params: Mapping[str, Any]) -> str:
        from mlflow.entities import Param

        with self.timed():
            run = self.client.create_run(experiment_id, run_name=name, tags={**provenance_tags(), **tags})
        rid = run.info.run_id
        items = [Param(k, _param_value(v)) for k, v in params.items()]
        for i in range(0, len(items), MAX_PARAMS_PER_BATCH):
            self.defer(self.client.log_batch, rid, params=items[i:i + MAX_PARAMS_PER_BATCH])
        return rid

    def end(self, run_id: str, status: str, tags: Mapping[str, str] | None = None,
            sink: MLflowSink | None = None, metrics: list | None = None) -> None:
        """Send ``metrics`` (or ``sink``'s buffered ones) with ``tags`` (one batch when they fit), then set
        the terminal status (FINISHED / FAILED / KILLED)."""
        metrics = list(metrics or []) + (sink.drain() if sink is not None else [])
        tag_list = _tags(tags or {})
        limit = MAX_METRICS_PER_BATCH - len(tag_list)
        with self.timed():
            if metrics or tag_list:
                self.client.log_batch(run_id, metrics=metrics[:limit], tags=tag_list)
            for i in range(limit, len(metrics), MAX_METRICS_PER_BATCH):
                self.client.log_batch(run_id, metrics=metrics[i:i + MAX_METRICS_PER_BATCH])
            self.client.set_terminated(run_id, status=status)

    def set_tags(self, run_id: str, tags: Mapping[str, str]) -> None:
        with self.timed():
            self.client.log_batch(run_id, tags=_tags(tags))

    def log(self, run_id: str, metrics: Mapping[str, float], step: int = 0) -> None:
        sink = MLflowSink(self, run_id)
        sink.log(metrics, step)
        sink.close()

    def log_series(self, run_id: str, key: str, values: list[tuple[int, float]]) -> None:
        """One metric history in one batch (e.g. ``sweep/hypervolume`` per completed trial)."""
        sink = MLflowSink(self, run_id)
        for step, v in values:
            sink.log({key: v}, step)
        sink.close()

    def sink(self, run_id: str, flush_s: float = 10.0) -> MLflowSink:
        return MLflowSink(self, run_id, flush_s=flush_s)

    def running_children(self, experiment_id: str, parent_id: str, number: int) -> list[str]:
        """RUNNING child runs of trial ``number`` (a run whose id never reached Optuna, after a crash)."""
        with self.timed():
            runs = self.client.search_runs(
                [experiment_id], f"tags.`{PARENT_TAG}` = '{parent_id}' and tags.`optuna.trial_number` = '{number}' "
                                 "and attributes.status = 'RUNNING'")
        return [r.info.run_id for r in runs]

    def final_metrics(self, run_id: str) -> dict[str, float]:
        """The latest ``final/*``, ``psi0/*`` and ``adapter/*`` values of a run."""
        with self.timed():
            metrics = self.client.get_run(run_id).data.metrics
        return {k: v for k, v in metrics.items() if k.split("/", 1)[0] in ("final", "psi0", "adapter")}

    def log_text(self, run_id: str, text: str, name: str) -> None:
        with self.timed():
            self.client.log_text(run_id, text, name)

    def log_reward(self, run_id: str, result: Mapping[str, Any], path: str) -> None:
        """A trial result's adapted reward as a flora checkpoint under artifact ``path``."""
        from flora.trial import save_adapted_reward

        self._upload_folder(run_id, path, lambda folder: save_adapted_reward(folder, dict(result)))

    def log_style_adapters(self, run_id: str, result: Mapping[str, Any], path: str) -> None:
        """A composition trial's style adapters (:func:`flora.rewards.style_adapters.save_style_adapters`) under
        artifact ``path``, one folder per style."""
        from flora.rewards.style_adapters import save_style_adapters

        self._upload_folder(run_id, path, lambda folder: save_style_adapters(folder, dict(result)))

    def log_policy(self, run_id: str, result: Mapping[str, Any], path: str) -> None:
        """An online trial result's final actor as a policy artifact folder (:func:`flora.envs.video.save_policy`)
        under artifact ``path``."""
        from flora.envs.video import save_policy

        self._upload_folder(run_id, path, lambda folder: save_policy(folder, dict(result)))

    def _upload_folder(self, run_id: str, path: str, write: Callable[[Path], Any]) -> None:
        """``write(folder)`` into a temporary folder, uploaded as artifact ``path``, all on the background writer
        (a trial's result is not used by anyone else afterwards)."""
        import shutil
        import tempfile

        def upload() -> None:
            folder = Path(tempfile.mkdtemp(prefix="flora-artifact-"))
            try:
                write(folder / "out")
                self.client.log_artifacts(run_id, str(folder / "out"), path)
            finally:
                shutil.rmtree(folder, ignore_errors=True)

        self.defer(upload)

    def log_dict(self, run_id: str, data: Mapping[str, Any], name: str, background: bool = False) -> None:
        if background:
            self.defer(self.client.log_dict, run_id, dict(data), name)
            return
        with self.timed():
            self.client.log_dict(run_id, dict(data), name)


def _param_value(v: Any) -> str:
    if isinstance(v, (list, tuple)):
        return ",".join(str(x) for x in v)
    return str(v)[:6000]


def _tags(tags: Mapping[str, str]) -> list:
    from mlflow.entities import RunTag

    return [RunTag(k, str(v)[:8000]) for k, v in tags.items()]
