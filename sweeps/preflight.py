"""Store URLs checked before a sweep creates anything: known kinds, reachable, not corrupt, and writable.

``flora sweep run`` creates the Optuna study first and contacts MLflow afterwards (sweeps.controller), so
without this a bad tracking URI was found only once the study, and for sqlite its database file, existed.
Worse, MLflow's REST client retries a refused connection ``MLFLOW_HTTP_REQUEST_MAX_RETRIES`` times (7) with
exponential backoff (``MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR`` 2; MLflow docs, "Environment variables"), so an
unreachable server cost minutes before its traceback. Here every store is probed once, with a
:data:`TIMEOUT_S` timeout and no retry, and nothing is created:

* sqlite files: an existing file must start with the 16-byte header ``SQLite format 3\\0`` (sqlite.org, "Database
  File Format", §1.3) or be empty (sqlite treats an empty file as an empty database); a missing one must be
  creatable (its nearest existing ancestor a writable directory). Nothing is opened for writing;
* Optuna journal files (``journal://``): an existing one must start with a JSON line, as Optuna writes them;
* Postgres/MySQL URLs: one ``SELECT 1`` over a fresh connection with libpq's ``connect_timeout``;
* ``http(s)://`` tracking URIs: one read-only ``search_experiments(max_results=1)`` through MLflow's own
  client (so its auth and TLS settings apply), with retries off and the request timeout at TIMEOUT_S.

Every failure is a one-line :class:`~flora.errors.FloraError` (exit 2) naming the URL, password hidden.
"""

from __future__ import annotations

import json
import os
import re
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator
from urllib.parse import urlsplit, urlunsplit

from flora.errors import FloraError
from orchestration.locks import sqlite_file

TIMEOUT_S = 5  # seconds per probe: a local or LAN store answers in milliseconds, a WAN one in well under 1 s
SQLITE_HEADER = b"SQLite format 3\x00"
# Connect-timeout keyword of each DB-API driver sqlalchemy may pick (libpq's and the MySQL clients' own name).
_TIMEOUT_ARG = {"psycopg2": "connect_timeout", "psycopg": "connect_timeout", "pymysql": "connect_timeout",
                "mysqldb": "connect_timeout", "pg8000": "timeout"}


def check_stores(storage: str, tracking: str) -> None:
    """Both stores of ``flora sweep run``; raises FloraError before either is created."""
    db = sqlite_file(storage)
    if db is not None and db == sqlite_file(tracking):
        raise FloraError(f"Optuna storage and MLflow tracking URI are the same file {db}: both "
                         "keep their schema version in an alembic_version table, so they cannot share one; "
                         "name two files")
    check_storage(storage)
    check_tracking(tracking)


def check_storage(url: str) -> None:
    """An Optuna storage URL (sweeps.resume.make_storage's kinds: sqlite, journal, any sqlalchemy database)."""
    what = "Optuna storage"
    if url.startswith("journal://"):
        _check_journal(Path(url[len("journal://"):]), what, url)
    elif url.startswith("sqlite:"):
        _check_sqlite(url, what)
    else:
        _check_database(url, what)


def check_tracking(uri: str) -> None:
    """An MLflow tracking URI: sqlite, a database, an http(s) server, or a local directory (file store)."""
    what = "MLflow tracking URI"
    scheme = urlsplit(uri).scheme.lower()
    if uri.startswith("sqlite:"):
        _check_sqlite(uri, what)
    elif scheme in ("http", "https"):
        _check_server(uri, what)
    elif scheme in ("", "file"):
        path = Path(urlsplit(uri).path if scheme else uri)
        if path.exists() and not path.is_dir():
            raise FloraError(f"{what} {uri}: {path} is a file, not a directory (MLflow's file store is a folder)")
        _check_creatable(path, what, uri)
    elif scheme.split("+")[0] in ("postgresql", "mysql", "mssql"):
        _check_database(uri, what)
    # other schemes (databricks, ...) are MLflow's to resolve; flora has no cheap probe for them


# ---------------------------------------------------------------------------------------------- files

def _check_sqlite(url: str, what: str) -> None:
    if not url.startswith("sqlite:///") and url not in ("sqlite:", "sqlite://"):
        raise FloraError(f"{what} {url} is not a sqlite URL: write sqlite:///relative/path.db or "
                         "sqlite:////absolute/path.db")
    path = sqlite_file(url)
    if path is None:
        return
    head = _existing_head(path, what, url, "database", lambda f: f.read(len(SQLITE_HEADER)))
    if head is None:
        return
    if head and head != SQLITE_HEADER:
        raise FloraError(f"{what} {url}: {path} is not an SQLite database (corrupt, or another kind of file); "
                         "move it away or name another file")
    if not os.access(path, os.W_OK) or not os.access(path.parent, os.W_OK | os.X_OK):
        # sqlite writes a -wal/-journal file next to the database, so the folder must be writable too
        raise FloraError(f"{what} {url}: {path} or its folder is not writable")


def _check_journal(path: Path, what: str, url: str) -> None:
    path = path.resolve()
    first = _existing_head(path, what, url, "journal", lambda f: f.readline(1 << 20))
    if first is None:
        return
    first = first.strip()
    try:
        ok = not first or isinstance(json.loads(first), dict)  # Optuna's journal: one JSON object a line
    except ValueError:
        ok = False
    if not ok:
        raise FloraError(f"{what} {url}: {path} is not an Optuna journal (its first line is not a JSON object); "
                         "move it away or name another file")


def _existing_head(path: Path, what: str, url: str, kind: str, read) -> bytes | None:
    """The first bytes of store file ``path`` as ``read(file)`` returns them; None (after checking that it could
    be created) when it does not exist yet."""
    if not path.exists():
        _check_creatable(path, what, url)
        return None
    if not path.is_file():
        raise FloraError(f"{what} {url}: {path} is a directory, not a {kind} file")
    try:
        with open(path, "rb") as f:
            return read(f)
    except OSError as exc:
        raise FloraError(f"{what} {url}: cannot read {path} ({exc.strerror or exc})") from None


def _check_creatable(path: Path, what: str, url: str) -> None:
    """``path`` does not exist: its nearest existing ancestor must be a writable directory. Creates nothing."""
    from flora.files import creation_blocker

    blocker = creation_blocker(path)
    if blocker:
        raise FloraError(f"{what} {url}: cannot create {path}: {blocker}")


# ---------------------------------------------------------------------------------------------- servers

def _check_database(url: str, what: str) -> None:
    import sqlalchemy
    from sqlalchemy.exc import ArgumentError, NoSuchModuleError, SQLAlchemyError
    from sqlalchemy.pool import NullPool

    try:
        u = sqlalchemy.engine.make_url(url)
    except ArgumentError:
        raise FloraError(f"{what} {_hide(url)} is not a URL: use sqlite:///FILE, journal://FILE or a database "
                         "URL such as postgresql+psycopg2://USER@HOST:5432/DB") from None
    shown = u.render_as_string(hide_password=True)
    try:
        driver = u.get_dialect().driver  # the dialect class only; create_engine imports the driver
        args = {_TIMEOUT_ARG[driver]: TIMEOUT_S} if driver in _TIMEOUT_ARG else {}
        engine = sqlalchemy.create_engine(u, poolclass=NullPool, connect_args=args)
    except NoSuchModuleError:
        raise FloraError(f"{what} {shown}: {u.drivername!r} is not a kind of store flora knows: use sqlite:///FILE, "
                         "journal://FILE or a database URL such as postgresql+psycopg2://USER@HOST:5432/DB") from None
    except ImportError as exc:
        raise FloraError(f"{what} {shown}: the database driver for {u.drivername!r} is not installed ({exc}); for "
                         "Postgres write postgresql+psycopg2://") from None
    except (ArgumentError, TypeError, ValueError) as exc:
        raise FloraError(f"{what} {shown}: {exc}") from None
    try:
        with engine.connect() as conn:
            conn.execute(sqlalchemy.text("SELECT 1"))
    except SQLAlchemyError as exc:
        raise FloraError(f"{what} {shown}: cannot connect ({_first_line(getattr(exc, 'orig', None) or exc)}); is "
                         "the server running and the URL right?") from None
    finally:
        engine.dispose()


def _check_server(uri: str, what: str) -> None:
    from mlflow import MlflowClient

    with _env(MLFLOW_HTTP_REQUEST_MAX_RETRIES="0", MLFLOW_HTTP_REQUEST_TIMEOUT=str(TIMEOUT_S)):
        try:
            MlflowClient(uri).search_experiments(max_results=1)
        except Exception as exc:  # noqa: BLE001 - MlflowException wraps requests' errors in its own message
            raise FloraError(f"{what} {_hide(uri)} is unreachable or not an MLflow tracking server: "
                             f"{_reason(exc)}") from None


@contextmanager
def _env(**values: str) -> Iterator[None]:
    """Set environment variables for the duration (MLflow reads its HTTP settings from them on every request)."""
    old = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _reason(exc: BaseException) -> str:
    text = str(exc)
    errno = re.search(r"\[Errno -?\d+\] ([^'\")]+)", text)
    if errno:
        return errno.group(1).strip()
    if "timed out" in text.lower():
        return f"no answer within {TIMEOUT_S} s"
    return _first_line(exc)


def _first_line(exc: object) -> str:
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    return (lines[0] if lines else type(exc).__name__)[:300]


def _hide(url: str) -> str:
    """``url`` with its password, if any, replaced by ``***``."""
    parts = urlsplit(url)
    if parts.password is None:
        return url
    netloc = f"{parts.username}:***@{parts.hostname}" + (f":{parts.port}" if parts.port else "")
    return urlunsplit(parts._replace(netloc=netloc))
