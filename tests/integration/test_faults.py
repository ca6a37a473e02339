"""Faults with real processes: PostgreSQL unavailable while a job finalizes.

The outage is made by a TCP proxy between the workers and PostgreSQL (the server itself is
shared with the other tests and keeps running): paused, it drops every connection and
refuses new ones, exactly what a worker sees when the database goes away.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import shutil
import socket
import subprocess
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import pytest

from schemas import GenerateRequest, JobState, PointCloudPrompt, Unavailable
from storage import repo
from storage.models import Part
from tests.integration.conftest import REDIS, worker_env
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
def proxy(own_pg_url: str) -> Iterator[Proxy]:
    parts = urlsplit(own_pg_url.replace("postgresql+psycopg", "postgresql"))
    p = Proxy((parts.hostname or "127.0.0.1", parts.port or 5432))
    yield p
    p.close()


def test_postgres_down_for_10_s_during_finalize_the_job_retries_and_succeeds(
    own_pg_url: str, redis_url: str, proxy: Proxy, tmp_path: Path, chair_ply: Path
) -> None:
    pg_url = own_pg_url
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
    own_pg_url: str, tmp_path: Path, chair_ply: Path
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
    env = worker_env(own_pg_url, broker, tmp_path, MESHRAG_STALE_AFTER_S="6")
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
                outage: list[GenerateRequest] = []
                for m in range(2):  # submits while the broker is down fail with a message
                    key = f"during-outage-{m}"
                    request = GenerateRequest(prompt=prompt, seed=100 + m, idempotency_key=key)
                    with pytest.raises(Unavailable, match=r"(?i)could not enqueue.*connect"):
                        client.submit(request)
                    with client.rt.db.session() as s:
                        failed = repo.find_job_by_key(s, key)
                        assert failed is not None
                        jobs.append(failed.id)
                    assert client.status(failed.id).state is JobState.failed
                    outage.append(request)
                time.sleep(1.0)
                server = _redis_server(port, tmp_path)
                # the web backend retries the refused submits, same keys: the same jobs run
                assert [client.submit(r) for r in outage] == jobs[-2:]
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
        assert [st.state for st in states[3:5]] == [JobState.succeeded] * 2  # retried
        assert sum(st.state is JobState.succeeded for st in states) >= 8
        print(f"reaper: {reaped}")
    finally:
        cluster.stop_all()
        server.kill()


def _bad_corpus(client: Client, tmp: Path, chair_ply: Path) -> list[tuple[str, Any, str]]:
    """(name, a callable that submits it, what the refusal must say): files, images, text
    and requests a web backend might send."""
    import numpy as np

    from schemas import EditRequest, PartOps
    from schemas.blobs import BlobRef
    from schemas.prompts import ImagePrompt, ImageViewRef
    from tests.unit import badimages
    from tests.unit.test_embedded import BAD_FILES

    def upload(name: str, data: bytes) -> Any:
        return lambda: client.upload_prompt(data, filename=name)

    def image(name: str, data: bytes, view: str | None = "front") -> Any:
        return lambda: client.upload_image(data, view=view, filename=name)

    good = client.upload_prompt(chair_ply)
    st = client.wait(client.submit(GenerateRequest(prompt=good, segmenter="whole")), 120)
    assert st.state is JobState.succeeded and st.result is not None
    asset = st.result.asset_id
    view = client.upload_image(badimages.png(badimages.disc(64)), view="front", filename="ok.png")
    many = np.random.default_rng(2).normal(size=(70_000, 3))
    # a deployment whose limit is 50,000 points per prompt
    limited = Client(dataclasses.replace(client.settings, max_points=50_000))
    many_xyz = "\n".join(f"{x} {y} {z}" for x, y, z in many).encode()
    corpus: list[tuple[str, Any, str]] = [(n, upload(n, d), m) for n, d, m in BAD_FILES]
    corpus += [
        ("directory", lambda: client.upload_prompt(tmp), "directory"),
        ("missing file", lambda: client.upload_prompt(tmp / "nope.ply"), "does not exist"),
        (
            "too many points",
            lambda: limited.upload_prompt(many_xyz, filename="many.xyz"),
            "at most 50000 are accepted",
        ),
        (
            "truncated png",
            image("t.png", badimages.truncated_png(badimages.disc(128))),
            "truncated",
        ),
        ("text as png", image("t.png", b"hello, a text file\n"), "not a PNG, JPEG or WebP"),
        ("30000x30000 png", image("h.png", badimages.huge_png_header()), "30000x30000"),
        ("empty image", image("e.png", b""), "empty"),
        (
            "unknown view",
            image("v.png", badimages.png(badimages.disc(32)), "sideways"),
            "unknown view",
        ),
        ("zero views", lambda: client.image_prompt([]), "got 0"),
        ("nine views", lambda: client.image_prompt([view] * 9), "got 9"),
        ("empty text", lambda: client.text_prompt("  "), "must not be empty"),
        ("10000-char text", lambda: client.text_prompt("a" * 10_000), "at most 1000"),
        (
            "text no template matches",
            lambda: client.submit(GenerateRequest(prompt=client.text_prompt("zzqq xxvv"))),
            "no template",
        ),
        (
            "unknown segmenter",
            lambda: client.submit(GenerateRequest(prompt=good, segmenter="nope")),
            "unknown segmenter",
        ),
        (
            "unknown generator",
            lambda: client.submit(GenerateRequest(prompt=good, generator="nope")),
            "unknown generator",
        ),
        (
            "unknown lifter",
            lambda: client.submit(
                GenerateRequest(prompt=client.text_prompt("a chair"), lifter="nope")
            ),
            "unknown lifter",
        ),
        (
            "lifter that cannot lift text",
            lambda: client.submit(
                GenerateRequest(prompt=client.text_prompt("a chair"), lifter="visual_hull")
            ),
            "not text",
        ),
        (
            "bad generator config",
            lambda: client.submit(
                GenerateRequest(prompt=good, generator_config={"face_budget": -1})
            ),
            "face_budget",
        ),
        (
            "bad segmenter config",
            lambda: client.submit(GenerateRequest(prompt=good, segmenter_config={"max_parts": 0})),
            "max_parts",
        ),
        (
            "blob never uploaded",
            lambda: client.submit(
                GenerateRequest(
                    prompt=PointCloudPrompt(blob=BlobRef(key="b" * 64, size=5), format="ply")
                )
            ),
            "not stored",
        ),
        (
            "image blob never uploaded",
            lambda: client.submit(
                GenerateRequest(
                    prompt=ImagePrompt(
                        views=[ImageViewRef(blob=BlobRef(key="c" * 64, size=5), view="top")]
                    )
                )
            ),
            "not stored",
        ),
        (
            "unknown asset",
            lambda: client.submit(GenerateRequest(prompt=good, asset_id=uuid.uuid4())),
            "does not exist",
        ),
        (
            "edit of an unknown part",
            lambda: client.submit(EditRequest(asset_id=asset, guidance=PartOps(remove=["nope"]))),
            "not in version",
        ),
        (
            "edit of a missing version",
            lambda: client.submit(
                EditRequest(asset_id=asset, base_version=7, guidance=PartOps(remove=["0"]))
            ),
            "no version 7",
        ),
        (
            "edit removing every part",
            lambda: client.submit(EditRequest(asset_id=asset, guidance=PartOps(remove=["0"]))),
            "removes every part",
        ),
        (
            "request JSON with a bad seed",
            lambda: GenerateRequest.model_validate(
                {"prompt": good.model_dump(mode="json"), "seed": -1}
            ),
            "greater than or equal to 0",
        ),
        (
            "request JSON with an unknown field",
            lambda: GenerateRequest.model_validate(
                {"prompt": good.model_dump(mode="json"), "colour": "red"}
            ),
            "Extra inputs",
        ),
    ]
    return corpus


def test_a_corpus_of_bad_inputs_is_refused_and_the_workers_keep_working(
    cluster: Cluster, dclient: Client, tmp_path: Path, chair_ply: Path
) -> None:
    corpus = _bad_corpus(dclient, tmp_path, chair_ply)
    assert len(corpus) >= 30
    jobs_before = _job_count(dclient)
    for name, submit, message in corpus:
        with pytest.raises(Exception) as info:
            submit()
            pytest.fail(f"{name}: accepted")
        text = str(getattr(info.value, "message", "") or info.value)
        assert message.lower() in text.lower(), f"{name}: {text}"
    assert _job_count(dclient) == jobs_before  # nothing was created for any of them
    # bad bytes behind the client's back reach the workers and fail there, cleanly
    import numpy as np

    from schemas.blobs import BlobRef

    pts = np.random.default_rng(0).normal(size=(300, 3))
    pts[3, 1] = np.nan
    ref = dclient.rt.blobs.put(b"".join(f"{x} {y} {z}\n".encode() for x, y, z in pts))
    bad = dclient.submit(
        GenerateRequest(prompt=PointCloudPrompt(blob=ref, format="xyz")), validate=False
    )
    junk = dclient.rt.blobs.put(b"\x89PNG\r\n\x1a\n" + b"\x01" * 50)
    bad_image = dclient.submit(
        GenerateRequest(
            prompt={
                "kind": "image",
                "views": [
                    {"blob": BlobRef(key=junk.key, size=junk.size).model_dump(), "view": "front"}
                ],
            }  # type: ignore[arg-type]
        ),
        validate=False,
    )
    for job in (bad, bad_image):
        st = dclient.wait(job, timeout=120)
        assert st.state is JobState.failed and st.error is not None and st.error.message
    # the workers are all still up and take the next job
    assert all(p.poll() is None for p in cluster.procs.values())
    ok = dclient.wait(dclient.submit(GenerateRequest(prompt=dclient.upload_prompt(chair_ply))), 180)
    assert ok.state is JobState.succeeded, ok.error


def _job_count(client: Client) -> int:
    from storage.models import Job

    with client.rt.db.session() as s:
        return s.query(Job).count()


@pytest.fixture(scope="module")
def dclient(cluster: Cluster) -> Client:
    return Client(Settings.from_env(cluster.env))
