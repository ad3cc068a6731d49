"""RayRoles: the trial's roles as Ray actors pinned to explicit placement-group bundles.

``RayRoles`` implements :class:`flora.roles.RoleFactory`. It runs inside the trial-coordinator actor
(``actors.TrialHost``), so the trial gets remote handles (:class:`RemoteRole`) that satisfy the same role
protocols as the plain objects: ``handle.method(*a)`` is ``ray.get(actor.call.remote("method", a, {}))`` with a
timeout, and properties (``oracle.used``) are read through the actor's ``get_attr``. Env workers come as one
:class:`RayWorkers` group whose ``foreach`` runs calls on every worker at once.

Bundle layout of a trial's placement group (:func:`trial_bundles`): 0 coordinator, 1 oracle,
2 learner, 3.. env workers. Every child is created with
``PlacementGroupSchedulingStrategy(pg, placement_group_bundle_index=i)``: relying on
``placement_group_capture_child_tasks`` with heterogeneous fractional bundles lets a small actor
take a big bundle and hangs the trial (measured; docs/reference-notes.md, 'Ray').

Errors: a role's own :class:`flora.errors.FloraError` is re-raised as is
(a bad env name reads the same as inline); a dead actor, a call past its timeout or any other
remote exception becomes :class:`RoleFailed` whose message is a one-paragraph reason, never a Ray
traceback wall. Env workers restart (``max_restarts``) and their in-flight ``collect`` is retried
(``max_task_retries``); the learner and oracle are stateful and never restart, so their death fails
the trial.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import os
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, cast

import ray
from ray.exceptions import GetTimeoutError, RayActorError, RayError, RayTaskError
from ray.util.scheduling_strategies import PlacementGroupSchedulingStrategy

from flora.config import ResourcesConfig, TrialConfig
from flora.errors import ConfigError, FloraError
from flora.preferences.label_queue import QUEUE_ENV
from flora.roles import EnvWorker, LearnerSpec, Oracle, OracleSpec, RewardLearner, WorkerSpec, contract_members
from orchestration.actors import RoleActor

COORDINATOR, ORACLE, LEARNER, FIRST_ENV = 0, 1, 2, 3
MIN_CPU = 0.01  # Ray rejects all-zero bundles; a role configured with 0 CPUs gets this much


class RoleFailed(RuntimeError):
    """A role actor died, timed out or raised a non-flora error. ``str()`` is the reason."""


# --------------------------------------------------------------------------------------- resources
def role_resources(res: ResourcesConfig) -> list[dict[str, float]]:
    """Ray options (``num_cpus``/``num_gpus``) per bundle index, in :func:`trial_bundles` order."""
    def opts(cpus: float, gpus: float = 0.0) -> dict[str, float]:
        out = {"num_cpus": max(float(cpus), MIN_CPU)}
        if gpus > 0:
            out["num_gpus"] = float(gpus)
        return out

    return ([opts(res.coordinator_cpus, res.coordinator_gpus), opts(res.oracle_cpus),
             opts(res.learner_cpus, res.learner_gpus)]
            + [opts(res.cpus_per_env_worker) for _ in range(res.env_workers)])


def check_devices(cfg: TrialConfig) -> None:
    """Refuse ``resources.device: cuda`` for a role that reserves no GPU: Ray sets CUDA_VISIBLE_DEVICES to none for
    an actor without GPUs, so it could only fail once it started. (``auto`` computes where the role's GPUs are.)"""
    res = cfg.resources
    if res.device != "cuda":
        return
    if res.learner_gpus <= 0:
        raise ConfigError("resources.learner_gpus", "must be > 0 with resources.device cuda on Ray (Ray shows no GPU "
                                                    "to a role that reserves none); or use resources.device auto")
    if cfg.mode == "online" and res.coordinator_gpus <= 0:
        raise ConfigError("resources.coordinator_gpus", "must be > 0 with resources.device cuda for online trials on "
                                                        "Ray (the coordinator owns the SAC agent); or use "
                                                        "resources.device auto")


def trial_bundles(res: ResourcesConfig) -> list[dict[str, float]]:
    """The placement-group bundles of one trial: each one holds exactly its role's actor."""
    return [{"CPU": o["num_cpus"], **({"GPU": o["num_gpus"]} if "num_gpus" in o else {})}
            for o in role_resources(res)]


def driver_label_queue(cfg: TrialConfig) -> str:
    """A human trial's label queue as the driver names it ('' for a scripted one): the default ``oracle.queue: ''``
    and a relative path are resolved in the driver's working directory, where inline trials find them and where a
    person runs `flora label serve`. On Ray the trial's coordinator and oracle are actors whose working directory is
    wherever Ray started its workers (another directory, or another machine), so the driver resolves the queue and
    :meth:`RayRoles.oracle` hands it to the oracle. A URL is used as it is."""
    if cfg.oracle.kind != "human":
        return ""
    from flora.preferences.label_queue import resolve_url

    url = resolve_url(cfg.oracle.queue)
    return url if "://" in url else str(Path(url).resolve())


# ------------------------------------------------------------------------------------------ errors
def _reason(exc: RayActorError) -> str:
    """The human part of an actor-death message (drops Ray's tab-indented id/pid/ip lines)."""
    lines = str(exc).splitlines()
    keep = [ln.strip() for ln in lines[1:] if ln.strip() and not ln.startswith("\t")]
    text = " ".join(keep) or (lines[0] if lines else type(exc).__name__)
    return text[:500]


def _tail(traceback_str: str, n: int = 3) -> str:
    lines = [ln for ln in (traceback_str or "").strip().splitlines() if ln.strip()]
    return "\n".join(lines[-n:])


def _message(exc: BaseException) -> str:
    """An exception's text; a KeyError's message without the repr quotes it gets from ``str()``."""
    if isinstance(exc, KeyError) and len(exc.args) == 1 and isinstance(exc.args[0], str):
        return exc.args[0]
    return str(exc)


def unwrap(exc: BaseException, what: str, timeout_s: float | None = None, starting: bool = False) -> BaseException:
    """The exception a caller of role ``what`` should see instead of Ray's ``exc``.

    ``starting``: ``exc`` came from building the role, so the reason reads "failed to start" and
    carries no traceback lines (the role's own message says what was wrong with its spec).
    """
    if isinstance(exc, GetTimeoutError):
        verb = "did not start" if starting else "did not answer"
        return RoleFailed(f"{what} {verb} within {timeout_s:g} s")
    if isinstance(exc, RayTaskError):
        cause = exc.cause
        if isinstance(cause, (FloraError, RoleFailed)):
            return cause
        if isinstance(cause, RayError):
            return unwrap(cause, what, timeout_s, starting)
        if starting:
            return RoleFailed(f"{what} failed to start: {type(cause).__name__}: {_message(cause)}")
        return RoleFailed(f"{what} raised {type(cause).__name__}: {_message(cause)}\n{_tail(exc.traceback_str)}")
    if isinstance(exc, RayActorError):
        return RoleFailed(f"{what} {'failed to start' if starting else 'died'}: {_reason(exc)}")
    if isinstance(exc, RayError):
        first = str(exc).splitlines()[0] if str(exc) else ""
        return RoleFailed(f"{what}: {type(exc).__name__}: {first}")
    return exc


def describe_role_error(exc: BaseException) -> str:
    """A trial's failure reason: flora and role errors as their message, others with a short traceback."""
    from orchestration.executors import describe_error

    if isinstance(exc, (FloraError, RoleFailed)):
        return str(exc)
    if isinstance(exc, RayError):
        return str(unwrap(exc, "trial"))
    return describe_error(exc)


# ----------------------------------------------------------------------------------------- proxies
class RemoteRole:
    """Synchronous handle of one role actor that satisfies the role's protocol (:mod:`flora.roles`).

    ``handle.update(new)`` is ``ray.get(actor.call.remote("update", (new,), {}))`` with a timeout; a property of
    the protocol (``oracle.used``) is read through the actor's ``get_attr``. Only the protocol's members are
    forwarded (:func:`flora.roles.contract_members`): anything else is an AttributeError here, as on the plain
    object it stands for.

    The actor is started when the handle is made but not waited for: the first call first waits (up to
    ``start_timeout_s`` from creation) for the actor's ``ready()``, so roles a trial asks for back to back (learner,
    then oracle; every env worker) start in parallel, and a start-up error still surfaces, as the role's own
    message, at that first call. Every call is then bounded by ``timeout_s``.
    """

    def __init__(self, roles: "RayRoles", actor: Any, what: str, kind: str, contract: type):
        self._roles, self.actor, self.what, self.kind = roles, actor, what, kind
        self._methods, self._props = contract_members(contract)
        self.timeout_s, self.start_timeout_s = roles.call_timeout_s, roles.start_timeout_s
        self._t_created = time.time()
        self._ready_ref: Any = actor.ready.remote()
        self._t_ready: float | None = None
        self.broken = False  # a call failed in Ray (died, timed out): never handed to another trial

    def __getattr__(self, name: str) -> Any:
        # only reached for names that are not instance attributes: the role's contract
        if name in self.__dict__.get("_methods", ()):
            return functools.partial(self.call, name)
        if name in self.__dict__.get("_props", ()):
            return self._resolve(name, (self.actor.get_attr.remote(name), time.perf_counter()))
        raise AttributeError(f"{self.what} has no {name!r} in its role contract")

    def call(self, method: str, *args: Any, **kwargs: Any) -> Any:
        return self._resolve(method, self.submit(method, *args, **kwargs))

    def submit(self, method: str, *args: Any, **kwargs: Any) -> tuple[Any, float]:
        """Start ``method`` on the actor; :meth:`resolve` waits for it. Queued behind ``ready()`` on the actor, so
        it may be sent before the role is confirmed built."""
        return self.actor.call.remote(method, args, kwargs), time.perf_counter()

    def _wait_ready(self) -> float:
        """Block until the role is built (once); returns when that was confirmed (perf_counter)."""
        if self._t_ready is None:
            left = self.start_timeout_s - (time.time() - self._t_created)
            try:
                info = ray.get(self._ready_ref, timeout=max(0.0, left))
            except RayError as exc:
                self.broken = True
                self._roles._kill(self.actor)
                raise unwrap(exc, self.what, self.start_timeout_s, starting=True) from None
            self._t_ready = time.perf_counter()
            self._roles._record_start(self.kind, float(info["t"]) - self._t_created)
        return self._t_ready

    def _resolve(self, method: str, pending: tuple[Any, float]) -> Any:
        ref, t_submit = pending
        t0 = max(t_submit, self._wait_ready())
        try:
            return ray.get(ref, timeout=max(0.0, self.timeout_s - (time.perf_counter() - t0)))
        except RayError as exc:
            self.broken = True
            if isinstance(exc, GetTimeoutError):
                self._roles._kill(self.actor)  # a wedged actor must not keep its bundle
            raise unwrap(exc, f"{self.what}.{method}", self.timeout_s) from None
        finally:
            self._roles._record(f"{self.kind}.{method}", time.perf_counter() - t0)

    resolve = _resolve

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.what}>"


class RayWorkers:
    """:class:`flora.roles.WorkerGroup` of env-worker actors: ``foreach`` submits every call, then resolves them
    in order, so the workers run in parallel while the caller sees ordinary results."""

    def __init__(self, roles: "RayRoles", workers: list[RemoteRole]):
        self._roles, self.workers = roles, workers

    def __len__(self) -> int:
        return len(self.workers)

    def __getitem__(self, i: int) -> RemoteRole:
        return self.workers[i]

    def foreach(self, method: str, calls: Sequence[tuple[int, tuple[Any, ...]]],
                on_result: Callable[[int, Any], None] | None = None) -> list[Any]:
        pending = [(self.workers[i], self.workers[i].submit(method, *args)) for i, args in calls]
        out = []
        for k, (worker, p) in enumerate(pending):
            out.append(worker.resolve(method, p))
            if on_result is not None:
                on_result(k, out[-1])
        return out

    def release(self) -> None:
        for w in self.workers:
            self._roles._kill(w.actor)  # never pooled: a restarted worker rebuilds from its first spec


# -------------------------------------------------------------------------------------- the factory
class RayRoles:
    """RoleFactory of one trial's placement group (bundle layout in the module docstring).

    Args:
      pg: the trial's placement group (created and removed by the executor).
      resources: the trial's ``cfg.resources``; it must be the one the bundles were made from.
      tag: unique prefix of the child actors' names (``<tag>/env0.1``), so tests and operators can
        find them with ``ray.get_actor``.
      start_timeout_s: bound on building a role (process start, ``import torch``, loading ψ0).
      call_timeout_s: bound on any single role call (a whole bank chunk is one ``collect`` call).
      warm_learner: a learner ``RoleActor`` already started without spec on bundle 2, or None.
      idle: the warm host's pool of learner and oracle actors (kept across the trials of one coordinator), or
        None. With a pool those roles come from it first (each rebuilt from its new spec: RoleHost.reset) and go
        back to it on release, so a host's next trial starts no learner or oracle process; an actor whose call
        failed is killed instead. Env workers are never pooled: Ray restarts a crashed actor with the arguments it
        was created with, so a restarted worker would come back with its first trial's spec.
    """

    def __init__(self, pg: Any, resources: ResourcesConfig, tag: str, start_timeout_s: float = 120.0,
                 call_timeout_s: float = 3600.0, warm_learner: Any = None, idle: dict[str, list[Any]] | None = None):
        self.pg, self.res, self.tag = pg, resources, tag
        self._warm_learner = warm_learner
        self._idle = idle
        self.start_timeout_s, self.call_timeout_s = float(start_timeout_s), float(call_timeout_s)
        self._opts = role_resources(resources)
        self._serial = itertools.count()
        self._lock = threading.Lock()
        self._calls: dict[str, list[float]] = {}
        self._starts: dict[str, list[float]] = {}
        self._reused: dict[str, int] = {}

    # RoleFactory -----------------------------------------------------------------------------
    def env_workers(self, specs: list[WorkerSpec]) -> RayWorkers:
        """One actor per spec on bundles 3, 4, ...; restarted after a crash, its call retried."""
        if len(specs) > self.res.env_workers:
            raise RoleFailed(f"{len(specs)} env workers asked for, but the trial's placement group has "
                             f"{self.res.env_workers} env-worker bundles (resources.env_workers)")
        restarts = int(self.res.max_restarts)
        return RayWorkers(self, [RemoteRole(self, self._create("env", FIRST_ENV + i, f"env{i}", spec,
                                                               max_restarts=restarts, max_task_retries=restarts),
                                            f"env worker {i}", "env", EnvWorker)
                                 for i, spec in enumerate(specs)])

    def learner(self, spec: LearnerSpec) -> RewardLearner:
        """The reward learner on bundle 2. Never restarted: its state is the trial's.

        The first one is the executor's warm learner when there is one (started with the
        coordinator, so its process start and ``import torch`` are off the critical path).
        """
        actor, self._warm_learner = self._warm_learner, None
        if actor is not None:
            actor.configure.remote(spec)  # this caller's calls run in order: configure, then ready
        else:
            actor = self._reuse("learner", spec) or self._create("learner", LEARNER, "learner", spec)
        return cast(RewardLearner, RemoteRole(self, actor, "reward learner", "learner", RewardLearner))

    def oracle(self, spec: OracleSpec) -> Oracle:
        """The oracle on bundle 1. Never restarted: it counts the budget. A human oracle's ``label`` waits up to
        ``oracle.timeout_s`` for people by design, so its calls get that long (and a minute to store the
        timeouts) when it exceeds the executor's per-call bound: the oracle's own timeout must fire first, or
        the round would be lost instead of reported as skipped. Its label queue is the one the driver resolved
        (:func:`driver_label_queue`), not one resolved in this actor's working directory."""
        queue = os.environ.get(QUEUE_ENV, "")  # the driver's queue (driver_label_queue)
        if spec.oracle.kind == "human" and queue:
            # the study keeps the name the spec gives it (a default name hashes the spec, the queue included), so
            # a trial restarted inline, or on another executor, finds its answers again
            spec = dataclasses.replace(spec, study=spec.study_name(),
                                       oracle=dataclasses.replace(spec.oracle, queue=queue))
        actor = self._reuse("oracle", spec) or self._create("oracle", ORACLE, "oracle", spec)
        handle = RemoteRole(self, actor, "oracle", "oracle", Oracle)
        if spec.oracle.kind == "human":
            handle.timeout_s = max(handle.timeout_s, float(spec.oracle.timeout_s) + 60.0)
        return cast(Oracle, handle)

    def release(self, role: Any) -> None:
        """Back to the warm host's pool (when there is one and the role is healthy), else kill the actor(s);
        their bundles are free again once the processes have exited."""
        if isinstance(role, RayWorkers):
            role.release()
        elif isinstance(role, RemoteRole):
            self._retire(role.kind, role)

    # helpers ---------------------------------------------------------------------------------
    def _create(self, kind: str, bundle: int, name: str, spec: Any, **extra: Any) -> Any:
        strategy = PlacementGroupSchedulingStrategy(self.pg, placement_group_bundle_index=bundle)
        return RoleActor.options(scheduling_strategy=strategy, name=f"{self.tag}/{name}.{next(self._serial)}",
                                 **self._opts[bundle], **extra).remote(kind, spec)

    def _reuse(self, kind: str, spec: Any) -> Any:
        """An idle actor of ``kind`` from the warm host's pool, reset to ``spec`` (None when there is none). The
        reset is queued before the handle's ``ready()``, so the first call sees the rebuilt role."""
        pool = self._idle.get(kind) if self._idle is not None else None
        if not pool:
            return None
        actor = pool.pop()
        actor.reset.remote(spec)
        with self._lock:
            self._reused[kind] = self._reused.get(kind, 0) + 1
        return actor

    def _retire(self, kind: str, role: RemoteRole) -> None:
        if self._idle is not None and not role.broken:
            self._idle.setdefault(kind, []).append(role.actor)
        else:
            self._kill(role.actor)

    @staticmethod
    def _kill(actor: Any) -> None:
        try:
            ray.kill(actor, no_restart=True)
        except Exception:  # noqa: BLE001 - already gone
            pass

    def _record_start(self, kind: str, seconds: float) -> None:
        with self._lock:
            entry = self._starts.setdefault(kind, [0, 0.0])
            entry[0] += 1
            entry[1] += seconds

    def _record(self, name: str, seconds: float) -> None:
        with self._lock:
            entry = self._calls.setdefault(name, [0, 0.0])
            entry[0] += 1
            entry[1] += seconds

    def stats(self) -> dict[str, Any]:
        """Where the trial spent time on Ray: role start-up (creation to built) and remote calls."""
        with self._lock:
            return {"start": {k: {"n": int(n), "s": float(s)} for k, (n, s) in sorted(self._starts.items())},
                    "calls": {k: {"n": int(n), "s": float(s)} for k, (n, s) in sorted(self._calls.items())},
                    "reused": dict(sorted(self._reused.items()))}
