"""RayExecutor: trials as coordinator actors in per-trial placement groups.

Implements the Executor contract of :mod:`orchestration.executors` (``submit / free_slots / poll /
shutdown``) for the sweep controller (docs/reference-notes.md, 'Architecture' and 'Ray'):

* **Ray.** Started or attached on the first ``submit``: if Ray is already initialised in this
  process (tests, a caller that configured it) it is reused and left running at ``shutdown``;
  otherwise ``ray.init(address)`` with ``address`` defaulting to ``$RAY_ADDRESS``, so one command
  runs embedded (no variable: a local Ray, started without dashboard to keep start-up short, shut
  down again at ``shutdown``) or on a cluster (``RAY_ADDRESS=ray://head:10001`` or ``auto``).
* **One placement group per trial**, strategy ``PACK``, bundles from ``cfg.resources``
  (:func:`orchestration.ray_roles.trial_bundles`: 0 coordinator, 1 oracle, 2 learner, 3.. env
  workers). ``poll`` checks readiness (``pg.wait(0)``) a tick at a time, never blocking the controller, and
  fails the trial with the bundle list and the cluster's free resources after ``pg_timeout_s``.
  ``free_slots()`` is 0 while any trial still waits for its bundles, so the controller never asks
  for more trials than the cluster can place (an asked but unscheduled trial would count as RUNNING
  and skew the sampler).
* **The coordinator actor** (``actors.TrialCoordinatorActor``) runs on bundle 0 and creates the
  role actors on their own bundles (``ray_roles.RayRoles``). The executor starts a *warm* learner
  actor on bundle 2 at the same moment, so the learner's process start and ``import torch``
  overlap the coordinator's; the trial's first learner is that actor, configured with its spec.
  After a trial that failed, was pruned or timed out, the executor kills the coordinator (its children share
  its fate as their owner) and removes the placement group, which also kills anything left on its bundles (the
  warm learner included): no trial leaks resources.
* **Warm hosts** (``reuse_hosts``; on by default in ``flora sweep run``, off with ``--no-warm-hosts``; Tune's
  ``reuse_actors``). After a trial that finished cleanly its placement group and coordinator are parked, the
  coordinator keeping its learner and oracle actors idle (``RayRoles(idle=...)``); the next trial with the same
  bundles runs on that host (``TrialHost.run_next``) and its roles are rebuilt from the new specs in the same
  processes (``RoleHost.reset``): no placement group to reserve and no process to start or ``import torch`` in.
  Env workers are never reused (a restarted actor would come back with its first spec). A parked host is checked
  to answer before reuse; hosts of another shape are torn down when a trial needs a new placement group, and all
  of them at ``shutdown``. Isolation is tested: the same trial on a fresh host and on a host that ran another
  trial gives bitwise the same result. A reused host's actors keep the names of the trial that started it, so
  the trial a host runs *now* is the name of its coordinator's running task (``<tag of the trial>/run``, for
  ``run`` and ``run_next`` alike; the state API's tasks); the cluster drill (tests/integration/
  test_cluster_drill.py) finds a running trial's node that way and kills the node under a trial on a reused host.
* **Progress and pruning.** Coordinators report every ``sink.log`` to one ``ProgressHub`` actor;
  ``poll`` drains it and calls ``on_progress(key, step, metrics)`` in the caller's thread, always
  before the outcome of that trial. If the callback returns True the trial is stopped at once
  (coordinator killed, PG removed) and finishes with ``pruned=True``. The inline executor stops at
  the same report; a Ray trial may have run a little further by the time ``poll`` sees the report,
  which only matters for wall time.
* **Failures** never hang the executor: the trial's own error text comes back in
  ``TrialOutcome.error`` (``actors.TrialHost`` catches it where it happens); a dead coordinator, an
  unplaceable PG or a trial past ``trial_timeout_s`` fail with a one-line reason.
"""

from __future__ import annotations

import logging
import os
import time
import uuid
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import ray
from ray.exceptions import RayError
from ray.util.placement_group import placement_group, remove_placement_group
from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy, PlacementGroupSchedulingStrategy

from flora.preferences.label_queue import QUEUE_ENV
from orchestration.actors import ProgressHubActor, RoleActor, TrialCoordinatorActor
from orchestration.executors import ProgressFn, TrialOutcome, TrialRequest, describe_error
from orchestration.ray_roles import COORDINATOR, LEARNER, check_devices, driver_label_queue, \
    role_resources, trial_bundles, unwrap

if TYPE_CHECKING:
    from flora.config import TrialConfig

log = logging.getLogger(__name__)
PG_TICK_S = 0.02  # how often a waiting poll re-checks placement groups that are not ready yet


@dataclass
class _Host:
    """A warm trial host: the placement group and coordinator of a finished trial (with the learner and oracle
    actors its coordinator keeps), parked for the next trial with the same bundles."""

    pg: Any
    coord: Any
    bundles: list[dict[str, float]]
    trials: int


@dataclass
class _Trial:
    request: TrialRequest
    on_progress: ProgressFn | None
    tag: str
    pg: Any
    bundles: list[dict[str, float]]
    role_opts: list[dict[str, float]]
    t_submit: float
    coord: Any = None
    run_ref: Any = None
    t_start: float = 0.0
    pruned: bool = False
    error: str = ""
    extra: dict[str, float] = field(default_factory=dict)
    trials_on_host: int = 0  # trials this host ran before this one (0: a fresh host)
    env: dict[str, str] = field(default_factory=dict)  # the trial's environment, resolved at submit (_trial_env)


class RayExecutor:
    """Runs up to ``max_concurrency`` trials at once on Ray. See the module docstring.

    Args:
      max_concurrency: trials in flight (PG pending or running) at most.
      address: Ray address; None = ``$RAY_ADDRESS``, and if that is unset too, a local Ray.
      pg_timeout_s: how long a trial may wait for its bundles before it fails.
      start_timeout_s / call_timeout_s: bounds on a role actor's start-up and on one role call.
      trial_timeout_s: bound on a whole trial once started (None: only the per-call bounds).
      tick_s: how often a waiting ``poll`` drains progress.
      init_kwargs: extra ``ray.init`` arguments when this executor starts Ray.
      reuse_hosts: keep a trial's placement group and processes for the next trial with the same bundles (Tune's
        ``reuse_actors``): its coordinator, learner and oracle processes are reused, each role rebuilt from the new
        trial's spec. Only hosts of trials that finished cleanly are kept; a failed, pruned or timed-out trial's
        host is torn down. ``flora sweep run`` turns it on (``--no-warm-hosts`` off); this constructor's default
        stays False, so a library caller gets a fresh host per trial (full teardown after each, as the tests and
        ``bench/orchestration.py`` that measure fresh hosts expect) unless it asks. The trial a host runs now is
        named by its coordinator's running task (``<tag>/run``; module docstring), which the cluster drill uses
        to cover node loss under a reused host.
    """

    def __init__(self, max_concurrency: int = 1, address: str | None = None, *, pg_timeout_s: float = 600.0,
                 start_timeout_s: float = 120.0, call_timeout_s: float = 3600.0,
                 trial_timeout_s: float | None = None, tick_s: float = 0.25, init_kwargs: dict | None = None,
                 reuse_hosts: bool = False):
        if max_concurrency < 1:
            raise ValueError(f"max_concurrency must be >= 1, got {max_concurrency}")
        self.max_concurrency = int(max_concurrency)
        self.address = address
        self.pg_timeout_s, self.trial_timeout_s, self.tick_s = pg_timeout_s, trial_timeout_s, tick_s
        self.timeouts = {"start_s": float(start_timeout_s), "call_s": float(call_timeout_s), "report_s": 60.0}
        self.init_kwargs = dict(init_kwargs or {})
        self._owns_ray = False
        self._hub: Any = None
        self._trials: dict[str, _Trial] = {}
        self._done: list[TrialOutcome] = []
        self.reuse_hosts = bool(reuse_hosts)
        self._idle: list[_Host] = []

    # ------------------------------------------------------------------------------ Executor API
    def submit(self, request: TrialRequest, on_progress: ProgressFn | None = None) -> None:
        """Reserve the trial's placement group; the coordinator starts from ``poll`` once it is ready.

        A config that does not validate fails the trial at once (outcome on the next ``poll``),
        without touching Ray. Raises RuntimeError when no slot is free (a controller bug).
        """
        if self.free_slots() <= 0:
            raise RuntimeError(f"RayExecutor: no free slot ({len(self._trials)} trials in flight, "
                               f"max_concurrency={self.max_concurrency}); check free_slots() first")
        t0 = time.perf_counter()
        try:
            from flora.config import trial_config

            cfg = trial_config(request.config)
            check_devices(cfg)
            res = cfg.resources
        except Exception as exc:  # noqa: BLE001 - a bad config is that trial's failure, not the sweep's
            self._done.append(TrialOutcome(request.key, False, error=describe_error(exc)))
            return
        self._ensure_ray()
        tag = f"flora-{''.join(c if c.isalnum() else '-' for c in request.key)[:40]}-{uuid.uuid4().hex[:6]}"
        bundles = trial_bundles(res)
        env = self._trial_env(cfg)
        host = self._warm_host(bundles)
        if host is not None:
            trial = _Trial(request, on_progress, tag, host.pg, bundles, role_resources(res), t0, coord=host.coord,
                           trials_on_host=host.trials, env=env)
            self._trials[tag] = trial
            # named after the trial it runs (a reused host's actors keep the names of its first trial)
            trial.run_ref = host.coord.run_next.options(name=f"{tag}/run").remote(
                tag, request.config, tag, env, time.time())
            trial.t_start = time.perf_counter()
            trial.extra.update(pg_wait_s=0.0, reused_host=1.0)
            return
        _warn_if_too_big(bundles)
        pg = placement_group(bundles, strategy="PACK", name=tag)
        self._trials[tag] = _Trial(request, on_progress, tag, pg, bundles, role_resources(res), t0, env=env)

    def free_slots(self) -> int:
        if any(t.coord is None for t in self._trials.values()):
            return 0  # a trial still waits for bundles: the cluster is full
        return max(0, self.max_concurrency - len(self._trials))

    def poll(self, timeout: float) -> list[TrialOutcome]:
        """Outcomes finished since the last call; waits up to ``timeout`` s for the first one.

        Also returns early (possibly with no outcome) as soon as a waiting trial got its bundles
        and ``free_slots()`` went up, so a controller filling its slots is not held back a whole
        ``timeout`` per trial.
        """
        deadline = time.perf_counter() + max(0.0, float(timeout))
        slots = self.free_slots()
        while True:
            out = self._step()
            remaining = deadline - time.perf_counter()
            if out or remaining <= 0 or not self._trials or self.free_slots() > slots:
                return out
            # A placement group is polled with ``pg.wait(0)`` (a GCS query; ``pg.ready()`` would need a
            # worker process just to say so), so a pending one is re-checked often.
            pending = any(t.coord is None for t in self._trials.values())
            wait_s = min(remaining, PG_TICK_S if pending else self.tick_s)
            refs = [t.run_ref for t in self._trials.values() if t.run_ref is not None]
            if refs:
                ray.wait(refs, num_returns=1, timeout=wait_s)
            else:
                time.sleep(wait_s)

    def shutdown(self) -> None:
        """Stop every trial, release its placement group (and every warm host's), and stop Ray if this executor
        started it."""
        for trial in list(self._trials.values()):
            self._release(trial)
        self._trials.clear()
        self._drop_idle()
        if self._hub is not None:
            _quietly(ray.kill, self._hub)
            self._hub = None
        if self._owns_ray and ray.is_initialized():
            ray.shutdown()
        self._owns_ray = False

    def __enter__(self) -> "RayExecutor":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.shutdown()

    # ------------------------------------------------------------------------------ internals
    def _ensure_ray(self) -> None:
        if not ray.is_initialized():
            address = self.address if self.address is not None else os.environ.get("RAY_ADDRESS")
            kwargs = dict(self.init_kwargs)
            if not address:
                kwargs.setdefault("include_dashboard", False)  # embedded: the dashboard only adds start-up time
            ray.init(address=address or None, **kwargs)
            self._owns_ray = True
        if self._hub is None:
            # A 0-CPU actor lands on any node; the hub must live as long as this driver, so pin it to the
            # driver's own node (found by the cluster drill: a hub on a killed worker failed every later trial).
            here = ray.get_runtime_context().get_node_id()
            self._hub = ProgressHubActor.options(
                scheduling_strategy=NodeAffinitySchedulingStrategy(here, soft=False)).remote()

    def _step(self) -> list[TrialOutcome]:
        out, self._done = self._done, []
        now = time.perf_counter()
        for trial in list(self._trials.values()):
            if trial.coord is None:
                if trial.pg.wait(0):
                    self._start(trial)
                elif now - trial.t_submit > self.pg_timeout_s:
                    trial.error = (f"placement group not ready after {self.pg_timeout_s:g} s: the trial needs bundles "
                                   f"{trial.bundles}; the cluster has {ray.available_resources()} free")
        running = [t.run_ref for t in self._trials.values() if t.run_ref is not None]
        finished = set(ray.wait(running, num_returns=len(running), timeout=0)[0]) if running else set()
        self._pump_progress()  # before outcomes: a trial's reports are delivered before its result
        for trial in list(self._trials.values()):
            if trial.run_ref is not None and trial.run_ref in finished:
                out.append(self._finish(trial))
            elif trial.pruned or trial.error:
                out.append(self._finish(trial))
            elif (self.trial_timeout_s is not None and trial.coord is not None
                  and now - trial.t_start > self.trial_timeout_s):
                trial.error = f"trial did not finish within trial_timeout_s={self.trial_timeout_s:g} s"
                out.append(self._finish(trial))
        return out

    def _start(self, trial: _Trial) -> None:
        trial.extra["pg_wait_s"] = time.perf_counter() - trial.t_submit
        env = trial.env
        # The learner's process start and `import torch` (the biggest fixed cost; docs/reference-notes.md, 'Ray')
        # overlap the coordinator's start; it stays on its own bundle and gets its spec later.
        warm: Any = RoleActor.options(  # an actor handle: ray's stubs do not type .method.remote()
            scheduling_strategy=PlacementGroupSchedulingStrategy(trial.pg, placement_group_bundle_index=LEARNER),
            name=f"{trial.tag}/learner.warm", **trial.role_opts[LEARNER]).remote("learner")
        warm.warm.remote()
        trial.coord = TrialCoordinatorActor.options(
            scheduling_strategy=PlacementGroupSchedulingStrategy(trial.pg, placement_group_bundle_index=COORDINATOR),
            name=f"{trial.tag}/coordinator", **trial.role_opts[COORDINATOR],
        ).remote(trial.tag, trial.request.config, trial.pg, self._hub, trial.tag, env, self.timeouts, time.time(),
                 warm)
        trial.run_ref = trial.coord.run.options(name=f"{trial.tag}/run").remote()
        trial.t_start = time.perf_counter()

    def _pump_progress(self) -> None:
        if self._hub is None:
            return
        trial: _Trial | None
        try:
            items = ray.get(self._hub.drain.remote(), timeout=self.timeouts["report_s"])
        except RayError as exc:
            for trial in self._trials.values():
                trial.error = trial.error or str(unwrap(exc, "progress hub"))
            _quietly(ray.kill, self._hub)
            self._hub = None  # the next submit starts a fresh hub; the trials above are retried by the controller
            return
        for tag, step, metrics in items:
            trial = self._trials.get(tag)
            if trial is None or trial.on_progress is None or trial.pruned or trial.error:
                continue
            try:
                if trial.on_progress(trial.request.key, step, metrics):
                    trial.pruned = True
            except Exception as exc:  # noqa: BLE001 - as inline: a failing callback fails its trial
                trial.error = describe_error(exc)

    def _finish(self, trial: _Trial) -> TrialOutcome:
        key, wall = trial.request.key, time.perf_counter() - trial.t_submit
        outcome: TrialOutcome
        if trial.pruned:
            outcome = TrialOutcome(key, False, pruned=True, wall_s=wall)
        elif trial.error:
            outcome = TrialOutcome(key, False, error=trial.error, wall_s=wall)
        else:
            try:
                reply = ray.get(trial.run_ref, timeout=self.timeouts["report_s"])
            except RayError as exc:
                reply = {"ok": False, "error": str(unwrap(exc, "trial coordinator"))}
            if reply["ok"]:
                result = reply["result"]
                result.setdefault("orchestration", {}).update(trial.extra)
                outcome = TrialOutcome(key, True, result, wall_s=wall)
            else:
                outcome = TrialOutcome(key, False, error=reply["error"], wall_s=wall)
        self._release(trial, reusable=outcome.ok)
        self._trials.pop(trial.tag, None)
        return outcome

    def _release(self, trial: _Trial, reusable: bool = False) -> None:
        if reusable and self.reuse_hosts and trial.coord is not None:
            self._idle.append(_Host(trial.pg, trial.coord, trial.bundles, trial.trials_on_host + 1))
            return
        _teardown(trial.coord, trial.pg)

    # ------------------------------------------------------------------------------ warm hosts
    def _trial_env(self, cfg: TrialConfig) -> dict[str, str]:
        from flora import cache

        env = {k: v for k, v in os.environ.items() if k.startswith("FLORA_")}
        env["FLORA_CACHE"] = str(cache.cache_root())  # resolved here: the driver's cwd decides the default
        # likewise a human trial's label queue; always set ('' when scripted), so a warm host's last one never lingers
        env[QUEUE_ENV] = driver_label_queue(cfg)
        return env

    def _warm_host(self, bundles: list[dict[str, float]]) -> _Host | None:
        """A parked host with exactly these bundles that still answers (its node may have died meanwhile); hosts
        of other shapes are torn down, so a new placement group never waits behind idle ones."""
        for host in self._idle:
            if host.bundles != bundles:
                _teardown(host.coord, host.pg)
        self._idle = [h for h in self._idle if h.bundles == bundles]
        while self._idle:
            host = self._idle.pop()
            try:
                ray.get(host.coord.ready.remote(), timeout=self.timeouts["report_s"])
                return host
            except RayError:
                _teardown(host.coord, host.pg)
        return None

    def _drop_idle(self) -> None:
        for host in self._idle:
            _teardown(host.coord, host.pg)
        self._idle = []


def _teardown(coord: Any, pg: Any) -> None:
    """Kill a trial host's coordinator (its role actors share its fate) and remove its placement group."""
    if coord is not None:
        _quietly(ray.kill, coord, no_restart=True)
    _quietly(remove_placement_group, pg)


def _warn_if_too_big(bundles: list[dict[str, float]]) -> None:
    """A PG larger than the whole cluster waits until ``pg_timeout_s`` (an autoscaler may still add
    nodes, so this is a warning, not an error)."""
    total = ray.cluster_resources()
    for name in ("CPU", "GPU"):
        need = sum(b.get(name, 0.0) for b in bundles)
        if need > total.get(name, 0.0) + 1e-9:
            log.warning("trial needs %.2f %s in one placement group but the cluster has %.2f; it will wait "
                        "for more nodes (or fail after pg_timeout_s). Lower cfg.resources.* to fit.",
                        need, name, total.get(name, 0.0))


def _quietly(fn: Any, *args: Any, **kwargs: Any) -> None:
    """Best-effort cleanup: the object may already be gone (a dead actor, a removed group)."""
    try:
        fn(*args, **kwargs)
    except Exception:  # noqa: BLE001
        pass
