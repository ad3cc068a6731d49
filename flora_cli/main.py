"""``flora``: the root parser, and how every command's errors become exit codes.

Exit codes: 0 success, 1 a trial or job failed, 2 bad input (unknown key, bad value, bad file, a missing optional
dependency) — with a one-line message naming the offending key, value or file and nothing half-written.
"""

from __future__ import annotations

import argparse
import sys
from importlib import metadata
from typing import Sequence

from flora.errors import FloraError

# Optional dependencies by the extra that installs them (pyproject.toml): a command that needs one says which
# extra to install instead of printing an ImportError traceback.
EXTRAS = {"ray": "ray", "optuna": "sweeps", "mlflow": "sweeps", "psycopg2": "sweeps", "sqlalchemy": "sweeps", "fastapi": "label",
          "uvicorn": "label"}


def version() -> str:
    try:
        return metadata.version("flora-rl")
    except metadata.PackageNotFoundError:  # run from a source tree that was never installed
        return "unknown"


def build_parser() -> argparse.ArgumentParser:
    from dashboards.cli import add_report_parser
    from dashboards.runs import add_runs_parser
    from flora_cli import keys, label, offline, online, render
    from sweeps.cli import add_sweep_parser

    p = argparse.ArgumentParser(prog="flora", description="Preference-based reward adaptation (FLoRA) and its "
                                                          "baselines: trials, sweeps and reports.")
    p.add_argument("--version", action="version", version=f"flora {version()}")
    sub = p.add_subparsers(dest="command", required=True)
    offline.add_parsers(sub)
    online.add_parsers(sub)
    add_sweep_parser(sub)
    add_report_parser(sub)
    add_runs_parser(sub)
    keys.add_parsers(sub)
    render.add_parsers(sub)
    label.add_parsers(sub)
    return p


def missing_extra(exc: ModuleNotFoundError) -> str | None:
    """The one-line message for a command whose optional dependency is not installed, or None."""
    top = (exc.name or "").split(".")[0]
    if top not in EXTRAS:
        return None
    extra = EXTRAS[top]
    return (f"this command needs the optional dependency {top!r}, which is not installed: "
            f"pip install 'flora-rl[{extra}]' (or 'flora-rl[all]')")


def main(argv: Sequence[str] | None = None) -> int:
    from orchestration import artifacts

    artifacts.install()  # psi0.path: runs:/... (MLflow is imported only when such a path is used)
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except FloraError as exc:
        print(f"flora: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except ModuleNotFoundError as exc:
        message = missing_extra(exc)
        if message is None:
            raise
        print(f"flora: error: {message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("flora: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
