"""A real offline trial with gold pairs: they come from held-out episodes only, never reach the learner, cost no
budget, and the trial's metrics carry the annotators' measurements (what MLflow records with the trial)."""

from __future__ import annotations

import sqlite3
import threading
import time

import numpy as np

from flora.config import trial_config
from flora.preferences.label_queue import LabelQueue
from flora.roles import InlineRoles
from flora.trial import TrialCoordinator, run_offline_trial
from tests.integration.labelling_helpers import KeepLearner


def test_gold_pairs_measure_the_annotator_and_nothing_else(tmp_path, tiny_trial, flora_cache):
    queue_file = tmp_path / "labels.sqlite"
    raw = {**tiny_trial, "query": {"budget": 8, "rounds": 2, "segment": 10},
           "oracle": {"kind": "human", "queue": str(queue_file), "study": "gold", "timeout_s": 300, "poll_s": 0.02,
                      "gold": 2}}
    cfg = trial_config(raw)
    stop = threading.Event()

    def annotate():
        """The person: gold pairs answered as the target orders them (read from the queue's gold table, which
        the page never sees), ordinary pairs always 'right'."""
        q = LabelQueue(str(queue_file))
        while not stop.is_set():
            p = q.studies() and q.next_pair("gold", "ada")
            if not p:
                time.sleep(0.01)
                continue
            con = sqlite3.connect(queue_file)
            row = con.execute("SELECT expected FROM flora_label_gold WHERE pair_id = ?", (p.pair_id,)).fetchone()
            con.close()
            q.answer(p.pair_id, row[0] if row else "right", "ada")

    t = threading.Thread(target=annotate, daemon=True)
    t.start()
    roles = KeepLearner()
    try:
        result = run_offline_trial(cfg, roles)
    finally:
        stop.set()
        t.join(10)

    m = result["metrics"]
    assert result["labels_used"] == 8
    assert m["human/gold_asked"] == 4 and m["human/gold_answers"] == 4 and m["human/gold_agreement"] == 1.0
    assert m["human/answers"] == 12 and m["human/annotators"] == 1 and "human/latency_s_median" in m
    assert 0.0 <= m["human/target_agreement"] <= 1.0

    # the learner trained on the 8 ordinary answers only, every one of them 'right' (1.0): no gold answer leaked
    labelled = roles.learners[-1].labelled_set()
    assert len(labelled) == 8 and np.all(labelled.label == 1.0)

    # gold segments come from held-out episodes: no trial ever trains on them
    _, train, held = TrialCoordinator(cfg, InlineRoles()).load_bank()
    con = sqlite3.connect(queue_file)
    gold_segments = [seg for (seg,) in con.execute(
        "SELECT p.segment FROM flora_label_pairs p JOIN flora_label_gold g ON g.pair_id = p.pair_id")]
    import json

    episodes = {json.loads(s)[side]["episode"] for s in gold_segments for side in ("first", "second")}
    assert len(gold_segments) == 4 and episodes <= set(np.unique(held.episode).tolist())
    assert not episodes & set(np.unique(train.episode).tolist())


def test_flora_adapt_logs_the_annotators_measurements_to_mlflow(tmp_path, flora_cache, mlflow_template):
    """The human/... metrics reach MLflow with the trial (`flora adapt --tracking-uri`), latency included, for an
    annotator answering from another process through the queue, as `flora label serve` does."""
    import shutil

    from tests.integration.test_cli_tracking import TINY_ADAPT, _env, _flora, _runs

    db = tmp_path / "mlflow.db"
    shutil.copy(mlflow_template, db)
    queue_file = tmp_path / "labels.sqlite"
    stop = threading.Event()

    def annotate():
        q = LabelQueue(str(queue_file))
        while not stop.is_set():
            p = q.studies() and q.next_pair("cli", "Ada Lovelace")
            if not p:
                time.sleep(0.02)
                continue
            time.sleep(0.05)  # a person takes a moment: latency > 0
            q.answer(p.pair_id, "left", "Ada Lovelace")

    t = threading.Thread(target=annotate, daemon=True)
    t.start()
    try:
        p = _flora("adapt", *TINY_ADAPT, "--set", "oracle.kind=human", "--set", f"oracle.queue={queue_file}",
                   "--set", "oracle.study=cli", "--set", "oracle.gold=1", "--set", "oracle.poll_s=0.05",
                   "--tracking-uri", f"sqlite:///{db}", cwd=tmp_path, env=_env(flora_cache))
    finally:
        stop.set()
        t.join(10)
    assert p.returncode == 0, p.stderr[-3000:]
    (run,) = _runs(f"sqlite:///{db}", "flora/walker-walk/adapt").to_dict("records")
    assert run["status"] == "FINISHED"
    assert run["metrics.final/human/answers"] == 22  # 20 labels and 2 gold pairs (1 per round)
    assert run["metrics.final/human/gold_asked"] == 2 and run["metrics.final/human/annotators"] == 1
    assert run["metrics.final/human/latency_s_median"] >= 0.04
    assert 0.0 <= run["metrics.final/human/annotator/Ada Lovelace/gold_agreement"] <= 1.0
    assert run["params.oracle.gold"] == "1" and run["params.oracle.kind"] == "human"
