"""Ray actors of one trial. This is the ONLY module that calls ``ray.remote``.

Each role actor hosts one plain flora object built from its frozen spec by the builders in
:mod:`flora.roles` (``build_worker``, ``build_learner``, ``build_oracle``), as RLlib wraps its plain
EnvRunner class. The role hosts know nothing about bundles or timeouts: the
options (resources, placement, restarts) are chosen by :mod:`orchestration.ray_roles` and
:mod:`orchestration.ray_executor`. ``TrialHost`` is the coordinator's process and ``ProgressHub``
the executor's mailbox of intermediate metrics.

Why a host object instead of ``ray.remote(EnvWorker)`` directly: the role is built *lazily*, on the
first call (normally :meth:`RoleHost.ready`), not in the actor's ``__init__``.

* An exception raised in an actor constructor reaches the caller only as the text of an
  ``ActorDiedError`` (the original exception object is not kept), so a bad spec would surface as a
  wall of Ray traceback. Raised from a method, the same exception arrives as ``RayTaskError`` whose
  ``cause`` is the original exception; ``ray_roles`` unwraps it, so errors read the same as inline.
* A restarted env worker (``max_restarts``) re-runs ``__init__`` and then the retried call
  (``max_task_retries``); the retried call rebuilds the worker from the same spec. ``EnvWorker``
  reseeds on every ``collect``, so the replayed call returns the same trajectories.

One generic host serves every role (the kinds are :data:`ROLE_KINDS`): ``ready() -> dict`` builds the role
(raising its construction error) and reports pid, host and the wall time ``t`` it was done;
``call(method, args, kwargs)`` runs a method of the role's protocol (:mod:`flora.roles`) and ``get_attr(name)``
reads one of its properties (``oracle.used``), with the same arguments and results as the plain object
(numpy / flora.types). Nothing outside the protocol is reachable.
"""

from __future__ import annotations

import os
import socket
import time
from typing import Any, Callable

import ray

from flora.roles import EnvWorker, Oracle, RewardLearner, build_learner, build_oracle, build_worker, contract_members
from orchestration import artifacts
from orchestration.executors import work_reporter


artifacts.install()  # a trial host resolves psi0.path runs:/... itself (MLflow imported only when one is used)

# Role kinds: (builder of the plain object from its spec, the role's protocol, modules a warm host imports early).
ROLE_KINDS: dict[str, tuple[Callable[[Any], Any], type, tuple[str, ...]]] = {
    "env": (build_worker, EnvWorker, ()),
    "learner": (build_learner, RewardLearner, ("torch", "flora.rewards.learner")),
    "oracle": (build_oracle, Oracle, ()),
}


class RoleHost:
    """Hosts one plain role object of ``kind``, built on first use from ``spec``; calls its contract's methods by name.

    ``spec`` may be None for a *warm* host started ahead of time (``warm()`` imports the role's modules);
    ``configure(spec)`` gives it its spec before first use.
    """

    def __init__(self, kind: str, spec: Any = None):
        if kind not in ROLE_KINDS:
            raise ValueError(f"unknown role kind {kind!r}; choose from {sorted(ROLE_KINDS)}")
        self.kind, self._spec = kind, spec
        self._build, contract, self._warm_imports = ROLE_KINDS[kind]
        self._methods, self._props = contract_members(contract)
        self._obj: Any = None

    def _role(self) -> Any:
        if self._obj is None:
            if self._spec is None:
                raise RuntimeError(f"the {self.kind} host has no spec: call configure(spec) first")
            self._obj = self._build(self._spec)
        return self._obj

    def warm(self) -> float:
        """Import the role's heavy modules now (torch for the learner); returns the seconds it took."""
        import importlib

        t = time.perf_counter()
        for name in self._warm_imports:
            importlib.import_module(name)
        return time.perf_counter() - t

    def configure(self, spec: Any) -> None:
        """Set the spec of a warm host (before its role is built)."""
        if self._obj is not None:
            raise RuntimeError(f"the {self.kind} host is already built")
        self._spec = spec

    def reset(self, spec: Any) -> None:
        """Drop the role a previous trial used and take ``spec`` for the next (a warm host between trials): the
        next call builds a new role object, exactly as a fresh host would; only the process (its imports, its
        warm caches) is kept."""
        self._obj = None
        self._spec = spec

    def ready(self) -> dict[str, Any]:
        """Build the role now; raises whatever its builder raises (a bad env name, a bad checkpoint)."""
        self._role()
        return {"pid": os.getpid(), "host": socket.gethostname(), "t": time.time()}

    def call(self, method: str, args: tuple[Any, ...] = (), kwargs: dict[str, Any] | None = None) -> Any:
        """``role.method(*args, **kwargs)`` for a method of the role's contract (nothing else is reachable)."""
        if method not in self._methods:
            raise AttributeError(f"{method!r} is not in the {self.kind} role's contract {list(self._methods)}")
        return getattr(self._role(), method)(*args, **(kwargs or {}))

    def get_attr(self, name: str) -> Any:
        """A property of the role's contract (``used``, ``remaining``)."""
        if name not in self._props:
            raise AttributeError(f"{name!r} is not a property of the {self.kind} role's contract {list(self._props)}")
        return getattr(self._role(), name)


class ProgressHub:
    """Mailbox of intermediate trial metrics, drained by the executor (docs/reference-notes.md, 'Ray').

    One hub per executor, outside every placement group (it needs no CPU). Coordinators ``report``
    synchronously, so once a trial's ``run`` has returned, all its reports are already in the hub
    and the executor can deliver them before the trial's outcome.
    """

    def __init__(self) -> None:
        self._items: list[tuple[str, int, dict]] = []

    def report(self, key: str, step: int, metrics: dict) -> None:
        self._items.append((key, int(step), dict(metrics)))

    def drain(self) -> list[tuple[str, int, dict]]:
        out, self._items = self._items, []
        return out


class TrialHost:
    """The trial coordinator's process: runs ``TrialCoordinator(cfg, RayRoles(...), sink).run()``.

    ``run`` never raises: it returns ``{"ok": True, "result": ...}`` or ``{"ok": False, "error":
    <the trial's own message>}`` so the executor gets a short reason instead of a Ray traceback.
    The constructor only stores its arguments, so it cannot fail either.

    Args:
      key: the key its progress reports carry (the executor passes its unique trial tag).
      config: the nested TrialConfig dict; validated again here, where it runs.
      pg: the trial's placement group; children go to bundles 1.. (ray_roles.trial_bundles).
      hub: the executor's ProgressHub actor, or None.
      tag: prefix of the child actors' names (unique per trial).
      env: environment variables to set before the trial (``FLORA_CACHE``: the driver's cache root,
        so every trial of a sweep shares one bank and ψ0; on a cluster it must be shared storage).
      timeouts: ``start_s`` / ``call_s`` / ``report_s`` bounds for child start-up, child calls and
        progress reports, so nothing hangs forever.
      t_created: wall time the executor created this actor (start-up cost in the result's stats).
      warm_learner: a learner actor the executor started alongside this one (see RayRoles.learner).
    """

    def __init__(self, key: str, config: dict, pg: Any, hub: Any, tag: str, env: dict[str, str],
                 timeouts: dict[str, float], t_created: float = 0.0, warm_learner: Any = None):
        self.key, self.config, self.pg, self.hub, self.tag = key, config, pg, hub, tag
        self.warm_learner = warm_learner
        self.env, self.timeouts = dict(env), dict(timeouts)
        self.t_created = t_created
        # role actors of finished trials, kept for the next trial on this host (RayRoles: kind -> actors)
        self.idle: dict[str, list[Any]] = {}
        self.trials = 0

    def run_next(self, key: str, config: dict, tag: str, env: dict[str, str], t_created: float) -> dict[str, Any]:
        """Run another trial on this warm host (same placement group, same bundles): its role actors are the
        previous trial's, each rebuilt from the new spec (RoleHost.reset)."""
        self.key, self.config, self.tag, self.t_created = key, config, tag, t_created
        self.env = dict(env)
        return self.run()

    def ready(self) -> dict[str, Any]:
        return {"pid": os.getpid(), "host": socket.gethostname()}

    def run(self) -> dict[str, Any]:
        t_entry = time.time()
        from orchestration.ray_roles import RayRoles, describe_role_error

        os.environ.update(self.env)
        try:
            from flora.config import trial_config
            from flora.trial import run_trial

            cfg = trial_config(self.config)
            warm, self.warm_learner = self.warm_learner, None
            roles = RayRoles(self.pg, cfg.resources, self.tag, start_timeout_s=self.timeouts["start_s"],
                             call_timeout_s=self.timeouts["call_s"], warm_learner=warm, idle=self.idle)
            sink = _HubSink(self.hub, self.key, self.timeouts["report_s"])
            self.trials += 1
            result = run_trial(cfg, roles, sink, progress=work_reporter(sink))
            result["orchestration"] = {"coordinator_start_s": t_entry - self.t_created if self.t_created else 0.0,
                                       "host_trial": self.trials, **roles.stats()}
            return {"ok": True, "result": result}
        except Exception as exc:  # noqa: BLE001 - the reason travels back as text (executors.py contract)
            return {"ok": False, "error": describe_role_error(exc)}


class _HubSink:
    """MetricSink of a Ray trial: every ``log`` becomes one synchronous ``hub.report``."""

    def __init__(self, hub: Any, key: str, timeout_s: float):
        self.hub, self.key, self.timeout_s = hub, key, timeout_s

    def log(self, metrics: Any, step: int) -> None:
        if self.hub is not None:
            ray.get(self.hub.report.remote(self.key, int(step), dict(metrics)), timeout=self.timeout_s)

    def close(self) -> None:
        return None


# ------------------------------------------------------------------------------------- remote classes
# Options that never change live here; per-trial options (bundle, CPUs, restarts, name) are set with
# ``.options(...)`` by the caller.
RoleActor = ray.remote(RoleHost)
TrialCoordinatorActor = ray.remote(max_restarts=0)(TrialHost)
ProgressHubActor = ray.remote(num_cpus=0, max_restarts=0)(ProgressHub)
