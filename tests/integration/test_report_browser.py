"""The report and the MLflow UI in headless Chromium.

A real bundled sweep (``alpha_ablation.yaml --smoke --inline``: 2 tiny LoRA trials with the alpha dial)
is reported, the report directory is served by ``python -m http.server`` and the same MLflow store by
``mlflow server``, both on 127.0.0.1 and free ports, and Chromium loads each page:

* the report: every ``<img>`` on the page was fetched with HTTP 200 (from the server's request log), the
  tables are in the DOM, the screenshot is a non-blank PNG;
* the MLflow UI (a JS app, so ``--virtual-time-budget``): the experiment's runs page shows the parent
  run ``sweep:<name>``; the REST API lists its two child runs and the report artifacts;
* the clips of an online sweep (the smallest online trial the tests run, two methods, one seed): a probe page
  beside the report frames it and reads each ``<video>``'s readyState and size, so a clip counts only when
  Chromium decoded its first frame (Debian's chromium plays H.264 MP4).

Screenshots stay in the test's tmp dir and are copied to ``$FLORA_TEST_ARTIFACTS`` when set. Every
process the test starts is stopped by its process-group id. Chromium is required (CI installs it with
``apt-get install -y chromium``): without it the test fails, it does not skip.
"""

from __future__ import annotations

import html
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mlflow")
pytest.importorskip("optuna")
pytest.importorskip("sklearn")

from dashboards.cli import main as report_main  # noqa: E402
from sweeps.cli import main as sweep_main  # noqa: E402

CHROMIUM = "/usr/bin/chromium"
ROOT = Path(__file__).resolve().parents[2]
SPEC, NAME = ROOT / "sweeps" / "alpha_ablation.yaml", "alpha-ablation-smoke"
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(cmd: list[str], log: Path, env: dict | None = None) -> subprocess.Popen:
    """Start ``cmd`` in its own process group, so stopping it also stops what it spawned."""
    fh = open(log, "wb")  # noqa: SIM115 - closed when the process is stopped
    proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, env=env, start_new_session=True)
    proc.log_handle = fh  # type: ignore[attr-defined]
    return proc


def _stop(proc: subprocess.Popen) -> None:
    """SIGTERM the process group (its id is the pid we started), SIGKILL after 10 s."""
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
        except ProcessLookupError:
            pass
    try:  # children left in the group (mlflow's uvicorn worker) go too
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass
    proc.log_handle.close()  # type: ignore[attr-defined]


def _chromium(url: str, shot: Path, profile: Path, *extra: str, timeout: float = 120) -> str:
    """Load ``url``; write a screenshot to ``shot``; return the DOM after load."""
    cmd = [CHROMIUM, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", f"--screenshot={shot}", "--dump-dom",
           "--window-size=1400,2200", *extra, url]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        dom, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        pytest.fail(f"chromium did not finish loading {url} within {timeout:.0f} s")
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)  # its zygote/renderer helpers, if any outlived it
        except ProcessLookupError:
            pass
    assert proc.returncode == 0, f"chromium exited {proc.returncode} on {url}"
    return dom.decode("utf-8", "replace")


def _wait_http(url: str, proc: subprocess.Popen, log: Path, bound_s: float) -> None:
    deadline = time.monotonic() + bound_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            pytest.fail(f"{url}: the server exited ({proc.returncode}):\n{log.read_text()[-3000:]}")
        try:
            with urllib.request.urlopen(url, timeout=5) as r:
                if r.status == 200:
                    return
        except OSError:
            time.sleep(0.5)
    pytest.fail(f"{url} did not answer within {bound_s:.0f} s:\n{log.read_text()[-3000:]}")


def _api(base: str, path: str, body: dict | None = None) -> dict:
    req = urllib.request.Request(base + path, data=json.dumps(body).encode() if body is not None else None,
                                 headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=30) as r:
        return json.loads(r.read())


def _assert_screenshot(path: Path) -> None:
    import matplotlib.image

    assert path.exists() and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", f"no screenshot at {path}"
    img = matplotlib.image.imread(path)
    assert float(np.std(img[..., :3])) > 0.02, f"{path} looks blank"


def _keep(paths: list[Path]) -> None:
    dest = os.environ.get("FLORA_TEST_ARTIFACTS")
    if dest:
        Path(dest).mkdir(parents=True, exist_ok=True)
        for p in paths:
            if p.exists():
                shutil.copy(p, Path(dest) / p.name)


def _need_chromium() -> None:
    if not Path(CHROMIUM).exists():
        pytest.fail(f"{CHROMIUM} not found: the browser test needs Debian's chromium "
                    "(apt-get update && apt-get install -y chromium)")


def test_report_and_mlflow_ui_render_in_chromium(tmp_path, tmp_path_factory, monkeypatch):
    _need_chromium()
    # Same cache as test_report.py (same tiny bank and ψ0): built once per session.
    monkeypatch.setenv("FLORA_CACHE", str(tmp_path_factory.getbasetemp() / "flora-report-cache"))
    monkeypatch.chdir(tmp_path)
    db = tmp_path / "mlflow.db"
    tracking, storage = f"sqlite:///{db}", f"sqlite:///{tmp_path}/optuna.db"
    assert sweep_main(["sweep", "run", str(SPEC), "--smoke", "--inline", "--storage", storage,
                       "--tracking-uri", tracking]) == 0
    out = tmp_path / "report"
    assert report_main(["report", NAME, "--out", str(out), "--tracking-uri", tracking, "--storage", storage]) == 0
    figures = sorted(p.name for p in (out / "figures").glob("*.png"))
    assert {"alpha_ablation.png", "alpha_dial.png", "tsne_walker-walk.png"} <= set(figures)

    web_port, ml_port = _free_port(), _free_port()
    # The job-execution consumers (huey) serve GenAI features this test does not use; they double start-up.
    env = {**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"}
    mlflow_bin = str(Path(sys.executable).with_name("mlflow"))
    mlflow = _start([mlflow_bin, "server", "--backend-store-uri", tracking, "--host", "127.0.0.1", "--port",
                     str(ml_port), "--workers", "1"], tmp_path / "mlflow-server.log", env)
    web = _start([sys.executable, "-m", "http.server", str(web_port), "--bind", "127.0.0.1", "--directory", str(out)],
                 tmp_path / "http-server.log")
    shots = [tmp_path / "report-page.png", tmp_path / "mlflow-ui.png"]
    try:
        page = f"http://127.0.0.1:{web_port}/index.html"
        _wait_http(page, web, tmp_path / "http-server.log", 30)
        dom = html.unescape(_chromium(page, shots[0], tmp_path / "chrome-report"))
        assert f"flora report: {NAME}" in dom and "2 of 2 trials finished" in dom
        assert "Table I: methods × tasks × budgets" in dom and "EPIC distances: ψ0 vs adapted" in dom
        # --smoke fixes the budget: one point per method is no curve, and the page says so.
        assert "the sweep uses one budget per method (20): no Preference accuracy vs budget figure" in dom
        assert sorted(re.findall(r'<img src="figures/([^"]+)"', dom)) == figures
        requests = (tmp_path / "http-server.log").read_text()
        fetched = set(re.findall(r'"GET /figures/([^ ]+) HTTP/1\.[01]" 200', requests))
        assert fetched == set(figures), "the browser loaded every figure"
        _assert_screenshot(shots[0])

        base = f"http://127.0.0.1:{ml_port}"
        _wait_http(base + "/health", mlflow, tmp_path / "mlflow-server.log", 120)
        exp = _api(base, f"/api/2.0/mlflow/experiments/get-by-name?experiment_name=flora/walker-walk/{NAME}")
        exp_id = exp["experiment"]["experiment_id"]
        runs = _api(base, "/api/2.0/mlflow/runs/search", {"experiment_ids": [exp_id]}).get("runs", [])
        (parent,) = [r for r in runs if r["info"]["run_name"] == f"sweep:{NAME}"]
        pid = parent["info"]["run_id"]
        children = _api(base, "/api/2.0/mlflow/runs/search", {
            "experiment_ids": [exp_id], "filter": f"tags.`mlflow.parentRunId` = '{pid}'"}).get("runs", [])
        assert len(children) == 2 and all(r["info"]["run_name"].startswith("t000") for r in children)
        listed = _api(base, f"/api/2.0/mlflow/artifacts/list?run_id={pid}&path=report").get("files", [])
        assert {"report/index.html", "report/report.md"} <= {f["path"] for f in listed}

        ui = _chromium(f"{base}/#/experiments/{exp_id}/runs", shots[1], tmp_path / "chrome-mlflow",
                       "--virtual-time-budget=15000", timeout=180)
        assert f"sweep:{NAME}" in html.unescape(ui), "the runs page lists the sweep's parent run"
        _assert_screenshot(shots[1])
    finally:
        for proc in (web, mlflow):
            _stop(proc)
        _keep(shots)
    for proc in (web, mlflow):
        assert proc.poll() is not None, f"pid {proc.pid} still running"
        with pytest.raises(ProcessLookupError):
            os.killpg(proc.pid, 0)  # nothing left in its process group


# Two online trials of the tests' smallest online size (tests/conftest.py TINY_ONLINE, 600 steps as in
# test_render.py): enough for a logged final actor per method, which is all the clips need.
CLIPS_NAME = "clips-browser"
CLIPS_SPEC = f"""
name: {CLIPS_NAME}
mode: online
method: grid
seed: 0
metrics:
  - {{name: eval/style_return, goal: maximize}}
parameters:
  method: {{values: [flora, finetune]}}
base:
  env: {{name: walker-walk, style: walker/upright}}
  psi0: {{path: authors/walker}}
  bank: {{steps: 2000}}
  eval: {{pairs: 100, epic_transitions: 100, epic_action_samples: 4}}
  agent: {{hidden: 32, batch: 32}}
  query: {{budget: 4, rounds: 2, large_batch: 2}}
  online: {{steps: 600, seed_steps: 200, unsup_steps: 100, feedback_every: 100, eval_every: 600, eval_episodes: 1,
           query_episodes: 5, label_every: 50}}
seeds: [0]
"""
# Same origin as the report, so its script may read the framed page's <video> elements (the report has no script).
PROBE = """<!doctype html><html><body><pre id=probe>pending</pre>
<iframe id=report src="index.html" style="width:1400px;height:2200px"></iframe>
<script>
setInterval(function () {
  var out = document.getElementById("probe");
  try {
    var videos = document.getElementById("report").contentDocument.querySelectorAll("#clips video");
    out.textContent = JSON.stringify(Array.prototype.map.call(videos, function (v) {
      return {src: v.getAttribute("src"), ready: v.readyState, width: v.videoWidth, height: v.videoHeight,
              error: v.error ? v.error.code : null, muted: v.muted, loop: v.loop, controls: v.controls};
    }));
  } catch (e) { out.textContent = "error " + e; }
}, 100);
</script></body></html>
"""


def test_online_report_clips_play_in_chromium(tmp_path, tmp_path_factory, monkeypatch):
    _need_chromium()
    monkeypatch.setenv("FLORA_CACHE", str(tmp_path_factory.getbasetemp() / "flora-report-cache"))
    monkeypatch.chdir(tmp_path)
    (tmp_path / "spec.yaml").write_text(CLIPS_SPEC)
    tracking, storage = f"sqlite:///{tmp_path}/mlflow.db", f"sqlite:///{tmp_path}/optuna.db"
    assert sweep_main(["sweep", "run", str(tmp_path / "spec.yaml"), "--inline", "--storage", storage,
                       "--tracking-uri", tracking]) == 0
    out = tmp_path / "report"
    assert report_main(["report", CLIPS_NAME, "--out", str(out), "--tracking-uri", tracking, "--storage", storage,
                        "--no-log"]) == 0
    page = html.unescape((out / "index.html").read_text())
    clips = sorted(re.findall(r'<video src="(clips/[^"]+\.mp4)"', page))
    assert len(clips) == 2, f"one clip per method, got {clips}: {re.findall(r'<p class=skip>([^<]*)', page)}"
    for method in ("flora", "finetune"):
        assert re.search(rf"<figcaption><b>{method}\.</b> walker-walk, trial #\d seed 0: original return "
                         r"-?\d+\.\d, walker/upright return -?\d+\.\d over 80 steps", page), method
    (out / "probe.html").write_text(PROBE)

    port = _free_port()
    web = _start([sys.executable, "-m", "http.server", str(port), "--bind", "127.0.0.1", "--directory", str(out)],
                 tmp_path / "http-server.log")
    shot = tmp_path / "report-clips.png"
    try:
        url = f"http://127.0.0.1:{port}/probe.html"
        _wait_http(url, web, tmp_path / "http-server.log", 30)
        dom = _chromium(url, shot, tmp_path / "chrome-clips", "--virtual-time-budget=10000",
                        "--autoplay-policy=no-user-gesture-required")
        probe = html.unescape(re.search(r'<pre id="probe">(.*?)</pre>', dom, re.S).group(1))
        assert probe.startswith("["), probe
        videos = json.loads(probe)
        assert sorted(v["src"] for v in videos) == clips
        for v in videos:  # HAVE_CURRENT_DATA or better: the browser decoded the clip, at its size
            assert v["error"] is None and v["ready"] >= 2 and (v["width"], v["height"]) == (160, 120), v
            assert v["muted"] and v["loop"] and v["controls"], v
        fetched = set(re.findall(r'"GET /(clips/[^ ]+\.mp4) HTTP/1\.[01]" 200',
                                 (tmp_path / "http-server.log").read_text()))
        assert fetched == set(clips)
        _assert_screenshot(shot)
    finally:
        _stop(web)
        _keep([shot])
    assert web.poll() is not None
