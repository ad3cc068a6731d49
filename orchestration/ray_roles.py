"""RayRoles: the trial's roles as Ray actors pinned to explicit placement-group bundles (issue #4, item 2).

``RayRoles`` implements :class:`flora.roles.RoleFactory`. It runs inside the trial-coordinator actor
(``actors.TrialHost``), so ``flora.trial.TrialCoordinator`` gets proxies whose methods look exactly
like the plain objects': ``proxy.method(*a)`` is ``ray.get(actor.method.remote(*a))`` with a timeout,
and attributes (``oracle.used``) are read through the actor's ``get_attr``.

Bundle layout of a trial's placement group (:func:`trial_bundles`): 0 coordinator, 1 oracle,
2 learner, 3.. env workers. Every child is created with
``PlacementGroupSchedulingStrategy(pg, placement_group_bundle_index=i)``: relying on
``placement_group_capture_child_tasks`` with heterogeneous fractional bundles lets a small actor
take a big bundle and hangs the trial (orchestration.md §4.3, the measured pitfall).

Errors (issue #4, items 2 and 5): a role's own :class:`flora.errors.FloraError` is re-raised as is
(a bad env name reads the same as inline); a dead actor, a call past its timeout or any other
remote exception becomes :class:`RoleFailed` whose message is a one-paragraph reason, never a Ray
traceback wall. Env workers restart (``max_restarts``) and their in-flight ``collect`` is retried
(``max_task_retries``); the learner and oracle are stateful and never restart, so their death fails
the trial.
"""

from __future__ import annotations

import itertools
import threading
import time
from collections.abc import Iterator, Sequence
from typing import Any

import ray
from ray.exceptions import GetTimeoutError, RayActorError, RayError, RayTaskError
from ray.util.scheduling_strategies import PlacementGroupSchedulingStrategy

from flora.config import ResourcesConfig
from flora.errors import FloraError
from flora.roles import LearnerSpec, OracleSpec, WorkerSpec
from orchestration.actors import EnvWorkerActor, LearnerActor, OracleActor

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

    return ([opts(res.coordinator_cpus), opts(res.oracle_cpus), opts(res.learner_cpus, res.learner_gpus)]
            + [opts(res.cpus_per_env_worker) for _ in range(res.env_workers)])


def trial_bundles(res: ResourcesConfig) -> list[dict[str, float]]:
    """The placement-group bundles of one trial: each one holds exactly its role's actor."""
    return [{"CPU": o["num_cpus"], **({"GPU": o["num_gpus"]} if "num_gpus" in o else {})}
            for o in role_resources(res)]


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
class _Proxy:
    """Synchronous face of one role actor.

    The actor is started when the proxy is made but not waited for: the first call first waits
    (up to ``start_timeout_s`` from creation) for the actor's ``ready()``, so roles a trial asks
    for back to back (learner, then oracle; every env worker) start in parallel, and a start-up
    error still surfaces, as the role's own message, at that first call. Every call is then
    bounded by ``timeout_s``.
    """

    kind = "role"  # the stats key prefix

    def __init__(self, roles: "RayRoles", actor: Any, what: str):
        self._roles, self.actor, self.what = roles, actor, what
        self.timeout_s, self.start_timeout_s = roles.call_timeout_s, roles.start_timeout_s
        self._t_created = time.time()
        self._ready_ref: Any = actor.ready.remote()
        self._t_ready: float | None = None

    def _wait_ready(self) -> float:
        """Block until the role is built (once); returns when that was confirmed (perf_counter)."""
        if self._t_ready is None:
            left = self.start_timeout_s - (time.time() - self._t_created)
            try:
                info = ray.get(self._ready_ref, timeout=max(0.0, left))
            except RayError as exc:
                self._roles._kill(self.actor)
                raise unwrap(exc, self.what, self.start_timeout_s, starting=True) from None
            self._t_ready = time.perf_counter()
            self._roles._record_start(self.kind, float(info["t"]) - self._t_created)
        return self._t_ready

    def _call(self, method: str, *args: Any) -> Any:
        return self._resolve(method, self._submit(method, *args))

    def _submit(self, method: str, *args: Any) -> tuple[Any, float]:
        # Queued behind ready() on the actor, so it may be sent before the role is confirmed built.
        return getattr(self.actor, method).remote(*args), time.perf_counter()

    def _resolve(self, method: str, pending: tuple[Any, float]) -> Any:
        ref, t_submit = pending
        t0 = max(t_submit, self._wait_ready())
        try:
            return ray.get(ref, timeout=max(0.0, self.timeout_s - (time.perf_counter() - t0)))
        except RayError as exc:
            if isinstance(exc, GetTimeoutError):
                self._roles._kill(self.actor)  # a wedged actor must not keep its bundle
            raise unwrap(exc, f"{self.what}.{method}", self.timeout_s) from None
        finally:
            self._roles._record(f"{self.kind}.{method}", time.perf_counter() - t0)

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.what}>"


class EnvWorkerProxy(_Proxy):
    """``EnvWorker`` contract: ``collect(steps, policy, seed) -> list[Trajectory]``."""

    kind = "env"

    def collect(self, steps: int, policy: str, seed: int, progress: Any = None) -> Sequence:
        """Start ``collect`` on the actor and return its trajectories as a lazy sequence.

        ``flora.preferences.bank.collect_bank`` calls its workers one after another; resolving
        each result on first use (``len``, indexing, iteration) lets every worker's chunk run in
        parallel while the caller still sees an ordinary sequence of trajectories, in order.
        A failure (a dead worker past its restarts, a timeout) is raised on that first use.
        ``progress`` is a local callback and cannot cross processes (EnvWorker.collect's
        contract); if given, the result is resolved at once and the callback fed per episode.
        """
        result = _PendingCollect(self, self._submit("collect", steps, policy, seed))
        if progress is not None:
            for traj in result:
                progress(len(traj))
        return result

    def evaluate(self, actor: dict, episodes: int, seed: int) -> Sequence:
        """Start ``evaluate`` on the actor; a lazy sequence as :meth:`collect` (workers run in parallel)."""
        return _PendingCollect(self, self._submit("evaluate", actor, episodes, seed), "evaluate")

    def info(self) -> dict:
        return self._call("info")


class _PendingCollect(Sequence):
    """The trajectories of one in-flight ``collect`` or ``evaluate`` call; fetched (once) on first use."""

    def __init__(self, proxy: EnvWorkerProxy, pending: tuple[Any, float], method: str = "collect"):
        self._proxy, self._pending, self._method = proxy, pending, method
        self._value: list | None = None

    def _get(self) -> list:
        if self._value is None:
            self._value = list(self._proxy._resolve(self._method, self._pending))
        return self._value

    def __len__(self) -> int:
        return len(self._get())

    def __getitem__(self, index: Any) -> Any:
        return self._get()[index]

    def __iter__(self) -> Iterator:
        return iter(self._get())


class LearnerProxy(_Proxy):
    """``RewardLearner`` contract (flora.roles docstring)."""

    kind = "learner"

    def update(self, new: Any, unlabelled: Any = None) -> dict:
        return self._call("update", new, unlabelled)

    def reward(self, inputs: Any, bf16: bool = False) -> Any:
        return self._call("reward", inputs, bf16)

    def resume(self, state: Any, labelled: Any) -> None:
        return self._call("resume", state, labelled)

    def labelled_set(self) -> Any:
        return self._call("labelled_set")

    def member_probs(self, pairs: Any) -> Any:
        return self._call("member_probs", pairs)

    def get_state(self) -> Any:
        return self._call("get_state")

    def set_state(self, state: Any) -> None:
        return self._call("set_state", state)

    def trainable_params(self) -> int:
        return self._call("trainable_params")

    def set_scale(self, scale: float) -> None:
        return self._call("set_scale", scale)


class OracleProxy(_Proxy):
    """``ScriptedTeacher`` contract: ``label``, ``set_thresholds``, ``used``/``remaining``."""

    kind = "oracle"

    def label(self, pairs: Any) -> Any:
        return self._call("label", pairs)

    def set_thresholds(self, *args: Any) -> None:
        return self._call("set_thresholds", *args)

    @property
    def used(self) -> int:
        return self._call("get_attr", "used")

    @property
    def remaining(self) -> int:
        return self._call("get_attr", "remaining")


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
      warm_learner: a ``LearnerActor`` already started without spec on bundle 2, or None.
    """

    def __init__(self, pg: Any, resources: ResourcesConfig, tag: str, start_timeout_s: float = 120.0,
                 call_timeout_s: float = 3600.0, warm_learner: Any = None):
        self.pg, self.res, self.tag = pg, resources, tag
        self._warm_learner = warm_learner
        self.start_timeout_s, self.call_timeout_s = float(start_timeout_s), float(call_timeout_s)
        self._opts = role_resources(resources)
        self._serial = itertools.count()
        self._lock = threading.Lock()
        self._calls: dict[str, list[float]] = {}
        self._starts: dict[str, list[float]] = {}

    # RoleFactory -----------------------------------------------------------------------------
    def env_workers(self, specs: list[WorkerSpec]) -> list[EnvWorkerProxy]:
        """One actor per spec on bundles 3, 4, ...; restarted after a crash, its call retried."""
        if len(specs) > self.res.env_workers:
            raise RoleFailed(f"{len(specs)} env workers asked for, but the trial's placement group has "
                             f"{self.res.env_workers} env-worker bundles (resources.env_workers)")
        restarts = int(self.res.max_restarts)
        return [EnvWorkerProxy(self, self._create(EnvWorkerActor, FIRST_ENV + i, f"env{i}", spec,
                                                  max_restarts=restarts, max_task_retries=restarts),
                               f"env worker {i}")
                for i, spec in enumerate(specs)]

    def learner(self, spec: LearnerSpec) -> LearnerProxy:
        """The reward learner on bundle 2. Never restarted: its state is the trial's.

        The first one is the executor's warm learner when there is one (started with the
        coordinator, so its process start and ``import torch`` are off the critical path).
        """
        actor, self._warm_learner = self._warm_learner, None
        if actor is not None:
            actor.configure.remote(spec)  # this caller's calls run in order: configure, then ready
        else:
            actor = self._create(LearnerActor, LEARNER, "learner", spec)
        return LearnerProxy(self, actor, "reward learner")

    def oracle(self, spec: OracleSpec) -> OracleProxy:
        """The scripted teacher on bundle 1. Never restarted: it counts the budget."""
        return OracleProxy(self, self._create(OracleActor, ORACLE, "oracle", spec), "oracle")

    def release(self, role: Any) -> None:
        """Kill the role's actor; its bundle is free again once the process has exited."""
        if isinstance(role, _Proxy):
            self._kill(role.actor)

    # helpers ---------------------------------------------------------------------------------
    def _create(self, cls: Any, bundle: int, name: str, spec: Any, **extra: Any) -> Any:
        strategy = PlacementGroupSchedulingStrategy(self.pg, placement_group_bundle_index=bundle)
        return cls.options(scheduling_strategy=strategy, name=f"{self.tag}/{name}.{next(self._serial)}",
                           **self._opts[bundle], **extra).remote(spec)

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
                    "calls": {k: {"n": int(n), "s": float(s)} for k, (n, s) in sorted(self._calls.items())}}
