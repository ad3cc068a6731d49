"""``flora report SWEEP --out DIR``.

``flora_cli/main.py`` calls :func:`add_report_parser` on its subparsers. mlflow, optuna, matplotlib and
scikit-learn are imported inside the handler only, so ``flora --help`` stays fast. ``python -m
dashboards.cli report SWEEP --out DIR`` works without flora_cli.

Exit codes: 0 when a report was written, including for an empty or unknown sweep (the page says so:
a report of "nothing yet" is an answer, not an error); 2 for bad input (``--out`` is a file).
"""

from __future__ import annotations

import argparse
import sys
from typing import Sequence


def add_report_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``report`` on an argparse subparsers object; the handler is ``args.func``."""
    p = subparsers.add_parser("report", help="static HTML + markdown report (tables, figures) of a sweep",
                              description="Read a sweep's MLflow runs (and its Optuna study) and write "
                                          "DIR/index.html, DIR/report.md and DIR/figures/*.png; the same "
                                          "files are logged as report/ artifacts of the sweep's parent run.")
    p.add_argument("sweep", help="sweep (Optuna study) name, e.g. quickstart or quickstart-smoke, or its spec file")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory (created if needed)")
    p.add_argument("--tracking-uri", default=None, metavar="URL",
                   help="MLflow tracking URI (default $MLFLOW_TRACKING_URI, else sqlite:///mlflow.db)")
    p.add_argument("--storage", default=None, metavar="URL",
                   help="Optuna storage for trial states and the Pareto set (default $FLORA_OPTUNA_STORAGE, "
                        "else sqlite:///.flora/optuna.db when that file exists)")
    p.add_argument("--no-log", dest="log", action="store_false",
                   help="do not log the report as artifacts of the parent run (read-only use)")
    p.set_defaults(func=cmd_report)
    return p


def cmd_report(args: argparse.Namespace) -> int:
    """Build the report and print where it is, its status line and what could not be drawn."""
    from pathlib import Path

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        print(f"flora: error: --out: {out} exists and is not a directory", file=sys.stderr)
        return 2
    import os

    from dashboards.report import build_report

    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")  # one bar per results file is noise

    from flora.errors import FloraError
    from orchestration.store_layout import study_name

    try:
        rep = build_report(study_name(args.sweep), out, args.tracking_uri, args.storage, log_artifacts=args.log)
    except FloraError as exc:  # an unknown sweep: nothing written
        print(f"flora: error: {exc}", file=sys.stderr)
        return exc.exit_code
    d = rep.data
    print(f"sweep {d.name}: {d.status_line()}")
    for note in d.notes:
        print(f"  note: {note}")
    for key, reason in rep.skipped.items():
        print(f"  {key}: {reason}")
    n = len(rep.figures)
    print(f"report: {rep.index.resolve()} ({n} figure{'' if n == 1 else 's'}"
          + (", logged to the parent run under report/)" if rep.logged else ")"))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Standalone entry: ``python -m dashboards.cli report SWEEP --out DIR``."""
    parser = argparse.ArgumentParser(prog="flora")
    add_report_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
