"""HumanOracle and its label queue: the scripted teacher's contract, with answers that come from another thread."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from flora.config import OracleConfig, trial_config
from flora.errors import BudgetExceeded, DataError
from flora.preferences.human import HumanOracle
from flora.preferences.label_queue import LabelQueue, pair_id
from flora.roles import OracleSpec, build_oracle
from flora.types import PairBatch, SegmentBatch

INFO = {"bank_path": "/banks/walker.npz", "bank_hash": "ab" * 32, "env": "walker-walk", "style": "upright"}


def pairs(b: int, length: int = 4, seed: int = 0) -> PairBatch:
    rng = np.random.default_rng(seed)

    def seg() -> SegmentBatch:
        return SegmentBatch(rng.normal(size=(b, length, 3)).astype(np.float32),
                            rng.uniform(-1, 1, size=(b, length, 2)).astype(np.float32),
                            np.zeros((b, length), np.float32), np.zeros((b, length), np.float32),
                            rng.integers(0, 9, b), rng.integers(0, 100, b))

    return PairBatch(seg(), seg())


def oracle(tmp_path, budget=10, timeout_s=5.0, study="s", **kw) -> HumanOracle:
    cfg = OracleConfig(kind="human", queue=str(tmp_path / "q.sqlite"), timeout_s=timeout_s, poll_s=0.01)
    return HumanOracle(cfg, budget, LabelQueue(cfg.queue), study, INFO, **kw)


class Annotator(threading.Thread):
    """The labelling server's side: answers every pair of ``study`` that waits, in queue order, from ``labels``."""

    def __init__(self, url: str, study: str, labels: list[str]):
        super().__init__(daemon=True)
        self.queue, self.study, self.labels, self.done = LabelQueue(url), study, list(labels), []
        self.stop = threading.Event()

    def run(self) -> None:
        while self.labels and not self.stop.is_set():
            p = self.queue.next_pair(self.study)
            if p is None:
                time.sleep(0.005)
                continue
            assert self.queue.answer(p.pair_id, self.labels.pop(0), "ann")
            self.done.append(p)


def test_answers_from_another_thread_reach_the_loop_as_labels(tmp_path):
    o = oracle(tmp_path)
    o.set_thresholds(1.0, 4, 10)  # a no-op, as the contract allows
    ann = Annotator(o.queue.url, "s", ["left", "right", "equal", "skip"])
    ann.start()
    p = pairs(4)
    out = o.label(p)
    ann.join(5)
    np.testing.assert_array_equal(out.skipped, [False, False, False, True])
    np.testing.assert_array_equal(out.label[:3], [0.0, 1.0, 0.5])  # y = P(second preferred): right = second
    assert np.isnan(out.label[3])
    assert (o.used, o.remaining, o.answered, o.skipped, o.timed_out) == (4, 6, 3, 1, 0)
    # the queued pairs carry what a renderer needs: the bank's identity, episode ids and start steps
    seg = ann.done[0].segment
    assert seg["bank_hash"] == INFO["bank_hash"] and seg["length"] == 4
    assert seg["first"] == {"episode": int(p.first.episode[0]), "start": int(p.first.start[0])}
    assert seg["second"] == {"episode": int(p.second.episode[0]), "start": int(p.second.start[0])}
    assert ann.done[0].pair_id == pair_id("s", 0, 0)


def test_a_timeout_reports_skipped_and_still_charges_the_budget(tmp_path):
    o = oracle(tmp_path, timeout_s=0.2)
    ann = Annotator(o.queue.url, "s", ["right"])  # answers one pair of three, then nobody
    ann.start()
    out = o.label(pairs(3))
    assert list(out.skipped) == [False, True, True] and out.label[0] == 1.0
    assert list(out.timed_out) == [False, True, True]
    assert (o.used, o.remaining, o.timed_out, o.skipped) == (3, 7, 2, 2)
    # the timeouts are stored: a late click cannot change the round the trial already used
    late = o.queue.next_pair("s")
    assert late is None
    assert not o.queue.answer(pair_id("s", 0, 1), "left", "late")
    assert o.queue.study_info("s")["waiting"] == 0


def test_a_restarted_trial_reasks_nothing_and_gets_the_stored_answers(tmp_path):
    first = oracle(tmp_path)
    ann = Annotator(first.queue.url, "s", ["left", "right", "equal"])
    ann.start()
    p0, p1 = pairs(3, seed=1), pairs(2, seed=2)
    out0 = first.label(p0)
    ann.join(5)
    # the trial dies while waiting for round 1: nobody answers, it times out quickly here
    first.cfg = OracleConfig(kind="human", queue=first.cfg.queue, timeout_s=0.05, poll_s=0.01)
    out1 = first.label(p1)
    assert out1.skipped.all()

    again = oracle(tmp_path, timeout_s=0.05)  # a new process on the same queue file, the same study
    asked_before = again.queue.study_info("s")["asked"]
    r0, r1 = again.label(p0), again.label(p1)
    np.testing.assert_array_equal(r0.label, out0.label)
    np.testing.assert_array_equal(r1.skipped, out1.skipped)
    assert again.queue.study_info("s")["asked"] == asked_before == 5  # no new pair was queued
    assert again.queue.next_pair("s") is None  # and nothing waits for a person
    assert again.used == 5
    # other segments under a known id are refused, never answered with a stale label
    with pytest.raises(DataError, match="other segments"):
        oracle(tmp_path).label(pairs(3, seed=9))


def test_budget_exceeded_changes_nothing(tmp_path):
    o = oracle(tmp_path, budget=3)
    with pytest.raises(BudgetExceeded):
        o.label(pairs(4))
    assert (o.used, o.remaining) == (0, 3)
    assert o.queue.study_info("s")["asked"] == 0  # nothing was queued
    # the queue enforces the study's budget on its own too (another process cannot overspend it)
    with pytest.raises(BudgetExceeded):
        o.queue.enqueue("s", 7, [{"x": i} for i in range(4)])
    assert o.queue.study_info("s")["asked"] == 0
    with pytest.raises(DataError, match="budget"):
        LabelQueue(o.queue.url).open_study("s", 5)


def test_build_oracle_builds_the_human_one_from_a_spec(tmp_path):
    cfg = OracleConfig(kind="human", queue=str(tmp_path / "q.sqlite"), timeout_s=1.0)
    o = build_oracle(OracleSpec(cfg, 5, 0, 1.0, study="trial-7", **INFO))
    assert isinstance(o, HumanOracle) and o.study == "trial-7" and o.info == INFO and o.remaining == 5
    # no study given: a hash of the spec, the same for the same spec
    a = build_oracle(OracleSpec(cfg, 5, 0, 1.0))
    assert a.study == build_oracle(OracleSpec(cfg, 5, 0, 1.0)).study != build_oracle(OracleSpec(cfg, 6, 0, 1.0)).study


def test_scripted_trials_keep_their_keys_and_psi0_is_always_scripted():
    from flora.config import flatten, teacher_dict, to_dict
    from flora.pretrain import psi0_teacher_spec

    c = trial_config()
    assert teacher_dict(c.oracle) == {k: v for k, v in to_dict(c.oracle).items()
                                      if k in ("beta", "gamma", "eps_mistake", "eps_skip", "eps_equal")}
    read = {k for k in flatten(to_dict(c)) if k not in c.unread_fields()}
    assert not {k for k in read if k.startswith("oracle.")} - {f"oracle.{k}" for k in teacher_dict(c.oracle)}
    h = trial_config(**{"oracle.kind": "human", "oracle.timeout_s": 10.0})
    assert {"oracle.kind", "oracle.timeout_s"} <= {k for k in flatten(to_dict(h)) if k not in h.unread_fields()}
    assert psi0_teacher_spec(h.oracle, 5, 0).oracle.kind == "scripted"


def test_a_queue_written_before_the_table_prefix_keeps_its_answers(tmp_path):
    """Queues made before the tables were prefixed (``flora_label_``) had bare ``studies``/``pairs``/``answers``:
    opened now, their studies, pairs and answers are all there, and nothing is asked again."""
    import sqlite3

    path = tmp_path / "old.sqlite"
    con = sqlite3.connect(path)
    con.executescript("""
        CREATE TABLE studies (study TEXT PRIMARY KEY, budget INTEGER NOT NULL, env TEXT NOT NULL,
            style TEXT NOT NULL, created REAL NOT NULL);
        CREATE TABLE pairs (pair_id TEXT PRIMARY KEY, study TEXT NOT NULL REFERENCES studies(study),
            round INTEGER NOT NULL, idx INTEGER NOT NULL, segment TEXT NOT NULL, asked_at REAL NOT NULL,
            served_at REAL, UNIQUE (study, round, idx));
        CREATE TABLE answers (pair_id TEXT PRIMARY KEY REFERENCES pairs(pair_id), label TEXT NOT NULL,
            annotator TEXT NOT NULL, latency_s REAL, answered_at REAL NOT NULL, timed_out INTEGER NOT NULL DEFAULT 0);
    """)
    pid = pair_id("s", 0, 0)
    con.execute("INSERT INTO studies VALUES ('s', 3, 'walker-walk', 'upright', 1.0)")
    con.execute("INSERT INTO pairs VALUES (?, 's', 0, 0, '{}', 1.0, NULL)", (pid,))
    con.execute("INSERT INTO answers VALUES (?, 'right', 'ann', 2.0, 3.0, 0)", (pid,))
    con.commit()
    con.close()
    q = LabelQueue(str(path))
    assert q.studies() == ["s"] and q.answers([pid])[pid].label == "right"
    assert q.study_info("s")["asked"] == 1 and q.enqueue("s", 0, [{}]) == [pid]  # the same pair, not a new one
    assert len(LabelQueue(str(path)).studies()) == 1  # adopted once: a second open copies nothing again
