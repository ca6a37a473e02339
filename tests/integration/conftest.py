"""Real services: PostgreSQL (a fresh database per session), Redis, celery worker processes."""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.conftest import require_service
from worker.devcluster import Cluster

PG_ADMIN = os.environ.get(
    "MESHRAG_TEST_PG_ADMIN", "postgresql+psycopg://postgres@127.0.0.1:5432/postgres"
)
REDIS = os.environ.get("MESHRAG_TEST_REDIS", "redis://127.0.0.1:6379")
REDIS_DB = int(os.environ.get("MESHRAG_TEST_REDIS_DB", "13"))


def _pg_up() -> tuple[bool, str]:
    from sqlalchemy import create_engine, text

    try:
        eng = create_engine(PG_ADMIN)
        with eng.connect() as c:
            c.execute(text("select 1"))
        eng.dispose()
        return True, ""
    except Exception as exc:
        return False, str(exc).splitlines()[0]


def _redis_up() -> tuple[bool, str]:
    import redis

    try:
        redis.Redis.from_url(f"{REDIS}/{REDIS_DB}", socket_timeout=2).ping()
        return True, ""
    except Exception as exc:
        return False, str(exc)


@pytest.fixture(scope="session")
def pg_url() -> Iterator[str]:
    """A fresh PostgreSQL database for this test session, dropped afterwards."""
    ok, why = _pg_up()
    require_service("PostgreSQL", ok, why)
    from sqlalchemy import create_engine, text

    name = f"meshrag_it_{uuid.uuid4().hex[:10]}"
    admin = create_engine(PG_ADMIN, isolation_level="AUTOCOMMIT")
    with admin.connect() as c:
        c.execute(text(f'CREATE DATABASE "{name}"'))
    url = PG_ADMIN.rsplit("/", 1)[0] + f"/{name}"
    yield url
    with admin.connect() as c:
        c.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
    admin.dispose()


def worker_env(pg: str, broker: str, tmp: Path, **extra: str) -> dict[str, str]:
    """The environment of workers (and their client) that a test runs on its own: this
    process's environment without MESHRAG_*, then database ``pg``, broker and result backend
    ``broker``, home and blobs under ``tmp``, and ``extra``."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("MESHRAG_")}
    env.update(
        {
            "MESHRAG_HOME": str(tmp / "home"),
            "MESHRAG_BLOB_URL": str(tmp / "blobs"),
            "MESHRAG_DATABASE_URL": pg,
            "MESHRAG_BROKER_URL": broker,
            "MESHRAG_RESULT_BACKEND": broker,
            "PYTHONUNBUFFERED": "1",
            **extra,
        }
    )
    return env


@pytest.fixture
def own_pg_url(pg_url: str) -> Iterator[str]:
    """A fresh PostgreSQL database for one test that runs its own workers: the session
    cluster's GPU worker fills its batches from every job in its database, and reads their
    points from its own blob store, so a test with its own blobs needs its own database."""
    from sqlalchemy import create_engine, text

    name = f"meshrag_it_{uuid.uuid4().hex[:10]}"
    admin = create_engine(PG_ADMIN, isolation_level="AUTOCOMMIT")
    with admin.connect() as c:
        c.execute(text(f'CREATE DATABASE "{name}"'))
    yield PG_ADMIN.rsplit("/", 1)[0] + f"/{name}"
    with admin.connect() as c:
        c.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
    admin.dispose()


@pytest.fixture(scope="session")
def redis_url() -> str:
    ok, why = _redis_up()
    require_service("Redis", ok, why)
    import redis

    url = f"{REDIS}/{REDIS_DB}"
    redis.Redis.from_url(url).flushdb()
    return url


@pytest.fixture(scope="session")
def cluster_env(
    pg_url: str, redis_url: str, tmp_path_factory: pytest.TempPathFactory
) -> dict[str, str]:
    home = tmp_path_factory.mktemp("cluster-home")
    env = {k: v for k, v in os.environ.items() if not k.startswith("MESHRAG_")}
    env.update(
        {
            "MESHRAG_HOME": str(home),
            "MESHRAG_DATABASE_URL": pg_url,
            "MESHRAG_BLOB_URL": str(home / "blobs"),
            "MESHRAG_BROKER_URL": redis_url,
            "MESHRAG_RESULT_BACKEND": redis_url,
            "PYTHONUNBUFFERED": "1",
        }
    )
    return env


@pytest.fixture(scope="session")
def cluster(
    cluster_env: dict[str, str], tmp_path_factory: pytest.TempPathFactory
) -> Iterator[Cluster]:
    """One real `celery worker` process per queue (front, gpu, finalize)."""
    from storage.db import Database

    db = Database(cluster_env["MESHRAG_DATABASE_URL"])
    db.migrate()
    db.dispose()
    c = Cluster(env=cluster_env, logs=tmp_path_factory.mktemp("worker-logs"))
    try:
        for queue in ("front", "gpu", "finalize"):
            c.start(queue, queue)
        c.wait_ready()
        yield c
    finally:
        c.stop_all()
