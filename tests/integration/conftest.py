"""Fixtures of the Ray integration tests (fast, tiny, seeded).

* ``ray_local`` - ONE local Ray for the whole session (``num_cpus=2``, no dashboard), shut down at
  the end. ``ray.init`` costs 3-5 s (docs/reference-notes.md, 'Ray'), so tests never start their own; if
  Ray is already initialised in this process it is reused and left running. Unit tests of
  ``flora/`` never request it, so they never start Ray.
* ``flora_cache`` - ``FLORA_CACHE`` pointed at one temporary directory for the session: trials
  with the same bank/ψ0 config reuse what the first one built, which keeps the files fast.
* ``fresh_cache`` - an empty cache for one test (collection and ψ0 pretraining happen again).
* ``tiny_config`` - the smallest trial the issue allows (bank 3000 steps, 50 ψ0 queries, budget 20).
"""

from __future__ import annotations

import contextlib
import copy
import os
import uuid

import pytest

TINY = {
    "bank": {"steps": 3000},
    "psi0": {"queries": 50},
    "query": {"budget": 20, "rounds": 2},
    "eval": {"pairs": 100, "epic_transitions": 100},
}


@pytest.fixture(scope="session")
def ray_local():
    ray = pytest.importorskip("ray")
    started = not ray.is_initialized()
    if started:
        ray.init(num_cpus=2, include_dashboard=False, object_store_memory=256 * 1024**2)
    yield ray
    if started:
        ray.shutdown()


@pytest.fixture(scope="session")
def flora_cache(tmp_path_factory):
    path = tmp_path_factory.mktemp("flora-cache")
    old = os.environ.get("FLORA_CACHE")
    os.environ["FLORA_CACHE"] = str(path)
    yield path
    if old is None:
        os.environ.pop("FLORA_CACHE", None)
    else:
        os.environ["FLORA_CACHE"] = old


@pytest.fixture
def fresh_cache(flora_cache, tmp_path, monkeypatch):
    path = tmp_path / "cache"
    monkeypatch.setenv("FLORA_CACHE", str(path))
    return path


@pytest.fixture
def tiny_config():
    return copy.deepcopy(TINY)


def _wait_outcome(executor, bound_s: float):
    """Poll ``executor`` until one outcome arrives; fail the test after ``bound_s`` seconds."""
    import time

    deadline = time.monotonic() + bound_s
    while time.monotonic() < deadline:
        out = executor.poll(min(1.0, max(0.0, deadline - time.monotonic())))
        if out:
            assert len(out) == 1, out
            return out[0]
    pytest.fail(f"no trial outcome within {bound_s} s")


def _live_flora_pgs() -> list[str]:
    """Placement groups of flora trials that are not removed (should be none between trials)."""
    from ray.util.placement_group import placement_group_table

    return [f"{v['name']}:{v['state']}" for v in placement_group_table().values()
            if v.get("name", "").startswith("flora-") and v["state"] != "REMOVED"]


@pytest.fixture
def wait_outcome():
    return _wait_outcome


@pytest.fixture
def live_flora_pgs():
    return _live_flora_pgs


# ---------------------------------------------------------------------------- sweep tests (shared fixtures)
@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """One bank/ψ0 cache for every sweep test module of the session (the tiny configs share entries)."""
    path = tmp_path_factory.getbasetemp() / "flora-sweep-cache"
    path.mkdir(exist_ok=True)
    return path


@pytest.fixture(scope="session")
def mlflow_template(tmp_path_factory):
    """One migrated MLflow sqlite file for the session, copied per test (creating one costs ~6 s on 2 cores)."""
    from mlflow import MlflowClient

    path = tmp_path_factory.mktemp("mlflow") / "template.db"
    MlflowClient(f"sqlite:///{path}").search_experiments()
    return path


# ---------------------------------------------------------------------------- Postgres (shared by sweep tests)
PG = dict(host="127.0.0.1", port=5432, user="postgres", dbname="test")


@contextlib.contextmanager
def _fresh_databases(names: list[str]):
    """Create the Postgres databases ``names`` on 127.0.0.1:5432 and drop them afterwards, their backends
    terminated first (a queue or storage may still hold connections); skips the test when Postgres is not
    reachable."""
    psycopg2 = pytest.importorskip("psycopg2")
    try:
        conn = psycopg2.connect(connect_timeout=3, **PG)
    except psycopg2.OperationalError as exc:
        pytest.skip(f"Postgres on 127.0.0.1:5432 is not reachable: {exc}")
    conn.autocommit = True
    with conn.cursor() as cur:
        for n in names:
            cur.execute(f'CREATE DATABASE "{n}"')
    try:
        yield names
    finally:
        with conn.cursor() as cur:
            for n in names:
                cur.execute("SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = %s", (n,))
                cur.execute(f'DROP DATABASE IF EXISTS "{n}"')
        conn.close()


@pytest.fixture
def databases():
    """A fresh pair of databases (Optuna, MLflow) on 127.0.0.1:5432 as SQLAlchemy URLs, dropped afterwards;
    skipped when Postgres is not reachable."""
    tag = uuid.uuid4().hex[:10]
    with _fresh_databases([f"flora_sweep_{tag}_{kind}" for kind in ("optuna", "mlflow")]) as names:
        yield [f"postgresql+psycopg2://postgres@127.0.0.1:5432/{n}" for n in names]


@pytest.fixture
def label_database():
    """A fresh Postgres database for one label queue, as a ``postgresql://`` URL, dropped afterwards (a queue
    keeps one connection per thread: terminated first); skipped when Postgres is not reachable."""
    with _fresh_databases([f"flora_labels_{uuid.uuid4().hex[:12]}"]) as (name,):
        yield f"postgresql://postgres@127.0.0.1:5432/{name}"
