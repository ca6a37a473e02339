"""What the benchmarks share: a fresh PostgreSQL database and a flushed Redis database for
one run, and the worker environment that points at them (dropped and flushed afterwards)."""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PG_ADMIN = os.environ.get(
    "MESHRAG_TEST_PG_ADMIN", "postgresql+psycopg://postgres@127.0.0.1:5432/postgres"
)
REDIS_BASE = os.environ.get("MESHRAG_TEST_REDIS", "redis://127.0.0.1:6379")


@contextmanager
def bench_env(tmp: Path, redis_db: int | None, name: str) -> Iterator[dict[str, str]]:
    """The env for workers and clients of one benchmark run: its own database
    ``meshrag_<name>_<random>``, Redis database ``redis_db`` (flushed before and after;
    None: no broker, Redis untouched), home and blobs under ``tmp``."""
    import redis
    from sqlalchemy import create_engine, text

    broker = f"{REDIS_BASE}/{redis_db}"
    r = redis.Redis.from_url(broker) if redis_db is not None else None
    if r is not None:
        r.flushdb()
    dbname = f"meshrag_{name}_{uuid.uuid4().hex[:8]}"
    admin = create_engine(PG_ADMIN, isolation_level="AUTOCOMMIT")
    with admin.connect() as c:
        c.execute(text(f'CREATE DATABASE "{dbname}"'))
    env = {k: v for k, v in os.environ.items() if not k.startswith("MESHRAG_")}
    env.update(
        {
            "MESHRAG_HOME": str(tmp / "home"),
            "MESHRAG_BLOB_URL": str(tmp / "blobs"),
            "MESHRAG_DATABASE_URL": PG_ADMIN.rsplit("/", 1)[0] + f"/{dbname}",
            **({"MESHRAG_BROKER_URL": broker, "MESHRAG_RESULT_BACKEND": broker} if r else {}),
            "PYTHONPATH": str(ROOT),
            "PYTHONUNBUFFERED": "1",
        }
    )
    try:
        yield env
    finally:
        with admin.connect() as c:
            c.execute(text(f'DROP DATABASE IF EXISTS "{dbname}" WITH (FORCE)'))
        admin.dispose()
        if r is not None:
            r.flushdb()
