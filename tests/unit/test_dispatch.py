"""Submit in distributed mode when the broker cannot be reached: the job does not hang."""

from __future__ import annotations

import uuid
from pathlib import Path

import pytest

from schemas import ErrorCode, GenerateRequest, InvalidPrompt, JobState, Unavailable
from worker import service
from worker.client import Client
from worker.config import Settings


def test_unreachable_broker_fails_the_job_with_the_reason(
    home: Path, chair_ply: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("MESHRAG_BROKER_URL", "redis://127.0.0.1:9/0")  # discard port: closed
    client = Client(Settings.from_env())
    client_prompt = client.upload_prompt(chair_ply)
    with pytest.raises(Unavailable, match=r"(?i)could not enqueue job .*connect") as refused:
        client.submit(GenerateRequest(prompt=client_prompt, segmenter="whole"))
    assert "idempotency key" not in refused.value.message  # none given: nothing to retry by
    from storage.models import Job

    with client.rt.db.session() as s:
        (job,) = s.query(Job).all()
        job_id = job.id
    assert refused.value.job_id == job_id
    st = client.status(job_id)
    assert st.state is JobState.failed
    assert st.error is not None and st.error.code is ErrorCode.unavailable
    assert f"could not enqueue job {job_id}" in st.error.message


def test_a_retry_with_the_same_key_dispatches_the_job_that_could_not_be_enqueued(
    home: Path, chair_ply: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("MESHRAG_BROKER_URL", "redis://127.0.0.1:9/0")
    client = Client(Settings.from_env())
    request = GenerateRequest(
        prompt=client.upload_prompt(chair_ply), segmenter="whole", idempotency_key="order-7"
    )
    with pytest.raises(Unavailable, match="again with the same idempotency key") as refused:
        client.submit(request)
    job_id = refused.value.job_id
    with pytest.raises(Unavailable):  # still down: the retry fails the same way
        client.submit(request)
    assert client.status(job_id).state is JobState.failed

    sent: list[uuid.UUID] = []  # the broker is back
    monkeypatch.setattr(client, "_dispatch", lambda job, priority, task="plan": sent.append(job))
    refused_at = client.status(job_id).created_at
    assert client.submit(request) == job_id
    assert sent == [job_id]
    st = client.status(job_id)
    assert st.state is JobState.queued and st.error is None and st.finished_at is None
    assert st.created_at > refused_at  # submitted now, as far as the reaper's grace goes
    assert client.submit(request) == job_id  # queued now: the same key sends nothing again
    assert sent == [job_id]

    # a job that failed for any other reason stays failed under its key
    other = GenerateRequest(prompt=request.prompt, segmenter="whole", idempotency_key="order-8")
    other_id = client.submit(other)
    service.fail(client.rt, other_id, InvalidPrompt("bad points"))
    assert client.submit(other) == other_id
    assert sent == [job_id, other_id]
    assert client.status(other_id).state is JobState.failed


def test_concurrent_submits_with_one_key_leave_no_asset_behind(home: Path, chair_ply: Path) -> None:
    """A submit whose key lookup found nothing, but whose job insert found the winner's
    job, made an asset of its own: it is removed, not left with no job and no version."""
    from storage.models import Asset

    client = Client(Settings.from_env())
    request = GenerateRequest(
        prompt=client.upload_prompt(chair_ply), asset_name="one", idempotency_key="k"
    )
    winner, created = client._insert_job(request)
    assert created
    # the race: this submit looked the key up (submit's _job_for_key) before the winner
    # committed, and inserts now
    assert client._insert_job(request) == (winner, False)
    with client.rt.db.session() as s:
        assert s.query(Asset).count() == 1


def test_chord_error_callback_fails_a_running_job_but_keeps_an_earlier_failure(
    home: Path, chair_ply: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The callback is the safety net for a header task that raised; when the task already
    failed the job with its own message (a generator that cannot be built), that stays."""
    from schemas.errors import InvalidPrompt
    from storage import repo
    from worker import service, tasks

    client = Client(Settings.from_env())
    monkeypatch.setattr(tasks, "_runtime", client.rt)
    prompt = client.upload_prompt(chair_ply)
    jobs = [client._insert_job(GenerateRequest(prompt=prompt, seed=i))[0] for i in range(2)]
    with client.rt.db.session() as s:
        for job in jobs:
            assert repo.start_stage(s, job, "generate")
    tasks.on_chord_error(None, RuntimeError("boom"), None, job_id=str(jobs[0]))
    st = client.status(jobs[0])
    assert st.state is JobState.failed and st.error is not None
    assert st.error.message == "RuntimeError: boom" and st.error.code.value == "internal"

    service.fail(client.rt, jobs[1], InvalidPrompt("the task's own reason"))
    tasks.on_chord_error(None, RuntimeError("Dependency x raised ..."), None, job_id=str(jobs[1]))
    st = client.status(jobs[1])
    assert st.error is not None and st.error.message == "the task's own reason"
    tasks.on_chord_error(None, None, None, job_id=None)  # nothing to fail: a no-op
    assert client.status(jobs[1]).error == st.error


def test_worker_default_node_name_is_unique_per_process() -> None:
    """Two `meshrag worker` on one host must not both be celery@host (health counts nodes)."""
    import os

    from worker.cli import default_hostname

    assert default_hostname(["front"]) == f"front-{os.getpid()}@%h"
    assert default_hostname(["front", "gpu"]).startswith("front+gpu-")


def test_a_chord_error_with_every_part_settled_finalizes_the_job(
    home: Path, chair_ply: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A batch finished but Celery could not store its result (Redis restarting): the chord
    fails though the work is done. The callback sends finalize, counted as an attempt,
    instead of failing the job; at the attempt limit it fails the job as before."""
    from worker import tasks

    client = Client(Settings.from_env())
    monkeypatch.setattr(tasks, "_runtime", client.rt)
    sent: list[tuple[str, str]] = []

    class Sig:
        def __init__(self, job: str) -> None:
            self.job = job
            self.errback: object = None

        def set(self, task_id: str) -> Sig:
            self.task_id = task_id
            return self

        def on_error(self, errback: object) -> Sig:
            self.errback = errback
            return self

        def apply_async(self) -> None:
            assert self.errback is not None  # a later failure still fails the job
            sent.append((self.job, self.task_id))

    monkeypatch.setattr(tasks.finalize, "si", Sig)
    job = client._insert_job(GenerateRequest(prompt=client.upload_prompt(chair_ply)))[0]
    assert service.plan(client.rt, job) == [0]
    assert service.generate_batch(client.rt, job, 0)["status"] == "done"
    before = client.status(job).attempts

    from celery.exceptions import ChordError, TimeLimitExceeded

    lost = ChordError("Dependency x raised ConnectionError('result store down')")
    tasks.on_chord_error(None, lost, None, job_id=str(job))
    assert [j for j, _ in sent] == [str(job)] and sent[0][1].startswith(f"{job}.finalize.")
    st = client.status(job)
    assert st.state is JobState.running and st.attempts == before + 1
    assert service.finalize(client.rt, job) is not None  # what the sent task does
    assert client.status(job).state is JobState.succeeded

    # the same failure at the attempt limit: the job fails, nothing is sent
    job2 = client._insert_job(GenerateRequest(prompt=client.upload_prompt(chair_ply), seed=1))[0]
    assert service.plan(client.rt, job2) == [0]
    service.generate_batch(client.rt, job2, 0)
    while client.status(job2).attempts < client.settings.max_attempts:
        tasks.on_chord_error(None, ChordError("down"), None, job_id=str(job2))
    sent.clear()
    tasks.on_chord_error(None, ChordError("down"), None, job_id=str(job2))
    st2 = client.status(job2)
    assert st2.state is JobState.failed and st2.error is not None
    assert "ChordError: down" in st2.error.message and sent == []

    # finalize itself failing (its time limit) is not bookkeeping: the job fails at once
    job3 = client._insert_job(GenerateRequest(prompt=client.upload_prompt(chair_ply), seed=2))[0]
    assert service.plan(client.rt, job3) == [0]
    service.generate_batch(client.rt, job3, 0)
    tasks.on_chord_error(None, TimeLimitExceeded(3600), None, job_id=str(job3))
    assert client.status(job3).state is JobState.failed and sent == []


def test_a_broker_that_accepts_but_never_answers_fails_the_submit_in_seconds(
    home: Path, chair_ply: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A hung broker (or a firewall that swallows replies) must not hang the web request
    that submits: the read times out (SOCKET_TIMEOUT_S) and the submit says so."""
    import socket
    import threading
    import time

    from worker.app import SOCKET_TIMEOUT_S

    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(16)
    held: list[socket.socket] = []

    def accept() -> None:
        while True:
            try:
                held.append(server.accept()[0])  # accepted, never answered
            except OSError:
                return

    threading.Thread(target=accept, daemon=True).start()
    try:
        monkeypatch.setenv("MESHRAG_BROKER_URL", f"redis://127.0.0.1:{server.getsockname()[1]}/0")
        client = Client(Settings.from_env())
        prompt = client.upload_prompt(chair_ply)
        t0 = time.monotonic()
        with pytest.raises(Unavailable, match=r"(?i)timeout"):
            client.submit(GenerateRequest(prompt=prompt, segmenter="whole"))
        assert time.monotonic() - t0 < 4 * SOCKET_TIMEOUT_S
    finally:
        server.close()
        for conn in held:
            conn.close()


def test_only_a_broker_that_did_not_answer_is_unavailable(
    home: Path, chair_ply: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A broker URL no transport reads is refused before a job exists; a dispatch that
    fails for another reason fails the job as internal and raises as itself: resubmitting
    would not help, so its key does not revive it."""
    from storage.models import Job
    from worker.config import ConfigError

    monkeypatch.setenv("MESHRAG_BROKER_URL", "redsi://127.0.0.1:6379/0")
    client = Client(Settings.from_env())
    prompt = client.upload_prompt(chair_ply)
    with pytest.raises(ConfigError, match="'redsi' is not a broker transport"):
        client.submit(GenerateRequest(prompt=prompt, segmenter="whole"))
    with client.rt.db.session() as s:
        assert s.query(Job).count() == 0

    monkeypatch.setenv("MESHRAG_BROKER_URL", "redis://127.0.0.1:9/0")
    client = Client(Settings.from_env())

    def broken(*args: object, **kwargs: object) -> None:
        raise RuntimeError("a bug in publishing")

    monkeypatch.setattr(client._app(), "send_task", broken)
    request = GenerateRequest(prompt=prompt, segmenter="whole", idempotency_key="bug-1")
    with pytest.raises(RuntimeError, match="a bug in publishing"):
        client.submit(request)
    with client.rt.db.session() as s:
        (job,) = s.query(Job).all()
        job_id = job.id
    st = client.status(job_id)
    assert st.state is JobState.failed and st.error is not None
    assert st.error.code is ErrorCode.internal
    assert client.submit(request) == job_id  # the same key: the same, failed job
    assert client.status(job_id).state is JobState.failed


def test_a_database_error_is_unavailable_only_when_the_database_did_not_answer() -> None:
    import sqlite3

    from sqlalchemy.exc import InterfaceError, OperationalError

    from schemas.errors import MeshragError
    from worker.client import database_away, database_refused
    from worker.config import ConfigError

    def sqlite(message: str) -> OperationalError:
        return OperationalError("SELECT 1", {}, sqlite3.OperationalError(message))

    assert database_away(sqlite("database is locked"))
    assert database_away(sqlite("unable to open database file"))
    assert not database_away(sqlite("no such column: jobs.progress"))
    assert not database_away(sqlite("attempt to write a readonly database"))
    assert database_away(OperationalError("SELECT 1", {}, OSError("connection refused")))
    assert database_away(InterfaceError("SELECT 1", {}, OSError("closed")))
    assert not database_away(ValueError("not a database error"))
    # PostgreSQL answered and refused: the URL must change, waiting will not help
    for reason in ('database "x" does not exist', 'role "nobody" does not exist',
                   'password authentication failed for user "u"'):  # fmt: skip
        refused = OperationalError(
            "", {}, OSError(f"connection failed: connection to server failed: FATAL:  {reason}")
        )
        assert not database_away(refused)
        config = database_refused(refused)
        assert isinstance(config, ConfigError) and isinstance(config, MeshragError)
        said = f"connection failed: connection to server failed: FATAL:  {reason}"
        assert str(config) == f"MESHRAG_DATABASE_URL: the database refused us: {said}"
    assert database_refused(OperationalError("", {}, OSError("Connection refused"))) is None
