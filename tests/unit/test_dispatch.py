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
