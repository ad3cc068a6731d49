"""A person labels an online trial (flora.online.human): its pairs carry their qpos inline so the page can show them,
a resume goes on in the same study without asking anyone again, and a scripted trial keeps nothing of it."""

from __future__ import annotations

import copy
import json
import os
import threading
import time

import numpy as np
import pytest

# before MuJoCo is imported, which picks its GL backend then (as tests/unit/test_clips.py): a clip renders offscreen
os.environ.setdefault("MUJOCO_GL", "egl")

from flora.agents.replay import ReplayBuffer
from flora.config import OracleConfig, trial_config
from flora.errors import DataError
from flora.metrics import MemorySink
from flora.online.human import QposLog, study_name
from flora.online.trial import OnlineTrial
from flora.preferences.human import HumanOracle
from flora.preferences.label_queue import LABEL_VALUE, LabelQueue, pair_id
from flora.roles import InlineRoles, OracleSpec
from flora.types import PairBatch, SegmentBatch

from tests.conftest import TINY_ONLINE

# The probe's mechanics-only trial (tests/unit/test_online.py) with 10-step segments (a clip is 0.2 s a frame in
# software EGL): rounds of 2 pairs at steps 500, 800 and 1100, a checkpoint at the end of episode 0 (step 1000).
SMALL = {"online.steps": 1150, "online.seed_steps": 400, "online.unsup_steps": 100, "online.eval_every": 1150,
         "online.checkpoint_every": 1000, "online.reset_updates": 5, "reward.epochs": 5, "query.segment": 10}
ANSWERS = ["left", "right", "equal", "right", "left", "left"]


def human_config(tmp_path, **overrides):
    return trial_config(copy.deepcopy(TINY_ONLINE), **{
        **SMALL, "oracle.kind": "human", "oracle.queue": str(tmp_path / "q.sqlite"), "oracle.timeout_s": 60.0,
        "oracle.poll_s": 0.01, **overrides})


class Annotator(threading.Thread):
    """The labelling page's side, through the LabelQueue API: answers every pair that waits in any study, in queue
    order, with ``answers`` and then ``skip`` (so a pair asked again shows up at once, not after a timeout)."""

    def __init__(self, url: str, answers: list[str]):
        super().__init__(daemon=True)
        self.queue, self.answers, self.done = LabelQueue(url), list(answers), []
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            waiting = [p for p in (self.queue.next_pair(s) for s in self.queue.studies()) if p is not None]
            if not waiting:
                time.sleep(0.005)
                continue
            for p in waiting:
                assert self.queue.answer(p.pair_id, self.answers.pop(0) if self.answers else "skip", "ann")
                self.done.append(p)


class Crash(Exception):
    pass


class CrashAt(MemorySink):
    """A sink whose process dies once step ``at`` is logged (after that step's feedback round)."""

    def __init__(self, at: int):
        super().__init__()
        self.at = at

    def log(self, record, step):
        super().log(record, step)
        if step == self.at:
            raise Crash(step)


def recompute_style(env, qpos: np.ndarray, style: str) -> np.ndarray:
    """The trial's style of each row of ``qpos``, from the qpos alone (mj_forward, as the clip renderer poses it)."""
    import mujoco

    model, data = env.mj()
    out = []
    for q in qpos:
        data.qpos[:] = q
        mujoco.mj_forward(model, data)
        out.append(env.styles()[style])
    return np.array(out)


@pytest.mark.e2e
def test_a_person_answers_an_online_trial_sees_its_pairs_and_a_resume_asks_nobody_again(tmp_path):
    cfg = human_config(tmp_path)
    ann = Annotator(cfg.oracle.queue, ANSWERS)
    ann.start()
    run = tmp_path / "run"
    # The run dies at step 1100, after its third round was asked and answered but before any checkpoint holds it
    # (the last one is at step 1000: two rounds done).
    with pytest.raises(Crash):
        OnlineTrial(cfg, sink=CrashAt(1100), run_dir=run).run()
    assert [(p.round, p.index) for p in ann.done] == [(r, i) for r in range(3) for i in range(2)]
    meta = json.loads((run / "checkpoint" / "meta.json").read_text())
    assert (meta["step"], meta["rounds_done"], meta["labels_used"]) == (1000, 2, 4)

    again = OnlineTrial(cfg, run_dir=run, resume=True)
    kept = {}
    again.on_finish = lambda t: kept.setdefault("labelled", t.learner.labelled_set())
    result = again.run()
    time.sleep(0.05)  # a pair queued at the very end would be answered (and counted) by now
    ann.stop.set()
    ann.join(5)
    queue = LabelQueue(cfg.oracle.queue)
    study = study_name(cfg)
    # (c) the resumed trial asked its third round again under the same ids, with the same segments, and got the
    # stored answers back: one study, six pairs, nobody asked anything new
    assert queue.studies() == [study] and len(ann.done) == 6
    info = queue.study_info(study)
    assert (info["budget"], info["asked"], info["waiting"]) == (6, 6, 0)
    # (a) the trial ends with exactly the answers given as its labelled set, in the order they were asked
    assert result["labels_used"] == 6 and result["env_steps"] == 1150
    # the annotators' measurements are the whole study's, resume or not (the queue holds every answer)
    assert result["metrics"]["human/answers"] == 6 and result["metrics"]["human/annotators"] == 1
    labelled = kept["labelled"]
    np.testing.assert_array_equal(labelled.label, [LABEL_VALUE[a] for a in ANSWERS])
    assert labelled.pairs.first.physics is None  # the learner trains on the pairs as they were, without qpos

    # (b) every queued side carries the qpos of exactly the steps it was labelled on: the style recomputed from
    # the qpos alone is the one stored with the labelled pair
    from flora.envs import registry

    env = registry.make(cfg.env.name, 0)
    try:
        nq = env.mj()[1].qpos.shape[0]
        for i, p in enumerate(ann.done):
            assert p.segment["env"] == cfg.env.name and p.segment["length"] == 10 and not p.segment["bank_hash"]
            for side in ("first", "second"):
                seg = getattr(labelled.pairs, side)
                s = p.segment[side]
                assert (s["episode"], s["start"]) == (int(seg.episode[i]), int(seg.start[i]))
                q = np.array(s["qpos"])
                assert q.shape == (10, nq)
                np.testing.assert_allclose(recompute_style(env, q, cfg.style_name), seg.style[i], rtol=1e-5,
                                           atol=1e-6)
    finally:
        env.close()

    pytest.importorskip("imageio_ffmpeg")
    from labelling.clips import ClipCache

    cache = ClipCache(tmp_path / "clips")
    try:
        assert cache.renderable(ann.done[-1].segment)
        clips = [cache.clip(ann.done[-1].segment, side) for side in ("first", "second")]
    finally:
        cache.close()
    assert all(c is not None and c.read_bytes()[4:8] == b"ftyp" for c in clips) and clips[0] != clips[1]


class KeepSpecs(InlineRoles):
    def __init__(self):
        self.specs = []

    def oracle(self, spec):
        self.specs.append(spec)
        return super().oracle(spec)


@pytest.mark.e2e
def test_a_scripted_online_run_keeps_no_qpos_and_asks_its_teacher_as_before(tmp_path):
    cfg = trial_config(copy.deepcopy(TINY_ONLINE), **{**SMALL, "online.steps": 600})
    roles = KeepSpecs()
    trial = OnlineTrial(cfg, roles=roles, run_dir=tmp_path)
    kept = {}
    trial.on_finish = lambda t: kept.setdefault("labelled", t.learner.labelled_set())
    assert trial.run()["labels_used"] == 2
    assert trial.qpos is None
    assert roles.specs == [OracleSpec(cfg.oracle, 6, trial.streams.seed("teacher"), cfg.env.style_weight)]
    assert kept["labelled"].pairs.first.physics is None
    stored = {k for k, _ in json.loads((tmp_path / "checkpoint" / "buffer.json").read_text())["__dict__"]}
    assert stored == set(ReplayBuffer.FIELDS) | {"episode", "t", "total", "labelled", "closed"}


# ------------------------------------------------------------------------------------------------ the parts
def test_the_qpos_of_a_replay_segment_is_the_one_of_its_steps_after_the_buffer_wraps():
    buf, log = ReplayBuffer(25, 2, 1), QposLog(25, 3)
    for step in range(60):  # episodes of 20 steps; the buffer keeps the last 25 (and cut episode 1 short)
        buf.add(np.zeros(2), np.zeros(1), np.zeros(2), False, float(step), [0.0], step // 20, step % 20,
                reward=0.0, episode_end=step % 20 == 19)
        log.add(buf, np.full(3, float(step)))
    pairs = buf.sample_pairs(8, 4, np.random.default_rng(0), recent=5)
    assert (pairs.first.start > 6).any()  # episode 2 starts at storage row 15: these segments run past row 24
    for seg in (pairs.first, pairs.second):
        q = log.segments(buf, seg)
        assert q is not None and q.shape == (8, 4, 3)
        np.testing.assert_array_equal(q[..., 0], seg.original)  # each row's qpos is its own step's
        np.testing.assert_array_equal(log.segments(buf, seg.window(1, 3)), q[:, 1:3])
    unknown = QposLog(25, 3)  # rows nobody recorded (a checkpoint without qpos): no clip rather than a wrong one
    assert unknown.segments(buf, pairs.first) is None


def test_segments_carry_qpos_inline_only_where_pairs_carry_physics(tmp_path):
    cfg = OracleConfig(kind="human", queue=str(tmp_path / "q.sqlite"), timeout_s=1.0, poll_s=0.01)
    o = HumanOracle(cfg, 4, LabelQueue(cfg.queue), "s", {"bank_path": "", "bank_hash": "", "env": "walker-walk",
                                                         "style": "walker/upright"})
    rng = np.random.default_rng(0)

    def seg(physics):
        return SegmentBatch(np.zeros((2, 3, 4), np.float32), np.zeros((2, 3, 1), np.float32),
                            np.zeros((2, 3), np.float32), np.zeros((2, 3), np.float32), np.arange(2), np.arange(2),
                            physics)

    q = rng.normal(size=(2, 2, 3, 9))
    shown = o.segments(PairBatch(seg(q[0]), seg(q[1])))
    assert np.array(shown[1]["second"]["qpos"]).tobytes() == q[1, 1].tobytes()  # every bit, through JSON too
    assert json.loads(json.dumps(shown)) == shown
    # a selected, windowed pair keeps its own steps' qpos (SURF labels a window of the stored segment)
    picked = o.segments(PairBatch(seg(q[0]), seg(q[1])).take(np.array([1])).window(1, 3))
    assert np.array(picked[0]["first"]["qpos"]).tobytes() == q[0, 1, 1:3].tobytes()
    plain = o.segments(PairBatch(seg(None), seg(None)))
    assert plain[0]["first"] == {"episode": 0, "start": 0}


def test_a_continuing_oracle_asks_from_its_first_round_within_the_studys_whole_budget(tmp_path):
    cfg = OracleConfig(kind="human", queue=str(tmp_path / "q.sqlite"), timeout_s=0.05, poll_s=0.01)
    queue = LabelQueue(cfg.queue)
    HumanOracle(cfg, 6, queue, "s")
    rest = HumanOracle(cfg, 2, queue, "s", first_round=2, study_budget=6)  # 4 of 6 spent in rounds 0 and 1
    p = PairBatch(*(SegmentBatch(np.zeros((2, 3, 1), np.float32), np.zeros((2, 3, 1), np.float32),
                                 np.zeros((2, 3), np.float32), np.zeros((2, 3), np.float32), np.arange(2),
                                 np.arange(2)) for _ in range(2)))
    rest.label(p)
    assert queue.pair(pair_id("s", 2, 0)) is not None and queue.pair(pair_id("s", 0, 0)) is None
    assert queue.study_info("s")["budget"] == 6 and rest.remaining == 0
    with pytest.raises(DataError, match="budget"):  # without the study's budget the queue refuses the rest
        HumanOracle(cfg, 2, queue, "s")


def test_an_online_study_is_named_by_its_config_alone(tmp_path):
    cfg = human_config(tmp_path)
    same = human_config(tmp_path, **{"online.steps": 1500, "online.eval_every": 500, "resources.env_workers": 2})
    assert study_name(cfg) == study_name(same)  # what a resume may change, and the resources, do not count
    assert study_name(human_config(tmp_path, seed=1)) != study_name(cfg)
    assert study_name(human_config(tmp_path, **{"oracle.study": "mine"})) == "mine"
