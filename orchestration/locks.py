"""Cross-process locks on the stores: schema creation, and the sweep controller's claims on a study.

* :func:`first_contact` builds a store's schema (Optuna's or MLflow's) under the store's ``schema`` lock.
* :func:`claim_lock` is the lock sweep controllers hold while they change who runs what in a study
  (ask a trial and stamp its owner, fail a stale trial, enqueue a retry), so two controllers sharing a
  study never take the same last slot, enqueue the same retry twice, or see a trial between its ask and
  its owner stamp (sweeps.controller, sweeps.recovery).

Per backend:

* sqlite files and journal files: ``fcntl.flock`` on a file beside the store (``<db>.flora-<name>.lock``).
  The kernel drops an flock when the process holding it exits or is killed (flock(2): the lock belongs to
  the open file description, which dies with the process), so a SIGKILLed controller leaves no stale
  lock behind and no lock file ever needs cleaning up. flock is only reliable on a local filesystem,
  which sqlite's WAL mode needs anyway ("WAL does not work over a network filesystem",
  https://www.sqlite.org/wal.html).
* Postgres: a session-level advisory lock (``pg_try_advisory_lock``; PostgreSQL docs, "Explicit Locking:
  Advisory Locks"). Advisory locks live in the current database and end with the session, so a killed
  controller's lock goes away with its connection.
* anything else: :class:`NullLock` (``real`` is False); the controller then falls back to its lock-free
  rule (withdraw a trial asked past run_cap).

Waiting polls a non-blocking try every ``POLL_S``: a blocking ``pg_advisory_lock`` sits inside libpq where
Ctrl-C cannot reach it, and both kinds need a deadline.
"""

from __future__ import annotations

import os
import random
import time
import zlib
from pathlib import Path
from typing import TYPE_CHECKING

from flora.errors import FloraError

if TYPE_CHECKING:
    from sqlalchemy import Connection, Engine

POLL_S = 0.02
SCHEMA_TIMEOUT_S = 600.0  # a fresh MLflow schema is ~50 alembic revisions: seconds, minutes on a slow disk
CLAIM_TIMEOUT_S = 120.0  # claims last milliseconds; only a stopped (SIGSTOP) holder or a dead DB waits this long


class LockTimeout(FloraError):
    """Another process held a store lock for longer than the deadline."""

    exit_code = 1


class _Lock:
    """Re-entrant within one process (depth counted), exclusive between processes."""

    real = True

    def __init__(self, what: str, timeout: float):
        self.what, self.timeout, self._depth = what, timeout, 0

    def acquire(self, timeout: float | None = None) -> bool:
        """Take the lock; False when ``timeout`` (default: the lock's own) passed first."""
        if self._depth:
            self._depth += 1
            return True
        deadline = time.monotonic() + (self.timeout if timeout is None else timeout)
        while not self._try():
            if time.monotonic() >= deadline:
                self._untry()
                return False
            time.sleep(POLL_S * (0.5 + random.random()))
        self._depth = 1
        return True

    def release(self) -> None:
        self._depth -= 1
        if self._depth == 0:
            self._untry()

    def hold(self) -> None:
        """acquire() or raise LockTimeout."""
        if not self.acquire():
            raise LockTimeout(f"could not take the {self.what} within {self.timeout:.0f} s: another process holds "
                              "it (a stopped controller, or the database stopped answering)")

    def __enter__(self) -> "_Lock":
        self.hold()
        return self

    def __exit__(self, *exc) -> None:
        self.release()

    def _try(self) -> bool:
        raise NotImplementedError

    def _untry(self) -> None:
        raise NotImplementedError


class FileLock(_Lock):
    def __init__(self, path: str | Path, what: str, timeout: float):
        super().__init__(f"{what} ({path})", timeout)
        self.path = Path(path)
        self._fd: int | None = None

    def _try(self) -> bool:
        import fcntl

        if self._fd is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return True
        except BlockingIOError:
            return False

    def _untry(self) -> None:
        fd, self._fd = self._fd, None
        if fd is not None:
            os.close(fd)  # closing the descriptor releases the flock


class AdvisoryLock(_Lock):
    def __init__(self, url: str, name: str, what: str, timeout: float):
        super().__init__(what, timeout)
        self.url, self.key = url, zlib.crc32(f"flora-{name}".encode()) & 0x7FFFFFFF
        self._engine: Engine | None = None
        self._conn: Connection | None = None

    def _try(self) -> bool:
        import sqlalchemy

        if self._engine is None:  # one pooled connection, checked (pre-ping) before each use
            self._engine = sqlalchemy.create_engine(self.url, pool_size=1, max_overflow=0, pool_pre_ping=True)
        if self._conn is None:
            self._conn = self._engine.connect()
        got = self._conn.execute(sqlalchemy.text("SELECT pg_try_advisory_lock(:k)"), {"k": self.key}).scalar()
        self._conn.commit()  # a session-level lock outlives the transaction; nothing else is held open
        return bool(got)

    def _untry(self) -> None:
        import sqlalchemy

        conn, self._conn = self._conn, None
        if conn is None:
            return
        try:
            conn.execute(sqlalchemy.text("SELECT pg_advisory_unlock(:k)"), {"k": self.key})
            conn.commit()
            conn.close()
        except Exception:  # noqa: BLE001 - never hand a connection that may still hold the lock back to the pool
            conn.invalidate()


class NullLock(_Lock):
    real = False

    def __init__(self, what: str = "no lock"):
        super().__init__(what, 0.0)

    def _try(self) -> bool:
        return True

    def _untry(self) -> None:
        return None


def sqlite_file(url: str) -> Path | None:
    """The database file of a ``sqlite:///`` URL (query string dropped, made absolute), or None for another
    backend or an in-memory database."""
    db = url[len("sqlite:///"):].split("?", 1)[0] if url.startswith("sqlite:///") else ""
    return None if not db or ":memory:" in db else Path(db).resolve()


def store_lock(url: str, name: str, timeout: float) -> _Lock:
    """The lock ``name`` of the store at ``url`` (see the module docstring for what each backend uses)."""
    what = f"{name} lock of {url.split('@')[-1]}"  # never print a password
    path = sqlite_file(url)
    if path is not None:
        return FileLock(f"{path}.flora-{name}.lock", what, timeout)
    if url.startswith("journal://"):
        return FileLock(f"{url[len('journal://'):]}.flora-{name}.lock", what, timeout)
    if url.startswith("postgresql"):
        return AdvisoryLock(url, name, what, timeout)
    return NullLock(what)


def claim_lock(url: str) -> _Lock:
    return store_lock(url, "claims", CLAIM_TIMEOUT_S)


def first_contact(make, url: str = "", attempts: int = 8):
    """``make()`` (the first call that builds a store's schema), safe against another process doing the same.

    Two controllers started together on a fresh database both run Optuna's (or MLflow's) CREATE TABLE and
    alembic migrations. A retry on the loser's error is not enough on sqlite: MLflow's upgrade commits
    each of its ~50 alembic revisions apart, so the loser can fail at any of them with different errors
    ("table ... already exists", "database is locked", alembic's CommandError "Online migration expected
    to match one row", which is not even an SQLAlchemy error). Holding the store's schema lock around the
    whole of ``make()`` means the second process starts only when the first is done and finds the schema
    at head. Backends without a lock (e.g. MySQL) keep the retry on a duplicate-object error.
    """
    from sqlalchemy.exc import SQLAlchemyError

    lock = store_lock(url, "schema", SCHEMA_TIMEOUT_S)
    if lock.real:
        try:
            lock.hold()
        except OSError:  # no lock file in a read-only directory: nobody can create a schema there either
            return make()
        try:
            return make()
        finally:
            lock.release()
    for i in range(attempts):
        try:
            return make()
        except Exception as exc:  # noqa: BLE001 - MLflow wraps SQLAlchemy errors in its own exception
            cause = exc if isinstance(exc, SQLAlchemyError) else exc.__cause__ or exc.__context__
            text = str(exc).lower()
            racing = isinstance(cause, SQLAlchemyError) and ("exist" in text or "duplicate" in text)
            if i == attempts - 1 or not racing:
                raise
            time.sleep(1.0 + 2 * random.random())
