"""One trial on a chosen executor: the backend of ``flora adapt --executor inline|ray``.

``run_trial(config, executor)`` returns the trial's result dict (``flora.trial.TrialCoordinator.run``):

* ``inline`` - ``flora.trial.run_offline_trial`` in this process, no Ray imported. Errors propagate
  unchanged, so the CLI maps a :class:`flora.errors.FloraError` to exit code 2 as usual.
* ``ray`` - one :class:`orchestration.ray_executor.RayExecutor` trial. Ray is attached or started as
  that executor does: ``$RAY_ADDRESS`` (or ``address=``) points the same command at a cluster,
  otherwise a local Ray runs for the duration of the call. The config is validated here first, so a
  bad config fails with the same ``ConfigError`` as inline, before any Ray start-up. A trial that
  fails on Ray raises :class:`TrialFailed` carrying the trial's own reason.

``progress(step, metrics)``, if given, receives every intermediate report (both executors); with ``bars`` the
trial's long builds (bank, ψ0) draw tqdm bars on stderr, from the Ray trial's work reports on that path.
"""

from __future__ import annotations

from typing import Any, Callable, Mapping

from flora.errors import ConfigError, FloraError

EXECUTORS = ("inline", "ray")


class TrialFailed(FloraError):
    """A trial run on Ray failed; ``str()`` is its reason (the trial's own message when it has one)."""

    exit_code = 1  # not the user's input necessarily: a crashed actor, an unplaceable trial


class _ProgressSink:
    """MetricSink that forwards to a ``progress(step, metrics)`` callback (inline executor)."""

    def __init__(self, progress: Callable[[int, dict], Any]):
        self.progress = progress

    def log(self, metrics: Mapping[str, float], step: int) -> None:
        self.progress(int(step), dict(metrics))

    def close(self) -> None:
        return None


def run_trial(config: Mapping[str, Any], executor: str = "inline", *,
              progress: Callable[[int, dict], Any] | None = None, address: str | None = None,
              poll_s: float = 1.0, bars: bool = True, **executor_kwargs: Any) -> dict[str, Any]:
    """Run one offline trial of ``config`` (a nested TrialConfig dict) on ``executor``.

    Args:
      config: the trial config, as ``flora.config.trial_config`` accepts it.
      executor: ``inline`` or ``ray``.
      progress: optional ``progress(step, metrics)`` callback for intermediate metrics.
      address: Ray address for ``ray`` (default ``$RAY_ADDRESS``, else a local Ray).
      poll_s: how often the ``ray`` path wakes up to deliver progress.
      bars: tqdm bars on stderr for the trial's bank collection and ψ0 pretraining.
      executor_kwargs: passed to ``RayExecutor`` (``pg_timeout_s``, ``call_timeout_s``, ...).

    Returns:
      The trial result (``metrics``, ``psi0``, ``rounds``, ...). On Ray it also holds
      ``orchestration``: start-up and remote-call times of the run.

    Raises:
      ConfigError: the config is invalid, or ``executor`` is unknown.
      TrialFailed: the Ray trial failed (its reason is the message).
      FloraError / other: inline, whatever the trial raised.
    """
    from flora.config import trial_config

    if executor not in EXECUTORS:
        raise ConfigError("executor", f"unknown executor {executor!r}; choose from {list(EXECUTORS)}")
    cfg = trial_config(dict(config))  # user errors first, the same way on both executors
    if executor == "inline":
        from flora.trial import run_trial as run_local

        return run_local(cfg, sink=_ProgressSink(progress) if progress else None, progress=bars)

    from orchestration.executors import TrialRequest, split_work
    from orchestration.ray_executor import RayExecutor
    from flora.progress import Meter

    meters: dict[str, Meter] = {}

    def on_progress(_key: str, step: int, metrics: dict) -> bool:
        work, metrics = split_work(metrics)
        for stage, (done, total) in work.items() if bars else ():
            meter = meters.setdefault(stage, Meter(True, stage, total))
            meter.update(done - meter.done)
            if done >= total:
                meter.close()
        if progress is not None and metrics:
            progress(step, metrics)
        return False

    ex = RayExecutor(1, address=address, **executor_kwargs)
    try:
        ex.submit(TrialRequest("adapt", dict(config)), on_progress)
        while True:
            for outcome in ex.poll(poll_s):
                if not outcome.ok:
                    raise TrialFailed(outcome.error or "the trial was stopped")
                return outcome.result
    finally:
        for meter in meters.values():
            meter.close(complete=False)
        ex.shutdown()
