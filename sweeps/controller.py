"""The sweep controller: Optuna ask-and-tell over an Executor, the study's only writer.

One controller process (docs/reference-notes.md, 'Architecture'):

* opens or resumes the study (sweeps.resume) and the MLflow parent run (orchestration.tracking);
* per trial: ``study.ask()`` then one ``suggest_*`` per parameter the trial reads (sweeps.conditional.Plan: the
  LoRA shape of a full fine-tune is never drawn), one TrialConfig per replicate seed, a child
  MLflow run, one TrialRequest per seed to the executor; per-round progress goes to MLflow (mean over
  seeds at each step) and, for single-objective sweeps with ``early_terminate``, to
  ``trial.report``/``should_prune``; at the end ``tell`` the mean over seeds of each objective;
* a trial that fails is told FAIL (run FAILED) and re-enqueued with identical params while retries remain;
  an interrupted one (Ctrl-C, SIGTERM, a killed controller) always, at no cost (sweeps.recovery).

Sharing one study between controllers (sqlite, Postgres): a controller counts COMPLETE+PRUNED (done) and
RUNNING (live, any controller) trials and asks only while ``done + live < run_cap``; the count, the ask and
the owner stamp on the new trial happen under the study's claim lock (orchestration.locks), as do stale
recovery and every retry, so two controllers never take the same last slot or enqueue one retry twice.
Where the backend has no lock, two may ask at the same moment; right after ``ask`` each checks that its
trial is among the first ``run_cap - done`` RUNNING trials by number and otherwise withdraws it (FAIL,
user attr ``flora.withdrawn``, never run; re-enqueued for grid samplers so no grid point is lost). Live-vs-
stale is the heartbeat rule of sweeps.resume. The sweep ends when done >= run_cap, or, for a grid whose
every point has been tried, when nothing is left to run: the points whose retries are used up are then
reported missing (SweepResult.missing; ``flora sweep run`` exits 3).
"""

from __future__ import annotations

import math
import sys
import time
from collections import deque
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from flora.errors import FloraError
from orchestration.executors import TrialOutcome, TrialRequest, split_work
from orchestration.locks import claim_lock
from orchestration.tracking import FAILED, FINISHED, KILLED, Tracker, experiment_name, trial_params, trial_run_name, \
    trial_tags
from sweeps import recovery, resume
from sweeps.report import StepMeans, SweepResult, aggregate, best_rows, dial_series, log_parent_summary, nondominated
from sweeps.conditional import plan, suggest
from sweeps.space import effective_key, resolve
from flora.trial import split_reward_state
from orchestration import store_layout as layout

if TYPE_CHECKING:
    from tqdm import tqdm


class SweepAborted(FloraError):
    """Too many trials in a row failed; the sweep stops (exit 1)."""

    exit_code = 1


@dataclass
class _Live:
    """A trial this controller runs: its replicates, their results and the per-step aggregation."""

    trial: Any
    seeds: list
    run_id: str
    sink: Any
    keys: list[str]
    outstanding: set[str]
    results: dict[str, dict] = field(default_factory=dict)
    steps: StepMeans = field(default=None)  # type: ignore[assignment]
    stop: str = ""  # "" | "pruned" | "failed": ask remaining replicates to stop
    error: str = ""
    key: str = ""  # sweeps.space.effective_key of its configs


class SweepController:
    """Runs ``sweep`` (a validated :class:`sweeps.spec.Sweep`) to ``run_cap`` COMPLETE+PRUNED trials.

    Args:
      sweep: the validated spec. storage_url / tracking_uri: resolved URLs (sweeps.resume.resolve_url).
      executor: an orchestration Executor (InlineExecutor, RayExecutor); the caller shuts it down.
      force: continue a study whose stored spec hash differs.
      progress: show the tqdm bar (stderr). heartbeat_s / stale_s: see sweeps.resume.
      max_consecutive_failures: stop with SweepAborted after this many failed trials in a row.
    """

    def __init__(self, sweep, storage_url: str, tracking_uri: str, executor, *, force: bool = False,
                 progress: bool = True, heartbeat_s: float = resume.HEARTBEAT_S, stale_s: float = resume.STALE_S,
                 poll_s: float = 0.5, recover_every_s: float = 30.0, max_consecutive_failures: int = 5):
        self.sweep, self.storage_url, self.tracking_uri, self.executor = sweep, storage_url, tracking_uri, executor
        self.force, self.progress = force, progress
        self.stale_s, self.poll_s, self.recover_every_s = stale_s, poll_s, recover_every_s
        self.max_consecutive_failures = max_consecutive_failures
        self.owner = resume.Owner()
        self.claims = claim_lock(storage_url)
        self.heartbeat = resume.Heartbeat(heartbeat_s)
        # Seconds per cost; "reuse" is the wall time of told-without-running trials (its MLflow/tell/storage
        # parts are also counted in those categories).
        self.timings = {"ask": 0.0, "tell": 0.0, "storage": 0.0, "progress": 0.0, "trial_wall": 0.0, "reuse": 0.0}
        self._live: dict[int, _Live] = {}
        self._by_key: dict[str, _Live] = {}
        self._queue: deque[TrialRequest] = deque()
        self._pareto: set[int] = set()
        self._failed_in_row = 0
        self._failed = 0
        self._reports = 0
        self._reused = 0
        self._complete: dict[int, Any] = {}  # number -> FrozenTrial of every COMPLETE trial seen
        self._parked: dict[str, list] = {}  # effective key -> [(trial, configs, key)] waiting for a live twin
        self._unpark: deque = deque()
        self._finals: dict[int, dict] = {}  # this controller's COMPLETE trials' final/* metrics (for reuse)
        self._snap: tuple[float, list] = (0.0, [])
        self._bar: tqdm | None = None
        self._work = ""  # the build a trial reported last (bank, ψ0, agent steps), shown on the bar

    # ------------------------------------------------------------------------------------------------ timing
    def _timed(self, what: str, fn, *a, **kw):
        t0 = time.perf_counter()
        try:
            return fn(*a, **kw)
        finally:
            self.timings[what] += time.perf_counter() - t0

    # ------------------------------------------------------------------------------------------------ setup
    def _open(self) -> None:
        import optuna

        optuna.logging.set_verbosity(optuna.logging.WARNING)
        s = self.sweep
        self.study = self._timed("storage", lambda: resume.open_study(s, resume.make_storage(self.storage_url),
                                                                       self.force))
        self.tracker = Tracker(self.tracking_uri)
        self.experiment_id = self.tracker.experiment_id(experiment_name(s.env_label(), s.name))
        attrs = self.study.user_attrs
        tags = {"optuna.study_name": s.name, layout.SPEC_SHA: s.sha, layout.METHOD: s.method,
                layout.DIRECTIONS: ",".join(s.directions), layout.METRICS: ",".join(s.metric_names),
                layout.RUN_CAP: str(s.run_cap)}
        self.parent_id = self.tracker.open_parent(self.experiment_id, s.name, attrs.get("mlflow.parent_run_id"), tags)
        if attrs.get("mlflow.parent_run_id") != self.parent_id:
            self.study.set_user_attr("mlflow.parent_run_id", self.parent_id)
            self.study.set_user_attr("mlflow.experiment_id", self.experiment_id)
        self.tracker.log_dict(self.parent_id, s.raw, "sweep.yaml")
        self.plan = plan(s.base, list(s.dims), s.cases)
        self._snapshot()
        self._pareto = self._pareto_set()

    def _snapshot(self) -> list:
        """All trials, fresh from storage; also refreshes the local table of COMPLETE values (Pareto, reuse)."""
        from optuna.trial import TrialState

        trials = self._timed("storage", self.study.get_trials, deepcopy=False)
        for t in trials:
            if t.state == TrialState.COMPLETE:
                self._complete[t.number] = t
        self._snap = (time.monotonic(), trials)
        return trials

    def _counts(self, trials: list | None = None) -> tuple[int, list[int], int]:
        """(COMPLETE+PRUNED, sorted RUNNING numbers, FAIL) over all controllers, from ``trials`` or storage."""
        from optuna.trial import TrialState as S

        trials = self._snapshot() if trials is None else trials
        done = sum(t.state in (S.COMPLETE, S.PRUNED) for t in trials)
        return done, sorted(t.number for t in trials if t.state == S.RUNNING), sum(t.state == S.FAIL for t in trials)

    def _recover(self) -> None:
        with self.claims:
            self._timed("storage", recovery.recover_stale, self.study, self.owner, self.stale_s,
                        self.sweep.max_retries, self._kill_lost_run, claimed=self.claims.real)

    def _requeue(self) -> None:
        with self.claims:
            self._timed("storage", recovery.requeue, self.study, self.sweep.max_retries)

    def _kill_lost_run(self, frozen) -> None:
        """A stale trial's MLflow run -> KILLED (by the id in its user attrs, else by its tags)."""
        rid = frozen.user_attrs.get("mlflow_run_id")
        ids = [rid] if rid else self.tracker.running_children(self.experiment_id, self.parent_id, frozen.number)
        for r in ids:
            self.tracker.end(r, KILLED, {layout.STATE: "FAIL", layout.ERROR: "lost: its controller stopped"})

    # ------------------------------------------------------------------------------------------------ asking
    def _fill(self) -> None:
        """Submit queued replicates and ask new trials while the executor has free slots."""
        while self._unpark:
            self._start(*self._unpark.popleft())
        while self.executor.free_slots() > 0:
            if self._queue:
                self._submit(self._queue.popleft())
                continue
            # A snapshot taken right after this controller's last ask is still exact for its own actions
            # (a tell moves a trial from running to done); only other controllers can make it stale, and
            # the check after ask catches that.
            age, trials = self._snap
            done, running, _ = self._counts(trials if time.monotonic() - age < 2.0 else None)
            if done + len(running) >= self.sweep.run_cap:
                return
            with self.claims:  # the decision, the ask and the owner stamp: one step for other controllers
                trials = self._snapshot()
                done, running, _ = self._counts(trials)
                if done + len(running) >= self.sweep.run_cap or not recovery.can_ask(self.sweep, trials):
                    return
                trial = self._timed("ask", self._ask)
                trials = self._snapshot()
                done, running, _ = self._counts(trials)
                if trial.number not in running[: max(0, self.sweep.run_cap - done)]:
                    self._withdraw(trial)  # only without a lock (module docstring)
                    return
                # No heartbeat attr yet: until the first beat, staleness is judged by datetime_start
                # (sweeps.resume.is_stale); an unstamped trial seen under the lock is an orphan (recovery).
                self._timed("storage", trial.set_user_attr, resume.OWNER, self.owner.attr())
                self.heartbeat.add(trial)
            self._launch(trial)

    def _ask(self):
        """A new trial with the params it reads, drawn in the plan's order. An enqueued retry gets its stored
        params back from the same suggestions; it holds exactly the names it held before, because the
        deciding ones come first and take their stored values."""
        trial = self.study.ask()
        self.plan.draw(lambda d: suggest(trial, d))
        return trial

    def _withdraw(self, trial) -> None:
        """Another controller took the last slot at the same moment: give this trial back (see module doc)."""
        fixed = "fixed_params" in self.study._storage.get_trial_system_attrs(trial._trial_id)  # enqueued
        self._timed("storage", trial.set_user_attr, layout.WITHDRAWN, True)
        # Its params are owed another run when they were a retry or a grid point; a sampled point is not.
        kind = recovery.INTERRUPTED if fixed or self.sweep.method in ("grid", "bruteforce") else recovery.FINAL
        self._timed("tell", recovery.fail, self.study, trial, kind, "withdrawn: run_cap was reached meanwhile")
        self._requeue()

    def _launch(self, trial) -> None:
        from flora.config import trial_config
        from flora.errors import ConfigError

        s = self.sweep
        params = dict(trial.params)
        try:
            configs = [trial_config(resolve(s.base, list(s.dims), params, seed, s.cases)) for seed in s.seeds]
        except ConfigError as exc:  # a combination the spec's bound checks could not see
            self._fail_untracked(trial, f"invalid config for params {params}: {exc}")
            return
        key = effective_key(configs)
        self._timed("storage", trial.set_user_attr, layout.CONFIG_KEY, key)
        self._start(trial, configs, key)

    def _start(self, trial, configs: list, key: str) -> None:
        """Reuse an identical COMPLETE computation, wait for an identical one in flight, or run the trial."""
        from flora.config import to_dict

        s = self.sweep
        source = self._same_computation(key)
        if source is None and any(l.key == key for l in self._live.values()):
            self._parked.setdefault(key, []).append((trial, configs, key))  # its twin's result will be reused
            return
        seeds = [c.seed for c in configs]
        retry_of = trial.user_attrs.get("retry_of")
        flat = trial_params(configs)  # exactly the params the trial reads, its replicate seeds
        tags = trial_tags(trial.number, s.name, configs[0], seeds, retry_of)
        if source is not None:
            tags[layout.REUSED_FROM] = str(source.number)
        rid = self.tracker.start_trial(self.experiment_id, self.parent_id, trial_run_name(trial.number, configs[0]),
                                       tags, flat)
        self._timed("storage", trial.set_user_attr, "mlflow_run_id", rid)
        if source is not None:
            self._timed("reuse", self._reuse, trial, source, rid)
            return
        keys = [f"{trial.number}/s{x}" for x in seeds]
        live = _Live(trial, seeds, rid, self.tracker.sink(rid), keys, set(keys), steps=StepMeans(len(keys)), key=key)
        self._live[trial.number] = live
        for k, c in zip(keys, configs):
            self._by_key[k] = live
            self._queue.append(TrialRequest(k, to_dict(c)))
        self._advance(0)

    def _same_computation(self, key: str):
        """A COMPLETE trial that computed exactly this (see sweeps.space.effective_key), or None."""
        for t in self._complete.values():
            if t.user_attrs.get(layout.CONFIG_KEY) == key and t.user_attrs.get("mlflow_run_id"):
                return t
        return None

    def _reuse(self, trial, source, rid: str) -> None:
        """Tell ``source``'s values without running: the grid point differs from it only in fields the
        method ignores (e.g. the rank of a full fine-tune). The new run gets the source's final metrics."""
        from optuna.trial import TrialState

        self.heartbeat.remove(trial.number)
        finals = self._finals.get(source.number) or self.tracker.final_metrics(source.user_attrs["mlflow_run_id"])
        sink = self.tracker.sink(rid)
        sink.log(finals, int(finals.get("final/labels_used", 0)))
        self._timed("storage", trial.set_user_attr, layout.REUSED_FROM, source.number)
        for name in layout.HEADLINE_METRICS:  # the same results as its source, in optuna-dashboard's table too
            if name in source.user_attrs:
                self._timed("storage", trial.set_user_attr, name, source.user_attrs[name])
        self._close(trial, rid, sink, FINISHED, {layout.STATE: "COMPLETE"}, TrialState.COMPLETE, list(source.values))
        self._reused += 1
        self._record(trial, list(source.values))
        self._advance()

    def _fail_untracked(self, trial, error: str) -> None:
        self.heartbeat.remove(trial.number)
        self._timed("tell", recovery.fail, self.study, trial, recovery.FINAL, error)
        self._count_failure(error)

    def _submit(self, req: TrialRequest) -> None:
        self.executor.submit(req, self._on_progress)
        for o in self.executor.poll(0):  # the inline executor has already finished: tell before asking again
            self._on_outcome(o)

    # ------------------------------------------------------------------------------------------------ progress
    def _on_progress(self, key: str, step: int, metrics: dict) -> bool:
        """Executor callback: aggregate over seeds, log to MLflow, decide pruning. True = stop this replicate."""
        t0 = time.perf_counter()
        try:
            live = self._by_key.get(key)
            if live is None or live.stop:
                return True
            work, metrics = split_work(metrics)
            if work:
                self._show_work(live.trial.number, work)
            metrics = {k: v for k, v in metrics.items() if not k.startswith("final/")}  # finals come from results
            if not metrics:
                return False
            mean = live.steps.add(key, int(step), metrics)
            if mean is None:  # other seeds have not reached this step yet
                return False
            live.sink.log(mean, int(step))
            et = self.sweep.early_terminate
            if et is not None:
                value = mean.get(et.metric or self.sweep.metric_names[0])
                if value is not None and math.isfinite(value):
                    if et.goal is not None and et.goal != self.sweep.directions[0]:
                        value = -value  # the pruner compares in the study's direction
                    self._reports += 1
                    live.trial.report(value, int(step))
                    if live.trial.should_prune():
                        live.stop = "pruned"
                        return True
            return False
        finally:
            self.timings["progress"] += time.perf_counter() - t0

    # ------------------------------------------------------------------------------------------------ outcomes
    def _on_outcome(self, o: TrialOutcome) -> None:
        live = self._by_key.pop(o.key, None)
        self.timings["trial_wall"] += o.wall_s
        if live is None or live.trial.number not in self._live:
            return  # a replicate of a trial already told FAIL
        live.outstanding.discard(o.key)
        if o.ok:
            record, reward = split_reward_state(o.result)
            from flora.envs.video import POLICY_STATE
            from flora.rewards.style_adapters import STYLE_ADAPTERS

            live.results[o.key] = record
            seed = o.key.rsplit('/s', 1)[1]
            # Each replicate's full result as artifact results/seed<k>.json: per-seed statistics for
            # dashboards/report.py (flora report), which reads nothing but MLflow and Optuna.
            self.tracker.log_dict(live.run_id, record, f"results/seed{seed}.json", background=True)
            if reward is not None:  # the adapted reward, loadable as runs:/<run>/reward/seed<k> (psi0.path, score)
                self.tracker.log_reward(live.run_id, o.result, f"reward/seed{seed}")
            if o.result.get(POLICY_STATE) is not None:  # an online trial's final actor: runs:/<run>/policy/seed<k>
                self.tracker.log_policy(live.run_id, o.result, f"policy/seed{seed}")
            if o.result.get(STYLE_ADAPTERS):  # a composition's adapters: runs:/<run>/adapters/seed<k>/<style>
                self.tracker.log_style_adapters(live.run_id, o.result, f"adapters/seed{seed}")
        elif o.pruned:
            live.stop = live.stop or "pruned"
        else:
            live.stop, live.error = "failed", o.error or "the trial failed"
            self._queue = deque(r for r in self._queue if r.key not in live.keys)
            live.outstanding = {k for k in live.outstanding if k in self._by_key}
            for k in live.keys:
                if k not in live.outstanding:
                    self._by_key.pop(k, None)
            self._finish(live)  # other replicates still running stop at their next progress report
            return
        if not live.outstanding:
            self._finish(live)

    def _finish(self, live: _Live) -> None:
        from optuna.trial import TrialState

        n = live.trial.number
        del self._live[n]
        self.heartbeat.remove(n)
        self._unpark.extend(self._parked.pop(live.key, []))  # started (or reused) by the next _fill
        if live.stop == "failed":
            self._timed("storage", live.trial.set_user_attr, layout.ERROR, live.error[:2000])
            self._timed("storage", live.trial.set_user_attr, recovery.FAIL_KIND, recovery.FAILED)
            self._close(live.trial, live.run_id, live.sink, FAILED,
                        {layout.STATE: "FAIL", layout.ERROR: live.error[:4000]}, TrialState.FAIL,
                        then=self._requeue)
            self._count_failure(live.error)
            return
        if live.stop == "pruned":
            self._close(live.trial, live.run_id, live.sink, KILLED, {layout.STATE: "PRUNED"}, TrialState.PRUNED)
            self._failed_in_row = 0
            self._advance()
            return
        results = [live.results[k] for k in live.keys]
        values, finals = aggregate(results, self.sweep.metric_names)
        bad = [m for m, v in zip(self.sweep.metric_names, values) if not math.isfinite(v)]
        if bad:
            live.stop, live.error = "failed", f"objective {bad[0]} is not finite" + _undefined_why(bad[0], results)
            self._timed("storage", live.trial.set_user_attr, layout.ERROR, live.error)
            self._timed("storage", live.trial.set_user_attr, recovery.FAIL_KIND, recovery.FINAL)
            self._close(live.trial, live.run_id, live.sink, FAILED, {layout.STATE: "FAIL", layout.ERROR: live.error},
                        TrialState.FAIL)
            self._count_failure(live.error)
            return
        live.sink.log(finals, int(finals.get("final/labels_used", 0)))
        self._finals[live.trial.number] = finals
        for name in layout.HEADLINE_METRICS:  # before tell: a finished trial's attributes are frozen
            if math.isfinite(finals.get(f"final/{name}", math.nan)):
                self._timed("storage", live.trial.set_user_attr, name, finals[f"final/{name}"])
        dial = dial_series(results)
        for at in sorted(dial):
            live.sink.log(dial[at], at)
        self._close(live.trial, live.run_id, live.sink, FINISHED, {layout.STATE: "COMPLETE"}, TrialState.COMPLETE, values)
        self._failed_in_row = 0
        self._record(live.trial, values)
        self._advance()

    def _close(self, trial, run_id: str, sink, status: str, tags: dict, state, values=None, then=None) -> None:
        """End the MLflow run (final metrics + status), THEN tell Optuna, then ``then()`` (e.g. a retry).

        A crash in between leaves a RUNNING trial, which the next start fails and retries (its run becomes
        KILLED), never a COMPLETE trial whose run lacks results. If the trial was already finished
        elsewhere its run is marked KILLED and ``then`` is skipped. (Both stay synchronous: queued on the
        background writer they only competed with the next ask for the GIL and the sqlite lock.)
        """
        from optuna.trial import TrialState

        self.tracker.end(run_id, status, tags, sink=sink)
        if state == TrialState.COMPLETE:
            told = self._timed("tell", recovery.safe_tell, self.study, trial,
                               values if self.sweep.multi_objective else values[0])
        else:
            told = self._timed("tell", recovery.safe_tell, self.study, trial, state=state)
        if not told:
            self.tracker.end(run_id, KILLED, {layout.STATE: "FAIL", layout.ERROR: "finished by another controller"})
        elif then is not None:
            then()

    def _count_failure(self, error: str) -> None:
        self._failed += 1
        self._failed_in_row += 1
        self._advance(0)
        if self._failed_in_row >= self.max_consecutive_failures:
            raise SweepAborted(f"{self._failed_in_row} trials failed in a row; stopping (rerun to resume). "
                               f"Last error: {error}")

    # ------------------------------------------------------------------------------------------------ pareto
    def _record(self, trial, values: list[float]) -> None:
        """Add this controller's newly COMPLETE trial to the local table and re-tag the Pareto set."""
        from optuna.trial import FrozenTrial, TrialState

        frozen = FrozenTrial(trial.number, TrialState.COMPLETE, None, None, None, {}, {},
                             {"mlflow_run_id": trial.user_attrs.get("mlflow_run_id"),
                              layout.CONFIG_KEY: trial.user_attrs.get(layout.CONFIG_KEY)}, {}, {}, trial._trial_id,
                             values=values)
        self._complete[trial.number] = frozen
        self._update_pareto()

    def _pareto_set(self) -> set[int]:
        return nondominated({n: t.values for n, t in self._complete.items()}, self.sweep.directions)

    def _update_pareto(self) -> None:
        """Re-tag child runs whose membership of the Pareto set (SO: best trial) changed."""
        now = self._timed("storage", self._pareto_set)
        for n in now ^ self._pareto:
            rid = self._complete[n].user_attrs.get("mlflow_run_id") if n in self._complete else None
            if rid:  # a display tag: written off the controller's path (Tracker.defer)
                self.tracker.defer(self.tracker.client.set_tag, rid, layout.PARETO, str(n in now).lower())
        self._pareto = now

    # ------------------------------------------------------------------------------------------------ the loop
    def _advance(self, n: int = 1) -> None:
        if self._bar is not None:
            self._bar.update(n)
            self._postfix(refresh=False)

    def _postfix(self, refresh: bool) -> None:
        assert self._bar is not None
        extra = {"build": self._work} if self._work else {}
        self._bar.set_postfix(running=len(self._live), failed=self._failed, **extra, refresh=refresh)

    def _show_work(self, number: int, work: dict[str, tuple[int, int]]) -> None:
        """A long build inside trial ``number`` (its bank, ψ0, an agent's env steps): on the bar, never logged,
        since a sweep's first trial can spend minutes there with the bar otherwise standing still."""
        stage, (done, total) = next(iter(work.items()))
        self._work = f"#{number} {stage} {100 * done // max(1, total)}%" if done < total else ""
        if self._bar is not None:
            self._postfix(refresh=True)

    def run(self) -> SweepResult:
        """Run to completion. Raises SweepAborted; on Ctrl-C/SIGTERM, in-flight trials become FAIL
        (runs KILLED) and are re-enqueued, so the next run resumes them."""
        from tqdm import tqdm

        t0 = time.perf_counter()
        self._open()
        self._recover()
        seed = resume.resume_seed(self.sweep, self.study, self.owner, self.stale_s)
        if seed is not None:
            self.study.sampler = resume.make_sampler(self.sweep, seed)
        self._setup = {**self.timings, "mlflow": self.tracker.seconds, "setup_s": time.perf_counter() - t0}
        done, running, _ = self._counts()
        self._bar = tqdm(total=self.sweep.run_cap, initial=min(done, self.sweep.run_cap), desc=self.sweep.name,
                         unit="trial", disable=not self.progress, file=sys.stderr, dynamic_ncols=True)
        self.heartbeat.start()
        last_recover = time.monotonic()
        status = FINISHED
        try:
            while True:
                self._fill()
                if self._live:
                    for o in self.executor.poll(self.poll_s):
                        self._on_outcome(o)
                else:
                    done, running, _ = self._counts()
                    if done >= self.sweep.run_cap or (not running and self._exhausted()):
                        break
                    time.sleep(self.poll_s)  # other controllers' trials are in flight
                if time.monotonic() - last_recover > self.recover_every_s:
                    self._recover()
                    last_recover = time.monotonic()
        except SweepAborted:
            status = FAILED
            self._abandon()
            raise
        except BaseException:
            status = KILLED
            self._abandon()
            raise
        finally:
            self.heartbeat.stop()
            self._bar.close()
            self.result = self._finalize(status, time.perf_counter() - t0)
        et = self.sweep.early_terminate
        if et is not None and self._reports == 0 and self.result.complete:
            print(f"flora: warning: early_terminate: the trials reported no per-round "
                  f"{et.metric or self.sweep.metric_names[0]!r}, so nothing could be pruned; set "
                  "early_terminate.metric (and goal) to a per-round metric such as reward/train_acc", file=sys.stderr)
        return self.result

    def _exhausted(self) -> bool:
        """Nothing in flight anywhere, and nothing left to ask: a grid whose remaining points used up their
        retries. Decided under the claim lock after a recovery, so an interrupted trial of another
        controller is given its retry first, and the retry counts as something left."""
        from optuna.trial import TrialState as S

        self._recover()
        with self.claims:
            trials = self._snapshot()
            return not any(t.state == S.RUNNING for t in trials) and not recovery.can_ask(self.sweep, trials)

    def _abandon(self) -> None:
        """Ctrl-C, SIGTERM or abort: this controller's in-flight trials -> FAIL (interrupted) + KILLED runs,
        re-enqueued at no cost to their retries."""
        self.tracker.drain()  # queued tells land first
        waiting = [p[0] for p in self._unpark] + [p[0] for ps in self._parked.values() for p in ps]
        for trial in waiting:
            try:
                recovery.fail(self.study, trial, recovery.INTERRUPTED, "interrupted")
            except Exception:  # noqa: BLE001 - best effort, as below
                pass
        for live in list(self._live.values()):
            try:
                live.sink.close()
                recovery.fail(self.study, live.trial, recovery.INTERRUPTED, "interrupted")
                self.tracker.end(live.run_id, KILLED, {layout.STATE: "FAIL", layout.ERROR: "interrupted"})
            except Exception:  # noqa: BLE001 - best effort; the next run's stale recovery covers the rest
                pass
        self._live.clear()
        # The retries: only under the claim lock. If another controller holds it that long, the next
        # recovery (its own, or the next start's) enqueues them: requeue finds what is owed.
        try:
            if self.claims.acquire(timeout=5.0):
                try:
                    recovery.requeue(self.study, self.sweep.max_retries)
                finally:
                    self.claims.release()
        except Exception:  # noqa: BLE001 - best effort, as above
            pass

    def _finalize(self, status: str, wall: float) -> SweepResult:
        self.tracker.close()  # the background MLflow writes land before the sweep is reported done
        trials = self._snapshot()
        done, _, _ = self._counts(trials)
        failed, interrupted = recovery.fail_counts(trials)
        gone = recovery.given_up(self.sweep, trials) if done < self.sweep.run_cap else []
        best = best_rows(self.study, self.sweep.metric_names)
        try:
            log_parent_summary(self.tracker, self.parent_id, self.study, self.sweep.metric_names,
                               self.sweep.directions, best, self.sweep)
            if status != FINISHED or done >= self.sweep.run_cap:
                self.tracker.end(self.parent_id, status, {layout.COMPLETED: str(done)})
        except Exception as exc:  # noqa: BLE001 - never hide the sweep's own outcome behind a summary error
            print(f"flora: warning: could not write the sweep summary to MLflow: {exc}", file=sys.stderr)
        from optuna.trial import TrialState

        trials = self.study.get_trials(deepcopy=False, states=(TrialState.PRUNED,))
        # Per-trial costs only; creating/migrating the stores is reported apart as setup_s.
        setup = getattr(self, "_setup", {"setup_s": 0.0})
        timings = {k: v - setup.get(k, 0.0) for k, v in {**self.timings, "mlflow": self.tracker.seconds}.items()}
        timings["setup_s"] = setup["setup_s"]
        timings["mlflow_background"] = self.tracker.background_seconds
        return SweepResult(self.sweep.name, self.storage_url, self.tracking_uri, self.experiment_id, self.parent_id,
                           done - len(trials), len(trials), failed, best, wall, timings, self._reused,
                           interrupted=interrupted, run_cap=self.sweep.run_cap,
                           missing=max(0, self.sweep.run_cap - done), given_up=gone,
                           unit="grid points" if self.sweep.method in ("grid", "bruteforce") else "trials")


def _undefined_why(metric: str, results: list[dict]) -> str:
    """Why a chance-normalised objective is NaN (docs/metrics.md): its denominator is ψ0's margin over chance."""
    if metric.split("/")[-1] not in ("retention", "style_gain"):
        return ""
    key = "pref_acc/original" if metric.endswith("retention") else "pref_acc/target"
    scores = [r.get("psi0", {}).get("metrics", {}).get(key) for r in results]
    shown = ", ".join(f"{x:.3f}" for x in scores if isinstance(x, float))
    return (f": it is normalised by ψ0's margin over chance, and ψ0 orders its held-out pairs at or below chance "
            f"({key} {shown or 'unknown'}); pretrain ψ0 on more labels (psi0.queries) or a larger bank (bank.steps)")

