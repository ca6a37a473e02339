"""GPU workers killed and stopped with real processes: ``kill -9`` in the middle of a
batch, twenty times over, and SIGTERM (warm shutdown) while a batch is in hand.

Generation is the fixed-duration ``standin`` generator (1 s per call) so that a batch is
long enough to be caught in the middle; jobs are three parts, batches of four, with
cross-job batching on, so a killed worker takes parts of several jobs down with it.
"""

from __future__ import annotations

import os
import signal
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from schemas import GenerateRequest, JobState
from storage.models import Part
from tests.integration.conftest import REDIS, worker_env
from worker.client import Client
from worker.config import Settings
from worker.devcluster import Cluster
from worker.pipeline.samples import separated_spheres, write_ply

pytestmark = pytest.mark.integration

KILLS = int(os.environ.get("MESHRAG_TEST_KILLS", "20"))


def _request(client: Client, tmp: Path, n: int, seconds: float) -> GenerateRequest:
    path = tmp / f"spheres{n % 4}.ply"
    if not path.exists():
        path.write_bytes(write_ply(separated_spheres(n % 4)))
    return GenerateRequest(
        prompt=client.upload_prompt(path),
        segmenter="convex",
        segmenter_config={"concavity": 0.5},
        generator="standin",
        generator_config={"seconds_per_call": seconds},
        batch_size=4,
        seed=n,
    )


def _holders(client: Client) -> dict[int, int]:
    """pid of the worker process -> parts it holds now (claimed, being generated)."""
    with client.rt.db.session() as s:
        rows = s.query(Part.claimed_by).filter(Part.status == "claimed").all()
    out: dict[int, int] = {}
    for (who,) in rows:
        pid = int(str(who).rsplit(":", 1)[1])
        out[pid] = out.get(pid, 0) + 1
    return out


def _done(client: Client) -> int:
    with client.rt.db.session() as s:
        return int(s.query(Part).filter(Part.status == "done").count())


def _group_of(pid: int) -> int | None:
    try:
        return os.getpgid(pid)
    except ProcessLookupError:
        return None


def _check_outcomes(client: Client, jobs: list[uuid.UUID]) -> tuple[int, list[str]]:
    """Every job succeeded with exactly one version, or failed with a message. Returns
    (succeeded, failure messages)."""
    ok, failed = 0, []
    for job in jobs:
        st = client.status(job)
        if st.state is JobState.succeeded:
            assert st.result is not None
            assert [v.job_id for v in client.history(st.result.asset_id)] == [job]
            ok += 1
        else:
            assert st.state is JobState.failed, (job, st.state, st.stage)
            assert st.error is not None and st.error.message
            failed.append(st.error.message)
    return ok, failed


def test_kill_9_a_gpu_worker_mid_batch_20_times(own_pg_url: str, tmp_path: Path) -> None:
    import redis

    broker = f"{REDIS}/12"
    redis.Redis.from_url(broker).flushdb()
    env = worker_env(
        own_pg_url,
        broker,
        tmp_path,
        # a killed worker's message comes back after 6 s; its parts' leases lapse in 2 s;
        # a job that stopped moving for 20 s is requeued by the reaper
        MESHRAG_VISIBILITY_TIMEOUT_S="6",
        MESHRAG_PART_LEASE_S="2",
        MESHRAG_STALE_AFTER_S="20",
    )
    client = Client(Settings.from_env(env))
    cluster = Cluster(env=env, logs=tmp_path / "logs")
    jobs: list[uuid.UUID] = []
    kills: list[tuple[str, int]] = []
    reaped: list[tuple[uuid.UUID, str]] = []
    rng = np.random.default_rng(0)  # which holder dies, and when in its call

    def top_up() -> None:  # eight jobs in flight: both workers busy, kills spread over jobs
        unfinished = [j for j in jobs if not client.status(j).state.finished]
        for _ in range(8 - len(unfinished)):
            jobs.append(client.submit(_request(client, tmp_path, len(jobs), 1.0)))

    try:
        cluster.start("front", "front")
        cluster.start("finalize", "finalize")
        gpus = ["gpu0", "gpu1"]
        for name in gpus:
            cluster.start(name, "gpu")
        cluster.wait_ready()
        spawned = 2
        deadline = time.monotonic() + 600
        while len(kills) < KILLS:
            assert time.monotonic() < deadline, f"only {len(kills)} kills in time"
            top_up()
            live = {cluster.procs[n].pid: n for n in gpus if cluster.procs[n].poll() is None}
            holding = [
                (live[group], held)
                for pid, held in sorted(_holders(client).items())
                if (group := _group_of(pid)) in live and held
            ]
            if not holding:
                time.sleep(0.1)
                continue
            victim, held = holding[rng.integers(len(holding))]
            time.sleep(float(rng.uniform(0.1, 0.6)))  # inside its 1 s call
            cluster.stop(victim, signal.SIGKILL)
            kills.append((victim, held))
            gpus.remove(victim)
            replacement = f"gpu{spawned}"
            spawned += 1
            cluster.start(replacement, "gpu")
            gpus.append(replacement)
            cluster.wait_ready([replacement])
            # the next kill once a batch's worth of parts has been generated since this one
            # (else every batch is killed, not a worker now and then)
            done = _done(client)
            while _done(client) < done + 4:
                assert time.monotonic() < deadline, "no progress after a kill"
                top_up()
                time.sleep(0.1)
        end = time.monotonic() + 300
        while not all(client.status(j).state.finished for j in jobs):
            assert time.monotonic() < end, [
                (str(j), client.status(j).state, client.status(j).stage)
                for j in jobs
                if not client.status(j).state.finished
            ]
            # what a periodic `meshrag reap` does in production: a worker killed between its
            # last batch and sending the chord's callback leaves a job that no message moves
            reaped.extend(client.reap())
            time.sleep(0.5)
        ok, failed = _check_outcomes(client, jobs)
        print(f"{len(kills)} kills {kills}; {len(jobs)} jobs: {ok} succeeded, {len(failed)} failed")
        print(f"reaper: {reaped}")
        for message in failed:
            print("  failed:", message)
        assert len(kills) == KILLS
        # a job fails only by giving up a part that lost its worker MESHRAG_MAX_ATTEMPTS times
        assert all("interrupted 3 times" in m for m in failed), failed
        assert ok >= len(jobs) // 2
    finally:
        cluster.stop_all()
        redis.Redis.from_url(broker).flushdb()


def test_sigterm_finishes_the_batch_in_hand_and_the_rest_waits(
    own_pg_url: str, tmp_path: Path
) -> None:
    """Warm shutdown: the worker finishes (and acks) the batch it holds and exits 0; the
    job's other batch stays queued and a new worker finishes the job, one version."""
    import redis

    broker = f"{REDIS}/12"
    redis.Redis.from_url(broker).flushdb()
    env = worker_env(own_pg_url, broker, tmp_path, MESHRAG_CROSS_JOB="0")
    client = Client(Settings.from_env(env))
    cluster = Cluster(env=env, logs=tmp_path / "logs")
    try:
        for name, queue in (("front", "front"), ("finalize", "finalize"), ("gpu0", "gpu")):
            cluster.start(name, queue)
        cluster.wait_ready()
        request = _request(client, tmp_path, 0, 3.0).model_copy(update={"batch_size": 2})
        job = client.submit(request)  # 3 parts: batches of 2 and 1
        deadline = time.monotonic() + 60
        while not _holders(client):
            assert time.monotonic() < deadline, "no batch started"
            time.sleep(0.05)
        gpu0 = cluster.procs["gpu0"]
        os.kill(gpu0.pid, signal.SIGTERM)  # as a container runtime stops its main process
        assert gpu0.wait(timeout=60) == 0
        with client.rt.db.session() as s:
            states = sorted(p.status for p in s.query(Part).filter_by(job_id=job))
        assert states.count("done") in (1, 2) and "claimed" not in states, states
        assert client.status(job).state is JobState.running
        cluster.start("gpu1", "gpu")
        cluster.wait_ready(["gpu1"])
        st = client.wait(job, timeout=120)
        assert st.state is JobState.succeeded, st.error
        assert st.result is not None and len(client.history(st.result.asset_id)) == 1
    finally:
        cluster.stop_all()
        redis.Redis.from_url(broker).flushdb()
