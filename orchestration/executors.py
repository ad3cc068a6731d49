"""Executors run trials: in this process (InlineExecutor) or on Ray (orchestration.ray_executor).

The sweep controller is the only caller. Contract:

* ``submit(request, on_progress)`` starts a trial; ``free_slots()`` says how many more may start now.
* ``poll(timeout)`` returns the trials that finished since the last call (possibly none), waiting at
  most ``timeout`` seconds for the first one.
* ``on_progress(key, step, metrics)`` is called (in the controller's thread, from ``poll``) with the
  intermediate metrics a trial reports, so the controller can log them and decide pruning;
  returning True asks the executor to stop that trial (it then finishes with ``pruned=True``).
* A trial that raises finishes with ``ok=False`` and ``error`` = the trial's own message (no wall of
  framework traceback); it never hangs the executor.
* How far a trial's long builds are (bank, ψ0, an agent's env steps: :mod:`flora.progress`) travels on the same
  channel as reserved ``work/<stage>/done|total`` entries (:func:`work_reporter`); a listener separates them with
  :func:`split_work` before logging anything, so they never become metrics.
"""

from __future__ import annotations

import time
import traceback
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol

from flora.errors import FloraError

ProgressFn = Callable[[str, int, dict], bool | None]

WORK_PREFIX = "work/"
# A Ray trial's report is one synchronous remote call; a bar redrawn twice a second is as useful as one per step.
WORK_EVERY_S = 0.5


def work_reporter(sink: Any, every_s: float = WORK_EVERY_S) -> Callable[[str, int, int], None]:
    """A :data:`flora.progress.WorkFn` that sends ``work/<stage>/done`` and ``/total`` through ``sink.log``: the
    first and last report of a stage always, others at most one per ``every_s`` seconds."""
    last: dict[str, float] = {}

    def report(stage: str, done: int, total: int) -> None:
        now = time.monotonic()
        if 0 < done < total and now - last.get(stage, -every_s) < every_s:
            return
        last[stage] = now
        sink.log({f"{WORK_PREFIX}{stage}/done": float(done), f"{WORK_PREFIX}{stage}/total": float(total)}, int(done))

    return report


def split_work(metrics: dict) -> tuple[dict[str, tuple[int, int]], dict]:
    """(stage -> (done, total), the real metrics) of one report."""
    work: dict[str, list[int]] = {}
    rest = {}
    for k, v in metrics.items():
        if k.startswith(WORK_PREFIX) and k.endswith(("/done", "/total")):
            stage, _, part = k[len(WORK_PREFIX):].rpartition("/")
            work.setdefault(stage, [0, 0])[part == "total"] = int(v)
        else:
            rest[k] = v
    return {stage: (d, t) for stage, (d, t) in work.items()}, rest


@dataclass(frozen=True)
class TrialRequest:
    """``key`` identifies the trial to the caller (e.g. "12/seed0"); ``config`` is a nested TrialConfig dict."""

    key: str
    config: dict


@dataclass(frozen=True)
class TrialOutcome:
    key: str
    ok: bool
    result: dict = field(default_factory=dict)  # the trial's full result (flora.trial.TrialCoordinator.run)
    error: str = ""
    pruned: bool = False
    wall_s: float = 0.0


class Executor(Protocol):
    def submit(self, request: TrialRequest, on_progress: ProgressFn | None = None) -> None: ...

    def free_slots(self) -> int: ...

    def poll(self, timeout: float) -> list[TrialOutcome]: ...

    def shutdown(self) -> None: ...


class TrialPruned(Exception):
    """Raised inside a trial when its progress callback asked to stop it."""


class _CallbackSink:
    """A MetricSink that forwards to an on_progress callback and stops the trial when asked."""

    def __init__(self, key: str, on_progress: ProgressFn | None):
        self.key, self.on_progress = key, on_progress

    def log(self, metrics, step: int) -> None:
        if self.on_progress is not None and self.on_progress(self.key, int(step), dict(metrics)):
            raise TrialPruned(self.key)

    def close(self) -> None:
        return None


def run_trial_inline(config: dict, sink=None) -> dict[str, Any]:
    """Build the TrialConfig and run the offline trial with plain objects in this process."""
    from flora.config import trial_config
    from flora.trial import run_trial

    return run_trial(trial_config(config), sink=sink, progress=work_reporter(sink) if sink is not None else False)


def describe_error(exc: BaseException) -> str:
    """The trial's own message: user errors as-is, other errors with their last frames."""
    if isinstance(exc, FloraError):
        return str(exc)
    tb = traceback.format_exception(type(exc), exc, exc.__traceback__, limit=-3)
    return "".join(tb).strip()


class InlineExecutor:
    """Runs each trial synchronously inside ``submit``: one slot, no Ray, the test mode."""

    def __init__(self, run: Callable[[dict, Any], dict] = run_trial_inline):
        self._run = run
        self._done: deque[TrialOutcome] = deque()

    def submit(self, request: TrialRequest, on_progress: ProgressFn | None = None) -> None:
        t0 = time.perf_counter()
        try:
            result = self._run(request.config, _CallbackSink(request.key, on_progress))
            self._done.append(TrialOutcome(request.key, True, result, wall_s=time.perf_counter() - t0))
        except TrialPruned:
            self._done.append(TrialOutcome(request.key, False, pruned=True, wall_s=time.perf_counter() - t0))
        except Exception as exc:  # noqa: BLE001 - a failed trial must not take the sweep down
            self._done.append(TrialOutcome(request.key, False, error=describe_error(exc),
                                           wall_s=time.perf_counter() - t0))

    def free_slots(self) -> int:
        return 1

    def poll(self, timeout: float) -> list[TrialOutcome]:
        out = list(self._done)
        self._done.clear()
        return out

    def shutdown(self) -> None:
        return None
