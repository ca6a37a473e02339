"""Cancellation, attempt limits, the reaper, transient retries, health and metrics."""

from __future__ import annotations

import dataclasses
import uuid
from datetime import timedelta
from pathlib import Path

import pytest
from sqlalchemy import update

from schemas import GenerateRequest, JobState
from storage.models import AssetVersion, Job, Part, utcnow
from worker import service
from worker.client import Client
from worker.config import Settings
from worker.service import Runtime


@pytest.fixture
def rt(settings: Settings) -> Runtime:
    return Runtime(settings)


def _job(rt: Runtime, prompt_path: Path) -> uuid.UUID:
    """A queued job that no executor runs (inserted, not dispatched), with no runner, as
    a distributed submit leaves it (an embedded one names its process, which the reaper
    leaves the job to while it lives)."""
    client = Client(rt.settings)
    client.rt = rt
    prompt = client.upload_prompt(prompt_path)
    job_id, _ = client._insert_job(GenerateRequest(prompt=prompt, segmenter="whole"))
    with rt.db.session() as s:
        s.execute(update(Job).where(Job.id == job_id).values(runner=None))
    return job_id


def _state(rt: Runtime, job_id: uuid.UUID) -> Job:
    with rt.db.session() as s:
        job = s.get(Job, job_id)
        assert job is not None
        s.expunge(job)
        return job


def test_a_queued_job_is_canceled_at_once(rt: Runtime, chair_ply: Path) -> None:
    job_id = _job(rt, chair_ply)
    assert service.cancel(rt, job_id) == "canceled"
    assert service.plan(rt, job_id) is None  # a worker that gets the message does nothing
    job = _state(rt, job_id)
    assert job.status == "canceled" and job.finished_at is not None


def test_a_running_job_stops_at_its_next_batch_with_no_version(
    rt: Runtime, chair_ply: Path
) -> None:
    job_id = _job(rt, chair_ply)
    batches = service.plan(rt, job_id)
    assert batches == [0]
    assert service.cancel(rt, job_id) == "running"  # cooperative: noted, not yet stopped
    assert service.generate_batch(rt, job_id, 0)["status"] == "canceled"
    assert service.finalize(rt, job_id) is None
    job = _state(rt, job_id)
    assert job.status == "canceled"
    with rt.db.session() as s:
        assert s.query(AssetVersion).filter_by(job_id=job_id).count() == 0
    # a finished job is left alone
    assert service.cancel(rt, job_id) == "canceled"


def test_a_cancel_during_finalize_leaves_no_version(rt: Runtime, chair_ply: Path) -> None:
    """Asked while the parts are being placed, a cancel is honoured before the commit."""
    job_id = _job(rt, chair_ply)
    assert service.plan(rt, job_id) == [0]
    assert service.generate_batch(rt, job_id, 0)["status"] == "done"
    answers: list[str] = []

    def cancel_once(stage: str, fraction: float) -> None:
        if stage == "retrieve" and not answers:
            answers.append(service.cancel(rt, job_id))

    assert service.finalize(rt, job_id, on_progress=cancel_once) is None
    assert answers == ["running"]
    job = _state(rt, job_id)
    assert job.status == "canceled" and job.result is None
    with rt.db.session() as s:
        assert s.query(AssetVersion).filter_by(job_id=job_id).count() == 0


def test_a_job_whose_plan_keeps_being_redelivered_gives_up(rt: Runtime, chair_ply: Path) -> None:
    rt = Runtime(dataclasses.replace(rt.settings, max_attempts=2))
    job_id = _job(rt, chair_ply)
    for _ in range(2):  # two deliveries that "lost their worker" after plan started
        assert service.plan(rt, job_id) == [0]
    with pytest.raises(Exception, match="gave up after 2 attempts"):
        service.plan(rt, job_id)


def test_a_part_that_keeps_killing_its_worker_is_given_up(rt: Runtime, chair_ply: Path) -> None:
    rt = Runtime(dataclasses.replace(rt.settings, max_attempts=2))
    job_id = _job(rt, chair_ply)
    service.plan(rt, job_id)
    with rt.db.session() as s:  # two earlier deliveries died mid-batch
        s.execute(update(Part).where(Part.job_id == job_id).values(attempts=2))
    out = service.generate_batch(rt, job_id, 0)
    assert out["status"] == "failed"
    assert "interrupted 2 times" in out["parts"][0]["error"]
    with pytest.raises(Exception, match="parts failed to generate"):
        service.finalize(rt, job_id)
    with rt.db.session() as s:  # failed in generation: not shown as retrieving
        assert s.get(Job, job_id).stage == "generate"  # type: ignore[union-attr]


def test_the_reaper_requeues_then_fails_stale_jobs(rt: Runtime, chair_ply: Path) -> None:
    job_id = _job(rt, chair_ply)
    service.plan(rt, job_id)  # running, attempts 1
    old = utcnow() - timedelta(hours=2)
    with rt.db.session() as s:
        s.execute(update(Job).where(Job.id == job_id).values(updated_at=old))
    requeued: list[uuid.UUID] = []
    assert service.reap(rt, 3600, requeued.append) == [(job_id, "requeued")]
    assert requeued == [job_id]
    assert service.reap(rt, 3600, requeued.append) == []  # its clock restarted
    with rt.db.session() as s:
        s.execute(update(Job).where(Job.id == job_id).values(updated_at=old, attempts=3))
    assert service.reap(rt, 3600, requeued.append) == [(job_id, "failed")]
    job = _state(rt, job_id)
    assert job.status == "failed" and "no progress for more than 3600 s" in job.error["message"]  # type: ignore[index]


def test_the_reaper_leaves_a_backlog_alone_and_reports_a_refused_requeue(
    rt: Runtime, chair_ply: Path
) -> None:
    """A job whose queue has messages waiting is behind a backlog, not lost: it is neither
    requeued nor failed, however long it waits. A requeue the broker refuses is reported,
    leaves that job's clock as it was, and does not stop the reaper."""
    queued, planned = _job(rt, chair_ply), _job(rt, chair_ply)
    assert service.plan(rt, planned) == [0]  # running, waiting for the gpu queue
    old = utcnow() - timedelta(hours=30)  # ten times past every limit
    with rt.db.session() as s:
        s.execute(update(Job).where(Job.id == planned).values(updated_at=old))
        s.execute(update(Job).where(Job.id == queued).values(updated_at=old, created_at=old))
    depth = {"front": 3, "gpu": 1, "finalize": 0}
    asked: list[str] = []

    def waiting(queue: str) -> int:
        asked.append(queue)
        return depth[queue]

    requeued: list[uuid.UUID] = []
    found = dict(service.reap(rt, 3600, requeued.append, waiting))
    assert found == {queued: "waiting", planned: "waiting"} and requeued == []
    assert sorted(asked) == ["front", "gpu"]  # once per queue
    assert {_state(rt, j).status for j in (queued, planned)} == {"queued", "running"}

    def refused(job_id: uuid.UUID) -> None:
        if job_id == queued:
            raise ConnectionError("broker down")
        requeued.append(job_id)

    depth.update(front=0, gpu=0)  # the queues drained: their messages were lost
    recent = utcnow() - timedelta(hours=2)  # within a never-started job's attempts
    with rt.db.session() as s:
        s.execute(update(Job).where(Job.id == queued).values(updated_at=old, created_at=recent))
    found = dict(service.reap(rt, 3600, refused, waiting))
    assert found[queued] == "error: ConnectionError: broker down"
    assert found[planned] == "requeued" and requeued == [planned]
    assert _state(rt, queued).updated_at.replace(tzinfo=None) == old.replace(tzinfo=None)

    # every part generated, the finalize message lost: the job waits on finalize, not on
    # a gpu queue that other jobs keep busy
    assert service.generate_batch(rt, planned, 0)["status"] == "done"
    with rt.db.session() as s:
        s.execute(update(Job).where(Job.id == planned).values(updated_at=old))
    depth.update(gpu=5, finalize=0)
    asked.clear()
    assert dict(service.reap(rt, 3600, requeued.append, waiting))[planned] == "requeued"
    assert "finalize" in asked and "gpu" not in asked

    def down(queue: str) -> int:
        raise ConnectionError("no broker")

    with rt.db.session() as s:
        s.execute(update(Job).where(Job.id == planned).values(updated_at=old))
    found = dict(service.reap(rt, 3600, requeued.append, down))
    assert set(found.values()) == {"error: ConnectionError: no broker"}
    assert _state(rt, planned).status == "running"


def test_a_cancel_of_a_job_whose_worker_is_gone_is_finished_by_the_reaper(
    rt: Runtime, chair_ply: Path
) -> None:
    """Cancel asks the worker to stop; with the worker gone nobody would. The request is
    not progress (the job's clock keeps running) and the reaper then cancels the job."""
    job_id = _job(rt, chair_ply)
    assert service.plan(rt, job_id) == [0]
    old = utcnow() - timedelta(hours=2)
    with rt.db.session() as s:
        s.execute(update(Job).where(Job.id == job_id).values(updated_at=old))
    assert service.cancel(rt, job_id) == "running"
    assert _state(rt, job_id).updated_at.replace(tzinfo=None) == old.replace(tzinfo=None)
    requeued: list[uuid.UUID] = []
    assert service.reap(rt, 3600, requeued.append, lambda queue: 0) == [(job_id, "canceled")]
    assert requeued == [] and _state(rt, job_id).status == "canceled"


def test_transient_errors_are_retried_with_backoff_and_others_are_not() -> None:
    import sqlalchemy.exc

    from worker.tasks import MAX_RETRIES, _retry_transient, backoff

    class Retry(Exception):
        pass

    class FakeTask:
        name = "meshrag.finalize"

        def __init__(self, retries: int) -> None:
            self.request = type("R", (), {"retries": retries})()
            self.calls: list[float] = []

        def retry(self, exc: BaseException, countdown: float, max_retries: int) -> Exception:
            self.calls.append(countdown)
            return Retry()

    db_down = sqlalchemy.exc.OperationalError("select 1", {}, ConnectionRefusedError())
    task = FakeTask(retries=3)
    with pytest.raises(Retry):
        _retry_transient(task, db_down)
    assert task.calls == [backoff(3)] == [4.0]
    _retry_transient(FakeTask(retries=3), ValueError("a bad prompt"))  # not retried
    _retry_transient(FakeTask(retries=MAX_RETRIES), db_down)  # retries spent
    assert [backoff(n) for n in (0, 1, 2, 10)] == [0.5, 1.0, 2.0, 30.0]


def _one_job(settings: Settings, prompt: Path) -> Client:
    """A client whose database holds one succeeded job (embedded)."""
    client = Client(settings)
    st = client.wait(
        client.submit(GenerateRequest(prompt=client.upload_prompt(prompt), segmenter="whole")),
        60,
    )
    assert st.state is JobState.succeeded
    return client


def test_health_and_metrics_embedded(settings: Settings, chair_ply: Path) -> None:
    from worker.ops import health, metrics_text

    client = _one_job(settings, chair_ply)
    report = health(client.rt)
    assert report["ok"] and [c["name"] for c in report["checks"]] == ["database", "blobs"]
    text = metrics_text(client.rt)
    assert 'meshrag_jobs{state="succeeded"} 1' in text
    assert 'meshrag_stage_jobs{stage="generate"} 1' in text
    assert 'meshrag_stage_seconds_mean{stage="generate"} ' in text
    # a stage's count is the jobs that ran it: only the text job lifted
    text_job = client.submit(
        GenerateRequest(prompt=client.text_prompt("a chair"), segmenter="whole")
    )
    assert client.wait(text_job, 60).state is JobState.succeeded
    text = metrics_text(client.rt)
    assert 'meshrag_stage_jobs{stage="generate"} 2' in text
    assert 'meshrag_stage_jobs{stage="lift"} 1' in text
    broken = Runtime(
        dataclasses.replace(settings, database_url="postgresql+psycopg://nobody@127.0.0.1:1/none")
    )
    bad = health(broken)
    assert not bad["ok"] and not bad["checks"][0]["ok"]


def test_every_metric_is_declared_and_the_server_answers_scrapes(
    settings: Settings, chair_ply: Path
) -> None:
    """Each sample's family has HELP and TYPE; the server takes a query string and HEAD,
    and a database that does not answer is a 503, not a dropped connection."""
    import re
    import threading
    import urllib.error
    import urllib.request

    from worker.ops import metrics_server, metrics_text

    client = _one_job(settings, chair_ply)
    text = metrics_text(client.rt)
    declared = set(re.findall(r"^# TYPE (\S+) (gauge|counter)$", text, re.M))
    helped = set(re.findall(r"^# HELP (\S+) ", text, re.M))
    families = {n for n, _ in declared}
    samples = {m.split("{")[0].split()[0] for m in text.splitlines() if not m.startswith("#")}
    assert samples and samples <= families <= helped

    def serve(rt: Runtime) -> tuple[str, object]:
        server = metrics_server(rt, 0, host="127.0.0.1")
        threading.Thread(target=server.serve_forever, daemon=True).start()
        return f"http://127.0.0.1:{server.server_address[1]}", server

    base, server = serve(client.rt)
    try:
        with urllib.request.urlopen(f"{base}/metrics?job=meshrag", timeout=10) as r:
            assert r.status == 200 and b"meshrag_jobs" in r.read()
        head = urllib.request.Request(f"{base}/metrics", method="HEAD")
        with urllib.request.urlopen(head, timeout=10) as r:
            assert r.status == 200 and r.read() == b""
        with pytest.raises(urllib.error.HTTPError, match="404"):
            urllib.request.urlopen(f"{base}/other", timeout=10)
    finally:
        server.shutdown()  # type: ignore[attr-defined]
    broken = Runtime(
        dataclasses.replace(settings, database_url="postgresql+psycopg://nobody@127.0.0.1:1/none")
    )
    base, server = serve(broken)
    try:
        with pytest.raises(urllib.error.HTTPError, match="503"):
            urllib.request.urlopen(f"{base}/metrics", timeout=30)
    finally:
        server.shutdown()  # type: ignore[attr-defined]


@pytest.mark.parametrize("port, needle", [(70000, "a port is 0 to 65535"), (-1, "a port is")])
def test_metrics_serve_refuses_a_port_out_of_range(
    settings: Settings, capsys: pytest.CaptureFixture[str], port: int, needle: str
) -> None:
    from worker.cli import main

    assert main(["metrics", "--serve", str(port)]) == 2
    assert needle in capsys.readouterr().err


def test_metrics_serve_refuses_a_port_in_use(
    settings: Settings, capsys: pytest.CaptureFixture[str]
) -> None:
    import socket

    from worker.cli import main

    taken = socket.socket()
    taken.bind(("0.0.0.0", 0))
    taken.listen(1)
    try:
        assert main(["metrics", "--serve", str(taken.getsockname()[1])]) == 2
        assert "cannot listen there" in capsys.readouterr().err
    finally:
        taken.close()
