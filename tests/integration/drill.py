"""The docker-compose topology on loopback, without containers: the cluster drill of tests/integration/test_cluster_drill.py.

:class:`LoopbackStack` starts, bound to 127.0.0.1 only and on free ports:

* a Ray head (``ray start --head --block``) with its dashboard, which serves the Jobs API. It is
  given 0 CPUs by default, so it runs the job drivers and no trial, like a head pod on KubeRay;
* Ray worker nodes (``ray start --address HEAD --block``), each with its own ports and ``--temp-dir``
  (the head's too), so neither node shares a session directory or a ``ray_current_cluster`` file
  with any other Ray on the machine (a pytest session's ``ray.init`` looks for that file under
  ``/tmp/ray``, never here);
* an ``mlflow server`` whose backend store is a fresh Postgres database and which serves artifacts
  from a local folder (``--artifacts-destination``);
* a fresh Postgres database for the Optuna study.

Nothing here imports ray and nothing here sets ``RAY_ADDRESS`` in this process: the driver side goes
through the ``ray`` CLI (``ray job submit`` / ``ray job stop``) and the dashboard's HTTP API, so a
``ray.init`` in the calling process is neither reused nor disturbed. The stack has its own Ray auth
token (Ray 2.61 turns token authentication on by default), passed as ``RAY_AUTH_TOKEN`` to its
processes only: ``~/.ray/auth_token`` is neither read nor written, and nothing else can attach to it.

Loopback only. ``ray start`` replaces a loopback ``--node-ip-address`` by the host's outward address
(``ray._private.services.resolve_ip_for_localhost``) so that nodes on other machines can reach it, and
every Ray client resolves ``127.0.0.1`` the same way unless ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``
(Ray's single-host mode) is set, which in turn makes ``ray start --address`` refuse to add a node.
So the stack's processes get ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0`` (``127.0.0.1`` stays
``127.0.0.1`` in the head, drivers, agents and Ray workers), and worker nodes are started by
:data:`RAY_START_WORKER`: ``ray start`` with that check lifted and the address kept as given, in its
own process only. The head is a plain ``ray start --head``.

Every process is started in a session of its own, with ``FLORA_DRILL_TOKEN=<random>`` (and, on a
Ray node, ``FLORA_DRILL_NODE=<node name>``, which :meth:`LoopbackStack.kill_node` uses) in its
environment, and its pid is recorded. :meth:`LoopbackStack.close` ends the recorded process groups
(SIGTERM, then SIGKILL after a bound), then every process that still carries this stack's token (Ray
worker processes and job drivers run in sessions of their own, the token is how they are found), by
pid, and finally drops the databases. Every wait is bounded (:func:`wait_for`).
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import tempfile
import time
import urllib.request
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

LOOPBACK = "127.0.0.1"
TOKEN_VAR = "FLORA_DRILL_TOKEN"
NODE_VAR = "FLORA_DRILL_NODE"  # which node a process belongs to: Ray workers inherit it from their raylet
# `ray start --address`, keeping --node-ip-address 127.0.0.1 literal on a single host (module docstring).
RAY_START_WORKER = ("import sys; import ray._private.ray_constants as c, ray._private.services as s; "
                    "c.ENABLE_RAY_CLUSTER = True; s.resolve_ip_for_localhost = lambda host: host; "
                    "from ray.scripts.scripts import main; sys.argv[0] = 'ray'; sys.exit(main())")
PG_ADMIN = {"host": LOOPBACK, "port": 5432, "user": "postgres", "dbname": "postgres"}
# Ray per-node ports that default to fixed numbers (52365, 8265, 10001, ...) and would collide
# between two nodes on one host or with another Ray on the machine.
NODE_PORTS = ("node-manager-port", "object-manager-port", "dashboard-agent-listen-port",
              "dashboard-agent-grpc-port", "runtime-env-agent-port", "metrics-export-port")


class DrillTimeout(AssertionError):
    """A bounded wait ran out; the message says what was awaited."""


def wait_for(pred: Callable[[], Any], bound_s: float, what: str, every_s: float = 0.5) -> Any:
    """Call ``pred`` until it returns something truthy (returned) or ``bound_s`` passes (DrillTimeout)."""
    deadline = time.monotonic() + bound_s
    last_exc: BaseException | None = None
    while True:
        try:
            value = pred()
            if value:
                return value
        except Exception as exc:  # noqa: BLE001 - a service still coming up; retried until the bound
            last_exc = exc
        if time.monotonic() >= deadline:
            extra = f" (last error: {last_exc})" if last_exc is not None else ""
            raise DrillTimeout(f"{what}: not within {bound_s:g} s{extra}")
        time.sleep(every_s)


def free_ports(n: int) -> list[int]:
    """``n`` distinct ports that were free on 127.0.0.1 a moment ago (all bound at once, then released)."""
    socks = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.bind((LOOPBACK, 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


_NO_PROXY = urllib.request.build_opener(urllib.request.ProxyHandler({}))  # loopback never goes through a proxy


def http_json(url: str, method: str = "GET", body: Any = None, timeout: float = 5.0,
              token: str | None = None) -> Any:
    """One HTTP request to a loopback service (``token``: Ray's bearer token); the decoded JSON (or text)."""
    if not url.startswith(f"http://{LOOPBACK}:"):
        raise ValueError(f"the drill only talks to {LOOPBACK}: {url}")
    data = None if body is None else json.dumps(body).encode()
    headers = {"Content-Type": "application/json"}
    if token:
        headers["Authorization"] = f"Bearer {token}"
    req = urllib.request.Request(url, data=data, method=method, headers=headers)
    with _NO_PROXY.open(req, timeout=timeout) as resp:
        raw = resp.read().decode()
    try:
        return json.loads(raw)
    except ValueError:
        return raw


def port_open(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.5)
        return s.connect_ex((LOOPBACK, port)) == 0


def _read(path: str) -> bytes:
    try:
        with open(path, "rb") as fh:
            return fh.read()
    except OSError:
        return b""


def pids_with(needle: bytes, where: str = "environ") -> list[int]:
    """Pids (not this process) whose ``/proc/<pid>/<where>`` (environ or cmdline) contains ``needle``."""
    me = os.getpid()
    out = []
    for name in os.listdir("/proc"):
        if name.isdigit() and int(name) != me and needle in _read(f"/proc/{name}/{where}"):
            out.append(int(name))
    return out


def _addr(hexaddr: str) -> str:
    """An address of /proc/net/{tcp,udp}[6] ("0100007F:1F90") as text, without the port."""
    ip = bytes.fromhex(hexaddr.split(":")[0])
    words = b"".join(ip[i:i + 4][::-1] for i in range(0, len(ip), 4))  # each 32-bit word is host-order
    text = socket.inet_ntop(socket.AF_INET if len(ip) == 4 else socket.AF_INET6, words)
    return text[len("::ffff:"):] if text.startswith("::ffff:") else text


def _socket_table() -> dict[str, tuple[str, str, str, str]]:
    """inode -> (protocol, local address, remote address, state) for every IP socket of this netns."""
    table = {}
    for proto in ("tcp", "tcp6", "udp", "udp6"):
        for line in _read(f"/proc/net/{proto}").decode().splitlines()[1:]:
            f = line.split()
            if len(f) > 9:
                table[f[9]] = (proto, _addr(f[1]), _addr(f[2]), f[3])
    return table


def foreign_sockets(pids: Iterable[int]) -> tuple[int, list[str]]:
    """(how many IP sockets ``pids`` hold, descriptions of those that are not loopback-only): a
    connection to or from another address, or a listener on another or every address."""
    loop = {"127.0.0.1", "::1"}
    table = _socket_table()
    count, bad = 0, []
    for pid in pids:
        try:
            fds = os.listdir(f"/proc/{pid}/fd")
        except OSError:
            continue
        for fd in fds:
            try:
                target = os.readlink(f"/proc/{pid}/fd/{fd}")
            except OSError:
                continue
            if not target.startswith("socket:["):
                continue
            entry = table.get(target[len("socket:["):-1])
            if entry is None:
                continue  # a Unix socket
            count += 1
            proto, local, remote, state = entry
            unconnected = remote in ("0.0.0.0", "::")
            if local not in loop or (not unconnected and remote not in loop):
                name = _read(f"/proc/{pid}/comm").decode().strip()
                bad.append(f"{name}[{pid}] {proto} {local} -> {remote} state {state}")
    return count, bad


def _alive(pid: int) -> bool:
    stat = _read(f"/proc/{pid}/stat")
    if not stat:
        return False
    return stat.rsplit(b")", 1)[1].split()[0] != b"Z"  # a zombie is already dead


@dataclass
class Proc:
    """A process group this stack started: ``name`` (head, worker-1, mlflow, ...), its Popen, its log."""

    name: str
    popen: subprocess.Popen
    log: Path
    temp_dir: Path | None = None
    ports: dict[str, int] = field(default_factory=dict)

    @property
    def pid(self) -> int:
        return self.popen.pid

    def tail(self, n: int = 4000) -> str:
        return _read(str(self.log)).decode(errors="replace")[-n:]


class LoopbackStack:
    """Postgres databases + MLflow server + Ray head and workers on 127.0.0.1 (see the module docstring).

    Args:
      root: a folder for logs, the shared FLORA_CACHE and the MLflow artifacts.
      repo: the flora checkout (its ``.venv`` runs everything; its root goes on PYTHONPATH).
      say: where ``DRILL:`` lines go (default print); they are also appended to ``root/drill.log``.
    """

    def __init__(self, root: Path, repo: Path, say: Callable[[str], None] | None = None):
        self.root, self.repo = Path(root), Path(repo)
        self.bin = self.repo / ".venv" / "bin"
        self.token = uuid.uuid4().hex[:12]
        self.ray_token = secrets.token_hex(32)  # this cluster's own Ray auth token (module docstring)
        self.cache = self.root / "cache"  # FLORA_CACHE: one folder every node sees (a shared volume in compose)
        self.artifacts = self.root / "mlartifacts"
        # Ray's Unix sockets live under --temp-dir and must stay under ~107 characters: a short path.
        self.ray_tmp = Path(tempfile.mkdtemp(prefix="fd", dir="/tmp"))
        self.procs: dict[str, Proc] = {}
        self.databases: list[str] = []
        self.driver_pids: set[int] = set()
        self.head_port = self.dashboard_port = self.mlflow_port = 0
        self._say = say or print
        self.log_path = self.root / "drill.log"
        self.t0 = time.monotonic()

    # ------------------------------------------------------------------------------------------ logging
    def say(self, msg: str) -> None:
        line = f"DRILL: {msg}"
        with open(self.log_path, "a") as fh:
            fh.write(f"[{time.monotonic() - self.t0:6.1f}s] {line}\n")
        self._say(line)

    # ------------------------------------------------------------------------------------------ environment
    def base_env(self) -> dict[str, str]:
        """The environment of every process of the stack: this one's, minus anything that would point a
        process at another cluster or store, plus the stack's token."""
        env = {k: v for k, v in os.environ.items()
               if k not in ("RAY_ADDRESS", "RAY_AUTH_TOKEN_PATH", "FLORA_OPTUNA_STORAGE", "MLFLOW_TRACKING_URI",
                            "PYTEST_CURRENT_TEST")}
        env.update({
            "RAY_AUTH_MODE": "token",
            "RAY_AUTH_TOKEN": self.ray_token,
            "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0",  # 127.0.0.1 stays 127.0.0.1 (module docstring)
            "NO_PROXY": f"{LOOPBACK},localhost",
            "no_proxy": f"{LOOPBACK},localhost",
            "PATH": f"{self.bin}{os.pathsep}{env.get('PATH', '')}",
            "PYTHONPATH": str(self.repo),
            "FLORA_CACHE": str(self.cache),
            "OMP_NUM_THREADS": "1",
            "RAY_USAGE_STATS_ENABLED": "0",
            TOKEN_VAR: self.token,
        })
        return env

    def node_env(self, name: str) -> dict[str, str]:
        # Let `ray job stop` wait for the controller's clean stop (in-flight trials -> FAIL, runs KILLED,
        # retries enqueued) instead of Ray's default 3 s before SIGKILL.
        return {**self.base_env(), "RAY_JOB_STOP_WAIT_TIME_S": "30", NODE_VAR: self.node_name(name)}

    def _spawn(self, name: str, cmd: list[str], env: dict[str, str], **extra: Any) -> Proc:
        log = self.root / f"{name}.log"
        fh = open(log, "ab")
        try:
            popen = subprocess.Popen(cmd, env=env, cwd=self.root, stdout=fh, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, start_new_session=True)
        finally:
            fh.close()
        proc = Proc(name, popen, log, **extra)
        self.procs[name] = proc
        return proc

    def _check_running(self, proc: Proc) -> bool:
        if proc.popen.poll() is not None:
            raise RuntimeError(f"{proc.name} exited with {proc.popen.returncode}:\n{proc.tail()}")
        return True

    # ------------------------------------------------------------------------------------------ Postgres
    def create_databases(self, kinds: Iterable[str] = ("optuna", "mlflow")) -> dict[str, str]:
        """A fresh database per kind; returns kind -> SQLAlchemy URL. Raises psycopg2.OperationalError
        when Postgres is unreachable."""
        import psycopg2

        conn = psycopg2.connect(connect_timeout=3, **PG_ADMIN)
        conn.autocommit = True
        urls = {}
        try:
            with conn.cursor() as cur:
                for kind in kinds:
                    name = f"flora_drill_{self.token}_{kind}"
                    cur.execute(f'CREATE DATABASE "{name}"')
                    self.databases.append(name)
                    urls[kind] = f"postgresql+psycopg2://{PG_ADMIN['user']}@{LOOPBACK}:{PG_ADMIN['port']}/{name}"
        finally:
            conn.close()
        return urls

    def drop_databases(self) -> None:
        if not self.databases:
            return
        import psycopg2

        conn = psycopg2.connect(connect_timeout=3, **PG_ADMIN)
        conn.autocommit = True
        try:
            with conn.cursor() as cur:
                for name in self.databases:
                    cur.execute("SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = %s", (name,))
                    cur.execute(f'DROP DATABASE IF EXISTS "{name}"')
        finally:
            conn.close()
        self.databases = []

    # ------------------------------------------------------------------------------------------ MLflow
    def start_mlflow(self, backend_url: str) -> Proc:
        """``mlflow server`` on a free loopback port, Postgres backend store, artifacts served from a folder
        (the compose service's command, with loopback host and port)."""
        (self.mlflow_port,) = free_ports(1)
        p = self.mlflow_port
        cmd = [str(self.bin / "mlflow"), "server", "--backend-store-uri", backend_url,
               "--serve-artifacts", "--artifacts-destination", str(self.artifacts),
               "--host", LOOPBACK, "--port", str(p), "--workers", "1",
               "--allowed-hosts", f"{LOOPBACK},{LOOPBACK}:{p},localhost,localhost:{p}"]
        return self._spawn("mlflow", cmd, self.base_env())

    @property
    def mlflow_url(self) -> str:
        return f"http://{LOOPBACK}:{self.mlflow_port}"

    def mlflow_ready(self) -> bool:
        self._check_running(self.procs["mlflow"])
        return http_json(f"{self.mlflow_url}/health", timeout=2) == "OK"

    # ------------------------------------------------------------------------------------------ Ray
    def _node_cmd(self, launcher: list[str], name: str, temp_dir: Path, ports: dict[str, int],
                  num_cpus: int) -> list[str]:
        cmd = [*launcher, "start", "--block", "--node-ip-address", LOOPBACK, "--node-name", self.node_name(name),
               "--temp-dir", str(temp_dir), "--num-cpus", str(num_cpus),
               "--object-store-memory", str(100 * 1024**2), "--disable-usage-stats"]
        for flag in NODE_PORTS:
            cmd += [f"--{flag}", str(ports[flag])]
        return cmd

    def start_head(self, num_cpus: int = 0) -> Proc:
        ports = dict(zip(NODE_PORTS + ("port", "dashboard-port", "ray-client-server-port"),
                         free_ports(len(NODE_PORTS) + 3)))
        self.head_port, self.dashboard_port = ports["port"], ports["dashboard-port"]
        temp_dir = self.ray_tmp / "head"
        cmd = self._node_cmd([str(self.bin / "ray")], "head", temp_dir, ports, num_cpus) + [
            "--head", "--port", str(ports["port"]), "--dashboard-host", LOOPBACK,
            "--dashboard-port", str(ports["dashboard-port"]),
            "--ray-client-server-port", str(ports["ray-client-server-port"])]
        return self._spawn("head", cmd, self.node_env("head"), temp_dir=temp_dir, ports=ports)

    def start_worker(self, name: str, num_cpus: int) -> Proc:
        """A Ray node joining the head; call once the head's GCS port is open (:meth:`gcs_ready`)."""
        ports = dict(zip(NODE_PORTS, free_ports(len(NODE_PORTS))))
        temp_dir = self.ray_tmp / name
        launcher = [str(self.bin / "python"), "-c", RAY_START_WORKER]
        cmd = self._node_cmd(launcher, name, temp_dir, ports, num_cpus) + ["--address", f"{LOOPBACK}:{self.head_port}"]
        return self._spawn(name, cmd, self.node_env(name), temp_dir=temp_dir, ports=ports)

    @property
    def dashboard_url(self) -> str:
        return f"http://{LOOPBACK}:{self.dashboard_port}"

    def gcs_ready(self) -> bool:
        return self._check_running(self.procs["head"]) and port_open(self.head_port)

    def jobs_api_ready(self) -> bool:
        self._check_running(self.procs["head"])
        return isinstance(http_json(f"{self.dashboard_url}/api/jobs/", timeout=3, token=self.ray_token), list)

    def _state(self, resource: str, filters: dict[str, str] | None = None) -> list[dict]:
        """Rows of the dashboard's state API (``/api/v0/<resource>``), e.g. nodes or actors."""
        q = "limit=10000&detail=1"
        for k, v in (filters or {}).items():
            q += f"&filter_keys={k}&filter_predicates=%3D&filter_values={v}"
        reply = http_json(f"{self.dashboard_url}/api/v0/{resource}?{q}", timeout=10, token=self.ray_token)
        return reply["data"]["result"]["result"]

    def alive_nodes(self) -> list[dict]:
        return self._state("nodes", {"state": "ALIVE"})

    def node_name(self, name: str) -> str:
        """The Ray node name (``--node-name``) of the stack's node ``name``."""
        return f"drill-{self.token}-{name}"

    def node_id(self, name: str) -> str | None:
        """The Ray node id of the live node started as ``name``."""
        for n in self._state("nodes", {"node_name": self.node_name(name)}):
            if n.get("state") == "ALIVE":
                return n["node_id"]
        return None

    def node_names(self) -> dict[str, str]:
        """Ray node id -> the stack's name for it (head, worker-1, ...), live or dead."""
        prefix = self.node_name("")
        return {n["node_id"]: n["node_name"][len(prefix):] for n in self._state("nodes")
                if str(n.get("node_name", "")).startswith(prefix)}

    def alive_actors(self) -> list[dict]:
        return self._state("actors", {"state": "ALIVE"})

    def running_tasks(self) -> list[dict]:
        """Tasks RUNNING right now (actor tasks included: ``name``, ``actor_id``, ``node_id``, ...)."""
        return self._state("tasks", {"state": "RUNNING"})

    def kill_node(self, name: str) -> list[int]:
        """A machine loss: SIGKILL, all at once, the node's ``ray start`` group (raylet, agents, log
        monitor) and every process of the node outside it (its Ray workers, which run in process
        groups of their own, found by the node's ``FLORA_DRILL_NODE``). Returns the pids killed."""
        proc = self.procs[name]
        pids = {proc.pid} | {p for p in pids_with(f"{NODE_VAR}={self.node_name(name)}\0".encode()) if _alive(p)}
        _killpg(proc.pid, signal.SIGKILL)
        for pid in pids:
            _kill(pid, signal.SIGKILL)
        try:
            proc.popen.wait(timeout=10)
        except subprocess.TimeoutExpired:
            pass
        return sorted(pids)

    # ------------------------------------------------------------------------------------------ jobs
    def ray_cli(self, args: list[str], timeout_s: float = 90.0) -> subprocess.CompletedProcess:
        """``ray <args>`` as a subprocess (RAY_ADDRESS only in its environment)."""
        env = {**self.base_env(), "RAY_ADDRESS": self.dashboard_url}
        return subprocess.run([str(self.bin / "ray"), *args], env=env, cwd=self.root, capture_output=True,
                              text=True, timeout=timeout_s, stdin=subprocess.DEVNULL)

    def submit(self, submission_id: str, entrypoint: list[str], env_vars: dict[str, str]) -> None:
        """``ray job submit --no-wait`` through the Jobs API at the head's dashboard port."""
        args = ["job", "submit", "--address", self.dashboard_url, "--submission-id", submission_id, "--no-wait",
                "--runtime-env-json", json.dumps({"env_vars": env_vars}), "--", *entrypoint]
        r = self.ray_cli(args)
        if r.returncode != 0:
            raise RuntimeError(f"ray job submit failed ({r.returncode}):\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}")

    def stop_job(self, submission_id: str, timeout_s: float = 90.0) -> subprocess.CompletedProcess:
        """``ray job stop`` (waits until the job is stopped)."""
        return self.ray_cli(["job", "stop", "--address", self.dashboard_url, submission_id], timeout_s)

    def job(self, submission_id: str) -> dict:
        """The Jobs API's record of ``submission_id`` (``status``, ``driver_info``, ...); remembers the driver pid."""
        info = http_json(f"{self.dashboard_url}/api/jobs/{submission_id}", timeout=5, token=self.ray_token)
        pid = (info.get("driver_info") or {}).get("pid")
        if pid:
            self.driver_pids.add(int(pid))
        return info

    def job_logs(self, submission_id: str) -> str:
        try:
            reply = http_json(f"{self.dashboard_url}/api/jobs/{submission_id}/logs", timeout=10, token=self.ray_token)
            return reply.get("logs", "")
        except Exception as exc:  # noqa: BLE001 - diagnostics only
            return f"(no logs: {exc})"

    # ------------------------------------------------------------------------------------------ teardown
    def close(self, grace_s: float = 5.0) -> list[str]:
        """Stop everything this stack started (by pid), drop its databases, remove the Ray temp dirs.
        Returns lines describing what had to be force-killed (for the drill's log)."""
        notes = []
        for proc in self.procs.values():
            if proc.popen.poll() is None:
                _killpg(proc.pid, signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        for proc in self.procs.values():
            try:
                proc.popen.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                notes.append(f"{proc.name} (pid {proc.pid}) still running {grace_s:g} s after SIGTERM: SIGKILL")
            _killpg(proc.pid, signal.SIGKILL)  # stragglers of the group, if any
            try:
                proc.popen.wait(timeout=5)
            except subprocess.TimeoutExpired:
                notes.append(f"{proc.name} (pid {proc.pid}) still running after SIGKILL")
        left = [p for p in set(pids_with(f"{TOKEN_VAR}={self.token}".encode())) | self.driver_pids if _alive(p)]
        for pid in left:
            _kill(pid, signal.SIGTERM)
        wait_until = time.monotonic() + 5
        while time.monotonic() < wait_until and any(_alive(p) for p in left):
            time.sleep(0.2)
        for pid in left:
            if _alive(pid):
                _kill(pid, signal.SIGKILL)
        if left:
            notes.append(f"{len(left)} processes outside the started groups ended by pid: {sorted(left)}")
        try:
            self.drop_databases()
        except Exception as exc:  # noqa: BLE001 - reported, never masks the drill's own outcome
            notes.append(f"could not drop databases {self.databases}: {exc}")
        shutil.rmtree(self.ray_tmp, ignore_errors=True)
        return notes

    def stack_pids(self) -> list[int]:
        """Live processes of this stack: everything that carries its token."""
        return [p for p in pids_with(f"{TOKEN_VAR}={self.token}".encode()) if _alive(p)]

    def check_loopback(self) -> tuple[int, int, list[str]]:
        """(processes, IP sockets, non-loopback sockets) of the stack right now; the last should be []."""
        pids = self.stack_pids()
        count, bad = foreign_sockets(pids)
        return len(pids), count, bad

    def leftovers(self) -> list[int]:
        """Live processes that still carry this stack's token (should be none after close)."""
        return self.stack_pids()


def _killpg(pgid: int, sig: int) -> None:
    try:
        os.killpg(pgid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def _kill(pid: int, sig: int) -> None:
    try:
        os.kill(pid, sig)
    except (ProcessLookupError, PermissionError):
        pass
