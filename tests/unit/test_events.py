"""Job events: commits name the jobs they changed; watchers wake on them and poll too."""

from __future__ import annotations

import json
import socket
import time
import uuid
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path

import pytest

from schemas import GenerateRequest, JobEvent, JobState, JobStatus
from schemas.errors import InvalidRequest
from storage import repo
from storage.db import Database
from worker import cli, events
from worker.client import Client
from worker.config import Settings

STAGE_ORDER = ["load", "lift", "segment", "generate", "retrieve", "assemble"]


def _db(tmp_path: Path) -> Database:
    db = Database(f"sqlite:///{tmp_path / 'events.db'}")
    db.migrate()
    return db


def _new_job(s: object) -> uuid.UUID:
    job, _ = repo.create_job(
        s,  # type: ignore[arg-type]
        request={},
        request_hash="h",
        asset_id=None,
        idempotency_key=None,
        priority=0,
    )
    return job.id


def test_a_commit_names_the_jobs_it_changed_and_a_rollback_none(tmp_path: Path) -> None:
    db = _db(tmp_path)
    heard: list[frozenset[uuid.UUID]] = []
    db.on_commit(heard.append)
    with db.session() as s:
        a = _new_job(s)
        b = _new_job(s)
    assert heard == [frozenset({a, b})]
    with db.session() as s:
        repo.start_stage(s, a, "load")
    assert heard[-1] == frozenset({a})
    with db.session() as s:  # changes no job: nothing to hear
        repo.get_job(s, b)
    assert len(heard) == 2
    with pytest.raises(RuntimeError), db.session() as s:
        repo.start_stage(s, b, "load")
        raise RuntimeError("rolled back")
    with db.session() as s:  # the rolled-back change is not carried into the next commit
        repo.get_job(s, a)
    assert len(heard) == 2
    with db.session() as s:  # an UPDATE that matched no row changed nothing
        repo.cancel_job(s, a)
        repo.cancel_job(s, a)
    assert heard[-1] == frozenset({a}) and len(heard) == 3
    with db.session() as s:
        assert repo.cancel_job(s, a) is False
    assert len(heard) == 3


def test_a_failing_listener_does_not_undo_the_commit(tmp_path: Path) -> None:
    db = _db(tmp_path)

    def broken(_: frozenset[uuid.UUID]) -> None:
        raise OSError("listener down")

    heard: list[frozenset[uuid.UUID]] = []
    db.on_commit(broken)
    db.on_commit(heard.append)
    with db.session() as s:
        job = _new_job(s)
    assert heard == [frozenset({job})]  # the next listener still heard it
    with db.session() as s:
        assert repo.get_job(s, job).status == "queued"


def _status(job: uuid.UUID, state: str, stage: str | None = None, p: float = 0.0) -> JobStatus:
    now = datetime.now(UTC)
    return JobStatus(
        job_id=job,
        asset_id=None,
        state=JobState(state),
        stage=stage,
        progress=p,
        created_at=now,
        updated_at=now,
    )


def test_watch_yields_each_change_once_and_ends_finished() -> None:
    job = uuid.uuid4()
    reads = [
        _status(job, "queued"),
        _status(job, "queued"),  # no change: not yielded
        _status(job, "running", "load"),
        _status(job, "running", "generate", 0.0),
        _status(job, "running", "generate", 0.5),
        _status(job, "running", "generate", 0.5),
        _status(job, "succeeded", None, 1.0),
    ]
    woken: list[float] = []
    seen = list(events.watch(job, lambda: reads.pop(0), woken.append, timeout=60, poll=2.0))
    assert [(s.state.value, s.stage, s.progress) for s in seen] == [
        ("queued", None, 0.0),
        ("running", "load", 0.0),
        ("running", "generate", 0.0),
        ("running", "generate", 0.5),
        ("succeeded", None, 1.0),
    ]
    assert woken == [2.0] * 6  # between reads, never after the finished one
    assert not reads


def test_watch_times_out_naming_the_job() -> None:
    job = uuid.uuid4()
    with pytest.raises(TimeoutError, match=rf"job {job} still running \(segment\)"):
        list(
            events.watch(
                job, lambda: _status(job, "running", "segment"), time.sleep, timeout=0.2, poll=0.05
            )
        )


def test_job_event_says_where_a_status_stands() -> None:
    job = uuid.uuid4()
    running = JobEvent.of(_status(job, "running", "retrieve", 0.25))
    assert (running.state, running.stage, running.progress) == (JobState.running, "retrieve", 0.25)
    done = JobEvent.of(_status(job, "canceled", "generate", 0.5))
    assert done.stage is None  # a finished job is in no stage
    assert JobEvent.model_validate_json(done.model_dump_json()) == done


def test_embedded_events_wake_on_each_commit(settings: Settings, chair_ply: Path) -> None:
    """With a 30 s poll the job's events still come as its thread commits them: the
    process's bell wakes the watcher."""
    client = Client(settings)
    prompt = client.upload_prompt(chair_ply)
    t0 = time.monotonic()
    job = client.submit(GenerateRequest(prompt=prompt))
    seen = list(client.events(job, timeout=120, poll=30.0))
    assert time.monotonic() - t0 < 25.0
    assert seen[-1].state is JobState.succeeded
    assert seen[-1].version == 1 and seen[-1].progress == 1.0
    stages = [e.stage for e in seen if e.stage is not None]
    assert {"segment", "generate", "retrieve"} <= set(stages)
    order = [STAGE_ORDER.index(s) for s in dict.fromkeys(stages)]
    assert order == sorted(order)  # stages come in job order
    assert all(not e.state.finished for e in seen[:-1])
    assert client.wait(job, poll=30.0).state is JobState.succeeded  # finished: at once


def test_events_refuse_bad_arguments_at_the_call(settings: Settings) -> None:
    client = Client(settings)
    with pytest.raises(InvalidRequest, match="job"):
        client.events("not-a-job")
    with pytest.raises(InvalidRequest, match="poll must be > 0"):
        client.events(uuid.uuid4(), poll=0)
    with pytest.raises(InvalidRequest, match="poll must be > 0"):
        client.events(uuid.uuid4(), poll=float("nan"))


def test_status_follow_prints_a_line_per_event_then_the_status(
    settings: Settings, chair_ply: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    client = Client(settings)
    job = client.submit(GenerateRequest(prompt=client.upload_prompt(chair_ply)))
    # the job runs on this process's thread; the CLI's own Client watches it
    assert cli.main(["status", str(job), "--follow", "--json"]) == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    *evs, final = lines
    assert evs and all(JobEvent.model_validate(e).job_id == job for e in evs)
    assert {e["state"] for e in evs} <= {"queued", "running"}
    assert JobStatus.model_validate(final).state is JobState.succeeded
    assert final["result"]["version"] == 1


@pytest.fixture
def silent_redis() -> Iterator[str]:
    """A URL whose server accepts connections and never answers (a Redis paused, or a
    load balancer whose Redis is gone)."""
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(64)  # never accepted: connects succeed, replies never come
    try:
        yield f"redis://127.0.0.1:{server.getsockname()[1]}/0"
    finally:
        server.close()


def test_a_commit_never_waits_on_a_silent_broker(silent_redis: str) -> None:
    pub = events.Publisher(silent_redis)
    t0 = time.monotonic()
    for _ in range(50):
        pub([uuid.uuid4()])  # a commit's listener: it only queues the ids
    assert time.monotonic() - t0 < 0.1


def test_a_publish_fails_within_its_timeout_and_backs_off(silent_redis: str) -> None:
    now = [100.0]
    pub = events.Publisher(silent_redis, clock=lambda: now[0])
    t0 = time.monotonic()
    assert pub.send([uuid.uuid4()]) is False
    assert time.monotonic() - t0 < 4 * events.REDIS_TIMEOUT_S
    tried: list[int] = []

    class Broken:
        def pipeline(self, **_: object) -> None:
            tried.append(1)
            raise OSError("still away")

    pub._client = Broken()
    now[0] += events.BACKOFF_S / 2
    assert pub.send([uuid.uuid4()]) is False and tried == []  # backing off: not even tried
    now[0] += events.BACKOFF_S
    assert pub.send([uuid.uuid4()]) is False and tried == [1]


def test_watching_with_a_silent_broker_polls_and_a_finished_job_needs_no_broker(
    silent_redis: str, tmp_path: Path
) -> None:
    settings = Settings.from_env(
        {"MESHRAG_HOME": str(tmp_path / "home"), "MESHRAG_BROKER_URL": silent_redis}
    )
    client = Client(settings)
    with client.rt.db.session() as s:
        done = _new_job(s)
        repo.cancel_job(s, done)
        running = _new_job(s)
        repo.start_stage(s, running, "segment")
    t0 = time.monotonic()
    assert client.wait(done, timeout=60).state is JobState.canceled
    assert [e.state for e in client.events(done)] == [JobState.canceled]
    assert time.monotonic() - t0 < 0.5  # no subscription was opened
    t0 = time.monotonic()
    with pytest.raises(TimeoutError):
        list(client.events(running, timeout=1.0, poll=0.2))
    assert time.monotonic() - t0 < 1.0 + 4 * events.REDIS_TIMEOUT_S  # it did not hang


def test_which_brokers_carry_events_and_on_which_channel() -> None:
    url = events.redis_url
    assert url("redis://localhost:6379/0") == "redis://localhost:6379/0"
    assert url("rediss://h:6380/1?ssl_cert_reqs=CERT_REQUIRED") == (
        "rediss://h:6380/1?ssl_cert_reqs=required"  # Celery's spelling, then redis-py's
    )
    assert url("redis+socket:///run/redis.sock") == "unix:///run/redis.sock"
    assert url("redis+socket:///run/redis.sock?virtual_host=3") == (
        "unix:///run/redis.sock?db=3"  # kombu's database of a socket broker
    )
    for other in (None, "", "memory://", "amqp://guest@localhost//", "sentinel://h:26379"):
        assert url(other) is None
    # deployments on one Redis server, different databases: different channels
    assert events.channel("redis://h:6379/0") == "meshrag:jobs:0"
    assert events.channel("redis://h:6379") == "meshrag:jobs:0"
    assert events.channel("rediss://h:6380/12") == "meshrag:jobs:12"
    assert events.channel("unix:///run/redis.sock?db=3") == "meshrag:jobs:3"
    assert events.channel("redis://h/1?db=4") == "meshrag:jobs:4"


class FakePubSub:
    """A subscription whose messages and owed PONGs the test sets."""

    def __init__(self, messages: list[dict[str, object] | None], owed: list[int]) -> None:
        self.messages, self.owed = messages, owed
        self.health_check_response_counter = 0

    def get_message(self, timeout: float) -> dict[str, object] | None:
        self.health_check_response_counter = self.owed.pop(0) if self.owed else 1
        if not self.messages:
            raise EOFError("the test is over")
        return self.messages.pop(0)


def test_a_listener_rings_for_its_messages_and_drops_a_connection_that_stopped_answering() -> None:
    now = [0.0]

    def tick() -> float:
        now[0] += events.HEALTH_CHECK_S / 2  # each get_message waits its whole timeout
        return now[0]

    listener = events.Listener("redis://127.0.0.1:1/0", clock=tick)
    job = uuid.uuid4()
    with events.BELL.listen(job) as rung:
        # a PONG owed, then paid: alive; its message rings the job's watcher
        pubsub = FakePubSub([{"type": "message", "data": str(job).encode()}, None, None], [1, 0])
        with pytest.raises(EOFError):
            listener.listen(pubsub)
        assert rung.is_set()
    # a PONG owed for ever: dead after 2 × HEALTH_CHECK_S, not after TCP's quarter hour
    pubsub = FakePubSub([None] * 100, [])
    with pytest.raises(ConnectionError, match="did not answer a ping"):
        listener.listen(pubsub)
    assert len(pubsub.messages) > 90  # found within a few checks


def test_a_publisher_sends_what_was_queued_before_a_flush() -> None:
    pub = events.Publisher("redis://127.0.0.1:1/0")
    sent: list[set[uuid.UUID]] = []
    pub.send = lambda ids: sent.append(set(ids)) or True  # type: ignore[method-assign]
    jobs = [uuid.uuid4() for _ in range(3)]
    for job in jobs:
        pub([job])
    assert pub.flush(5.0)
    assert set().union(*sent) == set(jobs)
    assert events.Publisher("redis://127.0.0.1:1/0").flush(0.0)  # nothing queued: at once


def test_watch_keeps_its_deadline_while_the_database_is_away() -> None:
    from schemas.errors import Unavailable

    job = uuid.uuid4()

    def away() -> JobStatus:
        raise Unavailable("the database did not answer")

    t0 = time.monotonic()
    with pytest.raises(Unavailable, match=r"for 0\.2 s"):
        list(events.watch(job, away, time.sleep, timeout=0.2, poll=5.0))
    assert time.monotonic() - t0 < 1.5


def test_many_clients_share_one_publisher_thread(tmp_path: Path) -> None:
    """A web app that makes a Client per request must not make a thread (and a Redis
    connection) per Client."""
    import threading

    url = "redis://127.0.0.1:1/1"  # nothing listens: the publishes fail, quietly
    before = [t.name for t in threading.enumerate()].count("meshrag-events-publish")
    for _ in range(20):
        settings = Settings.from_env(
            {"MESHRAG_HOME": str(tmp_path / "home"), "MESHRAG_BROKER_URL": url}
        )
        client = Client(settings)
        with client.rt.db.session() as s:
            _new_job(s)
        client.rt.db.dispose()
    after = [t.name for t in threading.enumerate()].count("meshrag-events-publish")
    assert after == before + 1


def test_a_client_per_request_frees_its_database(tmp_path: Path) -> None:
    """Nothing keeps a dropped Client's Database (its engine, its pooled connections)
    alive: a web app that makes a Client per request must not run out of connections."""
    import gc
    import weakref

    from storage.db import Database as Db

    refs: list[weakref.ref[Db]] = []
    for _ in range(30):
        client = Client(Settings.from_env({"MESHRAG_HOME": str(tmp_path / "home")}))
        with client.rt.db.session() as s:
            _new_job(s)
        refs.append(weakref.ref(client.rt.db))
        del client, s
    gc.collect()
    assert [r for r in refs if r() is not None] == []


def test_a_pool_with_no_connection_free_is_unavailable_not_a_driver_error() -> None:
    """Every pooled connection held (by reads the database does not answer): a web
    backend gets Unavailable (503), and watchers ask again, not SQLAlchemy's own error."""
    import sqlalchemy.exc

    from schemas.errors import Unavailable
    from worker.client import _answers, database_away

    exhausted = sqlalchemy.exc.TimeoutError("QueuePool limit of size 5 overflow 10 reached")
    assert database_away(exhausted)

    @_answers
    def read() -> None:
        raise exhausted

    with pytest.raises(Unavailable, match="QueuePool limit"):
        read()


def test_threads_sharing_a_client_make_its_celery_app_once(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import threading

    import worker.app

    made: list[int] = []
    real = worker.app.make_app

    def slow_make_app(settings: object) -> object:
        made.append(1)
        time.sleep(0.05)  # the window in which other threads used to make their own
        return real(settings)  # type: ignore[arg-type]

    monkeypatch.setattr(worker.app, "make_app", slow_make_app)
    client = Client(
        Settings.from_env(
            {"MESHRAG_HOME": str(tmp_path / "home"), "MESHRAG_BROKER_URL": "redis://127.0.0.1:1/0"}
        )
    )
    apps: list[object] = []
    threads = [threading.Thread(target=lambda: apps.append(client._app())) for _ in range(16)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert made == [1] and len({id(a) for a in apps}) == 1
