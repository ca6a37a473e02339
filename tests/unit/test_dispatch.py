"""Submit in distributed mode when the broker cannot be reached: the job does not hang."""

from __future__ import annotations

from pathlib import Path

import pytest

from schemas import GenerateRequest, JobState
from worker.client import Client
from worker.config import Settings


def test_unreachable_broker_fails_the_job_with_the_reason(
    home: Path, chair_ply: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("MESHRAG_BROKER_URL", "redis://127.0.0.1:9/0")  # discard port: closed
    client = Client(Settings.from_env())
    client_prompt = client.upload_prompt(chair_ply)
    with pytest.raises(Exception, match=r"(?i)connect|refused"):
        client.submit(GenerateRequest(prompt=client_prompt, segmenter="whole"))
    from storage.models import Job

    with client.rt.db.session() as s:
        (job,) = s.query(Job).all()
        job_id = job.id
    st = client.status(job_id)
    assert st.state is JobState.failed
    assert st.error is not None and "could not enqueue the job" in st.error.message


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
