"""Interactive before bulk, with real processes: jobs wait for a GPU worker, and when one
starts it takes the urgent job's batch first — by the broker's priority (cross-job
batching off) and by the claim order (on: the urgent parts fill the first call)."""

from __future__ import annotations

import time
import uuid
from pathlib import Path

import pytest

from schemas import GenerateRequest, JobState
from storage.models import Part
from tests.integration.conftest import REDIS, worker_env
from worker.client import Client
from worker.config import Settings
from worker.devcluster import Cluster
from worker.pipeline.samples import separated_spheres, write_ply

pytestmark = pytest.mark.integration


@pytest.mark.parametrize("cross", ["0", "1"])
def test_an_urgent_job_is_generated_before_the_bulk_queued_ahead_of_it(
    own_pg_url: str, tmp_path: Path, cross: str
) -> None:
    import redis

    broker = f"{REDIS}/12"
    redis.Redis.from_url(broker).flushdb()
    env = worker_env(own_pg_url, broker, tmp_path, MESHRAG_CROSS_JOB=cross)
    client = Client(Settings.from_env(env))
    path = tmp_path / "spheres.ply"
    path.write_bytes(write_ply(separated_spheres(1)))
    prompt = client.upload_prompt(path)
    cluster = Cluster(env=env, logs=tmp_path / "logs")

    def request(priority: int, seed: int) -> GenerateRequest:
        return GenerateRequest(
            prompt=prompt,
            segmenter="convex",
            segmenter_config={"concavity": 0.5},
            generator="standin",
            generator_config={"seconds_per_call": 0.3},
            batch_size=3,
            priority=priority,
            seed=seed,
        )

    try:
        cluster.start("front", "front", pool="solo")
        cluster.start("finalize", "finalize", pool="solo")
        cluster.wait_ready()
        bulk = [client.submit(request(9, n)) for n in range(4)]
        urgent = client.submit(request(0, 99))  # submitted last
        jobs = [*bulk, urgent]
        deadline = time.monotonic() + 60
        while True:  # all planned; their batches wait on the gpu queue
            with client.rt.db.session() as s:
                planned = {p.job_id for p in s.query(Part.job_id).filter(Part.job_id.in_(jobs))}
            if planned == set(jobs):
                break
            assert time.monotonic() < deadline, "jobs not planned"
            time.sleep(0.05)
        cluster.start("gpu", "gpu", pool="solo")
        cluster.wait_ready(["gpu"])
        for job in jobs:
            assert client.wait(job, timeout=120).state is JobState.succeeded
        with client.rt.db.session() as s:
            generated: dict[uuid.UUID, object] = {}
            for p in s.query(Part).filter(Part.job_id.in_(jobs)):
                t = p.updated_at
                generated[p.job_id] = max(generated.get(p.job_id, t), t)  # type: ignore[type-var]
        order = sorted(jobs, key=lambda j: generated[j])  # type: ignore[arg-type, return-value]
        assert order[0] == urgent, [jobs.index(j) for j in order]
    finally:
        cluster.stop_all()
        redis.Redis.from_url(broker).flushdb()
