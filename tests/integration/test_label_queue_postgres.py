"""The label queue's contract on a real Postgres server (a fresh database per test, dropped after).

What it proves, for both spellings of the URL (``postgresql://`` and SQLAlchemy's ``postgresql+psycopg2://``):
reopening a study needs its budget, and two writers may open one new study at once; enqueue is idempotent per id
and refuses other segments under a known id; the budget holds, also when two writers queue rounds at the same
moment; a pair is answered at most once, also when two connections or two processes answer it at the same moment;
timeouts are stored but an earlier answer wins;
``next_pair`` serves in (round, index) order and latency is measured from the serving; the newest study is listed
first; a HumanOracle over the queue returns the answers another thread gives; and the queue can live in the
database of a sweep's Optuna storage without breaking either.

The races are made deterministic instead of left to timing: the first writer is held right after one statement of
its transaction (patched into the queue's cursor wrapper) while the second writer runs.
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("psycopg2")

from flora.config import OracleConfig  # noqa: E402
from flora.errors import BudgetExceeded, DataError  # noqa: E402
from flora.preferences import label_queue as lq  # noqa: E402
from flora.preferences.human import HumanOracle  # noqa: E402
from flora.preferences.label_queue import LabelQueue, pair_id  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
SEGS = [{"first": {"episode": i, "start": 0}, "second": {"episode": i + 1, "start": 5}} for i in range(4)]


@pytest.fixture(params=["postgresql://", "postgresql+psycopg2://"])
def url(request, label_database):
    return label_database.replace("postgresql://", request.param, 1)


@pytest.fixture
def q(url):
    queue = LabelQueue(url)
    yield queue
    queue.close()


class Hold:
    """Holds one thread's transaction right after the first statement that contains ``marker``, until released."""

    def __init__(self, monkeypatch, marker: str):
        self.marker, self.reached, self.go, self.thread = marker, threading.Event(), threading.Event(), None
        original = lq._Cursor.execute

        def execute(cur, stmt, params=()):
            original(cur, stmt, params)
            if threading.current_thread() is self.thread and marker in stmt and not self.reached.is_set():
                self.reached.set()
                self.go.wait(10)

        monkeypatch.setattr(lq._Cursor, "execute", execute)


def race(hold: Hold, first, second) -> list:
    """``first`` held inside its transaction, ``second`` run meanwhile (it may block on a lock), then both finish;
    each one's result or exception, in that order."""
    out: list = [None, None]

    def run(k, fn):
        try:
            out[k] = fn()
        except Exception as exc:  # noqa: BLE001 - the test asserts on it
            out[k] = exc

    t1 = threading.Thread(target=run, args=(0, first), daemon=True)
    hold.thread = t1
    t1.start()
    assert hold.reached.wait(10), f"the first writer never ran a statement with {hold.marker!r}"
    t2 = threading.Thread(target=run, args=(1, second), daemon=True)
    t2.start()
    t2.join(0.5)  # done, or blocked behind the first writer's lock (either is correct)
    hold.go.set()
    t1.join(20)
    t2.join(20)
    assert not t1.is_alive() and not t2.is_alive(), "a writer hangs"
    return out


def test_reopening_a_study_needs_its_budget_and_enqueue_is_idempotent(q, url):
    q.open_study("s", 6, "walker-walk", "upright")
    LabelQueue(url).open_study("s", 6)  # a restarted trial, another connection: fine
    with pytest.raises(DataError, match="budget"):
        LabelQueue(url).open_study("s", 7)
    with pytest.raises(DataError, match="open_study"):
        q.enqueue("nobody", 0, SEGS[:1])
    ids = q.enqueue("s", 0, SEGS[:3])
    assert ids == [pair_id("s", 0, i) for i in range(3)]
    assert LabelQueue(url).enqueue("s", 0, SEGS[:3]) == ids  # the same round again: nothing new
    assert (q.study_info("s")["budget"], q.study_info("s")["asked"]) == (6, 3)
    with pytest.raises(DataError, match="other segments"):
        q.enqueue("s", 0, [SEGS[3], *SEGS[1:3]])
    assert q.pair(ids[0]).segment == SEGS[0]  # the refused round changed nothing
    info = q.study_info("s")
    assert (info["asked"], info["waiting"], info["remaining"], info["env"]) == (3, 3, 3, "walker-walk")


def test_two_writers_opening_one_new_study_at_once_both_succeed(q, url, monkeypatch):
    other = LabelQueue(url)  # e.g. a trial and its retry, started together
    hold = Hold(monkeypatch, "budget")  # the first writer has looked the study up (or stored it) and waits
    assert race(hold, lambda: q.open_study("s", 3), lambda: other.open_study("s", 3)) == [None, None]
    assert q.study_info("s")["budget"] == 3


def test_the_budget_is_checked_and_a_refused_round_writes_nothing(q):
    q.open_study("s", 4)
    q.enqueue("s", 0, SEGS[:3])
    with pytest.raises(BudgetExceeded):
        q.enqueue("s", 1, SEGS[:2])
    assert q.study_info("s")["asked"] == 3 and q.pair(pair_id("s", 1, 0)) is None
    q.enqueue("s", 1, SEGS[:1])  # what still fits is queued
    assert q.study_info("s")["remaining"] == 0


def test_two_writers_queueing_at_once_never_overspend_the_budget(q, url, monkeypatch):
    q.open_study("s", 4)
    other = LabelQueue(url)
    hold = Hold(monkeypatch, "COUNT(")  # the first writer has counted the asked pairs and is about to insert
    out = race(hold, lambda: q.enqueue("s", 0, SEGS[:3]), lambda: other.enqueue("s", 1, SEGS[:3]))
    assert q.study_info("s")["asked"] <= 4, f"the budget of 4 was overspent: {out}"
    assert sum(isinstance(o, list) for o in out) == 1 and sum(isinstance(o, BudgetExceeded) for o in out) == 1, out


def test_a_pair_is_answered_once_and_a_timeout_never_overrides_an_answer(q):
    q.open_study("s", 4)
    a, b, c = q.enqueue("s", 0, SEGS[:3])
    assert q.answer(a, "left", "ada") is True
    assert q.answer(a, "right", "bob") is False  # the first answer stays
    with pytest.raises(DataError):
        q.answer("nope", "left", "ada")
    with pytest.raises(DataError):
        q.answer(b, "maybe", "ada")
    got = q.expire([a, b])
    assert (got[a].label, got[a].annotator, got[a].timed_out) == ("left", "ada", False)
    assert (got[b].label, got[b].timed_out, got[b].annotator) == ("skip", True, "")
    assert q.answer(b, "right", "late") is False  # a late click cannot change a round the trial used
    assert set(q.answers([a, b, c])) == {a, b} and q.expire([a, b]) == got  # expiring again changes nothing
    info = q.study_info("s")
    assert (info["answered"], info["waiting"]) == (2, 1)


def test_next_pair_serves_in_round_then_index_order_and_latency_counts_from_serving(q):
    q.open_study("s", 4)
    q.enqueue("s", 1, SEGS[2:4])  # round 1 queued before round 0 (a restarted trial re-asks in any order)
    q.enqueue("s", 0, SEGS[:2])
    order = []
    for _ in range(4):
        p = q.next_pair("s")
        order.append((p.round, p.index))
        assert p.segment == SEGS[2 * p.round + p.index]
        if len(order) == 2:
            time.sleep(0.4)
        assert q.answer(p.pair_id, "equal", "ada")
    assert order == [(0, 0), (0, 1), (1, 0), (1, 1)] and q.next_pair("s") is None
    lat = q.answers([pair_id("s", 0, 1), pair_id("s", 1, 0)])
    # stored times keep sub-second precision: a latency is the seconds between serving and answering
    assert 0.4 <= lat[pair_id("s", 0, 1)].latency_s < 5.0, lat
    assert 0.0 <= lat[pair_id("s", 1, 0)].latency_s < 0.4, lat


def test_studies_are_listed_newest_first(q):
    for name in ("older", "newer"):
        q.open_study(name, 1)
        time.sleep(0.05)
    assert q.studies() == ["newer", "older"]


def test_two_connections_answering_one_pair_at_once_one_wins(q, url, monkeypatch):
    q.open_study("s", 2)
    (pid,) = q.enqueue("s", 0, SEGS[:1])
    other = LabelQueue(url)
    hold = Hold(monkeypatch, "answers")  # the first page is inside its answer's transaction
    out = race(hold, lambda: q.answer(pid, "left", "ada"), lambda: other.answer(pid, "right", "bob"))
    assert sorted(out, key=repr) == [False, True], out  # no exception, exactly one winner
    winner = ("ada", "left") if out[0] else ("bob", "right")
    stored = q.answers([pid])[pid]
    assert (stored.annotator, stored.label) == winner


ANSWER_IN_ANOTHER_PROCESS = """
import sys
from flora.preferences import label_queue as lq
queue = lq.LabelQueue(sys.argv[1])  # built before the hook: its schema statements name the tables too
original = lq._Cursor.execute
def execute(cur, stmt, params=()):
    original(cur, stmt, params)
    if "answers" in stmt and not getattr(lq, "held", False):
        lq.held = True
        print("held", flush=True)
        sys.stdin.readline()
lq._Cursor.execute = execute
try:
    print("result", queue.answer(sys.argv[2], "left", "proc"), flush=True)
except Exception as exc:
    print("error", type(exc).__name__, str(exc).splitlines()[0], flush=True)
"""


def test_two_processes_answering_one_pair_at_once_one_wins(q, url):
    q.open_study("s", 2)
    (pid,) = q.enqueue("s", 0, SEGS[:1])
    proc = subprocess.Popen([sys.executable, "-c", ANSWER_IN_ANOTHER_PROCESS, url, pid], cwd=ROOT, text=True,
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        assert proc.stdout.readline().strip() == "held", proc.stderr.read()
        mine: list = []
        here = threading.Thread(target=lambda: mine.append(LabelQueue(url).answer(pid, "right", "here")))
        here.start()
        here.join(0.5)  # answered, or blocked behind the other process's insert
        proc.stdin.write("go\n")
        proc.stdin.flush()
        theirs = proc.stdout.readline().split()
        here.join(20)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(10)
    assert theirs[0] == "result", theirs
    assert sorted([mine[0], theirs[1] == "True"]) == [False, True], (mine, theirs)
    assert q.answers([pid])[pid].annotator == ("here" if mine[0] else "proc")


def test_a_human_oracle_over_postgres_gets_the_answers_of_another_thread(url):
    from tests.unit.test_human_oracle import INFO, Annotator, pairs

    cfg = OracleConfig(kind="human", queue=url, timeout_s=20.0, poll_s=0.01)
    o = HumanOracle(cfg, 10, LabelQueue(url), "s", INFO)
    ann = Annotator(url, "s", ["left", "right", "equal", "skip"])
    ann.start()
    out = o.label(pairs(4))
    ann.join(5)
    np.testing.assert_array_equal(out.skipped, [False, False, False, True])
    np.testing.assert_array_equal(out.label[:3], [0.0, 1.0, 0.5])
    assert not out.timed_out.any() and (o.used, o.answered, o.skipped) == (4, 3, 1)
    assert [p.pair_id for p in ann.done] == [pair_id("s", 0, i) for i in range(4)]
    assert ann.done[0].segment["bank_hash"] == INFO["bank_hash"]


def test_the_queue_lives_beside_a_sweeps_optuna_storage(label_database):
    """A sweep whose storage is Postgres may keep its label queue in the same database: Optuna has a table named
    ``studies`` too, so the two must not share table names."""
    optuna = pytest.importorskip("optuna")
    storage = label_database.replace("postgresql://", "postgresql+psycopg2://", 1)
    study = optuna.create_study(study_name="sweep", storage=storage)
    study.optimize(lambda t: t.suggest_float("x", 0, 1), n_trials=2)
    q = LabelQueue(storage)
    q.open_study("trial-0", 2)
    (pid,) = q.enqueue("trial-0", 0, SEGS[:1])
    assert q.answer(pid, "left", "ada") and q.studies() == ["trial-0"]
    again = optuna.load_study(study_name="sweep", storage=storage)
    assert len(again.trials) == 2 and optuna.get_all_study_names(storage) == ["sweep"]


def test_gold_pairs_cost_no_budget_and_each_annotator_answers_each_once(q):
    from flora.preferences.agreement import summarise

    q.open_study("s", 2)
    ids = q.enqueue("s", 0, SEGS[:3], gold={1: "left"})  # two ordinary pairs and one gold pair: within budget 2
    assert q.study_info("s")["asked"] == 2 and q.study_info("s")["gold"] == 1
    assert q.answer(ids[1], "left", "ann") and q.answer(ids[1], "right", "bob")
    assert not q.answer(ids[1], "left", "bob")  # bob's second answer of the same gold pair is refused
    assert q.answers([ids[1]])[ids[1]].label == "left"  # the first answer stays the pair's answer
    assert q.next_pair("s", "ann").pair_id == ids[0]  # the ordinary pairs still wait for someone
    m = summarise(q.annotations("s"))
    assert m["human/gold_agreement"] == 0.5 and m["human/inter_annotator_agreement"] == 0.0


def test_a_postgres_sweep_queues_human_pairs_in_its_own_database(label_database, monkeypatch):
    """``flora sweep run`` with a Postgres storage: trials with ``oracle.queue: ''`` queue there (through the
    environment, so no password reaches the config or MLflow), and the environment is put back afterwards."""
    from sweeps.cli import _default_label_queue

    monkeypatch.delenv(lq.QUEUE_ENV, raising=False)
    restore = _default_label_queue(label_database)
    try:
        assert lq.resolve_url("") == label_database
        o = HumanOracle(OracleConfig(kind="human"), 2, LabelQueue(""), "sweep-trial")
        assert LabelQueue(label_database).studies() == ["sweep-trial"] and o.remaining == 2
    finally:
        restore()
    assert lq.QUEUE_ENV not in __import__("os").environ
    _default_label_queue("sqlite:///optuna.db")()  # a sqlite storage changes nothing
    monkeypatch.setenv(lq.QUEUE_ENV, "/elsewhere.sqlite")
    _default_label_queue(label_database)
    assert lq.resolve_url("") == "/elsewhere.sqlite"  # an explicit queue wins


def test_a_queue_password_never_becomes_an_mlflow_param():
    from flora.config import trial_config
    from orchestration.tracking import trial_params

    url = "postgresql+psycopg2://flora:s3cret@db.example:5432/labels"
    cfg = trial_config({"oracle": {"kind": "human", "queue": url}})
    params = trial_params([cfg])
    assert params["oracle.queue"] == "postgresql+psycopg2://flora:***@db.example:5432/labels"
    assert "s3cret" not in repr(params)
