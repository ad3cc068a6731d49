"""From laptop to cluster: docker-compose.yml, and the same topology drilled on loopback.

* ``docker-compose.yml`` is parsed with PyYAML and checked service by service (always), and
  validated by ``docker compose config`` when a compose client is installed (skipped, with the
  reason, only when none is). No Docker engine runs here, so what the containers would run is run
  without them instead: the submitter's entrypoint (docker/submit.py) with a stand-in ``ray``; Ray's
  expansion of the job's ``${OPTUNA_DB_PASSWORD}``; the dashboard proxy's entrypoint and Caddyfile under
  the local Caddy in front of a stand-in dashboard (skipped without a caddy binary); the Postgres init
  script on a throwaway local cluster (skipped without initdb/psql 15+), then the services' URLs with
  PGPASSWORD; MLflow's own Host check on the compose file's --allowed-hosts. Secrets: required, never
  defaulted, never on a command line.
* The cluster drill (``ray``, ``slow``): a Ray head and a second Ray node started with ``ray start``,
  an ``mlflow server`` on a fresh Postgres database with artifact serving, the Optuna study on another
  fresh Postgres database (tests/integration/drill.py LoopbackStack, all on 127.0.0.1). The smoke sweep of
  ``sweeps/quickstart.yaml`` goes in with ``ray job submit``; the drill stops the job mid-trial
  (``ray job stop``) and resubmits it (= resume), then kills the node running a trial (a machine
  loss: SIGKILL to all of its processes) and adds a replacement node, as an autoscaler would. The
  sweep runs with warm hosts (the default), and the killed trial runs on a reused host: the host of
  the trial that completed before it. A reused host's actors keep the names of the trial that started
  it, so the drill takes the trial a host runs now from its coordinator's running task (RayExecutor
  names it ``<trial tag>/run``), cross-checked with the one RUNNING Optuna trial. Then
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

import base64
import http.client
import http.server
import json
import os
import re
import shlex
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
from pathlib import Path
from urllib.parse import urlsplit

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
# Warm hosts are on (flora sweep run's default): the node loss hits a trial on a reused host.
ENTRYPOINT = ["flora", "sweep", "run", str(SPEC), "--smoke", "--max-concurrency", "1"]


# ---------------------------------------------------------------------------------------------- compose
# The secrets of docker-compose.yml: each must be required (`${VAR:?message}`) and reach its program
# through the environment only.
SECRETS = ("RAY_AUTH_TOKEN", "POSTGRES_PASSWORD", "OPTUNA_DB_PASSWORD", "MLFLOW_DB_PASSWORD",
           "OPTUNA_DASHBOARD_PASSWORD")
# distinct, recognisable values for them (with characters a shell or a URL would mangle)
SECRET_VALUES = {name: f"s3cret-{name.lower()}-'$x\"" for name in SECRETS}
SECRET_NAME = re.compile(r"PASSWORD|TOKEN|SECRET|PASSWD|PGPASS")
PROXY_DIR = ROOT / "docker" / "dashboard-proxy"
PG_INIT = ROOT / "docker" / "postgres-init" / "10-flora-roles.sh"
SUBMIT = ROOT / "docker" / "submit.py"


def _compose() -> dict:
    return yaml.safe_load(COMPOSE.read_text())


def _command(service: dict, key: str = "command") -> str:
    cmd = service.get(key, "")
    return " ".join(cmd) if isinstance(cmd, list) else str(cmd or "")


def test_compose_services_structure():
    doc = _compose()
    services = doc["services"]
    assert set(services) >= {"postgres", "mlflow", "ray-head", "ray-worker", "optuna-dashboard", "dashboard-proxy",
                             "submitter"}

    # One flora image for head, workers and submitter (Ray needs the same Ray and Python everywhere),
    # and for the MLflow server, which needs the Postgres driver the official image lacks.
    built = {name for name, s in services.items() if "build" in s}
    flora_image = services["ray-head"]["image"]
    for name in ("ray-head", "ray-worker", "submitter", "mlflow", "optuna-dashboard"):
        assert services[name]["image"] == flora_image, name
    assert built == {"ray-head"}, "the image is built once; the other services reuse it by name"
    assert services["ray-head"]["build"]["dockerfile"] == "Dockerfile"
    assert services["postgres"]["image"].startswith("postgres:16")
    assert services["dashboard-proxy"]["image"].startswith("caddy:2")

    # postgres: the role/database init script, run on first start.
    pg = services["postgres"]
    assert "./docker/postgres-init:/docker-entrypoint-initdb.d:ro" in pg["volumes"]
    assert PG_INIT.is_file() and os.access(PG_INIT, os.X_OK), "the entrypoint runs it (not sources it)"
    assert "healthcheck" in pg

    ml = services["mlflow"]
    mc = _command(ml)
    for part in ("mlflow server", "--artifacts-destination /mlartifacts", "--serve-artifacts", "--host 0.0.0.0",
                 "--port 5000"):
        assert part in mc, part
    assert ml["environment"]["MLFLOW_BACKEND_STORE_URI"] == "postgresql+psycopg2://mlflow@postgres:5432/mlflow"
    assert any(str(v).endswith(":/mlartifacts") for v in ml["volumes"])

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
    # The GPU worker group: opt-in (a profile, so CPU hosts start without it), the host's GPUs reserved
    # through compose's device requests, and as many Ray GPUs announced as the trials may reserve.
    gpu = services["ray-gpu-worker"]
    assert gpu["profiles"] == ["gpu"] and gpu["image"] == flora_image
    gc = _command(gpu)
    assert "--address=ray-head:6379" in gc and "--num-gpus=" in gc and "--head" not in gc
    assert gpu["deploy"]["resources"]["reservations"]["devices"][0]["capabilities"] == ["gpu"]
    assert gpu["environment"] == worker["environment"]

    od = services["optuna-dashboard"]["command"]
    assert od[0] == "optuna-dashboard" and od[1] == "postgresql+psycopg2://optuna@postgres:5432/optuna"

    sub = services["submitter"]
    assert sub["entrypoint"] == ["/usr/bin/tini", "--", "python", "/app/docker/submit.py"]
    assert sub["command"] == [], "no image CMD appended to the entrypoint"
    assert "COPY docker/submit.py ./docker/submit.py" in DOCKERFILE.read_text()
    assert sub["environment"]["FLORA_SPEC"] == "${FLORA_SPEC:-sweeps/quickstart.yaml}"
    # The sweep's stores are the services, and they reach the job's driver through its runtime env.
    assert sub["environment"]["FLORA_OPTUNA_STORAGE"] == "postgresql+psycopg2://optuna@postgres:5432/optuna"
    assert sub["environment"]["MLFLOW_TRACKING_URI"] == "http://mlflow:5000"
    assert sub.get("restart", "no") == "no", "one-shot: resubmitting is a deliberate resume"

    # FLORA_CACHE on storage every Ray node shares.
    for name in ("ray-head", "ray-worker", "ray-gpu-worker"):
        env = services[name]["environment"]
        assert env["FLORA_CACHE"] == "/cache", name
        assert any(str(v).endswith(":/cache") for v in services[name]["volumes"]), name
    # The Ray cluster's auth token (on by default in Ray 2.61) is the same everywhere.
    tokens = {services[n]["environment"]["RAY_AUTH_TOKEN"] for n in ("ray-head", "ray-worker", "submitter")}
    assert len(tokens) == 1
    # The job's Optuna password is on the head (where the driver runs), not on the workers.
    assert "OPTUNA_DB_PASSWORD" in head["environment"] and "OPTUNA_DB_PASSWORD" not in worker["environment"]

    # Ordering: the submitter waits for healthy stores and head.
    deps = sub["depends_on"]
    for name in ("ray-head", "mlflow", "postgres"):
        assert deps[name]["condition"] == "service_healthy", name


def _gib(size: str) -> float:
    s = str(size).strip().lower().rstrip("b")
    scale = {"g": 1.0, "m": 1 / 1024, "k": 1 / 1024**2}
    return float(s[:-1]) * scale[s[-1]] if s[-1] in scale else float(s) / 1024**3


_VAR = re.compile(r"\$\$|\$\{(\w+)(?:(:-|:\?)([^}]*))?\}")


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
    return _VAR.sub(one, value)


def _interpolated(node, env: dict[str, str]):
    """The whole compose document, every string interpolated (compose does so after parsing the YAML)."""
    if isinstance(node, dict):
        return {k: _interpolated(v, env) for k, v in node.items()}
    if isinstance(node, list):
        return [_interpolated(v, env) for v in node]
    return _interpolate(node, env) if isinstance(node, str) else node


def _strings(node):
    """Every string value of a parsed compose document."""
    if isinstance(node, dict):
        return [s for v in node.values() for s in _strings(v)]
    if isinstance(node, list):
        return [s for v in node for s in _strings(v)]
    return [node] if isinstance(node, str) else []


def _launch_strings(service: dict) -> dict[str, str]:
    """What ends up on a process's command line: command, entrypoint and healthcheck test, as text."""
    test = (service.get("healthcheck") or {}).get("test", "")
    return {"command": _command(service), "entrypoint": _command(service, "entrypoint"),
            "healthcheck": " ".join(test) if isinstance(test, list) else str(test)}


def test_compose_secrets_are_required_and_never_defaulted():
    """No secret has a default: each reference is ``${VAR:?message}``, and compose refuses to start
    (KeyError here) without any one of them."""
    doc = _compose()
    text = "\n".join(_strings(doc))  # what compose interpolates: every value (comments are not)
    refs = [(m.group(1), m.group(2)) for m in _VAR.finditer(text) if m.group(0) != "$$"]
    secret_refs = [(name, op) for name, op in refs if SECRET_NAME.search(name)]
    assert {name for name, _ in secret_refs} == set(SECRETS), secret_refs
    assert all(op == ":?" for _, op in secret_refs), f"a secret with a default or no check: {secret_refs}"
    assert not re.search(r"\$\{\w*(PASSWORD|TOKEN|SECRET)\w*:?-", COMPOSE.read_text()), "no `:-` default on a secret"
    _interpolated(doc, SECRET_VALUES)  # all set: interpolates
    for name in SECRETS:
        with pytest.raises(KeyError, match=name):
            _interpolated(doc, {k: v for k, v in SECRET_VALUES.items() if k != name})


def test_compose_no_password_on_a_command_line():
    """With every secret set, no secret value is in any command, entrypoint or healthcheck (what ``ps``
    shows); no URL anywhere carries a password; secrets are only in ``environment:``."""
    raw = _compose()["services"]
    doc = _interpolated(_compose(), SECRET_VALUES)
    for name, service in doc["services"].items():
        for key, line in _launch_strings(service).items():
            for secret, value in SECRET_VALUES.items():
                assert value not in line, f"{name} {key}: the value of {secret}"
            assert not re.search(r"://[^/\s@]*:[^/\s@]*@", line), f"{name} {key}: a URL with a password: {line}"
        for key, line in _launch_strings(raw[name]).items():
            # command and entrypoint name no secret at all; a healthcheck may read one from its
            # environment (`os.environ['RAY_AUTH_TOKEN']`) or hand it to psql through psql's environment
            # (`PGPASSWORD="$OPTUNA_DB_PASSWORD" psql ...`), never pass it as an argument
            if key == "healthcheck":
                line = re.sub(r'\bPGPASSWORD="\$\$(OPTUNA|MLFLOW)_DB_PASSWORD" psql ', "psql ", line)
                line = re.sub(r"os\.environ\['\w+'\]", "os.environ[...]", line)
            assert "$POSTGRES_PASSWORD" not in line and "${POSTGRES_PASSWORD" not in line, f"{name} {key}"
            assert not SECRET_NAME.search(line), f"{name} {key}: {line}"
        for var, value in (service.get("environment") or {}).items():
            if "://" in str(value):
                assert urlsplit(str(value)).password is None, f"{name} {var}: a URL with a password"
    # and nothing outside `environment:` holds a secret value
    for name, service in doc["services"].items():
        rest = json.dumps({k: v for k, v in service.items() if k != "environment"})
        for secret, value in SECRET_VALUES.items():
            assert json.dumps(value)[1:-1] not in rest, f"{name}: the value of {secret} outside environment"


def _fake_ray(tmp_path: Path) -> Path:
    """A stand-in ``ray`` that prints its argv as JSON."""
    fake = tmp_path / "bin" / "ray"
    fake.parent.mkdir(exist_ok=True)
    fake.write_text(f"#!{sys.executable}\nimport json, sys\nprint(json.dumps(sys.argv[1:]))\n")
    fake.chmod(0o755)
    return fake


def _run_submitter(tmp_path: Path, host_env: dict[str, str], args: list[str] = ()):
    """The submitter's entrypoint as compose runs it (exec form: no shell), with a stand-in ``ray``."""
    sub = _interpolated(_compose(), host_env)["services"]["submitter"]
    entry = sub["entrypoint"]
    assert entry[:3] == ["/usr/bin/tini", "--", "python"] and entry[3] == "/app/docker/submit.py"
    argv = [sys.executable, str(SUBMIT), *sub["command"], *args]
    fake = _fake_ray(tmp_path)
    env = {**sub["environment"], "PATH": f"{fake.parent}:/usr/bin:/bin"}
    return subprocess.run(argv, env=env, capture_output=True, text=True, timeout=30, cwd=tmp_path)


def test_compose_submitter_passes_arguments_without_a_shell(tmp_path):
    """FLORA_SWEEP_ARGS and ``docker compose run --rm submitter ARG...`` reach ``flora sweep run`` as
    arguments, nothing expanded or run; the runtime env is JSON with no secret in it."""
    marker = tmp_path / "pwned"
    (tmp_path / "a.yaml").write_text("")  # a glob would match it
    hostile = f"--smoke --set 'psi0.path=/d i r' ; touch {marker} $(touch {marker}) `touch {marker}` *.yaml $HOME"
    host = {**SECRET_VALUES, "FLORA_SWEEP_ARGS": hostile, "FLORA_SPEC": "sweeps/my spec.yaml"}
    r = _run_submitter(tmp_path, host, ["--max-concurrency", "1", "$(id)"])
    assert r.returncode == 0, r.stderr
    args = json.loads(r.stdout)
    assert not marker.exists(), "nothing in FLORA_SWEEP_ARGS ran"
    sep = args.index("--")
    assert args[:4] == ["job", "submit", "--address", "http://ray-head:8265"]
    assert args[sep + 1:] == ["flora", "sweep", "run", "sweeps/my spec.yaml", "--smoke", "--set", "psi0.path=/d i r",
                              ";", "touch", str(marker), "$(touch", f"{marker})", "`touch", f"{marker}`", "*.yaml",
                              "$HOME", "--max-concurrency", "1", "$(id)"]
    runtime_env = json.loads(args[args.index("--runtime-env-json") + 1])
    assert runtime_env == {"env_vars": {
        "FLORA_OPTUNA_STORAGE": "postgresql+psycopg2://optuna@postgres:5432/optuna",
        "MLFLOW_TRACKING_URI": "http://mlflow:5000",
        "PGPASSWORD": "${OPTUNA_DB_PASSWORD}"}}  # a reference, resolved on the Ray head
    for secret, value in SECRET_VALUES.items():
        assert value not in r.stdout + r.stderr, secret

    # defaults: the quickstart spec, no flags
    r = _run_submitter(tmp_path, SECRET_VALUES)
    args = json.loads(r.stdout)
    assert args[args.index("--") + 1:] == ["flora", "sweep", "run", "sweeps/quickstart.yaml"]


def test_compose_submitter_refuses_a_password_in_a_store_url(tmp_path):
    """A store URL with a password would put it on the submit line and in the job's stored runtime env:
    exit 2, naming the variable, before ``ray`` runs; unbalanced quotes likewise."""
    fake = _fake_ray(tmp_path)
    base = {"PATH": f"{fake.parent}:/usr/bin:/bin", "MLFLOW_TRACKING_URI": "http://mlflow:5000",
            "FLORA_OPTUNA_STORAGE": "postgresql+psycopg2://optuna@postgres:5432/optuna"}
    for env, needle in (({"FLORA_OPTUNA_STORAGE": "postgresql+psycopg2://optuna:hunter2@postgres:5432/optuna"},
                         "FLORA_OPTUNA_STORAGE carries a password"),
                        ({"MLFLOW_TRACKING_URI": "http://u:hunter2@mlflow:5000"}, "MLFLOW_TRACKING_URI carries"),
                        ({"FLORA_SWEEP_ARGS": "--set 'a=b"}, "FLORA_SWEEP_ARGS: No closing quotation")):
        r = subprocess.run([sys.executable, str(SUBMIT)], env={**base, **env}, capture_output=True, text=True,
                           timeout=30)
        assert r.returncode == 2 and r.stdout == "", (env, r)
        assert needle in r.stderr and "hunter2" not in r.stderr, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_compose_job_password_resolves_on_the_head_only():
    """Ray expands the runtime env's ``${OPTUNA_DB_PASSWORD}`` from the environment of the node that
    starts the job's process (ray._private.utils.update_envs, what RuntimeEnvContext runs before a
    worker starts): the password on the head, an empty string on a worker that lacks it."""
    pytest.importorskip("ray")
    env_vars = {"PGPASSWORD": "${OPTUNA_DB_PASSWORD}", "FLORA_OPTUNA_STORAGE": "postgresql+psycopg2://optuna@h/o"}
    code = ("import json, os, sys\nfrom ray._private.utils import update_envs\n"
            "update_envs(json.loads(sys.argv[1]))\nprint(json.dumps(os.environ.get('PGPASSWORD')))\n")
    base = {"PATH": os.environ.get("PATH", "/usr/bin:/bin"), "HOME": os.environ.get("HOME", "/tmp")}
    secret = SECRET_VALUES["OPTUNA_DB_PASSWORD"]
    for node_env, expected in (({"OPTUNA_DB_PASSWORD": secret}, secret), ({}, "")):
        r = subprocess.run([sys.executable, "-c", code, json.dumps(env_vars)], env={**base, **node_env},
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        assert json.loads(r.stdout.strip().splitlines()[-1]) == expected


def test_compose_mlflow_allowed_hosts():
    """The in-network name and both loopback names, with and without the port, are in --allowed-hosts;
    MLflow's own Host check (exact match unless a pattern has ``*``) accepts them and nothing else."""
    cmd = _compose()["services"]["mlflow"]["command"]
    hosts = cmd[cmd.index("--allowed-hosts") + 1].split(",")
    assert {"mlflow", "mlflow:5000", "localhost", "localhost:5000", "127.0.0.1", "127.0.0.1:5000"} <= set(hosts)
    assert not [h for h in hosts if "*" in h], "no wildcard"
    security = pytest.importorskip("mlflow.server.security_utils")
    for host in ("127.0.0.1:5000", "localhost:5000", "mlflow:5000", "mlflow", "localhost"):
        assert security.is_allowed_host_header(hosts, host), host
    for host in ("evil.example", "evil.example:5000", "127.0.0.1.evil.example:5000", ""):
        assert not security.is_allowed_host_header(hosts, host), host


# ------------------------------------------------------------------ compose: the dashboard proxy
def _caddyfile_tree(text: str) -> list:
    """A Caddyfile as nested ``[tokens, children]`` (enough of the format for this file: one directive
    or block opener per line, ``#`` comments, quoted strings)."""
    root: list = []
    stack = [root]
    for raw in text.splitlines():
        toks = shlex.split(raw, comments=True)
        if not toks:
            continue
        if toks == ["}"]:
            stack.pop()
            continue
        if toks[-1] == "{":
            node = [toks[:-1], []]
            stack[-1].append(node)
            stack.append(node[1])
        else:
            stack[-1].append([toks, []])
    assert len(stack) == 1, "unbalanced braces"
    return root


def test_compose_dashboard_behind_the_proxy():
    """optuna-dashboard publishes no port; the proxy publishes loopback only; its Caddyfile checks Host,
    then Origin, then Basic auth, and only then proxies to the dashboard."""
    services = _compose()["services"]
    od, proxy = services["optuna-dashboard"], services["dashboard-proxy"]
    assert "ports" not in od and "network_mode" not in od, "the dashboard is reachable only through the proxy"
    assert proxy["ports"] == ["127.0.0.1:8080:8080"]
    assert proxy["entrypoint"] == ["/bin/sh", "/etc/flora-proxy/entrypoint.sh"]
    assert "./docker/dashboard-proxy:/etc/flora-proxy:ro" in proxy["volumes"]
    assert proxy["environment"]["CADDYFILE"] == "/etc/flora-proxy/Caddyfile"
    assert proxy["environment"]["OPTUNA_DASHBOARD_PASSWORD"].startswith("${OPTUNA_DASHBOARD_PASSWORD:?")
    published = {n for n, s in services.items() if s.get("ports")}
    assert published == {"mlflow", "ray-head", "dashboard-proxy"}
    for name in published:
        assert all(str(p).startswith("127.0.0.1:") for p in services[name]["ports"]), name

    tree = _caddyfile_tree((PROXY_DIR / "Caddyfile").read_text())
    (glob_toks, glob), (site_toks, site) = tree
    assert glob_toks == [] and ["admin", "off"] in [t for t, _ in glob] and ["persist_config", "off"] in [
        t for t, _ in glob]
    assert site_toks == [":8080"]
    (route_toks, route), = site
    assert route_toks == ["route"], "route keeps the checks in the order written"
    steps = [t[0] for t, _ in route]
    assert steps == ["@foreign_host", "respond", "@foreign_origin", "respond", "basic_auth", "reverse_proxy"], steps
    by_first = {t[0] + (t[1] if t[0] == "respond" else ""): (t, c) for t, c in route}
    host_toks, _ = by_first["@foreign_host"]
    assert host_toks[:3] == ["@foreign_host", "not", "host"] and set(host_toks[3:]) == {"localhost", "127.0.0.1"}
    assert by_first["respond@foreign_host"][0][-1] == "421"
    _, origin = by_first["@foreign_origin"]
    assert origin[0][0] == ["header", "Origin", "*"] and origin[1][0] == ["not"]
    assert {tuple(t) for t, _ in origin[1][1]} == {("header", "Origin", "http://localhost:8080"),
                                                  ("header", "Origin", "http://127.0.0.1:8080")}
    assert by_first["respond@foreign_origin"][0][-1] == "403"
    _, auth = by_first["basic_auth"]
    assert [t for t, _ in auth] == [["{$OPTUNA_DASHBOARD_USER}", "{$OPTUNA_DASHBOARD_PASSWORD_HASH}"]]
    assert by_first["reverse_proxy"][0] == ["reverse_proxy", "optuna-dashboard:8080"]
    entry = (PROXY_DIR / "entrypoint.sh").read_text()
    assert "| caddy hash-password" in entry and "unset OPTUNA_DASHBOARD_PASSWORD" in entry
    assert "--plaintext" not in entry, "the password goes on stdin, not on a command line"


class _Upstream(http.server.BaseHTTPRequestHandler):
    """A stand-in optuna-dashboard: records what reaches it."""
    seen: list = []

    def _any(self):
        type(self).seen.append((self.command, self.path, self.headers.get("Host")))
        body = b"dashboard"
        self.send_response(200)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    do_GET = do_POST = do_DELETE = do_PUT = do_PATCH = _any

    def log_message(self, *args):
        pass


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _caddy_version(caddy: str) -> tuple[int, int]:
    out = subprocess.run([caddy, "version"], capture_output=True, text=True, timeout=30).stdout
    m = re.search(r"v?(\d+)\.(\d+)", out)
    return (int(m.group(1)), int(m.group(2))) if m else (0, 0)


def test_compose_dashboard_proxy_enforces_host_origin_and_auth(tmp_path):
    """The real proxy logic: entrypoint.sh and the Caddyfile run by Caddy on loopback, in front of a
    stand-in dashboard. A foreign Host (what a DNS-rebinding page sends, the request that deleted a
    study) gets 421 and a foreign Origin 403 before authentication; a missing or wrong password 401;
    none of them reaches the dashboard. The running Caddy holds only the hash."""
    caddy = shutil.which("caddy")
    if caddy is None:
        pytest.skip("no caddy binary (Debian: apt-get install caddy); the Caddyfile is still checked by "
                    "test_compose_dashboard_behind_the_proxy")
    port, up_port = _free_port(), _free_port()
    text = (PROXY_DIR / "Caddyfile").read_text()
    # the compose-only parts, for loopback: listen address, upstream, and the directive's pre-2.8 name
    for old, new in ((":8080 {", f":{port} {{\n\tbind 127.0.0.1"),
                     ("reverse_proxy optuna-dashboard:8080", f"reverse_proxy 127.0.0.1:{up_port}")):
        assert text.count(old) == 1, old
        text = text.replace(old, new)
    version = _caddy_version(caddy)
    if version < (2, 8):  # e.g. Debian 12's 2.6: the directive's old name (still an alias in 2.8+)
        assert text.count("basic_auth {") == 1
        text = text.replace("basic_auth {", "basicauth {")
    if version < (2, 7):  # persist_config came in 2.6.3; autosave then goes to this test's XDG_CONFIG_HOME
        text = text.replace("\tpersist_config off\n", "")
    (tmp_path / "Caddyfile").write_text(text)

    _Upstream.seen = []
    upstream = http.server.ThreadingHTTPServer(("127.0.0.1", up_port), _Upstream)
    threading.Thread(target=upstream.serve_forever, daemon=True).start()
    password = "pa ss$w\"d'x"
    env = {"PATH": f"{Path(caddy).parent}:/usr/bin:/bin", "HOME": str(tmp_path),
           "XDG_CONFIG_HOME": str(tmp_path / "config"), "XDG_DATA_HOME": str(tmp_path / "data"),
           "OPTUNA_DASHBOARD_USER": "flora", "OPTUNA_DASHBOARD_PASSWORD": password,
           "CADDYFILE": str(tmp_path / "Caddyfile")}
    log = open(tmp_path / "caddy.log", "w")
    proc = subprocess.Popen(["sh", str(PROXY_DIR / "entrypoint.sh")], env=env, stdout=log, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 30
        while True:
            assert proc.poll() is None, (tmp_path / "caddy.log").read_text()
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                assert time.monotonic() < deadline, (tmp_path / "caddy.log").read_text()
                time.sleep(0.2)

        good = "Basic " + base64.b64encode(f"flora:{password}".encode()).decode()
        bad = "Basic " + base64.b64encode(b"flora:wrong").decode()

        def status(method: str, host: str, auth: str | None = None, origin: str | None = None) -> int:
            conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
            headers = {"Host": host, **({"Authorization": auth} if auth else {}),
                       **({"Origin": origin} if origin is not None else {})}
            conn.request(method, "/api/studies/0", headers=headers)
            code = conn.getresponse().status
            conn.close()
            return code

        refused = [
            ("DELETE", "evil.example", good, None, 421),         # DNS rebinding, even with the password
            ("DELETE", "evil.example:8080", None, None, 421),
            ("GET", "localhost.evil.example:8080", good, None, 421),
            ("DELETE", "localhost:8080", good, "http://evil.example", 403),  # cross-site, cached credentials
            ("POST", "127.0.0.1:8080", good, "null", 403),
            ("DELETE", "localhost:8080", good, "http://localhost:9999", 403),
            ("DELETE", "localhost:8080", None, None, 401),
            ("DELETE", "localhost:8080", bad, None, 401),
            ("GET", "127.0.0.1:8080", bad, "http://127.0.0.1:8080", 401),
        ]
        for method, host, auth, origin, expected in refused:
            assert status(method, host, auth, origin) == expected, (method, host, auth, origin)
        assert _Upstream.seen == [], "a refused request reached the dashboard"

        allowed = [("GET", "localhost:8080", None), ("GET", "127.0.0.1:8080", None),
                   ("DELETE", "localhost:8080", "http://localhost:8080"),
                   ("POST", "127.0.0.1:8080", "http://127.0.0.1:8080")]
        for method, host, origin in allowed:
            assert status(method, host, good, origin) == 200, (method, host, origin)
        assert [(m, h) for m, _, h in _Upstream.seen] == [(m, h) for m, h, _ in allowed]

        # the entrypoint exec'd Caddy: it holds the bcrypt hash, not the password, in environ and argv
        environ = Path(f"/proc/{proc.pid}/environ").read_bytes().split(b"\0")
        cmdline = Path(f"/proc/{proc.pid}/cmdline").read_bytes()
        assert Path(f"/proc/{proc.pid}/exe").resolve().name == "caddy"
        assert not [e for e in environ if password.encode() in e] and password.encode() not in cmdline
        assert any(e.startswith(b"OPTUNA_DASHBOARD_PASSWORD_HASH=$2") for e in environ)
        if "persist_config off" in text:
            assert not (tmp_path / "config" / "caddy" / "autosave.json").exists(), "persist_config off"
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        log.close()
        upstream.shutdown()
        upstream.server_close()


# ------------------------------------------------------------------ compose: Postgres roles
def test_compose_postgres_init_script_makes_one_owner_role_per_database():
    """Static: roles optuna and mlflow, neither a superuser, each owning its database, passwords read
    with psql's \\getenv (never on a command line), PUBLIC's access to the databases revoked; and no
    service logs in as the superuser."""
    text = PG_INIT.read_text()
    for role in ("optuna", "mlflow"):
        m = re.search(rf"CREATE ROLE {role} WITH ([A-Z ]+?)\s+PASSWORD :'{role}_password';", text)
        assert m and {"LOGIN", "NOSUPERUSER", "NOCREATEDB", "NOCREATEROLE"} <= set(m.group(1).split()), role
        assert f"CREATE DATABASE {role} OWNER {role};" in text
        assert f"REVOKE ALL ON DATABASE {role} FROM PUBLIC;" in text
        assert f"\\getenv {role}_password {role.upper()}_DB_PASSWORD" in text
    assert not re.search(r"(?<!NO)SUPERUSER", text), "no role is made a superuser"
    assert "<<'SQL'" in text, "a quoted here-doc: the shell expands nothing inside the SQL"
    services = _compose()["services"]
    superuser = services["postgres"]["environment"]["POSTGRES_USER"]
    for name in ("mlflow", "optuna-dashboard", "submitter"):
        flat = json.dumps(services[name])
        assert f"://{superuser}@" not in flat and f"://{superuser}:" not in flat, name
    assert "-U optuna -d optuna" in _launch_strings(services["postgres"])["healthcheck"]
    assert "-U mlflow -d mlflow" in _launch_strings(services["postgres"])["healthcheck"]


def _pg_binaries() -> tuple[str, str, str] | None:
    """initdb, pg_ctl and a psql of version 15 or newer (``\\getenv``), or None."""
    found = [shutil.which(b) for b in ("initdb", "pg_ctl", "psql")]
    if not all(found):
        return None
    out = subprocess.run([found[2], "--version"], capture_output=True, text=True).stdout
    m = re.search(r"(\d+)\.", out)
    return tuple(found) if m and int(m.group(1)) >= 15 else None


@pytest.fixture
def private_postgres():
    """A throwaway Postgres cluster on 127.0.0.1 (scram for TCP, trust on its own socket, as the
    postgres image does), so the init script runs on an empty server of its own."""
    bins = _pg_binaries()
    if bins is None:
        pytest.skip("no initdb/pg_ctl/psql 15+ here")
    initdb, pg_ctl, _ = bins
    as_user: list[str] = []
    base = Path(tempfile.mkdtemp(prefix="flora-pg-"))  # not under pytest's tmp_path: postgres must reach it
    if os.geteuid() == 0:  # initdb refuses root
        try:
            import pwd
            pw = pwd.getpwnam("postgres")
        except KeyError:
            shutil.rmtree(base)
            pytest.skip("running as root without a postgres user for initdb")
        os.chown(base, pw.pw_uid, pw.pw_gid)
        as_user = ["runuser", "-u", "postgres", "--"]
    port = _free_port()
    data = base / "data"
    try:
        subprocess.run(as_user + [initdb, "-D", str(data), "-U", "postgres", "--auth-local=trust",
                                  "--auth-host=scram-sha-256", "-E", "UTF8"],
                       check=True, capture_output=True, timeout=120)
        subprocess.run(as_user + [pg_ctl, "-D", str(data), "-l", str(base / "log"), "-w", "-t", "60", "-o",
                                  f"-c listen_addresses=127.0.0.1 -p {port} -k {base} -c fsync=off", "start"],
                       check=True, capture_output=True, timeout=120)
        yield {"socket": str(base), "port": port}
    finally:
        subprocess.run(as_user + [pg_ctl, "-D", str(data), "-m", "immediate", "stop"], capture_output=True,
                       timeout=60)
        shutil.rmtree(base, ignore_errors=True)


def test_compose_postgres_roles_work_with_passwordless_urls(private_postgres):
    """The init script on an empty server, as the postgres image runs it; then the services' own URLs
    (no password in them) with PGPASSWORD: each role reaches its own database only, is no superuser, and
    can create its schema (Optuna's here), and no login works without the password."""
    sqlalchemy = pytest.importorskip("sqlalchemy")
    pytest.importorskip("psycopg2")
    optuna = pytest.importorskip("optuna")
    port = private_postgres["port"]
    passwords = {"optuna": SECRET_VALUES["OPTUNA_DB_PASSWORD"], "mlflow": SECRET_VALUES["MLFLOW_DB_PASSWORD"]}
    env = {"PATH": os.environ.get("PATH", "/usr/bin:/bin"), "PGHOST": private_postgres["socket"],
           "PGPORT": str(port), "POSTGRES_USER": "postgres", "POSTGRES_DB": "postgres",
           "OPTUNA_DB_PASSWORD": passwords["optuna"], "MLFLOW_DB_PASSWORD": passwords["mlflow"]}
    missing = subprocess.run(["sh", str(PG_INIT)], env={k: v for k, v in env.items() if k != "MLFLOW_DB_PASSWORD"},
                             capture_output=True, text=True, timeout=60)
    assert missing.returncode != 0 and "MLFLOW_DB_PASSWORD" in missing.stderr
    r = subprocess.run(["sh", str(PG_INIT)], env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr

    def url(role: str, db: str) -> str:  # the compose services' URLs, on this server
        return f"postgresql+psycopg2://{role}@127.0.0.1:{port}/{db}"

    def connect(role: str, db: str, password: str | None):
        engine = sqlalchemy.create_engine(url(role, db), poolclass=sqlalchemy.pool.NullPool)
        old = os.environ.pop("PGPASSWORD", None)
        if password is not None:
            os.environ["PGPASSWORD"] = password
        try:
            with engine.connect() as c:
                return c.execute(sqlalchemy.text(
                    "select rolsuper, rolcreatedb, rolcreaterole, pg_get_userbyid(d.datdba) "
                    "from pg_roles r, pg_database d where r.rolname = current_user and d.datname = current_database()"
                )).one()
        finally:
            os.environ.pop("PGPASSWORD", None)
            if old is not None:
                os.environ["PGPASSWORD"] = old
            engine.dispose()

    for role, other in (("optuna", "mlflow"), ("mlflow", "optuna")):
        assert tuple(connect(role, role, passwords[role])) == (False, False, False, role)
        with pytest.raises(sqlalchemy.exc.OperationalError, match="permission denied for database"):
            connect(role, other, passwords[role])
        with pytest.raises(sqlalchemy.exc.OperationalError, match="password"):
            connect(role, role, None)
        with pytest.raises(sqlalchemy.exc.OperationalError, match="password authentication failed"):
            connect(role, role, "wrong")

    # the study database: Optuna creates its schema as the owner role, as the sweep's driver does
    os.environ["PGPASSWORD"] = passwords["optuna"]
    try:
        storage = optuna.storages.RDBStorage(url("optuna", "optuna"))
        optuna.create_study(study_name="compose-roles", storage=storage)
        assert optuna.get_all_study_names(storage) == ["compose-roles"]
        storage.engine.dispose()
    finally:
        del os.environ["PGPASSWORD"]


def test_dockerfile_is_one_flora_image():
    text = DOCKERFILE.read_text()
    assert "FROM python:3.11" in text
    assert re.search(r"pip install -c requirements\.lock \"\.\[all\]\"", text), \
        "the image installs flora and every extra from pyproject.toml, each at the lock's version"
    assert "COPY pyproject.toml requirements.lock" in text or "requirements.lock" in text.split("pip install -c")[0]
    # pyproject.toml pins what the services need (the ray and sweeps extras), and the build checks that the image
    # has it.
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    extras = project["optional-dependencies"]
    deps = " ".join(project["dependencies"] + extras["ray"] + extras["sweeps"])
    (everything,) = extras["all"]
    assert {"ray", "sweeps", "ui"} <= set(everything.removeprefix("flora-rl[").rstrip("]").split(","))
    assert "ray[default]==2.61" in deps and "psycopg2-binary" in deps and "mlflow" in deps
    for module in ("ray", "psycopg2", "mlflow", "optuna_dashboard"):
        assert re.search(rf"python -c \"import [^\"]*\b{module}\b", text), module
    assert "optuna-dashboard" in text
    for path in ("flora", "orchestration", "sweeps", "dashboards", "flora_cli"):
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
           **{name: "0" * 64 for name in SECRETS}}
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

    from drill import LoopbackStack, wait_for
    from sweeps.smoke import smoke
    from sweeps.spec import load_spec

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

        def trial_of(tag: str) -> int:
            """The trial number in a RayExecutor tag ``flora-<n>-s<seed>-<id>`` (actor and task names begin so)."""
            return int(tag.split("-")[1])

        def running_on(node: str) -> dict[int, dict]:
            """trial number -> {"host": the trial whose tag the host's actors carry, "roles": the host's live role
            actors} for each trial a coordinator on ``node`` is running now.

            A warm host's coordinator, learner and oracle keep the names of the trial that started the host, so the
            trial it runs *now* comes from its running task, which RayExecutor names ``<trial tag>/run`` (``run``
            on a fresh host, ``run_next`` on a reused one); role actors made for this trial (env workers, never
            reused) carry its own tag."""
            nid = stack.node_id(node)
            mine = [a for a in stack.alive_actors()
                    if a.get("node_id") == nid and str(a.get("name") or "").startswith("flora-")]
            roles: dict[str, list[str]] = {}
            for a in mine:
                tag, role = a["name"].rsplit("/", 1)
                roles.setdefault(tag, []).append(role)
            coords = {a["actor_id"]: a["name"].rsplit("/", 1)[0] for a in mine if a["name"].endswith("/coordinator")}
            out: dict[int, dict] = {}
            for task in stack.running_tasks():
                name, host = str(task.get("name") or ""), coords.get(task.get("actor_id"))
                if host is None or not (name.startswith("flora-") and name.endswith("/run")):
                    continue
                tag = name[:-len("/run")]
                out[trial_of(tag)] = {"host": trial_of(host), "roles": [
                    r for t in dict.fromkeys((host, tag)) for r in roles.get(t, []) if r != "coordinator"]}
            return out

        def mid_trial(node: str, number: int) -> dict | None:
            """``running_on(node)[number]`` once trial ``number``, the one RUNNING Optuna trial (the drill runs
            one at a time), runs on ``node`` past its start: its coordinator's task runs it there and a role
            actor is up (on a fresh host one the coordinator made, not only the warm learner the executor
            started beside it; on a reused host the earlier trial's roles, being rebuilt for this one)."""
            run = running_on(node).get(number)
            if run is None or [t.number for t in trials() if t.state == TrialState.RUNNING] != [number]:
                return None
            kinds = ("env0", "oracle", "learner")
            fresh = run["host"] == number
            made = [r for r in run["roles"] if r.split(".")[0] in kinds and not (fresh and r == "learner.warm")]
            return run if made else None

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
            run = done and len(live) == 1 and mid_trial("worker-1", live[0].number)
            return run and (live[0].number, run)
        victim, victim_run_on = wait_for(second_trial_mid, bound(180), "a trial running on worker-1 after one COMPLETE",
                                         every_s=0.3)
        # Warm hosts are flora sweep run's default: the trial after a COMPLETE one runs on that trial's host.
        host_trial = victim_run_on["host"]
        assert host_trial != victim, f"trial {victim} ran on a fresh host, not a reused one: {victim_run_on}"
        stack.say(f"trial {victim} runs on worker-1 on the warm host of trial {host_trial} (its actors "
                  f"{victim_run_on['roles']} carry that trial's names or its own)")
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
                  f"on the reused host of trial {host_trial} (the sweep's ProgressHub ran on "
                  f"{', '.join(hubs) or 'no node'})")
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
        assert states[host_trial] == "COMPLETE", f"the reused host's first trial finished cleanly: {states}"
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
