"""From laptop to cluster (issue #8): docker-compose.yml, and the same topology drilled on loopback.

* ``docker-compose.yml`` is parsed with PyYAML and checked service by service (always), and
  validated by ``docker compose config`` when a compose client is installed (skipped, with the
  reason, only when none is).
* The cluster drill (``ray``, ``slow``): a Ray head and a second Ray node started with ``ray start``,
  an ``mlflow server`` on a fresh Postgres database with artifact serving, the Optuna study on another
  fresh Postgres database (orchestration.drill.LoopbackStack, all on 127.0.0.1). The smoke sweep of
  ``sweeps/quickstart.yaml`` goes in with ``ray job submit``; the drill stops the job mid-trial
  (``ray job stop``) and resubmits it (= resume), then kills the node running a trial (a machine
  loss: SIGKILL to all of its processes) and adds a replacement node, as an autoscaler would. Then
  it checks that every trial completed exactly once, that Optuna states and MLflow run statuses are
  true, and that artifacts are readable through the MLflow server. Every fault and check is a
  ``DRILL:`` line (``pytest -s``; also ``drill.log`` under the test's tmp dir, printed on failure).

  The sweep's ProgressHub (a 0-CPU actor) is pinned to the driver's node by RayExecutor; the drill
  checks that it is not on the node it kills (the drill first found a hub on a killed worker failing
  every later trial).

The drill never touches the session's local Ray (tests/integration/conftest.py ``ray_local``): it
imports no ray, sets RAY_ADDRESS only in its subprocesses, and its nodes have their own temp dirs,
ports and auth token.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]
COMPOSE = ROOT / "docker-compose.yml"
DOCKERFILE = ROOT / "Dockerfile"
SPEC = ROOT / "sweeps" / "quickstart.yaml"
# The submitter's command, on loopback: smoke-sized, one trial at a time so each fault hits one trial.
# every wait of the drill ends by then (typical run: 130-170 s on 2 loaded cores; 420 s ran out once
# with the host stealing 70 % of the CPU)
DRILL_BUDGET_S = 560
ENTRYPOINT = ["flora", "sweep", "run", str(SPEC), "--smoke", "--max-concurrency", "1"]


# ---------------------------------------------------------------------------------------------- compose
def _compose() -> dict:
    return yaml.safe_load(COMPOSE.read_text())


def _command(service: dict) -> str:
    cmd = service.get("command", "")
    return " ".join(cmd) if isinstance(cmd, list) else str(cmd)


def test_compose_services_structure():
    doc = _compose()
    services = doc["services"]
    assert set(services) >= {"postgres", "mlflow", "ray-head", "ray-worker", "optuna-dashboard", "submitter"}

    # One flora image for head, workers and submitter (Ray needs the same Ray and Python everywhere),
    # and for the MLflow server, which needs the Postgres driver the official image lacks.
    built = {name for name, s in services.items() if "build" in s}
    flora_image = services["ray-head"]["image"]
    for name in ("ray-head", "ray-worker", "submitter", "mlflow", "optuna-dashboard"):
        assert services[name]["image"] == flora_image, name
    assert built == {"ray-head"}, "the image is built once; the other services reuse it by name"
    assert services["ray-head"]["build"]["dockerfile"] == "Dockerfile"
    assert services["postgres"]["image"].startswith("postgres:16")

    # postgres: the databases optuna and mlflow, created on first start.
    pg = services["postgres"]
    init = " ".join(json.dumps(c) for c in doc.get("configs", {}).values()) + json.dumps(pg)
    assert "CREATE DATABASE optuna" in init and "CREATE DATABASE mlflow" in init
    assert any("/docker-entrypoint-initdb.d" in str(v) for v in pg.get("configs", []) + pg.get("volumes", []))
    assert "healthcheck" in pg

    ml = _command(services["mlflow"])
    for part in ("mlflow server", "--backend-store-uri postgresql+psycopg2://", "@postgres:5432/mlflow",
                 "--artifacts-destination /mlartifacts", "--serve-artifacts", "--host 0.0.0.0",
                 "--allowed-hosts mlflow,mlflow:5000,localhost,localhost:5000"):
        assert part in ml, part
    assert any(str(v).endswith(":/mlartifacts") for v in services["mlflow"]["volumes"])

    head = services["ray-head"]
    hc = _command(head)
    for part in ("ray start --head", "--port=6379", "--dashboard-host=0.0.0.0", "--block"):
        assert part in hc, part
    assert _gib(head["shm_size"]) >= 2

    worker = services["ray-worker"]
    wc = _command(worker)
    assert "ray start" in wc and "--address=ray-head:6379" in wc and "--block" in wc and "--head" not in wc
    assert "container_name" not in worker, "a fixed container name would break `--scale ray-worker=N`"
    assert _gib(worker["shm_size"]) >= 2

    od = _command(services["optuna-dashboard"])
    assert "optuna-dashboard" in od and "postgresql+psycopg2://" in od and "@postgres:5432/optuna" in od

    sub = services["submitter"]
    sc = _command(sub)
    assert "ray job submit --address http://ray-head:8265" in sc
    assert "-- flora sweep run $$FLORA_SPEC" in sc
    assert sub["environment"]["FLORA_SPEC"] == "${FLORA_SPEC:-sweeps/quickstart.yaml}"
    # The sweep's stores are the services, and they reach the job's driver through its runtime env.
    assert sub["environment"]["FLORA_OPTUNA_STORAGE"].startswith("postgresql+psycopg2://")
    assert sub["environment"]["FLORA_OPTUNA_STORAGE"].endswith("@postgres:5432/optuna")
    assert sub["environment"]["MLFLOW_TRACKING_URI"] == "http://mlflow:5000"
    assert "--runtime-env-json" in sc
    assert sub.get("restart", "no") == "no", "one-shot: resubmitting is a deliberate resume"

    # FLORA_CACHE on storage every Ray node shares.
    for name in ("ray-head", "ray-worker"):
        env = services[name]["environment"]
        assert env["FLORA_CACHE"] == "/cache", name
        assert any(str(v).endswith(":/cache") for v in services[name]["volumes"]), name
    # The Ray cluster's auth token (on by default in Ray 2.61) is the same everywhere.
    tokens = {services[n]["environment"]["RAY_AUTH_TOKEN"] for n in ("ray-head", "ray-worker", "submitter")}
    assert len(tokens) == 1

    # Ordering: the submitter waits for healthy stores and head.
    deps = sub["depends_on"]
    for name in ("ray-head", "mlflow", "postgres"):
        assert deps[name]["condition"] == "service_healthy", name


def _gib(size: str) -> float:
    s = str(size).strip().lower().rstrip("b")
    scale = {"g": 1.0, "m": 1 / 1024, "k": 1 / 1024**2}
    return float(s[:-1]) * scale[s[-1]] if s[-1] in scale else float(s) / 1024**3


def _interpolate(value: str, env: dict[str, str]) -> str:
    """Compose's variable syntax, as much as docker-compose.yml uses: ``$$``, ``${V}``, ``${V:-d}``, ``${V:?e}``."""
    def one(m: re.Match) -> str:
        if m.group(0) == "$$":
            return "$"
        name, op, arg = m.group(1), m.group(2), m.group(3)
        if env.get(name):
            return env[name]
        if op == ":?":
            raise KeyError(f"{name}: {arg}")
        return arg if op == ":-" else ""
    return re.sub(r"\$\$|\$\{(\w+)(?:(:-|:\?)([^}]*))?\}", one, value)


def test_compose_submitter_command_runs_in_a_shell(tmp_path):
    """The submitter's ``sh -c`` line, interpolated as compose does, gives ``ray job submit`` the job's
    runtime env as valid JSON and the spec and flags as separate arguments (a stand-in ``ray`` prints them)."""
    sub = _compose()["services"]["submitter"]
    host = {"RAY_AUTH_TOKEN": "0" * 64, "POSTGRES_PASSWORD": "s3cret", "FLORA_SWEEP_ARGS": "--smoke"}
    env = {k: _interpolate(str(v), host) for k, v in sub["environment"].items()}
    argv = [_interpolate(a, host) for a in sub["command"]]
    assert argv[:2] == ["sh", "-c"]
    fake = tmp_path / "bin" / "ray"
    fake.parent.mkdir()
    fake.write_text(f"#!{sys.executable}\nimport json, sys\nprint(json.dumps(sys.argv[1:]))\n")
    fake.chmod(0o755)
    r = subprocess.run(argv, env={**env, "PATH": f"{fake.parent}:/usr/bin:/bin"}, capture_output=True, text=True,
                       timeout=30)
    assert r.returncode == 0, r.stderr
    args = json.loads(r.stdout)
    sep = args.index("--")
    assert args[:4] == ["job", "submit", "--address", "http://ray-head:8265"]
    runtime_env = json.loads(args[args.index("--runtime-env-json") + 1])
    assert runtime_env == {"env_vars": {
        "FLORA_OPTUNA_STORAGE": "postgresql+psycopg2://flora:s3cret@postgres:5432/optuna",
        "MLFLOW_TRACKING_URI": "http://mlflow:5000"}}
    assert args[sep + 1:] == ["flora", "sweep", "run", "sweeps/quickstart.yaml", "--smoke"]
    with pytest.raises(KeyError, match="RAY_AUTH_TOKEN"):  # no token, no cluster: compose refuses to start
        _interpolate(sub["environment"]["RAY_AUTH_TOKEN"], {})


def test_dockerfile_is_one_flora_image():
    text = DOCKERFILE.read_text()
    assert "FROM python:3.11" in text
    assert re.search(r"pip install \.", text), "the image installs flora from pyproject.toml"
    # pyproject.toml pins what the services need, and the build checks that the image has it.
    deps = " ".join(tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"])
    assert "ray[default]==2.61" in deps and "psycopg2-binary" in deps and "mlflow" in deps
    for module in ("ray", "psycopg2", "mlflow", "optuna_dashboard"):
        assert re.search(rf"python -c \"import [^\"]*\b{module}\b", text), module
    assert "optuna-dashboard" in text
    for path in ("flora", "orchestration", "sweeps", "dashboards"):
        assert f"COPY {path} ./{path}" in text, path


def _compose_client() -> list[str] | None:
    """``docker compose`` (the plugin) or ``docker-compose`` (standalone), whichever answers ``version``."""
    candidates = []
    if shutil.which("docker"):
        candidates.append(["docker", "compose"])
    if shutil.which("docker-compose"):
        candidates.append(["docker-compose"])
    for cmd in candidates:
        try:
            r = subprocess.run(cmd + ["version"], capture_output=True, text=True, timeout=30)
        except (OSError, subprocess.TimeoutExpired):
            continue
        if r.returncode == 0:
            return cmd
    return None


def test_compose_config_validates():
    """``docker compose config`` needs a compose client but no engine."""
    client = _compose_client()
    if client is None:
        have = "the docker CLI without its compose plugin" if shutil.which("docker") else "no docker CLI"
        pytest.skip(f"no compose client (found {have}); `docker compose config` cannot run here. The "
                    "PyYAML structure test still checks docker-compose.yml.")
    env = {"PATH": os.environ.get("PATH", "/usr/bin:/bin"), "HOME": os.environ.get("HOME", "/tmp"),
           "RAY_AUTH_TOKEN": "0" * 64}
    r = subprocess.run(client + ["-f", str(COMPOSE), "config"], capture_output=True, text=True, timeout=60,
                       cwd=ROOT, env=env)
    assert r.returncode == 0, r.stderr
    resolved = yaml.safe_load(r.stdout)
    assert set(resolved["services"]) >= {"postgres", "mlflow", "ray-head", "ray-worker", "optuna-dashboard",
                                         "submitter"}


# ---------------------------------------------------------------------------------------------- drill
@pytest.mark.ray
@pytest.mark.slow
@pytest.mark.timeout(DRILL_BUDGET_S + 120)  # teardown after the budget: stop jobs, nodes and the server
def test_cluster_drill(tmp_path):
    psycopg2 = pytest.importorskip("psycopg2")
    optuna = pytest.importorskip("optuna")
    pytest.importorskip("mlflow")
    from mlflow import MlflowClient
    from optuna.trial import TrialState

    from orchestration.drill import LoopbackStack, wait_for
    from sweeps.spec import load_spec, smoke

    sweep = smoke(load_spec(SPEC))
    run_cap, study_name = sweep.run_cap, sweep.name
    stack = LoopbackStack(tmp_path, ROOT)
    t0 = time.monotonic()
    deadline = t0 + DRILL_BUDGET_S

    def bound(cap: float) -> float:
        """A wait's bound: its own cap, but never past the drill's overall budget."""
        return max(5.0, min(cap, deadline - time.monotonic()))

    faults: list[str] = []
    ok = False
    try:
        try:
            urls = stack.create_databases()
        except psycopg2.OperationalError as exc:
            pytest.skip(f"Postgres on 127.0.0.1:5432 is not reachable: {exc}")
        stack.say(f"fresh Postgres databases {stack.databases}")

        # --------------------------------------------------------------- the stack
        stack.start_head(num_cpus=0)  # the head runs job drivers only; trials need a worker node
        stack.start_mlflow(urls["mlflow"])
        wait_for(stack.gcs_ready, bound(60), "Ray head GCS port")
        stack.start_worker("worker-1", num_cpus=2)
        ups = {}
        for what, ready, cap in (("jobs API", stack.jobs_api_ready, 120),
                                 ("2 nodes", lambda: stack.node_id("worker-1"), 90),
                                 ("mlflow", stack.mlflow_ready, 120)):
            wait_for(ready, bound(cap), what)
            ups[what] = round(time.monotonic() - t0)
        stack.say(f"stack up in {time.monotonic() - t0:.0f} s ({ups}): Ray head {stack.head_port} (dashboard "
                  f"{stack.dashboard_port}) + worker-1, mlflow server {stack.mlflow_port} on Postgres, "
                  f"Optuna on Postgres, FLORA_CACHE {stack.cache}")
        env_vars = {"FLORA_OPTUNA_STORAGE": urls["optuna"], "MLFLOW_TRACKING_URI": stack.mlflow_url}
        storage = optuna.storages.RDBStorage(urls["optuna"])

        def trials():
            try:
                return optuna.load_study(study_name=study_name, storage=storage).get_trials(deepcopy=False)
            except KeyError:
                return []

        def running_on(node: str) -> dict[str, list[str]]:
            """trial number -> roles of that trial's live actors on ``node`` (actor ``flora-<n>-s<seed>-<id>/<role>``)."""
            nid = stack.node_id(node)
            out: dict[str, list[str]] = {}
            for a in stack.alive_actors():
                name = a.get("name") or ""
                if a.get("node_id") == nid and name.startswith("flora-"):
                    out.setdefault(name.split("-")[1], []).append(name.rsplit("/", 1)[1])
            return out

        def mid_trial(node: str, number: int):
            """True once trial ``number`` runs on ``node`` past its start: coordinator plus a role actor."""
            roles = running_on(node).get(str(number), [])
            return "coordinator" in roles and any(r.split(".")[0] in ("env0", "oracle", "learner")
                                                  for r in roles if r != "learner.warm")

        def state(number: int) -> str:
            return next((t.state.name for t in trials() if t.number == number), "absent")

        # --------------------------------------------------------------- fault 1: job stop, resubmit
        stack.submit("drill-1", ENTRYPOINT, env_vars)
        stack.say(f"submitted drill-1: ray job submit --address {stack.dashboard_url} -- {' '.join(ENTRYPOINT)}")
        wait_for(lambda: mid_trial("worker-1", 0), bound(180), "trial 0 running on worker-1", every_s=0.3)
        stopped = stack.stop_job("drill-1")
        wait_for(lambda: stack.job("drill-1")["status"] == "STOPPED", bound(60), "drill-1 STOPPED")
        assert stopped.returncode == 0, stopped.stderr
        wait_for(lambda: state(0) == "FAIL", bound(30), "trial 0 told FAIL after the stop")
        faults.append("job stop")
        stack.say(f"injected job stop at trial 0 running (ray job stop: {stopped.returncode}, job STOPPED)")
        # The controller stopped cleanly on SIGTERM (not SIGKILLed by Ray after RAY_JOB_STOP_WAIT_TIME_S):
        # its trial is FAIL, the trial's run KILLED and the same params enqueued again.
        client = MlflowClient(stack.mlflow_url)
        t0_attrs = next(t for t in trials() if t.number == 0).user_attrs
        waiting = [t for t in trials() if t.state == TrialState.WAITING]
        run0 = client.get_run(t0_attrs["mlflow_run_id"]).info.status
        # Only the stopped controller could have done this before the resubmission; if Ray had to SIGKILL
        # it, the resubmitted controller's stale recovery does it instead (checked at the end).
        clean = run0 == "KILLED" and len(waiting) == 1
        stack.say(f"checked after the stop: trial 0 FAIL, its run {run0}, {len(waiting)} retry WAITING: the "
                  f"controller {'stopped cleanly on SIGTERM' if clean else 'did not stop cleanly'}; resubmitting")

        stack.submit("drill-2", ENTRYPOINT, env_vars)
        stack.say("submitted drill-2 (the same command: resume)")

        # --------------------------------------------------------------- fault 2: node loss mid-trial
        def second_trial_mid():
            done = [t for t in trials() if t.state == TrialState.COMPLETE]
            live = [t for t in trials() if t.state == TrialState.RUNNING]
            return done and live and mid_trial("worker-1", live[0].number) and live[0].number
        victim = wait_for(second_trial_mid, bound(180), "a trial running on worker-1 after one COMPLETE", every_s=0.3)
        n_procs, n_socks, foreign = stack.check_loopback()
        stack.say(f"checked loopback: {n_procs} stack processes hold {n_socks} IP sockets, "
                  f"{len(foreign)} not on 127.0.0.1")
        assert not foreign, foreign
        names = stack.node_names()
        hubs = [names.get(a.get("node_id"), "?") for a in stack.alive_actors() if a.get("class_name") == "ProgressHub"]
        assert "worker-1" not in hubs, f"the ProgressHub must live on the driver's node, found on {hubs}"
        killed = stack.kill_node("worker-1")
        faults.append("node loss")
        stack.say(f"injected node loss: SIGKILL to worker-1 ({len(killed)} processes) with trial {victim} running "
                  f"(the sweep's ProgressHub ran on {', '.join(hubs) or 'no node'})")
        stack.start_worker("worker-2", num_cpus=2)
        stack.say("replacement node worker-2 started (what an autoscaler or a Kubernetes ReplicaSet does)")

        final = wait_for(lambda: stack.job("drill-2")["status"] in ("SUCCEEDED", "FAILED", "STOPPED")
                         and stack.job("drill-2"), bound(240), "drill-2 finished")
        assert final["status"] == "SUCCEEDED", f"{final}\n{stack.job_logs('drill-2')[-6000:]}"
        stack.say(f"drill-2 SUCCEEDED at {time.monotonic() - t0:.0f} s")

        # --------------------------------------------------------------- checks: Optuna
        all_trials = sorted(trials(), key=lambda t: t.number)
        states = {t.number: t.state.name for t in all_trials}
        complete = [t for t in all_trials if t.state == TrialState.COMPLETE]
        failed = [t for t in all_trials if t.state == TrialState.FAIL]
        key = lambda t: json.dumps(t.params, sort_keys=True)  # noqa: E731
        dupes = len(complete) - len({key(t) for t in complete})
        lost = [t.number for t in failed if key(t) not in {key(c) for c in complete}]
        assert len(complete) == run_cap, states
        assert dupes == 0, [t.params for t in complete]
        assert not lost, f"failed trials never completed: {lost}; {states}"
        assert not [n for n, s in states.items() if s in ("RUNNING", "WAITING")], states
        assert states[0] == "FAIL" and states[victim] == "FAIL", states
        retried = {t.user_attrs.get("retry_of") for t in complete}
        assert {0, victim} <= retried, f"each fault's trial completed as its retry: {retried}"
        stack.say(f"checked COMPLETE={len(complete)} (run_cap {run_cap}) duplicates={dupes} lost={len(lost)} "
                  f"(failed trials whose params never completed); "
                  f"trials {states}")

        # --------------------------------------------------------------- checks: MLflow through the server
        exp = client.get_experiment_by_name(f"flora/{sweep.env_label()}/{study_name}")
        runs = client.search_runs([exp.experiment_id], "tags.`flora.kind` = 'trial'")
        by_id = {r.info.run_id: r for r in runs}
        status = {t.number: by_id[t.user_attrs["mlflow_run_id"]].info.status for t in all_trials}
        metric = f"final/{sweep.metric_names[0]}"
        lost_results = [t.number for t in complete if by_id[t.user_attrs["mlflow_run_id"]].info.status != "FINISHED"
                        or metric not in by_id[t.user_attrs["mlflow_run_id"]].data.metrics]
        assert not lost_results, f"COMPLETE trials without a FINISHED run holding {metric}: {lost_results}; {status}"
        assert status[0] == "KILLED", status  # stopped with its controller
        victim_run = by_id[next(t for t in all_trials if t.number == victim).user_attrs["mlflow_run_id"]]
        # The node loss is the trial's failure, seen by the controller: FAILED, with the reason.
        assert victim_run.info.status == "FAILED", status
        assert victim_run.data.tags.get("flora.error"), victim_run.data.tags
        assert len(runs) == len(all_trials), "one child run per trial, none made twice"
        assert all(r.info.status != "RUNNING" for r in runs), status
        stack.say(f"checked lost results=0: every COMPLETE trial has a FINISHED run with {metric}")
        stack.say(f"checked run statuses {status} (FINISHED for COMPLETE; KILLED for the stopped trial, FAILED "
                  f"for the node-loss trial: {victim_run.data.tags['flora.error'][:120]!r})")

        parent_id = optuna.load_study(study_name=study_name, storage=storage).user_attrs["mlflow.parent_run_id"]
        parent = client.get_run(parent_id)
        assert parent.info.status == "FINISHED", parent.info.status
        assert parent.info.artifact_uri.startswith("mlflow-artifacts:"), parent.info.artifact_uri
        dst = tmp_path / "downloaded"
        dst.mkdir()
        got = Path(client.download_artifacts(parent_id, "sweep.yaml", str(dst)))
        assert yaml.safe_load(got.read_text())["name"] == study_name
        seeds = [client.list_artifacts(t.user_attrs["mlflow_run_id"], "results") for t in complete]
        assert all(seeds), "each COMPLETE run has its results/seed*.json"
        stack.say(f"checked artifacts through the server: parent run {parent_id} FINISHED, sweep.yaml "
                  f"downloaded from {parent.info.artifact_uri}, results/ listed for {len(seeds)} runs")
        stack.say(f"figures: faults injected={len(faults)} ({', '.join(faults)}), trials completed={len(complete)}, "
                  f"duplicates={dupes}, lost trials={len(lost)}, lost results={len(lost_results)}, "
                  f"wall {time.monotonic() - t0:.0f} s")
        storage.engine.dispose()
        ok = True
    finally:
        if not ok:
            for sid in ("drill-1", "drill-2"):
                print(f"---- job {sid} logs (tail)\n{stack.job_logs(sid)[-4000:]}")
            for proc in stack.procs.values():
                print(f"---- {proc.name} log (tail)\n{proc.tail(2000)}")
        notes = stack.close()
        for n in notes:
            stack.say(f"teardown: {n}")
        left = stack.leftovers()
        stack.say(f"teardown: stopped everything by pid; {len(left)} processes left; databases dropped; "
                  f"total {time.monotonic() - t0:.0f} s")
        if not ok:
            print(f"---- {stack.log_path}\n{stack.log_path.read_text()}")
    assert not left, f"processes of the drill still alive: {left}"
