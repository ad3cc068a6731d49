"""The study's lifecycle: storage, create-or-resume, spec hash, staleness, heartbeats.

``flora sweep run`` is idempotent (docs/reference-notes.md, 'Resume routine'): every start

1. opens (or creates) the study; the spec hash lives in the study's user attrs and a changed spec is
   refused unless ``--force`` (:class:`SpecChanged`, exit 2);
2. turns stale RUNNING trials into FAIL (their MLflow runs KILLED, via a callback) and re-enqueues each
   with identical params; an interrupted trial always, at no cost to its ``max_retries`` (sweeps.recovery);
3. leaves COMPLETE and PRUNED trials alone.

Ask-and-tell has no Optuna heartbeat (docs/reference-notes.md, 'Optuna'), so we keep our own in trial user attrs:
``flora.owner`` (host, pid, process start time, a random token) and ``flora.heartbeat`` (epoch seconds),
refreshed by each controller for its own in-flight trials. A RUNNING trial is stale when its owner is a
dead process on this host, or its heartbeat is older than ``stale_s``. A second live controller's trials
are therefore never failed, which is what lets several controllers share one Postgres study. What
happens to a stale trial, and every other retry rule, is sweeps.recovery.
"""

from __future__ import annotations

import os
import socket
import threading
import time
import uuid
import warnings
from pathlib import Path
from typing import Any, cast

from flora.errors import FloraError
from orchestration import store_layout as layout

DEFAULT_STORAGE, DEFAULT_TRACKING_URI = layout.DEFAULT_STORAGE, layout.DEFAULT_TRACKING_URI
HEARTBEAT_S = 10.0
STALE_S = 120.0
SPEC_SHA = layout.SPEC_SHA
OWNER, BEAT = layout.OWNER, layout.HEARTBEAT


class SpecChanged(FloraError):
    """The spec differs from the one the study was created with."""


# ----------------------------------------------------------------------------------------------------------------
# Storage

def resolve_url(cli: str | None, env_var: str, spec_value: str | None, default: str) -> str:
    """Precedence: CLI flag > environment variable > the spec's key > built-in default.
    Relative sqlite paths become absolute, so the printed dashboard commands work from anywhere."""
    url = cli or os.environ.get(env_var) or spec_value or default
    return absolute_sqlite(url)


def absolute_sqlite(url: str) -> str:
    prefix = "sqlite:///"
    if url.startswith(prefix) and not url.startswith(prefix + "/") and ":memory:" not in url:
        return prefix + str(Path(url[len(prefix):]).resolve())
    return url


def make_storage(url: str):
    """One code path for sqlite, Postgres (``postgresql[+psycopg2]://``) and ``journal:///path``."""
    import optuna

    if url.startswith("journal://"):
        from optuna.storages.journal import JournalFileBackend

        path = Path(url[len("journal://"):])
        path.parent.mkdir(parents=True, exist_ok=True)
        return optuna.storages.JournalStorage(JournalFileBackend(str(path)))
    from orchestration.locks import first_contact
    from orchestration.tracking import tune_sqlite

    if url.startswith("sqlite:///"):
        db = url[len("sqlite:///"):]
        if db and ":memory:" not in db:
            tune_sqlite(db)  # WAL + synchronous=NORMAL: commits without an fsync each
        # a 30 s busy timeout instead of "database is locked" (a second reader or controller waits).
        return first_contact(lambda: optuna.storages.RDBStorage(url, engine_kwargs={"connect_args": {"timeout": 30}}),
                             url)
    return first_contact(lambda: optuna.storages.RDBStorage(url, engine_kwargs={"pool_pre_ping": True}), url)


def make_sampler(sweep, seed: int | None = None):
    """Seeded samplers; grid/bruteforce enumerate the parameter values, so the evaluated set is fixed.

    ``seed`` replaces ``sweep.seed`` for the history-driven samplers (see :func:`resume_seed`); grid and
    bruteforce always keep ``sweep.seed``: GridSampler maps trial numbers to a seed-shuffled grid, so
    every process sharing the study must shuffle the same way.
    """
    import optuna

    from sweeps.space import grid

    s = optuna.samplers
    seed = sweep.seed if seed is None else seed
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        if sweep.method == "tpe":
            return s.TPESampler(seed=seed)
        if sweep.method == "gp":
            return s.GPSampler(seed=seed)
        if sweep.method == "nsga2":
            return s.NSGAIISampler(seed=seed)
        if sweep.method == "random":
            return s.RandomSampler(seed=seed)
        if sweep.method == "grid":
            # a grid sweep's dimensions are all finite (parse_spec checks it), so grid() is never None here
            return s.GridSampler(cast("dict[str, list]", grid(list(sweep.dims))), seed=sweep.seed)
        return s.BruteForceSampler(seed=sweep.seed)


def resume_seed(sweep, study, owner: "Owner", stale_s: float) -> int | None:
    """The sampler seed for a study that already has trials, or None to keep ``sweep.seed``.

    A resumed RandomSampler(seed) would otherwise replay the points it suggested before the crash, and a
    second controller would replay the first one's. The seed is derived from the number of trials so far
    (a resume from the same state is reproducible), plus this controller's token when another live
    controller is already running trials.
    """
    import hashlib

    from optuna.trial import TrialState

    if sweep.method in ("grid", "bruteforce"):
        return None
    trials = study.get_trials(deepcopy=False)
    if not trials:
        return None
    live = any(t.state == TrialState.RUNNING and not is_stale(t, owner, stale_s) for t in trials)
    blob = f"{sweep.seed}:{len(trials)}:{owner.token if live else ''}".encode()
    return int(hashlib.sha256(blob).hexdigest()[:8], 16)


def make_pruner(sweep):
    """early_terminate -> an Optuna pruner (single-objective only; checked by the spec)."""
    import optuna

    et = sweep.early_terminate
    if et is None:
        return optuna.pruners.NopPruner()
    if et.type == "median":
        return optuna.pruners.MedianPruner(n_startup_trials=et.n_startup_trials, n_warmup_steps=et.min_iter or 0)
    return optuna.pruners.HyperbandPruner(min_resource=et.min_iter or 1, max_resource=et.max_iter or "auto",
                                          reduction_factor=et.eta)


def open_study(sweep, storage, force: bool = False):
    """Create or load the study; store or check the spec hash (before any trial is touched)."""
    import optuna

    sampler, pruner = make_sampler(sweep), make_pruner(sweep)
    try:
        study = optuna.load_study(study_name=sweep.name, storage=storage, sampler=sampler, pruner=pruner)
    except KeyError:
        study = optuna.create_study(study_name=sweep.name, storage=storage, sampler=sampler, pruner=pruner,
                                    directions=sweep.directions, load_if_exists=True)
    wanted = [d.upper() for d in sweep.directions]
    have = [d.name for d in study.directions]
    if have != wanted:
        raise SpecChanged(f"study {sweep.name!r} optimises {have}, the spec asks for {wanted}; directions of an "
                          "existing study cannot change, even with --force: give the sweep a new name")
    stored = study.user_attrs.get(SPEC_SHA)
    if stored is None:
        study.set_user_attr(SPEC_SHA, sweep.sha)
        _set_metric_names(study, sweep.metric_names)
    elif stored != sweep.sha:
        if not force:
            raise SpecChanged(f"the spec of sweep {sweep.name!r} changed since the study was created (stored spec "
                              f"hash {stored}, this file {sweep.sha}); rerun with --force to continue the study with "
                              "the new spec, or give the sweep a new name")
        _check_compatible(sweep, study)
        history = list(study.user_attrs.get(layout.SPEC_SHA_HISTORY, [])) + [stored]
        study.set_user_attr(layout.SPEC_SHA_HISTORY, history)
        study.set_user_attr(SPEC_SHA, sweep.sha)
        _set_metric_names(study, sweep.metric_names)
    return study


def _check_compatible(sweep, study) -> None:
    """--force cannot change what Optuna's storage forbids: a parameter's kind, log flag, or categorical
    choices within one study (optuna.distributions.check_distribution_compatibility)."""
    from optuna.distributions import check_distribution_compatibility

    new = {d.name: d for d in sweep.dims if d.searched}
    for t in study.get_trials(deepcopy=False):
        for name, old in t.distributions.items():
            if name in new:
                try:
                    check_distribution_compatibility(old, new[name].distribution())
                except ValueError as exc:
                    raise SpecChanged(f"parameters.{name}: even with --force, Optuna cannot change this parameter "
                                      f"within one study ({exc}; it was {old}); give the sweep a new name") from None


def _set_metric_names(study, names: list[str]) -> None:
    import optuna

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        study.set_metric_names(names)


# ----------------------------------------------------------------------------------------------------------------
# Ownership and heartbeats

def _start_ticks(pid: int) -> str | None:
    """The process start time (Linux /proc), so a reused pid is not mistaken for a live owner."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return stat.rsplit(")", 1)[1].split()[19]


class Owner:
    """Identity of this controller process, stored in each trial it runs."""

    def __init__(self) -> None:
        self.host, self.pid = socket.gethostname(), os.getpid()
        self.start = _start_ticks(self.pid)
        self.token = uuid.uuid4().hex[:12]

    def attr(self) -> dict[str, Any]:
        return {"host": self.host, "pid": self.pid, "start": self.start, "token": self.token}

    def owns(self, trial) -> bool:
        return (trial.user_attrs.get(OWNER) or {}).get("token") == self.token

    def dead_locally(self, attr: dict) -> bool:
        """True when ``attr`` names a process on this host that no longer exists."""
        if not attr or attr.get("host") != self.host:
            return False
        pid = int(attr.get("pid", -1))
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        except (PermissionError, OSError):
            return False
        start = _start_ticks(pid)
        return attr.get("start") is not None and start is not None and start != attr["start"]


def is_stale(trial, owner: Owner, stale_s: float, now: float | None = None) -> bool:
    """A RUNNING trial nobody is running any more (see module docstring)."""
    if owner.owns(trial):
        return False
    now = time.time() if now is None else now
    if owner.dead_locally(trial.user_attrs.get(OWNER) or {}):
        return True
    beat = trial.user_attrs.get(BEAT)
    if beat is None:  # never heartbeated (foreign or crashed right after ask): judge by its start time
        start = trial.datetime_start.timestamp() if trial.datetime_start else now
        return now - start > stale_s
    return now - float(beat) > stale_s


class Heartbeat:
    """A daemon thread that refreshes ``flora.heartbeat`` on this controller's in-flight trials, so a
    long inline trial (which blocks the controller loop) still looks alive to other controllers."""

    def __init__(self, interval: float = HEARTBEAT_S):
        self.interval = interval
        self._trials: dict[int, Any] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="flora-heartbeat", daemon=True)

    def add(self, trial) -> None:
        with self._lock:
            self._trials[trial.number] = trial

    def remove(self, number: int) -> None:
        with self._lock:
            self._trials.pop(number, None)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5)

    def _loop(self) -> None:
        while not self._stop.wait(self.interval):
            with self._lock:
                trials = list(self._trials.values())
            for t in trials:
                try:  # through the storage, not Trial.set_user_attr: that also edits the Trial's cached
                    # attrs, which the controller thread may be copying at the same moment
                    t.storage.set_trial_user_attr(t._trial_id, BEAT, time.time())
                except Exception:  # noqa: BLE001 - the trial finished meanwhile, or the DB blinked: next beat
                    pass
