"""Faults with real processes: PostgreSQL unavailable while a job finalizes.

The outage is made by a TCP proxy between the workers and PostgreSQL (the server itself is
shared with the other tests and keeps running): paused, it drops every connection and
refuses new ones, exactly what a worker sees when the database goes away.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import socket
import subprocess
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from urllib.parse import urlsplit

import pytest

from schemas import GenerateRequest, JobState
from storage import repo
from storage.models import Part
from tests.integration.conftest import REDIS
from worker.client import Client
from worker.config import Settings
from worker.devcluster import Cluster

pytestmark = pytest.mark.integration


class Proxy:
    """Forward 127.0.0.1:port to ``target``; ``pause()`` cuts and refuses connections."""

    def __init__(self, target: tuple[str, int]) -> None:
        self.target = target
        self.server = socket.create_server(("127.0.0.1", 0))
        self.port = self.server.getsockname()[1]
        self.paused = threading.Event()
        self.stopped = threading.Event()
        self.lock = threading.Lock()
        self.open: list[socket.socket] = []
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while not self.stopped.is_set():
            try:
                client, _ = self.server.accept()
            except OSError:
                return
            if self.paused.is_set():
                client.close()
                continue
            try:
                upstream = socket.create_connection(self.target, timeout=5)
            except OSError:
                client.close()
                continue
            with self.lock:
                self.open += [client, upstream]
            for a, b in ((client, upstream), (upstream, client)):
                threading.Thread(target=self._pipe, args=(a, b), daemon=True).start()

    @staticmethod
    def _pipe(src: socket.socket, dst: socket.socket) -> None:
        try:
            while data := src.recv(65536):
                dst.sendall(data)
        except OSError:
            pass
        finally:
            for s in (src, dst):
                with contextlib.suppress(OSError):
                    s.shutdown(socket.SHUT_RDWR)
                s.close()

    def pause(self) -> None:
        self.paused.set()
        with self.lock:
            for s in self.open:
                with contextlib.suppress(OSError):
                    s.shutdown(socket.SHUT_RDWR)
                s.close()
            self.open.clear()

    def resume(self) -> None:
        self.paused.clear()

    def close(self) -> None:
        self.stopped.set()
        self.pause()
        self.server.close()


@pytest.fixture
def proxy(pg_url: str) -> Iterator[Proxy]:
    parts = urlsplit(pg_url.replace("postgresql+psycopg", "postgresql"))
    p = Proxy((parts.hostname or "127.0.0.1", parts.port or 5432))
    yield p
    p.close()


def test_postgres_down_for_10_s_during_finalize_the_job_retries_and_succeeds(
    pg_url: str, redis_url: str, proxy: Proxy, tmp_path: Path, chair_ply: Path
) -> None:
    import redis

    broker = f"{REDIS}/14"  # not the session cluster's database: its workers must not help
    redis.Redis.from_url(broker).flushdb()
    netloc = urlsplit(pg_url).netloc
    through_proxy = pg_url.replace(netloc, f"{netloc.split('@')[0]}@127.0.0.1:{proxy.port}")
    base = {k: v for k, v in os.environ.items() if not k.startswith("MESHRAG_")}
    common = {
        "MESHRAG_HOME": str(tmp_path / "home"),
        "MESHRAG_BLOB_URL": str(tmp_path / "blobs"),
        "MESHRAG_BROKER_URL": broker,
        "MESHRAG_RESULT_BACKEND": broker,
        "PYTHONUNBUFFERED": "1",
    }
    workers_env = {**base, **common, "MESHRAG_DATABASE_URL": through_proxy}
    client = Client(Settings.from_env({**common, "MESHRAG_DATABASE_URL": pg_url}))
    cluster = Cluster(env=workers_env, logs=tmp_path / "logs")
    try:
        cluster.start("front", "front")
        cluster.start("gpu", "gpu")
        cluster.wait_ready()
        job = client.submit(GenerateRequest(prompt=client.upload_prompt(chair_ply), seed=21))
        deadline = time.monotonic() + 120
        while True:  # generation done; the finalize message waits (no finalize worker yet)
            with client.rt.db.session() as s:
                states = [p.status for p in s.query(Part).filter_by(job_id=job)]
            if states and all(st == "done" for st in states):
                break
            assert time.monotonic() < deadline, f"parts not generated: {states}"
            time.sleep(0.2)
        proxy.pause()
        paused_at = time.monotonic()
        cluster.start("finalize", "finalize")
        cluster.wait_ready(["finalize"])
        time.sleep(max(0.0, 10.0 - (time.monotonic() - paused_at)))
        assert client.status(job).state is JobState.running  # it could not finish meanwhile
        proxy.resume()
        st = client.wait(job, timeout=120)
        assert st.state is JobState.succeeded, st.error
        assert st.result is not None and st.result.version == 1
        log = cluster.log("finalize")
        assert "transient" in log and "retry" in log, log[-2000:]
        assert len(client.history(st.result.asset_id)) == 1  # exactly one version
    finally:
        cluster.stop_all()
        redis.Redis.from_url(broker).flushdb()


def test_proxy_really_cuts_connections(proxy: Proxy, pg_url: str) -> None:
    """The fault is real: through the paused proxy a query fails; resumed, it works."""
    from sqlalchemy import create_engine, text
    from sqlalchemy.exc import OperationalError

    netloc = urlsplit(pg_url).netloc
    url = pg_url.replace(netloc, f"{netloc.split('@')[0]}@127.0.0.1:{proxy.port}")
    engine = create_engine(url, pool_pre_ping=True)
    with engine.connect() as c:
        assert c.execute(text("select 1")).scalar() == 1
    proxy.pause()
    with pytest.raises(OperationalError), engine.connect() as c:
        c.execute(text("select 1"))
    proxy.resume()
    with engine.connect() as c:
        assert c.execute(text("select 1")).scalar() == 1
    engine.dispose()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _redis_server(port: int, tmp: Path) -> subprocess.Popen[bytes]:
    proc = subprocess.Popen(
        [
            "redis-server",
            "--port",
            str(port),
            "--bind",
            "127.0.0.1",
            "--save",
            "",
            "--appendonly",
            "no",
            "--dir",
            str(tmp),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    import redis

    deadline = time.monotonic() + 10
    while True:
        try:
            redis.Redis(port=port, socket_timeout=1).ping()
            return proc
        except redis.exceptions.ConnectionError:
            assert time.monotonic() < deadline, "redis-server did not start"
            time.sleep(0.1)


def test_a_redis_restart_mid_stream_leaves_no_job_running_forever(
    pg_url: str, tmp_path: Path, chair_ply: Path
) -> None:
    """A private redis-server (it keeps nothing on disk) is killed and restarted while
    jobs stream in: queued messages and chord state are lost with it. Every job still ends
    succeeded (with exactly one version) or failed with a message; the reaper requeues
    what the restart lost."""
    if shutil.which("redis-server") is None:
        from tests.conftest import require_service

        require_service("redis-server binary", False, "not on PATH")
    port = _free_port()
    server = _redis_server(port, tmp_path)
    broker = f"redis://127.0.0.1:{port}/0"
    env = {k: v for k, v in os.environ.items() if not k.startswith("MESHRAG_")}
    env.update(
        {
            "MESHRAG_HOME": str(tmp_path / "home"),
            "MESHRAG_BLOB_URL": str(tmp_path / "blobs"),
            "MESHRAG_DATABASE_URL": pg_url,
            "MESHRAG_BROKER_URL": broker,
            "MESHRAG_RESULT_BACKEND": broker,
            "MESHRAG_STALE_AFTER_S": "6",
            "PYTHONUNBUFFERED": "1",
        }
    )
    client = Client(Settings.from_env(env))
    cluster = Cluster(env=env, logs=tmp_path / "logs")
    jobs: list[uuid.UUID] = []
    reaped: list[tuple[uuid.UUID, str]] = []
    try:
        for q in ("front", "gpu", "finalize"):
            cluster.start(q, q)
        cluster.wait_ready()
        prompt = client.upload_prompt(chair_ply)
        for n in range(6):
            if n == 3:  # the restart, with jobs queued and in flight
                server.kill()
                server.wait()
                for m in range(2):  # submits while the broker is down fail with a message
                    key = f"during-outage-{m}"
                    request = GenerateRequest(prompt=prompt, seed=100 + m, idempotency_key=key)
                    with pytest.raises(Exception, match=r"(?i)connect|redis|refused"):
                        client.submit(request)
                    with client.rt.db.session() as s:
                        failed = repo.find_job_by_key(s, key)
                        assert failed is not None
                        jobs.append(failed.id)
                time.sleep(1.0)
                server = _redis_server(port, tmp_path)
            jobs.append(client.submit(GenerateRequest(prompt=prompt, seed=n)))
            time.sleep(0.3)
        deadline = time.monotonic() + 240
        while True:
            states = [client.status(j) for j in jobs]
            if all(st.state.finished for st in states):
                break
            assert time.monotonic() < deadline, [(s.state, s.stage) for s in states]
            reaped += client.reap()  # what a periodic `meshrag reap` does in production
            time.sleep(2.0)
        for st in states:
            if st.state is JobState.succeeded:
                assert st.result is not None
                assert [v.job_id for v in client.history(st.result.asset_id)] == [st.job_id]
            else:
                assert st.state is JobState.failed and st.error and st.error.message
        outage = [st for st in states[3:5]]
        assert all(
            "could not enqueue the job" in (st.error.message if st.error else "") for st in outage
        )
        assert sum(st.state is JobState.succeeded for st in states) >= 6
        print(f"reaper: {reaped}")
    finally:
        cluster.stop_all()
        server.kill()
