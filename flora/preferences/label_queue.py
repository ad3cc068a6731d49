"""The durable label queue between a trial's human oracle and the labelling page (`flora label serve`).

Tables per queue, keyed by study (one trial's name in the queue), all prefixed ``flora_label_`` so that the queue
can live in a database that holds other tables (a sweep's Optuna storage has its own ``studies`` table):

* ``studies``: the study's budget, task and style (what the page shows);
* ``pairs``: every pair the trial asked, under a stable id (:func:`pair_id` of study, round and index), with what a
  renderer needs to find both segments again (the bank file and content hash, episode ids, start steps, length);
* ``answers``: at most one answer per pair (left | right | equal | skip), who gave it and how long it took; a pair
  the trial stopped waiting for gets a ``skip`` answer marked ``timed_out``, written by the trial itself. This
  first answer is the one the trial uses;
* ``gold``: which pairs are gold pairs (mixed in to measure the annotators, never trained on, not counted in the
  budget) and the label the target reward gives them. The page never sees this table;
* ``gold_answers``: every annotator's own answer to a gold pair (each annotator is shown each gold pair once), from
  which :mod:`flora.preferences.agreement` computes agreement with the target and between annotators.

Why it is safe to restart either side:

* a pair is inserted once (``ON CONFLICT DO NOTHING`` on its id) and answered once (the answer's primary key is the
  pair's id): a restarted trial re-asks the same ids and gets the stored answers back instead of a new question;
* every write is one transaction (sqlite's ``BEGIN IMMEDIATE`` takes the write lock first, so two writers never
  interleave a read-check-write; https://www.sqlite.org/lang_transaction.html), so a crash leaves a round either
  queued completely or not at all, and an answer either stored or not;
* the budget is checked inside the transaction that queues a round: distinct pairs of a study never exceed it.

Backends: a sqlite file (stdlib ``sqlite3``, WAL journal so the page reads while the trial writes;
https://www.sqlite.org/wal.html), or a ``postgresql://`` URL (SQLAlchemy's ``postgresql+psycopg2://`` spelling is
accepted too) through psycopg2, for sweeps whose Optuna storage is Postgres. The SQL is the common subset of both.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import sqlite3
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence

from flora.errors import BudgetExceeded, DataError

LABELS = ("left", "right", "equal", "skip")
# y = P(second preferred) (flora/types.py): left = the first segment, right = the second.
LABEL_VALUE = {"left": 0.0, "right": 1.0, "equal": 0.5}
DEFAULT_QUEUE = ".flora/labels.sqlite"
QUEUE_ENV = "FLORA_LABEL_QUEUE"  # the queue of trials whose oracle.queue is '' (resolve_url)

_LABEL_CHECK = "CHECK (label IN ('left', 'right', 'equal', 'skip'))"
# Times and latencies are DOUBLE PRECISION: Postgres's REAL is 4 bytes, which rounds time.time() to 128 s
# (https://www.postgresql.org/docs/current/datatype-numeric.html); sqlite stores either as an 8-byte float.
_SCHEMA = (
    """CREATE TABLE IF NOT EXISTS flora_label_studies (
        study TEXT PRIMARY KEY, budget INTEGER NOT NULL, env TEXT NOT NULL, style TEXT NOT NULL,
        created DOUBLE PRECISION NOT NULL)""",
    """CREATE TABLE IF NOT EXISTS flora_label_pairs (
        pair_id TEXT PRIMARY KEY, study TEXT NOT NULL REFERENCES flora_label_studies(study),
        round INTEGER NOT NULL, idx INTEGER NOT NULL, segment TEXT NOT NULL, asked_at DOUBLE PRECISION NOT NULL,
        served_at DOUBLE PRECISION, UNIQUE (study, round, idx))""",
    f"""CREATE TABLE IF NOT EXISTS flora_label_answers (
        pair_id TEXT PRIMARY KEY REFERENCES flora_label_pairs(pair_id), label TEXT NOT NULL {_LABEL_CHECK},
        annotator TEXT NOT NULL, latency_s DOUBLE PRECISION, answered_at DOUBLE PRECISION NOT NULL,
        timed_out INTEGER NOT NULL DEFAULT 0)""",
    f"""CREATE TABLE IF NOT EXISTS flora_label_gold (
        pair_id TEXT PRIMARY KEY REFERENCES flora_label_pairs(pair_id), expected TEXT NOT NULL {_LABEL_CHECK.replace(
            'label', 'expected')})""",
    f"""CREATE TABLE IF NOT EXISTS flora_label_gold_answers (
        pair_id TEXT NOT NULL REFERENCES flora_label_gold(pair_id), annotator TEXT NOT NULL,
        label TEXT NOT NULL {_LABEL_CHECK}, latency_s DOUBLE PRECISION, answered_at DOUBLE PRECISION NOT NULL,
        PRIMARY KEY (pair_id, annotator))""",
)
# Postgres advisory lock key taken while the tables are created: two queues opened at once on an empty database
# otherwise collide in pg_type (https://www.postgresql.org/docs/current/explicit-locking.html#ADVISORY-LOCKS).
_SCHEMA_LOCK = 0x666C6F7261  # "flora"
# A sqlite queue written before the tables had their prefix: its rows are copied over once, on open.
_UNPREFIXED = ("studies", "pairs", "answers")


def pair_id(study: str, round_index: int, index: int) -> str:
    """Stable id of pair ``index`` of round ``round_index`` of ``study``: a restarted trial asks the same ids."""
    return hashlib.sha256(f"{study}\x00{round_index}\x00{index}".encode()).hexdigest()[:24]


@dataclass(frozen=True)
class Answer:
    pair_id: str
    label: str  # one of LABELS
    annotator: str
    latency_s: float | None
    timed_out: bool


@dataclass(frozen=True)
class Annotation:
    """One answer a person gave: ``expected`` is the gold label of a gold pair, None for an ordinary pair."""

    pair_id: str
    annotator: str
    label: str  # one of LABELS
    latency_s: float | None
    expected: str | None


@dataclass(frozen=True)
class QueuedPair:
    pair_id: str
    study: str
    round: int
    index: int
    segment: dict[str, Any]  # what a renderer needs: bank path and hash, env, style, length, first/second


def resolve_url(url: str) -> str:
    """'' -> ``$FLORA_LABEL_QUEUE`` (set by a sweep whose Optuna storage is Postgres, and by the Ray executor to the
    queue its driver resolved), else the default sqlite file; a path stays a path; sqlite:/// URLs become their
    path."""
    if not url:
        url = os.environ.get(QUEUE_ENV, "")
    if not url:
        return str(Path(DEFAULT_QUEUE).resolve())
    if url.startswith("sqlite:///"):
        return url[len("sqlite:///"):]
    return url


def is_postgres(url: str) -> bool:
    """Whether ``url`` names a Postgres database (libpq's and SQLAlchemy's spellings)."""
    return url.startswith(("postgresql://", "postgresql+psycopg2://", "postgres://"))


def redact(url: str) -> str:
    """``url`` without its password (printed, logged): ``postgresql://user:secret@host/db`` -> ``user:***@``."""
    return re.sub(r"(://[^:/@]+):[^@]*@", r"\1:***@", url)


class LabelQueue:
    """One label queue (a sqlite file or a Postgres database), safe to share between threads and processes."""

    def __init__(self, url: str = ""):
        self.url = resolve_url(url)
        self._pg = is_postgres(self.url)
        self._local = threading.local()
        self._lock = threading.Lock()
        if not self._pg:
            if "://" in self.url:
                raise DataError(f"label queue {url!r}: a sqlite file or a postgresql:// URL is expected")
            Path(self.url).parent.mkdir(parents=True, exist_ok=True)
        with self._tx() as cur:
            if self._pg:  # CREATE TABLE IF NOT EXISTS races on Postgres's catalog: one creator at a time
                cur.execute("SELECT pg_advisory_xact_lock(?)", (_SCHEMA_LOCK,))
            for stmt in _SCHEMA:
                cur.execute(stmt)
            if not self._pg:
                _adopt_unprefixed(cur)

    # ---------------------------------------------------------------------------------------- connections
    def _connect(self) -> Any:
        if self._pg:
            import psycopg2  # the sweeps extra: only a Postgres queue needs it

            return psycopg2.connect(self.url.replace("postgresql+psycopg2://", "postgresql://", 1))
        # isolation_level=None: we issue BEGIN ourselves (BEGIN IMMEDIATE); timeout: wait for a writer's lock
        con = sqlite3.connect(self.url, timeout=30.0, isolation_level=None, check_same_thread=False)
        con.execute("PRAGMA journal_mode=WAL")
        con.execute("PRAGMA foreign_keys=ON")
        return con

    def _con(self) -> Any:
        con = getattr(self._local, "con", None)
        if con is None:
            con = self._local.con = self._connect()
        return con

    def _sql(self, stmt: str) -> str:
        return stmt.replace("?", "%s") if self._pg else stmt

    @contextmanager
    def _tx(self) -> Iterator["_Cursor"]:
        """One transaction: committed when the block ends, rolled back when it raises."""
        con = self._con()
        cur = con.cursor()
        if not self._pg:
            cur.execute("BEGIN IMMEDIATE")
        try:
            yield _Cursor(cur, self._sql)
        except BaseException:
            con.rollback()
            raise
        else:
            con.commit()
        finally:
            cur.close()

    def close(self) -> None:
        con = getattr(self._local, "con", None)
        if con is not None:
            con.close()
            self._local.con = None

    # ---------------------------------------------------------------------------------------- the trial's side
    def open_study(self, study: str, budget: int, env: str = "", style: str = "") -> None:
        """Register ``study`` with its budget; reopening it (a restarted trial) must name the same budget."""
        with self._tx() as cur:  # insert-or-keep, then compare: two trials opening one study race safely
            cur.execute("INSERT INTO flora_label_studies (study, budget, env, style, created) VALUES (?, ?, ?, ?, ?) "
                        "ON CONFLICT DO NOTHING", (study, int(budget), env, style, time.time()))
            cur.execute("SELECT budget FROM flora_label_studies WHERE study = ?", (study,))
            row = cur.fetchone()
            if int(row[0]) != int(budget):
                raise DataError(f"label queue {redact(self.url)}: study {study!r} was opened with budget {row[0]}, not "
                                f"{budget}; name another oracle.study for another budget")

    def enqueue(self, study: str, round_index: int, segments: Sequence[dict[str, Any]],
                gold: Mapping[int, str] | None = None) -> list[str]:
        """Queue one round's pairs (ids :func:`pair_id`); ids already queued are left as they are, but must describe
        the same segments (a restarted trial that asks other pairs under the same ids is an error, not a reuse).
        ``gold`` maps the indices of the round's gold pairs to the label the target reward gives them ('left' or
        'right'): those pairs are not counted against the budget.

        Raises:
          BudgetExceeded: the study's distinct non-gold pairs would exceed its budget; nothing is written.
          DataError: an id is queued with other segments, or the study was never opened.
        """
        gold = dict(gold or {})
        ids = [pair_id(study, round_index, i) for i in range(len(segments))]
        blobs = [json.dumps(s, sort_keys=True) for s in segments]
        with self._tx() as cur:
            # the study's row locked until commit (sqlite: BEGIN IMMEDIATE already serialises writers): under
            # Postgres's READ COMMITTED two writers would otherwise both count the asked pairs, then both insert
            cur.execute("SELECT budget FROM flora_label_studies WHERE study = ?" + (" FOR UPDATE" if self._pg else ""),
                        (study,))
            row = cur.fetchone()
            if row is None:
                raise DataError(f"label queue {redact(self.url)}: no study {study!r} (open_study first)")
            budget = int(row[0])
            known = dict(cur.select_in("SELECT pair_id, segment FROM flora_label_pairs WHERE pair_id IN ({})", ids))
            for pid, blob in zip(ids, blobs):
                if pid in known and known[pid] != blob:
                    raise DataError(f"label queue {redact(self.url)}: pair {pid} of study {study!r} (round {round_index}) "
                                    f"was queued with other segments; the restarted trial is not the one that "
                                    f"asked it (name another oracle.study to start afresh)")
            new = [(pid, i, blob) for i, (pid, blob) in enumerate(zip(ids, blobs)) if pid not in known]
            cur.execute("SELECT COUNT(*) FROM flora_label_pairs WHERE study = ? AND pair_id NOT IN "
                        "(SELECT pair_id FROM flora_label_gold)", (study,))
            asked = int(cur.fetchone()[0])
            n_new = sum(1 for _, i, _ in new if i not in gold)
            if asked + n_new > budget:
                raise BudgetExceeded(f"study {study!r}: {n_new} new pairs would exceed its budget of {budget} "
                                     f"({asked} asked)")
            now = time.time()
            for pid, i, blob in new:
                cur.execute("INSERT INTO flora_label_pairs (pair_id, study, round, idx, segment, asked_at) VALUES "
                            "(?, ?, ?, ?, ?, ?) ON CONFLICT DO NOTHING", (pid, study, round_index, i, blob, now))
                if i in gold:
                    cur.execute("INSERT INTO flora_label_gold (pair_id, expected) VALUES (?, ?) "
                                "ON CONFLICT DO NOTHING", (pid, gold[i]))
        return ids

    def answers(self, ids: Sequence[str]) -> dict[str, Answer]:
        """The stored (first) answers among ``ids``."""
        with self._tx() as cur:
            rows = cur.select_in("SELECT pair_id, label, annotator, latency_s, timed_out FROM flora_label_answers "
                                 "WHERE pair_id IN ({})", list(ids))
        return {r[0]: Answer(r[0], r[1], r[2], r[3], bool(r[4])) for r in rows}

    def expire(self, ids: Sequence[str]) -> dict[str, Answer]:
        """Give up on the unanswered pairs among ``ids``: store a timed-out skip for each (an answer that arrived
        first wins), then return every answer of ``ids``, all in one transaction. So a restarted trial sees the same
        skip the first run saw, and a late click on the page cannot change a round the trial has already used."""
        now = time.time()
        with self._tx() as cur:
            for pid in ids:
                cur.execute("INSERT INTO flora_label_answers (pair_id, label, annotator, latency_s, answered_at, "
                            "timed_out) VALUES (?, 'skip', '', NULL, ?, 1) ON CONFLICT DO NOTHING", (pid, now))
            rows = cur.select_in("SELECT pair_id, label, annotator, latency_s, timed_out FROM flora_label_answers "
                                 "WHERE pair_id IN ({})", list(ids))
        return {r[0]: Answer(r[0], r[1], r[2], r[3], bool(r[4])) for r in rows}

    def annotations(self, study: str) -> list[Annotation]:
        """Every answer a person gave in ``study``: the first answer of each ordinary pair (timed-out skips left
        out) and every annotator's answer of each gold pair, with the gold label."""
        with self._tx() as cur:
            cur.execute("SELECT a.pair_id, a.annotator, a.label, a.latency_s FROM flora_label_answers a "
                        "JOIN flora_label_pairs p ON p.pair_id = a.pair_id WHERE p.study = ? AND a.timed_out = 0 "
                        "AND a.pair_id NOT IN (SELECT pair_id FROM flora_label_gold) ORDER BY a.answered_at",
                        (study,))
            plain = [Annotation(r[0], r[1], r[2], r[3], None) for r in cur.fetchall()]
            cur.execute("SELECT g.pair_id, g.annotator, g.label, g.latency_s, d.expected FROM flora_label_gold_answers g "
                        "JOIN flora_label_gold d ON d.pair_id = g.pair_id JOIN flora_label_pairs p ON "
                        "p.pair_id = g.pair_id WHERE p.study = ? ORDER BY g.answered_at", (study,))
            gold = [Annotation(r[0], r[1], r[2], r[3], r[4]) for r in cur.fetchall()]
        return plain + gold

    # ---------------------------------------------------------------------------------------- the page's side
    def studies(self) -> list[str]:
        """Every study, most recently created first."""
        with self._tx() as cur:
            cur.execute("SELECT study FROM flora_label_studies ORDER BY created DESC")
            return [r[0] for r in cur.fetchall()]

    def study_info(self, study: str) -> dict[str, Any]:
        """Budget, asked (gold pairs apart), gold, answered (timed-out skips included) and waiting pair counts of
        ``study``, its task and style."""
        with self._tx() as cur:
            cur.execute("SELECT budget, env, style FROM flora_label_studies WHERE study = ?", (study,))
            row = cur.fetchone()
            if row is None:
                raise DataError(f"label queue {redact(self.url)}: no study {study!r}")
            cur.execute("SELECT COUNT(*), COUNT(a.pair_id), COUNT(d.pair_id) FROM flora_label_pairs p "
                        "LEFT JOIN flora_label_answers a ON a.pair_id = p.pair_id "
                        "LEFT JOIN flora_label_gold d ON d.pair_id = p.pair_id WHERE p.study = ?", (study,))
            total, answered, gold = (int(x) for x in cur.fetchone())
        asked = total - gold
        return {"study": study, "budget": int(row[0]), "env": row[1], "style": row[2], "asked": asked, "gold": gold,
                "answered": answered, "waiting": total - answered, "remaining": int(row[0]) - asked}

    def next_pair(self, study: str, annotator: str = "") -> QueuedPair | None:
        """The pair to show next, marked as served now (latency is measured from there), or None when nothing
        waits: the oldest pair without an answer (round, then index order), else, for a named ``annotator``, the
        oldest gold pair they have not answered yet (every annotator sees every gold pair once)."""
        with self._tx() as cur:
            cur.execute("SELECT p.pair_id, p.round, p.idx, p.segment FROM flora_label_pairs p LEFT JOIN "
                        "flora_label_answers a ON a.pair_id = p.pair_id WHERE p.study = ? AND a.pair_id IS NULL "
                        "ORDER BY p.round, p.idx LIMIT 1", (study,))
            row = cur.fetchone()
            if row is None and annotator:
                cur.execute("SELECT p.pair_id, p.round, p.idx, p.segment FROM flora_label_pairs p JOIN "
                            "flora_label_gold d ON d.pair_id = p.pair_id WHERE p.study = ? AND p.pair_id NOT IN "
                            "(SELECT pair_id FROM flora_label_gold_answers WHERE annotator = ?) "
                            "ORDER BY p.round, p.idx LIMIT 1", (study, annotator))
                row = cur.fetchone()
            if row is None:
                return None
            cur.execute("UPDATE flora_label_pairs SET served_at = ? WHERE pair_id = ?", (time.time(), row[0]))
        return QueuedPair(row[0], study, int(row[1]), int(row[2]), json.loads(row[3]))

    def upcoming(self, study: str, n: int) -> list[QueuedPair]:
        """The next ``n`` pairs without an answer, in the order the page shows them (not marked as served): what a
        page may render ahead of time."""
        with self._tx() as cur:
            cur.execute("SELECT p.pair_id, p.round, p.idx, p.segment FROM flora_label_pairs p LEFT JOIN "
                        "flora_label_answers a ON a.pair_id = p.pair_id WHERE p.study = ? AND a.pair_id IS NULL "
                        "ORDER BY p.round, p.idx LIMIT ?", (study, int(n)))
            rows = cur.fetchall()
        return [QueuedPair(r[0], study, int(r[1]), int(r[2]), json.loads(r[3])) for r in rows]

    def pair(self, pid: str) -> QueuedPair | None:
        with self._tx() as cur:
            cur.execute("SELECT pair_id, study, round, idx, segment FROM flora_label_pairs WHERE pair_id = ?", (pid,))
            row = cur.fetchone()
        return None if row is None else QueuedPair(row[0], row[1], int(row[2]), int(row[3]), json.loads(row[4]))

    def answer(self, pid: str, label: str, annotator: str) -> bool:
        """Store ``annotator``'s answer of pair ``pid``; False (and nothing written) when it is already answered (an
        ordinary pair by anyone, or timed out; a gold pair by this annotator). A gold pair's first answer is also
        the pair's answer. Latency: seconds since the pair was last served to a page.

        The inserts are ``ON CONFLICT DO NOTHING`` and their row count says who won: two pages answering one pair at
        once get one True and one False on either backend (under Postgres's READ COMMITTED a check-then-insert
        would let both pass the check and fail the second insert instead).

        Raises:
          DataError: unknown pair or label.
        """
        if label not in LABELS:
            raise DataError(f"label must be one of {LABELS}, got {label!r}")
        now = time.time()
        with self._tx() as cur:
            cur.execute("SELECT p.served_at, d.pair_id FROM flora_label_pairs p LEFT JOIN flora_label_gold d "
                        "ON d.pair_id = p.pair_id WHERE p.pair_id = ?", (pid,))
            row = cur.fetchone()
            if row is None:
                raise DataError(f"no queued pair {pid!r}")
            latency = None if row[0] is None else max(0.0, now - float(row[0]))
            first = cur.insert("INSERT INTO flora_label_answers (pair_id, label, annotator, latency_s, answered_at, "
                               "timed_out) VALUES (?, ?, ?, ?, ?, 0) ON CONFLICT DO NOTHING",
                               (pid, label, annotator, latency, now))
            if row[1] is None:
                return first
            return cur.insert("INSERT INTO flora_label_gold_answers (pair_id, annotator, label, latency_s, "
                              "answered_at) VALUES (?, ?, ?, ?, ?) ON CONFLICT DO NOTHING",
                              (pid, annotator, label, latency, now))


def _adopt_unprefixed(cur: "_Cursor") -> None:
    """Copy a sqlite queue's rows from the tables it had before the ``flora_label_`` prefix, once (when the new
    tables are still empty): its answers must not vanish because flora was upgraded."""
    cur.execute("SELECT name FROM sqlite_master WHERE type = 'table'")
    names = {r[0] for r in cur.fetchall()}
    if not set(_UNPREFIXED) <= names:
        return
    cur.execute("SELECT COUNT(*) FROM flora_label_studies")
    if int(cur.fetchone()[0]):
        return
    cur.execute("PRAGMA table_info(pairs)")
    if "segment" not in {r[1] for r in cur.fetchall()}:  # another program's ``pairs``: not ours to adopt
        return
    for table in _UNPREFIXED:
        cur.execute(f"INSERT INTO flora_label_{table} SELECT * FROM {table}")


class _Cursor:
    """A DB-API cursor that writes qmark SQL in the backend's paramstyle (sqlite: ?, psycopg2: %s)."""

    def __init__(self, cur: Any, sql: Any):
        self._cur, self._sql = cur, sql

    def execute(self, stmt: str, params: Sequence[Any] = ()) -> None:
        self._cur.execute(self._sql(stmt), tuple(params))

    def fetchone(self) -> Any:
        return self._cur.fetchone()

    def fetchall(self) -> list[Any]:
        return list(self._cur.fetchall())

    def insert(self, stmt: str, params: Sequence[Any] = ()) -> bool:
        """Run an ``INSERT ... ON CONFLICT DO NOTHING``; True when it stored its row."""
        self.execute(stmt, params)
        return int(self._cur.rowcount) == 1

    def select_in(self, stmt: str, values: list[str], chunk: int = 500) -> list[Any]:
        """``stmt`` with its ``IN ({})`` filled with ``values``, in chunks (sqlite caps bound parameters)."""
        out: list[Any] = []
        for i in range(0, len(values), chunk):
            part = values[i:i + chunk]
            self.execute(stmt.format(", ".join("?" * len(part))), part)
            out.extend(self.fetchall())
        return out
