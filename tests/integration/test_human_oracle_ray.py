"""A human-oracle trial on Ray: the real offline trial (tiny, budget 6 over 2 rounds) with ``oracle.kind: human``
runs through the RayExecutor (coordinator, oracle and learner as actors), and a thread of the test answers its
pairs through the LabelQueue API, as the labelling page does.

What it proves:

* the default queue (``oracle.queue: ''``) is the driver's ``.flora/labels.sqlite``: the test changes its working
  directory after Ray started (so Ray's workers run elsewhere) and the trial's pairs still appear in the file under
  the test's directory, the one a person starts `flora label serve` in;
* the trial completes, charging its whole budget, and trains on exactly the answers given: the same config run
  again inline re-asks the same pair ids in the same study (a restart across executors finds its answers), gets the
  stored answers back without a new question, its labelled set is the non-skip answers (segments and label values),
  and its adapted reward is bitwise the Ray trial's.
"""

from __future__ import annotations

import copy
import json
import threading
import time

import numpy as np
import pytest

pytestmark = pytest.mark.ray

# the answers, in queue order: y = P(second preferred), so left = 0, right = 1, equal = 0.5, skip = no label
PLAN = ["left", "right", "skip", "equal", "right", "left"]


class Annotator(threading.Thread):
    """The labelling page's side: once the queue file exists, answers every waiting pair in queue order from PLAN."""

    def __init__(self, path):
        super().__init__(daemon=True)
        self.path, self.given, self.stop, self.error = path, [], threading.Event(), None

    def run(self) -> None:
        from flora.preferences.label_queue import LabelQueue

        try:
            while not self.path.exists():  # opening the queue would create it: wait for the trial's
                if self.stop.wait(0.05):
                    return
            queue = LabelQueue(str(self.path))
            while len(self.given) < len(PLAN) and not self.stop.is_set():
                pair = next((p for s in queue.studies() if (p := queue.next_pair(s)) is not None), None)
                if pair is None:
                    time.sleep(0.02)
                    continue
                label = PLAN[len(self.given)]
                assert queue.answer(pair.pair_id, label, "ann")
                self.given.append((pair.study, pair.pair_id, label))
        except BaseException as exc:  # noqa: BLE001 - reported by the test thread
            self.error = exc


def test_a_human_trial_on_ray_uses_the_drivers_queue_and_trains_on_the_answers(
        ray_local, flora_cache, tiny_config, tmp_path, monkeypatch, wait_outcome, live_flora_pgs):
    from flora.config import trial_config
    from flora.preferences.label_queue import LabelQueue
    from flora.trial import run_offline_trial
    from orchestration.executors import TrialRequest
    from tests.integration.labelling_helpers import KeepLearner, expected_rows, labelled_rows
    from orchestration.ray_executor import RayExecutor

    def cwd() -> str:  # nested: Ray's workers cannot import a test module, so it travels by value
        import os

        return os.getcwd()

    ray_cwd = ray_local.get(ray_local.remote(cwd).remote())
    monkeypatch.chdir(tmp_path)  # the driver's working directory is now another one than Ray's workers'
    assert ray_cwd != str(tmp_path)
    config = {**copy.deepcopy(tiny_config), "query": {"budget": 6, "rounds": 2},
              # timeout_s only bounds a failure: the annotator answers within milliseconds
              "oracle": {"kind": "human", "queue": "", "timeout_s": 60.0, "poll_s": 0.05}}
    queue_file = tmp_path / ".flora" / "labels.sqlite"
    annotator = Annotator(queue_file)
    annotator.start()
    ex = RayExecutor(1)
    try:
        ex.submit(TrialRequest("human", copy.deepcopy(config)))
        out = wait_outcome(ex, 420)
    finally:
        ex.shutdown()
        annotator.stop.set()
        annotator.join(10)
    assert annotator.error is None, annotator.error
    assert out.ok, out.error
    assert queue_file.exists(), f"the trial's queue is not the driver's default (Ray's workers run in {ray_cwd})"
    ray_result = out.result
    assert ray_result["labels_used"] == 6
    assert [r["pref/skipped"] for r in ray_result["rounds"]] == [1.0, 0.0]  # round 1 (3 pairs) holds the skip
    assert all(r["pref/timed_out"] == 0.0 for r in ray_result["rounds"]), ray_result["rounds"]
    assert ray_result["rounds"][-1]["reward/labels"] == 5.0  # the learner holds the five non-skip answers

    queue = LabelQueue(str(queue_file))
    (study,) = queue.studies()
    given = [(pid, label) for s, pid, label in annotator.given if s == study]
    assert [label for _, label in given] == PLAN, annotator.given
    info = queue.study_info(study)
    assert (info["asked"], info["answered"], info["waiting"], info["budget"]) == (6, 6, 0, 6)
    stored = queue.answers([pid for pid, _ in given])
    assert [(stored[pid].label, stored[pid].annotator, stored[pid].timed_out) for pid, _ in given] == \
        [(label, "ann", False) for _, label in given]
    assert live_flora_pgs() == []

    # The same config again, inline, in the same directory: the same study and pair ids, answered from the queue.
    roles = KeepLearner()
    again = run_offline_trial(trial_config(copy.deepcopy(config)), roles=roles)
    assert queue.studies() == [study] and queue.study_info(study)["asked"] == 6  # nothing new was asked
    want = expected_rows(queue, given)
    assert labelled_rows(roles.learners[-1].labelled_set()) == want and len(want) == 5
    # trained on the same labels on both executors: bitwise the same rounds, metrics and adapted reward
    assert json.dumps(again["rounds"], sort_keys=True) == json.dumps(ray_result["rounds"], sort_keys=True)
    assert json.dumps(again["metrics"], sort_keys=True) == json.dumps(ray_result["metrics"], sort_keys=True)
    for k, w in again["reward_state"].items():
        np.testing.assert_array_equal(ray_result["reward_state"][k], w, err_msg=k)
