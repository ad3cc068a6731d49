"""flora.progress: where long builds report how far they are, and that those reports never pose as metrics."""

from __future__ import annotations

import pytest

from flora.progress import Meter, work
from orchestration.executors import split_work, work_reporter


def test_a_callback_hears_the_start_every_nth_unit_and_the_end():
    heard = []
    with work(lambda *a: heard.append(a), "collect walker-walk", 10, every=3) as m:
        for _ in range(10):
            m.update(1)
    assert heard == [("collect walker-walk", d, 10) for d in (0, 3, 6, 9, 10)]


def test_a_failed_build_is_not_reported_complete():
    heard = []
    with pytest.raises(RuntimeError):
        with work(lambda *a: heard.append(a), "pretrain", 4) as m:
            m.update(1)
            raise RuntimeError("boom")
    assert heard == [("pretrain", 0, 4), ("pretrain", 1, 4)]


def test_false_reports_nothing_and_true_draws_a_bar(capsys):
    m = Meter(False, "x", 3)
    m.update(3)
    m.close()
    assert capsys.readouterr().err == ""
    with work(True, "collect cheetah-run", 5, unit="step") as bar:
        bar.update(5)
    assert "collect cheetah-run" in capsys.readouterr().err


def test_a_resumed_meter_starts_where_it_was_and_never_passes_its_total():
    heard = []
    m = Meter(lambda *a: heard.append(a), "train", 100, initial=40, every=1)
    m.update(80)
    m.close()
    assert heard == [("train", 40, 100), ("train", 100, 100)]


class _Sink:
    def __init__(self):
        self.records = []

    def log(self, metrics, step):
        self.records.append((step, dict(metrics)))


def test_work_reports_ride_the_metric_channel_and_split_off_again():
    sink = _Sink()
    report = work_reporter(sink, every_s=3600.0)  # only the first and last of a stage get through
    for done in range(0, 101, 10):
        report("collect walker-walk", done, 100)
    assert [s for s, _ in sink.records] == [0, 100]
    work_part, rest = split_work({**sink.records[-1][1], "pref_acc/target": 0.8})
    assert work_part == {"collect walker-walk": (100, 100)}
    assert rest == {"pref_acc/target": 0.8}
    assert split_work({"pref_acc/target": 0.8, "work_s": 1.0}) == ({}, {"pref_acc/target": 0.8, "work_s": 1.0})
