"""Gold pairs and the annotators' measurements: gold pairs hide among a round's pairs, cost no budget, never reach
the loop, are shown to every annotator once, and the agreement numbers are the hand-computed ones."""

from __future__ import annotations

import sqlite3
import threading
import time

import numpy as np
import pytest

from flora.config import OracleConfig
from flora.preferences import agreement
from flora.preferences.human import HumanOracle
from flora.preferences.label_queue import Annotation, LabelQueue
from flora.types import PairBatch, SegmentBatch

INFO = {"bank_path": "/banks/walker.npz", "bank_hash": "ab" * 32, "env": "walker-walk", "style": "upright"}


def pairs(b: int, first_return: float, second_return: float, length: int = 4, start: int = 0) -> PairBatch:
    """b pairs whose first/second segments have these target returns (original only), told apart by start step."""
    def seg(ret: float, offset: int) -> SegmentBatch:
        return SegmentBatch(np.zeros((b, length, 3), np.float32), np.zeros((b, length, 2), np.float32),
                            np.full((b, length), ret / length, np.float32), np.zeros((b, length), np.float32),
                            np.arange(b) + offset, np.arange(start, start + b))

    return PairBatch(seg(first_return, 0), seg(second_return, 100))


def make(tmp_path, gold_per_round=2, budget=6, gold_rounds=3, seed=0):
    cfg = OracleConfig(kind="human", queue=str(tmp_path / "q.sqlite"), timeout_s=10.0, poll_s=0.005,
                       gold=gold_per_round)
    gold = pairs(gold_per_round * gold_rounds, 100.0, 0.0, start=500)  # the target prefers the first: 'left'
    return HumanOracle(cfg, budget, LabelQueue(cfg.queue), "s", INFO, gold=gold, seed=seed)


def answer_all(queue: LabelQueue, label_of, annotator="ann", stop=None):
    """Answers every pair served to ``annotator`` with ``label_of(pair)`` until ``stop`` is set."""
    while not stop.is_set():
        p = queue.next_pair("s", annotator)
        if p is None:
            time.sleep(0.002)
            continue
        queue.answer(p.pair_id, label_of(p), annotator)


def run_round(o: HumanOracle, batch: PairBatch, label_of, annotator="ann"):
    stop = threading.Event()
    t = threading.Thread(target=answer_all, args=(LabelQueue(o.queue.url), label_of, annotator, stop), daemon=True)
    t.start()
    try:
        return o.label(batch)
    finally:
        stop.set()
        t.join(5)


def is_gold(p) -> bool:
    return p.segment["first"]["start"] >= 500


def test_gold_pairs_are_mixed_in_cost_no_budget_and_never_reach_the_loop(tmp_path):
    o = make(tmp_path)
    # ordinary pairs: the person says 'right'; gold pairs: 'left', so a leak of a gold answer shows as a 0 label
    labels = run_round(o, pairs(3, 0.0, 1.0), lambda p: "left" if is_gold(p) else "right")
    np.testing.assert_array_equal(labels.label, np.ones(3, np.float32))
    assert o.used == 3 and o.remaining == 3 and o.gold_asked == 2
    info = o.queue.study_info("s")
    assert info["asked"] == 3 and info["gold"] == 2 and info["remaining"] == 3 and info["waiting"] == 0
    con = sqlite3.connect(o.queue.url)
    idx = [i for (i,) in con.execute("SELECT p.idx FROM flora_label_pairs p JOIN flora_label_gold g "
                                     "ON g.pair_id = p.pair_id ORDER BY p.idx")]
    assert len(idx) == 2 and idx != [3, 4]  # not simply appended after the round's own pairs (seed 0)
    # the second round uses the next gold pairs, and the whole budget still fits
    run_round(o, pairs(3, 0.0, 1.0, start=50), lambda p: "left" if is_gold(p) else "right")
    assert o.used == 6 and o.gold_asked == 4 and o.queue.study_info("s")["gold"] == 4


def test_a_restarted_trial_draws_the_same_gold_positions(tmp_path):
    o = make(tmp_path)
    run_round(o, pairs(3, 0.0, 1.0), lambda p: "left" if is_gold(p) else "right")
    again = make(tmp_path)  # the same config: same study and seed. Other gold positions would put other segments
    labels = again.label(pairs(3, 0.0, 1.0))  # under the same ids (a DataError); no one answers: stored answers only
    np.testing.assert_array_equal(labels.label, np.ones(3, np.float32))
    assert not labels.skipped.any() and again.queue.study_info("s")["asked"] == 3
    other = make(tmp_path, seed=1)  # another seed would move the gold pairs: refused, not silently re-asked
    with pytest.raises(Exception, match="other segments"):
        other.label(pairs(3, 0.0, 1.0))


def test_every_annotator_sees_each_gold_pair_once_and_ordinary_pairs_once_in_all(tmp_path):
    o = make(tmp_path)
    run_round(o, pairs(3, 0.0, 1.0), lambda p: "left" if is_gold(p) else "right", annotator="ann")
    q = o.queue
    assert q.next_pair("s", "ann") is None  # ann has answered everything
    seen = []
    while (p := q.next_pair("s", "bob")) is not None:
        assert is_gold(p)  # bob is shown only the gold pairs; the ordinary ones are answered
        assert q.answer(p.pair_id, "right", "bob")  # bob disagrees with the target and with ann
        assert not q.answer(p.pair_id, "right", "bob")  # once per annotator
        seen.append(p.pair_id)
    assert len(seen) == 2 and q.next_pair("s", "") is None
    m = o.summary()
    assert m["human/annotators"] == 2 and m["human/gold_answers"] == 4
    assert m["human/gold_agreement"] == 0.5  # ann 2/2, bob 0/2
    assert m["human/annotator/ann/gold_agreement"] == 1.0 and m["human/annotator/bob/gold_agreement"] == 0.0
    assert m["human/inter_annotator_agreement"] == 0.0 and m["human/inter_annotator_comparisons"] == 2
    assert m["human/inter_annotator_kappa"] == 0.0  # chance agreement is 0 too (always left vs always right)
    assert m["human/target_agreement"] == 1.0  # the ordinary pairs' target prefers the second: 'right' agrees
    assert m["human/answers"] == 3 + 4 and m["human/latency_s_median"] >= 0.0
    assert m["human/gold_asked"] == 2 and m["human/timed_out"] == 0


def test_a_timeout_leaves_gold_pairs_out_of_the_labels_and_the_metrics(tmp_path):
    cfg = OracleConfig(kind="human", queue=str(tmp_path / "q.sqlite"), timeout_s=0.05, poll_s=0.01, gold=2)
    o = HumanOracle(cfg, 4, LabelQueue(cfg.queue), "s", INFO, gold=pairs(2, 5.0, 0.0, start=500))
    labels = o.label(pairs(2, 0.0, 1.0))
    assert labels.skipped.all() and labels.timed_out.sum() == 2 and o.used == 2
    m = o.summary()
    assert m["human/answers"] == 0 and "human/gold_agreement" not in m and m["human/timed_out"] == 2


def test_gold_pairs_are_the_widest_margins():
    batch = pairs(5, 0.0, 0.0)
    margins = np.array([1.0, -7.0, 3.0, 0.5, 6.0], np.float32)
    batch = PairBatch(batch.first, SegmentBatch(batch.second.obs, batch.second.act,
                                                np.repeat(margins[:, None] / 4, 4, axis=1), batch.second.style,
                                                batch.second.episode, batch.second.start))
    picked = agreement.widest_margin(batch, 2, style_weight=1.0)
    r1, r2 = agreement.target_returns(picked, 1.0)
    np.testing.assert_allclose(r2 - r1, [-7.0, 6.0], rtol=1e-6)
    assert agreement.target_label(picked, 1.0) == ["left", "right"]


def ann(pid, who, label, expected="left", latency=1.0):
    return Annotation(pid, who, label, latency, expected)


def test_cohen_and_light_kappa_match_hand_computation():
    # two annotators, 4 items: a = L L R R, b = L R R R. p_o = 3/4; chance = (2/4)(1/4) + (2/4)(3/4) = 1/2
    a, b = ["left", "left", "right", "right"], ["left", "right", "right", "right"]
    assert agreement.cohen_kappa(a, b) == pytest.approx((0.75 - 0.5) / 0.5)
    gold = [ann(f"p{i}", "a", x) for i, x in enumerate(a)] + [ann(f"p{i}", "b", x) for i, x in enumerate(b)]
    gold += [ann("p0", "c", "skip")]  # a skip is no opinion: it neither agrees nor disagrees
    m = agreement.inter_annotator(gold)
    assert m["human/inter_annotator_agreement"] == 0.75 and m["human/inter_annotator_comparisons"] == 4
    assert m["human/inter_annotator_kappa"] == pytest.approx(0.5)
    assert agreement.inter_annotator([ann("p0", "a", "left")]) == {}  # one annotator: nothing to compare
    same = agreement.inter_annotator([ann("p0", "a", "left"), ann("p0", "b", "left")])
    assert same["human/inter_annotator_agreement"] == 1.0
    assert "human/inter_annotator_kappa" not in same  # both always said one same label: kappa is undefined


def test_summary_latency_and_names():
    rows = [ann("p0", "Ann Lee", "left", None, 2.0), ann("p1", "Ann Lee", "right", None, 4.0),
            ann("p2", "x/y", "equal", "left", 10.0)]
    m = agreement.summarise(rows, target=[("Ann Lee", True), ("Ann Lee", False)])
    assert m["human/latency_s_median"] == 4.0 and m["human/latency_s_p90"] == pytest.approx(8.8)
    assert m["human/gold_agreement"] == 0.0  # 'equal' on a wide-margin pair is a disagreement
    assert m["human/annotator/Ann Lee/target_agreement"] == 0.5
    assert m["human/annotator/x_y/answers"] == 1  # no '/' inside a name's part of the key



def test_flora_label_agreement_reads_the_queue_alone(tmp_path, capsys):
    import json

    from flora_cli.main import main

    q = LabelQueue(str(tmp_path / "q.sqlite"))
    q.open_study("s", 2)
    ids = q.enqueue("s", 0, [{"a": 1}, {"a": 2}, {"a": 3}], gold={1: "left"})
    assert q.answer(ids[0], "right", "ann") and q.answer(ids[1], "left", "ann")
    assert q.answer(ids[1], "left", "bob")  # bob labels the gold pair after ann (the trial may be over)
    assert main(["label", "agreement", "--queue", q.url, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["study"] == "s" and out["human/gold_agreement"] == 1.0
    assert out["human/inter_annotator_agreement"] == 1.0 and out["human/answers"] == 3
    assert main(["label", "agreement", "--queue", q.url, "--study", "nope"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "'nope'" in err and "Traceback" not in err


def test_gold_pairs_are_refused_where_they_are_not_built():
    from flora.config import trial_config
    from flora.errors import ConfigError

    with pytest.raises(ConfigError, match="oracle.gold"):
        trial_config({"mode": "online", "oracle": {"kind": "human", "gold": 2}})
    trial_config({"oracle": {"gold": 2}})  # a scripted trial never reads it (a sweep may search oracle.kind)
