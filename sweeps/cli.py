"""``flora sweep run|status|pareto`` (docs/reference-notes.md, 'Sweep YAML and CLI').

``flora_cli/main.py`` calls :func:`add_sweep_parser` on its subparsers; every handler returns an exit code
(0 ok, 1 the sweep stopped on failures, 2 bad input: spec, storage or study name; 3 the sweep ended
without covering its grid: points whose retries are used up, named in the summary; 130 interrupted).
optuna, mlflow and ray are imported inside handlers only, so ``flora --help`` stays fast.

``sweep run`` validates the whole spec, then probes both stores (sweeps.preflight), before touching any
storage: a bad spec or store exits 2 with a message naming the key or URL, and creates no Optuna study or
trial and no MLflow run. Rerunning the same command resumes (sweeps.resume). ``python -m sweeps.cli sweep
run SPEC`` works without flora_cli.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Sequence

from flora.errors import FloraError
from flora.signals import interrupts_raise
from orchestration.store_layout import STORAGE_ENV, TRACKING_ENV

if TYPE_CHECKING:
    from sweeps.report import SweepResult


def add_sweep_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``sweep run``, ``sweep status`` and ``sweep pareto`` on an argparse subparsers object."""
    sweep = subparsers.add_parser("sweep", help="Optuna sweeps over trial configs, tracked in MLflow")
    sub = sweep.add_subparsers(dest="sweep_command", required=True)

    run = sub.add_parser("run", help="create or resume a sweep from a YAML spec (idempotent)",
                         epilog="exit status: 0 done, 1 stopped on failures, 2 bad input, 3 ended with grid points "
                                "missing (their retries used up), 130 interrupted")
    run.add_argument("spec", help="sweep YAML (see sweeps/quickstart.yaml)")
    run.add_argument("--executor", choices=("ray", "inline"), default="ray",
                     help="where trials run: ray (default; a local Ray starts unless RAY_ADDRESS names a cluster) or "
                          "inline (one at a time in this process, without Ray)")
    run.add_argument("--inline", dest="executor", action="store_const", const="inline",
                     help="the same as --executor inline")
    run.add_argument("--no-warm-hosts", dest="warm_hosts", action="store_false",
                     help="Ray: give every trial a fresh placement group and fresh processes. By default (warm "
                          "hosts) a trial runs on the processes of a finished trial with the same resources (no "
                          "placement group to reserve, no process to start); roles are rebuilt per trial")
    run.add_argument("--warm-hosts", dest="warm_hosts", action="store_true", default=True,
                     help="accepted for old command lines and does nothing: warm hosts are the default")
    run.add_argument("--max-concurrency", type=int, default=None, metavar="N", help="trial runs in flight (Ray)")
    run.add_argument("--storage", default=None, metavar="URL",
                     help=f"Optuna storage (overrides ${STORAGE_ENV} and the spec; default sqlite:///.flora/optuna.db)")
    run.add_argument("--tracking-uri", default=None, metavar="URL",
                     help=f"MLflow tracking URI (overrides ${TRACKING_ENV} and the spec; default sqlite:///mlflow.db)")
    run.add_argument("--force", action="store_true", help="continue a study whose spec changed")
    run.add_argument("--smoke", action="store_true", help="2 tiny trials, study <name>-smoke (a quick check)")
    run.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                     help="override a TrialConfig field of the spec's base (e.g. psi0.path=DIR)")
    run.set_defaults(func=cmd_sweep_run)

    status = sub.add_parser("status", help="trial counts and best trials of a sweep")
    status.add_argument("name", help="sweep (study) name, or its spec file")
    status.add_argument("--storage", default=None, metavar="URL", help=f"Optuna storage (default ${STORAGE_ENV})")
    status.set_defaults(func=cmd_sweep_status)

    pareto = sub.add_parser("pareto", help="the Pareto set (or best trials) of a sweep")
    pareto.add_argument("name", help="sweep (study) name, or its spec file")
    pareto.add_argument("--csv", action="store_true", help="print CSV instead of a table")
    pareto.add_argument("--storage", default=None, metavar="URL", help=f"Optuna storage (default ${STORAGE_ENV})")
    pareto.set_defaults(func=cmd_sweep_pareto)
    return sweep


def _error(exc: BaseException) -> int:
    print(f"flora: error: {exc}", file=sys.stderr)
    return getattr(exc, "exit_code", 2)


def _executor(args, max_concurrency: int):
    from orchestration.executors import InlineExecutor

    make = getattr(args, "make_executor", None)
    if make is not None:
        return make(max_concurrency)
    if args.executor == "inline":
        return InlineExecutor()
    try:
        from orchestration.ray_executor import RayExecutor
    except ImportError as exc:
        print(f"flora: warning: the Ray executor is not available ({exc}); running trials inline", file=sys.stderr)
        return InlineExecutor()
    return RayExecutor(max_concurrency, reuse_hosts=bool(getattr(args, "warm_hosts", True)))


def _default_label_queue(storage: str) -> Callable[[], None]:
    """Human-oracle trials whose ``oracle.queue`` is '' queue their pairs in the sweep's Optuna database when that is
    Postgres (its tables are prefixed ``flora_label_``, so they sit beside Optuna's), so that annotators elsewhere
    on the cluster reach the same queue. Through the environment, not the config: the URL may carry a password,
    which must not become an MLflow param, and the config names the study. An explicit $FLORA_LABEL_QUEUE wins.
    Returns what puts the environment back (the command may run inside a longer-lived process)."""
    from flora.preferences.label_queue import QUEUE_ENV, is_postgres

    if not is_postgres(storage) or os.environ.get(QUEUE_ENV):
        return lambda: None
    os.environ[QUEUE_ENV] = storage

    def restore() -> None:
        os.environ.pop(QUEUE_ENV, None)

    return restore


def cmd_sweep_run(args: argparse.Namespace) -> int:
    """Validate, then create-or-resume and run the sweep; print the best trials and dashboard commands."""
    from sweeps.preflight import check_stores
    from sweeps.resume import DEFAULT_STORAGE, DEFAULT_TRACKING_URI, resolve_url
    from sweeps.smoke import smoke
    from sweeps.spec import load_spec

    try:  # everything up to here touches no storage, so a bad spec writes nothing
        from flora.config import parse_sets

        sweep = load_spec(args.spec, parse_sets(args.set))
        if args.smoke:
            sweep = smoke(sweep)
        if args.max_concurrency is not None and args.max_concurrency < 1:
            raise FloraError(f"--max-concurrency: must be >= 1, got {args.max_concurrency}")
        storage = resolve_url(args.storage, STORAGE_ENV, sweep.storage, DEFAULT_STORAGE)
        tracking = resolve_url(args.tracking_uri, TRACKING_ENV, sweep.tracking_uri, DEFAULT_TRACKING_URI)
        # the controller creates the study before it contacts MLflow: probe both stores first (seconds, no retries)
        check_stores(storage, tracking)
    except FloraError as exc:
        return _error(exc)

    from sweeps.controller import SweepAborted, SweepController
    from sweeps.report import format_summary

    concurrency = 1 if args.executor == "inline" else (args.max_concurrency or sweep.max_concurrency)
    restore_queue = _default_label_queue(storage)
    # SIGTERM -> the same clean stop as Ctrl-C, and an interrupt that lands in a callback is not swallowed
    with interrupts_raise():
        executor = controller = None
        result: SweepResult | None
        try:
            executor = _executor(args, concurrency)
            controller = SweepController(sweep, storage, tracking, executor, force=args.force)
            result = controller.run()
            code = 3 if result.missing else 0  # never 0 for a sweep short of its grid (SweepResult.missing)
        except SweepAborted as exc:
            result, code = getattr(controller, "result", None), _error(exc)
        except FloraError as exc:
            return _error(exc)
        except KeyboardInterrupt:
            print("flora: interrupted; rerun the same command to resume the sweep", file=sys.stderr)
            return 130
        finally:
            restore_queue()
            if executor is not None:
                executor.shutdown()
    if result is not None:
        print(format_summary(result, sweep.directions, sweep.metric_names))
    return code


def load_study(name: str, storage_arg: str | None):
    """The study ``name`` (or that of the spec file ``name``) from storage, or a FloraError that lists the studies
    there."""
    import optuna

    from orchestration.store_layout import study_name

    from sweeps.preflight import check_storage
    from sweeps.resume import DEFAULT_STORAGE, absolute_sqlite, make_storage, resolve_url

    name = study_name(name)
    url = resolve_url(storage_arg, STORAGE_ENV, None, DEFAULT_STORAGE)
    if url.startswith("sqlite:///") and not Path(url[len("sqlite:///"):]).exists():
        raise FloraError(f"--storage: no Optuna database at {url}")
    check_storage(url)  # a corrupt file or an unreachable server: one line, within seconds
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    storage = make_storage(absolute_sqlite(url))
    try:
        return optuna.load_study(study_name=name, storage=storage), url
    except KeyError:
        names = optuna.get_all_study_names(storage)
        raise FloraError(f"no sweep named {name!r} in {url}; studies there: {names or 'none'}") from None


def _metric_names(study) -> list[str]:
    return study.metric_names or [f"values_{i}" for i in range(len(study.directions))]


def cmd_sweep_status(args: argparse.Namespace) -> int:
    """Counts per trial state, live vs stale RUNNING trials, and the best trials."""
    from collections import Counter

    from sweeps.report import best_rows, format_table
    from sweeps.resume import STALE_S, Owner, is_stale

    try:
        study, url = load_study(args.name, args.storage)
    except FloraError as exc:
        return _error(exc)
    names = _metric_names(study)
    trials = study.get_trials(deepcopy=False)
    counts = Counter(t.state.name for t in trials)
    stale = sum(1 for t in trials if t.state.name == "RUNNING" and is_stale(t, Owner(), STALE_S))
    attrs = study.user_attrs
    print(f"sweep {study.study_name} ({url})")
    print(f"  objectives: " + ", ".join(f"{n} ({d.name.lower()})" for n, d in zip(names, study.directions)))
    print(f"  spec hash: {attrs.get('flora.spec_sha', '?')}   MLflow parent run: {attrs.get('mlflow.parent_run_id', '?')}")
    order = ("COMPLETE", "PRUNED", "RUNNING", "WAITING", "FAIL")
    print("  trials: " + ", ".join(f"{counts.get(s, 0)} {s}" for s in order)
          + (f" ({stale} RUNNING look stale: rerun `flora sweep run` to recover them)" if stale else ""))
    title = "Pareto set" if len(study.directions) > 1 else "Best trials"
    print(f"{title}:")
    print(format_table(best_rows(study, names), names))
    return 0


def cmd_sweep_pareto(args: argparse.Namespace) -> int:
    """The Pareto set (multi-objective) or the best trials (single), as a table or ``--csv``."""
    from sweeps.report import best_rows, format_table, rows_to_csv

    try:
        study, _ = load_study(args.name, args.storage)
    except FloraError as exc:
        return _error(exc)
    names = _metric_names(study)
    rows = best_rows(study, names)
    print(rows_to_csv(rows, names) if args.csv else format_table(rows, names), end="\n" if not args.csv else "")
    return 0


def main(argv: Sequence[str] | None = None, make_executor: Callable[[int], Any] | None = None) -> int:
    """Standalone entry (``python -m sweeps.cli sweep run SPEC``); ``make_executor(max_concurrency)``
    replaces the executor choice (tests)."""
    parser = argparse.ArgumentParser(prog="flora")
    add_sweep_parser(parser.add_subparsers(dest="command", required=True))
    parser.set_defaults(make_executor=make_executor)
    args = parser.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
