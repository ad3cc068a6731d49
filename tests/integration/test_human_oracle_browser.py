"""A person labels a trial in headless Chromium: a real offline trial with ``oracle.kind: human`` (budget 10),
`flora label serve`'s app on loopback, and ten answers given with real mouse clicks and key presses over the
Chrome DevTools protocol. The trial must finish with exactly the answers given as its labelled set.

A screenshot of the page (the first pair, both clips loaded) is checked for content; with
FLORA_UPDATE_SCREENSHOTS=1 it replaces docs/img/labelling.png, the README's picture. Chromium is
Debian's (/usr/bin/chromium, as tests/integration/test_report_browser.py); without it the test fails.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("fastapi")
pytest.importorskip("uvicorn")
pytest.importorskip("imageio_ffmpeg")

from flora.config import trial_config  # noqa: E402
from flora.preferences.label_queue import LabelQueue  # noqa: E402
from flora.trial import run_offline_trial  # noqa: E402
from labelling.clips import ClipCache  # noqa: E402
from labelling.serve import LabelServer  # noqa: E402
from tests.integration.cdp import CDP  # noqa: E402
from tests.integration.labelling_helpers import (  # noqa: E402
    KeepLearner, expected_rows, labelled_rows)

CHROMIUM = "/usr/bin/chromium"
ROOT = Path(__file__).resolve().parents[2]
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--autoplay-policy=no-user-gesture-required", "--window-size=1200,900"]
# the answers, in queue order, and how each is given: (label, "click" | key name)
PLAN = [("left", "click"), ("right", "ArrowRight"), ("equal", "click"), ("right", "click"), ("left", "ArrowLeft"),
        ("skip", "s"), ("equal", "ArrowDown"), ("right", "click"), ("left", "click"), ("equal", "=")]
KEYS = {"ArrowLeft": ("ArrowLeft", 37), "ArrowRight": ("ArrowRight", 39), "ArrowDown": ("ArrowDown", 40),
        "s": ("KeyS", 83), "=": ("Equal", 187)}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _chromium(profile: Path) -> tuple[subprocess.Popen, CDP]:
    port = _free_port()
    proc = subprocess.Popen([CHROMIUM, *FLAGS, f"--remote-debugging-port={port}", f"--user-data-dir={profile}",
                             "about:blank"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    deadline = time.monotonic() + 60
    while True:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=5) as r:
                pages = [t for t in json.loads(r.read()) if t.get("type") == "page"]
            if pages:
                return proc, CDP(pages[0]["webSocketDebuggerUrl"])
        except OSError:
            pass
        if time.monotonic() > deadline or proc.poll() is not None:
            os.killpg(proc.pid, signal.SIGKILL)
            pytest.fail("chromium's DevTools endpoint did not come up")
        time.sleep(0.3)


def _config(queue_file: Path) -> dict:
    return {
        "env": {"name": "walker-walk", "style": "walker/height"},
        "bank": {"steps": 3000, "seed": 0}, "psi0": {"queries": 60},
        "query": {"budget": 10, "rounds": 2, "segment": 10},
        "eval": {"pairs": 200, "epic_transitions": 200, "epic_action_samples": 4},
        "oracle": {"kind": "human", "queue": str(queue_file), "study": "browser", "timeout_s": 600, "poll_s": 0.1},
    }


def _open(page: CDP, url: str, name: str | None = "Ada") -> None:
    page.call("Page.navigate", url=url)
    page.wait_for("document.readyState === 'complete' && !!document.getElementById('save-name')")
    if name:  # the annotator's name, typed once
        _click_until(page, "#name", "document.activeElement === document.getElementById('name')")
        page.call("Input.insertText", text=name)
        assert page.eval("document.getElementById('name').value") == name
        _click_until(page, "#save-name", f"localStorage.getItem('flora-annotator') === {json.dumps(name)}")


def _click_until(page: CDP, selector: str, done: str, tries: int = 5) -> None:
    """Click ``selector`` until ``done`` holds. A click at an element's measured centre can miss it: the page's
    state poll fills in text above it and may move it in between (a missed name was seen in CI on a loaded
    machine, cause not reproduced). A person would click again, and so does this, a bounded number of times."""
    for _ in range(tries):
        page.click(selector)
        try:
            page.wait_for(done, timeout=5)
            return
        except TimeoutError:
            continue
    raise AssertionError(f"{tries} clicks on {selector} never made {done} true")


def _answer(page: CDP, k: int, label: str, how: str, timeout: float = 300) -> str:
    """Wait for a pair, answer it with a click or a key, wait until the page moved on; its id."""
    pid = page.wait_for("current && !busy && !document.getElementById('task').classList.contains('hidden') "
                        "&& current.pair_id", timeout=timeout)
    if how == "click":
        page.click(f"#btn-{label}")
    else:
        page.key(how, *KEYS[how])
    try:
        page.wait_for(f"!current || current.pair_id !== {json.dumps(pid)}", timeout=60)
    except TimeoutError:
        pytest.fail(f"answer {k} ({label} by {how}) did not take: the page says "
                    f"{page.eval('document.getElementById(' + repr('error') + ').textContent')!r}")
    return pid


def test_a_person_labels_a_trial_in_the_browser(tmp_path, monkeypatch):
    if not Path(CHROMIUM).exists():
        pytest.fail(f"{CHROMIUM} not found: apt-get install -y chromium")
    monkeypatch.setenv("FLORA_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("MUJOCO_GL", os.environ.get("MUJOCO_GL", "egl"))
    queue_file = tmp_path / "labels.sqlite"
    cfg = trial_config(_config(queue_file))
    roles = KeepLearner()
    out: dict = {}

    def trial() -> None:
        try:
            out["result"] = run_offline_trial(cfg, roles=roles)
        except BaseException as exc:  # noqa: BLE001 - reported by the test thread
            out["error"] = exc

    runner = threading.Thread(target=trial, daemon=True)
    runner.start()
    queue = LabelQueue(str(queue_file))
    clips = ClipCache(tmp_path / "clips")
    server = LabelServer(queue, port=0, study="browser", clips=clips).start()
    proc, page = _chromium(tmp_path / "profile")
    given: list[tuple[str, str]] = []
    shot = tmp_path / "labelling.png"
    try:
        page.call("Page.enable")
        page.call("Runtime.enable")
        _open(page, server.url)
        for k, (label, how) in enumerate(PLAN):
            if k == 0:  # the page as a person sees it: both clips playing, the style and the budget shown
                page.wait_for("current && !busy && current.pair_id", timeout=300)
                page.wait_for("Array.from(document.querySelectorAll('video')).every(v => v.readyState >= 2) "
                              "&& document.querySelectorAll('video').length === 2", timeout=180)
                assert page.eval("document.getElementById('remaining').textContent") == "5"  # round 1 of 2 asked 5
                assert "walker/height" in page.eval("document.getElementById('style-name').textContent")
                assert "torso" in page.eval("document.getElementById('style-desc').textContent")
                page.screenshot(str(shot))
            given.append((_answer(page, k, label, how), label))
        runner.join(600)
    finally:
        page.close()
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(10)
        server.stop()
        clips.close()
    assert not runner.is_alive(), "the trial did not finish after its ten answers"
    assert "error" not in out, out.get("error")
    result = out["result"]
    assert result["labels_used"] == 10
    # every answer was stored as given, by the person named, with a latency
    stored = queue.answers([pid for pid, _ in given])
    assert [(pid, stored[pid].label, stored[pid].annotator) for pid, _ in given] == \
        [(pid, label, "Ada") for pid, label in given]
    assert all(stored[pid].latency_s is not None for pid, _ in given)
    assert queue.study_info("browser")["waiting"] == 0
    # the trial's labelled set is exactly the non-skip answers: same segments, same label values
    got = labelled_rows(roles.learners[-1].labelled_set())
    assert got == expected_rows(queue, given) and len(got) == 9
    assert all(r.get("pref/timed_out") == 0.0 for r in result["rounds"])
    assert re.fullmatch(r"[0-9a-f]{24}", given[0][0])
    import matplotlib.image

    img = matplotlib.image.imread(shot)
    assert float(np.std(img[..., :3])) > 0.02, "the screenshot looks blank"
    if os.environ.get("FLORA_UPDATE_SCREENSHOTS"):  # the README's picture; a test run never edits the checkout
        (ROOT / "docs" / "img").mkdir(parents=True, exist_ok=True)
        shutil.copy(shot, ROOT / "docs" / "img" / "labelling.png")


# The trial in its own process (so it can be killed): runs the config, writes its labelled set and labels used.
TRIAL_SCRIPT = """
import json, sys
from flora.config import trial_config
from flora.roles import InlineRoles
from flora.trial import run_offline_trial

class Keep(InlineRoles):
    def learner(self, spec):
        self.kept = super().learner(spec)
        return self.kept

roles = Keep()
result = run_offline_trial(trial_config(json.loads(sys.argv[1])), roles=roles)
s = roles.kept.labelled_set()
rows = [[int(s.pairs.first.episode[i]), int(s.pairs.first.start[i]), int(s.pairs.second.episode[i]),
         int(s.pairs.second.start[i]), float(s.label[i])] for i in range(len(s))]
json.dump({"labels_used": result["labels_used"], "rows": rows}, open(sys.argv[2], "w"))
"""


def test_the_server_and_the_trial_restart_without_losing_or_reasking_a_pair(tmp_path, monkeypatch):
    """Round 1: two answers, the server is killed and started again (a new token: the page is opened anew), one
    more answer, then the trial is killed while it waits and started again with the same config. It must re-ask
    the same pair ids (no new question for the three answered), take the stored answers, and finish on the seven
    answers still to give."""
    if not Path(CHROMIUM).exists():
        pytest.fail(f"{CHROMIUM} not found: apt-get install -y chromium")
    monkeypatch.setenv("FLORA_CACHE", str(tmp_path / "cache"))
    queue_file = tmp_path / "labels.sqlite"
    cfg = json.dumps(_config(queue_file))
    result_file = tmp_path / "result.json"

    def start_trial() -> subprocess.Popen:
        log = open(tmp_path / "trial.log", "ab")  # noqa: SIM115 - closed with the test's tmp dir
        return subprocess.Popen([sys.executable, "-c", TRIAL_SCRIPT, cfg, str(result_file)], stdout=log,
                                stderr=subprocess.STDOUT, start_new_session=True, cwd=ROOT)

    trial = start_trial()
    queue = LabelQueue(str(queue_file))
    server = LabelServer(queue, port=0, study="browser").start()  # no clips: not what this test is about
    proc, page = _chromium(tmp_path / "profile")
    given: list[tuple[str, str]] = []
    plan = iter(PLAN)
    try:
        page.call("Page.enable")
        page.call("Runtime.enable")
        _open(page, server.url)
        for k in range(2):
            label, how = next(plan)
            given.append((_answer(page, k, label, how), label))
        port = server.port
        server.stop()  # the server dies mid-queue; it comes back on its port (`flora label serve`'s is fixed)
        server = LabelServer(queue, port=port, study="browser").start()
        _open(page, server.url, name=None)  # a new token; the name is remembered by the browser (same origin)
        label, how = next(plan)
        given.append((_answer(page, 2, label, how), label))
        os.killpg(trial.pid, signal.SIGKILL)  # the trial dies while waiting for round 1's last two answers
        trial.wait(30)
        asked = queue.study_info("browser")["asked"]
        assert asked == 5
        trial = start_trial()
        for k, (label, how) in enumerate(plan, start=3):
            given.append((_answer(page, k, label, how), label))
        assert trial.wait(600) == 0, (tmp_path / "trial.log").read_text()[-3000:]
    finally:
        page.close()
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(10)
        server.stop()
        if trial.poll() is None:
            os.killpg(trial.pid, signal.SIGKILL)
    info = queue.study_info("browser")
    assert (info["asked"], info["answered"], info["waiting"]) == (10, 10, 0)  # nothing asked twice, none lost
    assert len({pid for pid, _ in given}) == 10
    done = json.loads(result_file.read_text())
    assert done["labels_used"] == 10
    assert sorted(map(tuple, done["rows"])) == expected_rows(queue, given)
