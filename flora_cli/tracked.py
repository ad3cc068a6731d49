"""The MLflow run of a single command: ``flora adapt`` and ``flora train`` log one run when given a tracking URI
(``--tracking-uri`` or ``$MLFLOW_TRACKING_URI``), with the params, metrics and artifacts a sweep trial logs."""

from __future__ import annotations

import argparse
from typing import Any

from flora.errors import ConfigError
from flora.signals import interrupts_raise


def add_tracking_args(parser: Any, kind: str) -> None:
    """``--tracking-uri`` and ``--experiment`` of ``flora adapt`` / ``flora train``."""
    from orchestration.store_layout import TRACKING_ENV

    parser.add_argument("--tracking-uri", dest="tracking_uri", metavar="URI",
                        help=f"log this run to MLflow here: one run with the params the trial reads, its metrics and "
                             f"the adapted reward as artifact reward/seed<N> (default ${TRACKING_ENV} when it is set; "
                             f"else nothing is logged)")
    parser.add_argument("--experiment", metavar="NAME",
                        help=f"the MLflow experiment of that run (default flora/<env>/{kind})")


def _interrupted(exc: BaseException) -> bool:
    """Whether ``exc`` was caused by an interrupt: a signal handler's KeyboardInterrupt raised while a C extension
    initialises comes out as ``ImportError: initialization failed`` with the interrupt as its context."""
    seen: set[int] = set()
    e: BaseException | None = exc
    while e is not None and id(e) not in seen:
        if isinstance(e, KeyboardInterrupt):
            return True
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return False


class TrackedRun:
    """The one MLflow run of a ``flora adapt`` / ``flora train`` command, in three steps so that bad input costs
    nothing: :meth:`resolve` checks the URI and creates nothing; :meth:`start` (after every other input check)
    creates the run with its tags and params; ``with run.active():`` around the trial ends it FINISHED only
    after :meth:`finish` logged everything, else FAILED (an error) or KILLED (Ctrl-C, SIGTERM), so a run that
    died never looks complete. Mirrors what a sweep logs for a trial (orchestration.tracking's layout):
    per-round metrics at their step, ``final/*``, ``psi0/*``, ``adapter/*``, ``dial/*``, the record as
    ``results/seed<N>.json`` and the adapted reward as ``reward/seed<N>``."""

    def __init__(self, uri: str, source: str, experiment: str | None, cfg: Any, kind: str):
        self.uri, self.source, self.experiment, self.cfg, self.kind = uri, source, experiment, cfg, kind
        self.tracker: Any = None
        self.run_id: str | None = None
        self.sink: Any = None
        self.finished = False

    @classmethod
    def resolve(cls, args: argparse.Namespace, cfg: Any, kind: str) -> "TrackedRun | None":
        """None when neither ``--tracking-uri`` nor ``$MLFLOW_TRACKING_URI`` names a store (no logging)."""
        import os

        from flora.errors import FloraError
        from orchestration.store_layout import TRACKING_ENV
        from sweeps.preflight import check_tracking
        from sweeps.resume import absolute_sqlite

        uri, source = args.tracking_uri, "--tracking-uri"
        if not uri:
            uri, source = os.environ.get(TRACKING_ENV), f"${TRACKING_ENV}"
        if not uri:
            if args.experiment:
                raise ConfigError("--experiment", f"names where to log, but nothing is logged without --tracking-uri "
                                                  f"or ${TRACKING_ENV}")
            return None
        uri = absolute_sqlite(uri)  # the printed runs:/ hint must work from any directory
        try:
            check_tracking(uri)  # one probe, no retries, nothing created
        except FloraError as exc:
            raise ConfigError(source, str(exc)) from None
        return cls(uri, source, args.experiment, cfg, kind)

    def start(self) -> None:
        from orchestration import store_layout as layout
        from orchestration.tracking import Tracker, command_experiment, config_tags, run_label, trial_params

        cfg = self.cfg
        try:
            self.tracker = Tracker(self.uri)
            exp = self.tracker.experiment_id(self.experiment or command_experiment(cfg, self.kind))
            tags = {layout.KIND: self.kind, **config_tags(cfg, [cfg.seed])}
            self.run_id = self.tracker.start_run(exp, f"{self.kind}-{run_label(cfg)}-seed{cfg.seed}", tags,
                                                 trial_params([cfg]))
        except ModuleNotFoundError:
            raise  # a missing extra is main's one-line message, not a bad URI
        except Exception as exc:  # noqa: BLE001 - MLflow raises many kinds for a store it cannot use
            from sweeps.preflight import _first_line, _hide

            raise ConfigError(self.source, f"MLflow tracking URI {_hide(self.uri)}: cannot open a run there "
                                           f"({_first_line(exc)})") from None
        self.sink = _RoundSink(self.tracker.sink(self.run_id))

    def active(self):
        """Context manager: the run's terminal status follows how the block ends."""
        from contextlib import contextmanager

        @contextmanager
        def scope():
            with interrupts_raise():  # `kill` ends the run KILLED too, and no interrupt is swallowed on the way
                try:
                    yield self
                    if not self.finished:  # a path that returned without logging its results must not look complete
                        self._abort("FAILED", "the command ended before its results were logged")
                except KeyboardInterrupt:
                    self._abort("KILLED", "interrupted")
                    raise
                except BaseException as exc:
                    if _interrupted(exc):  # Ctrl-C or SIGTERM inside an extension's import: an ImportError around it
                        self._abort("KILLED", "interrupted")
                        raise KeyboardInterrupt("interrupted") from exc
                    self._abort("FAILED", f"{type(exc).__name__}: {exc}")
                    raise
                finally:
                    if self.tracker is not None:
                        self.tracker.close()

        return scope()

    def finish(self, result: dict[str, Any]) -> None:
        """Log the result as a sweep logs a trial's, wait until every write arrived, then end the run FINISHED."""
        from flora.trial import split_reward_state
        from orchestration import store_layout as layout
        from sweeps.report import aggregate, dial_series

        record, reward = split_reward_state(result)
        seed = self.cfg.seed
        _, finals = aggregate([record], [])
        self.sink.inner.log(finals, int(finals.get("final/labels_used", 0)))
        for at, metrics in sorted(dial_series([record]).items()):
            self.sink.inner.log(metrics, at)
        self.tracker.log_dict(self.run_id, record, f"results/seed{seed}.json", background=True)
        if reward is not None:
            self.tracker.log_reward(self.run_id, result, self.reward_path)
        from flora.envs.video import POLICY_STATE
        from flora.rewards.style_adapters import STYLE_ADAPTERS

        if result.get(POLICY_STATE) is not None:
            self.tracker.log_policy(self.run_id, result, f"policy/seed{seed}")
        if result.get(STYLE_ADAPTERS):
            self.tracker.log_style_adapters(self.run_id, result, f"adapters/seed{seed}")
        self.tracker.drain(strict=True)
        self.tracker.end(self.run_id, "FINISHED", {layout.STATE: "COMPLETE"}, sink=self.sink.inner)
        self.finished = True

    @property
    def reward_path(self) -> str:
        return f"reward/seed{self.cfg.seed}"

    def _abort(self, status: str, error: str) -> None:
        """End the run ``status``, best effort: the error that got us here is the one the user must see."""
        import sys

        from orchestration import store_layout as layout

        if self.tracker is None or self.run_id is None or self.finished:
            return
        try:
            self.tracker.drain()
            self.tracker.end(self.run_id, status, {layout.STATE: "FAIL" if status == "FAILED" else "KILLED",
                                                   layout.ERROR: error[:4000]}, sink=self.sink.inner)
        except Exception as exc:  # noqa: BLE001
            print(f"flora: warning: could not mark MLflow run {self.run_id} {status}: {exc}", file=sys.stderr)

    def report(self) -> None:
        """Where the run went, and how to load its reward back."""
        import os

        from orchestration.store_layout import TRACKING_ENV

        print(f"  mlflow run               {self.run_id} ({self.uri})")
        env = "" if os.environ.get(TRACKING_ENV) == self.uri else f"{TRACKING_ENV}={self.uri} "
        print(f"  adapted reward           runs:/{self.run_id}/{self.reward_path}  "
              f"(e.g. {env}flora reward score --psi0 runs:/{self.run_id}/{self.reward_path} ...)")


class _RoundSink:
    """A trial's per-round metrics into the run's MLflowSink. The trial's own ``final/*`` record is dropped:
    as in a sweep, the finals come from the result (sweeps.report.aggregate), logged once."""

    def __init__(self, inner: Any):
        self.inner = inner

    def log(self, metrics: Any, step: int) -> None:
        rounds = {k: v for k, v in metrics.items() if not k.startswith("final/")}
        if rounds:
            self.inner.log(rounds, step)

    def close(self) -> None:
        pass  # what is still buffered goes out with the run's end (Tracker.end)


