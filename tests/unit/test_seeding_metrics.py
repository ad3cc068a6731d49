"""Seed derivation (flora/seeding.py) and metric sinks (flora/metrics.py)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from flora.metrics import FanoutSink, JsonlSink, MemorySink, MetricSink, NullSink
from flora.seeding import child_seed, make_rng


# Pinned values: if derivation changes, every trial's random streams silently change with it.
PINNED = [1363463845, 2991341631]


def test_child_seed_is_pinned():
    assert [child_seed(0, "oracle"), child_seed(7, "env", 3)] == PINNED


def test_child_seed_same_in_a_fresh_process_with_another_hash_seed():
    code = "from flora.seeding import child_seed; print(child_seed(0, 'oracle'), child_seed(7, 'env', 3))"
    env = dict(os.environ, PYTHONHASHSEED="12345")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert [int(v) for v in out.stdout.split()] == PINNED


def test_child_seed_keys_are_typed_and_unambiguous():
    seeds = {child_seed(0, 1), child_seed(0, "1"), child_seed(0, "a", "b"), child_seed(0, "ab"), child_seed(1, 0),
             child_seed(0), child_seed(0, np.int64(1) + 1)}
    assert len(seeds) == 7
    assert child_seed(0, np.int64(1)) == child_seed(0, 1)
    assert all(0 <= s < 2**32 for s in seeds)
    with pytest.raises(TypeError):
        child_seed(0, True)
    with pytest.raises(TypeError):
        child_seed(0, 1.5)


def test_make_rng_reproducible_and_independent():
    a, b, c = make_rng(3, "sampler"), make_rng(3, "sampler"), make_rng(3, "oracle")
    xa = a.random(5)
    np.testing.assert_array_equal(xa, b.random(5))
    assert not np.array_equal(xa, c.random(5))


def test_memory_sink():
    s = MemorySink()
    assert isinstance(s, MetricSink)
    with pytest.raises(LookupError):
        s.last()
    s.log({"a": np.float32(1.5), "b": 2}, step=0)
    s.log({"a": 3.0}, step=1)
    assert s.records == [(0, {"a": 1.5, "b": 2.0}), (1, {"a": 3.0})]
    assert s.last() == {"a": 3.0} and s.last("b") == 2.0
    with pytest.raises(LookupError):
        s.last("c")


def test_jsonl_sink_appends_strict_json(tmp_path):
    path = tmp_path / "runs" / "m.jsonl"
    with JsonlSink(path) as s:
        assert isinstance(s, MetricSink)
        s.log({"pref_acc/target": 0.75}, step=1)
        s.log({"epic/style": float("nan")}, step=2)
        with pytest.raises(ValueError, match="reserved"):
            s.log({"step": 1.0}, step=3)
    with pytest.raises(ValueError, match="closed"):
        s.log({"x": 1.0}, step=4)
    JsonlSink(path).close()  # reopening appends, it does not truncate
    with JsonlSink(path) as s:
        s.log({"x": 1.0}, step=5)
    lines = path.read_text().splitlines()
    assert [json.loads(x) for x in lines] == [{"step": 1, "pref_acc/target": 0.75}, {"step": 2, "epic/style": None},
                                              {"step": 5, "x": 1.0}]


def test_fanout_and_null():
    a, b = MemorySink(), MemorySink()
    f = FanoutSink(a, NullSink(), b)
    f.log({"x": 1.0}, step=3)
    assert a.records == b.records == [(3, {"x": 1.0})]

    class Broken(NullSink):
        def close(self):
            raise OSError("disk gone")

    closed = []

    class Tracking(NullSink):
        def close(self):
            closed.append(True)

    with pytest.raises(OSError):
        FanoutSink(Broken(), Tracking()).close()
    assert closed == [True]
