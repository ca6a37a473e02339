"""Embedded jobs whose process ended before they finished (a web server's worker
recycled, a script killed): a retry with the same key runs the job here, and ``reap``
ends the others at once, instead of leaving them queued or running for an hour."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from schemas import GenerateRequest, JobState, Orphaned
from storage import repo
from worker import processes
from worker.cli import main
from worker.client import Client
from worker.config import Settings

ROOT = Path(__file__).resolve().parents[2]

#: submits a slow job (it keeps the process's one job thread busy), then a keyed job
#: (still queued), prints their ids and ends without running either
CHILD = """
import os, sys
from schemas import GenerateRequest
from schemas.prompts import PointCloudPrompt
from worker.client import Client

c = Client()
prompt = PointCloudPrompt.model_validate_json(sys.argv[1])
slow = c.submit(GenerateRequest(prompt=prompt, segmenter="whole", generator="standin",
                                generator_config={"seconds_per_call": 60.0}))
keyed = c.submit(GenerateRequest(prompt=prompt, segmenter="whole", idempotency_key="req-42"))
print(slow, keyed, flush=True)
os._exit(0)
"""


def _orphans(client: Client, home: Path) -> tuple[GenerateRequest, str, str]:
    from worker.pipeline.samples import chair, sample_surface, write_ply

    cloud = client.upload_prompt(
        write_ply(sample_surface(chair(0), 2048, seed=0)), filename="c.ply"
    )
    out = subprocess.run(
        [sys.executable, "-c", CHILD, cloud.model_dump_json()],
        env={**os.environ, "MESHRAG_HOME": str(home), "PYTHONPATH": str(ROOT)},
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    slow, keyed = out.stdout.split()
    request = GenerateRequest(prompt=cloud, segmenter="whole", idempotency_key="req-42")
    return request, slow, keyed


def test_a_retry_runs_the_job_its_ended_process_left_and_reap_ends_the_rest(
    settings: Settings, home: Path
) -> None:
    client = Client(settings)
    request, slow, keyed = _orphans(client, home)
    with client.rt.db.session() as s:
        runners = {str(j): r for j, r in repo.unfinished_runners(s, processes.this_host())}
    assert set(runners) == {slow, keyed}
    assert all(processes.runner_alive(r) is False for r in runners.values())

    job = client.submit(request)  # the web backend's retry after its worker was recycled
    assert str(job) == keyed
    st = client.wait(job, timeout=120)
    assert st.state is JobState.succeeded, st.error

    reaped = client.reap()  # at once, not after MESHRAG_STALE_AFTER_S
    assert [(str(j), a) for j, a in reaped] == [(slow, "failed")]
    st = client.status(slow)
    assert st.state is JobState.failed and st.error is not None
    assert f"its process ({runners[slow]}) ended before the job finished" in st.error.message
    assert client.reap() == []
    assert client.submit(request) == job  # finished: the same job, not run again


def test_waiting_on_a_job_whose_process_ended_says_so_at_once(
    settings: Settings, home: Path
) -> None:
    """wait (and status --wait, and events) waited the whole timeout for it: nothing
    would ever run it. Now they raise Orphaned at once and leave the job as it is, so a
    retry with its idempotency key still runs it here."""
    client = Client(settings)
    request, slow, keyed = _orphans(client, home)
    unfinished = (JobState.queued, JobState.running)
    retry = {
        slow: "it has no idempotency key, so a new submit makes a new job; reap ends this one",
        keyed: r"submit the same request with its idempotency key \('req-42'\) to run it",
    }
    for job in (slow, keyed):
        t0 = time.monotonic()
        with pytest.raises(
            Orphaned, match=f"job {job} will not finish: its process .*{retry[job]}"
        ):
            client.wait(job, timeout=60)
        with pytest.raises(Orphaned):
            list(client.events(job, timeout=60))
        assert time.monotonic() - t0 < 10
        assert client.status(job).state in unfinished  # left as it was
    assert main(["status", slow, "--wait", "--timeout", "60"]) == 2
    assert client.wait(client.submit(request), timeout=120).state is JobState.succeeded
    assert [(str(j), a) for j, a in client.reap()] == [(slow, "failed")]


def test_reap_leaves_a_slow_embedded_job_to_its_live_process(
    settings: Settings, chair_ply: Path
) -> None:
    """It failed a job that its process (on this host, alive) was still running."""
    from worker import service

    client = Client(settings)
    prompt = client.upload_prompt(chair_ply)
    job, _ = client._insert_job(GenerateRequest(prompt=prompt, segmenter="whole"))
    assert service.plan(client.rt, job) == [0]  # running, in this (live) process
    # never dispatched (interrupted between insert and dispatch): no thread has it
    stuck, _ = client._insert_job(GenerateRequest(prompt=prompt, segmenter="whole", seed=1))
    time.sleep(0.05)
    assert sorted(client.reap(0.01)) == sorted([(job, "running"), (stuck, "failed")])
    assert client.status(job).state is JobState.running
    client.cancel(job)  # asked to stop, it is canceled by the next reap
    time.sleep(0.05)
    assert client.reap(0.01) == [(job, "canceled")]


def test_runners_are_told_apart_by_host_pid_namespace_and_start_time() -> None:
    me = processes.this_runner()
    host, pid, namespace, start = me.split(":")
    assert (host, int(pid)) == (processes.this_host(), os.getpid())
    assert processes.runner_alive(me) is True
    assert processes.runner_alive(f"elsewhere:{pid}:{namespace}:{start}") is None
    if start:  # /proc: a pid that another process had before (a reboot, a wrap) is not it
        assert processes.runner_alive(f"{host}:{pid}:{namespace}:{int(start) + 1}") is False
        assert processes.runner_alive(f"{host}:{pid}:other-ns:{start}") is None
    ended = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                           capture_output=True, text=True, check=True)  # fmt: skip
    gone = int(ended.stdout)
    assert processes.runner_alive(f"{host}:{gone}:{namespace}:") is False


@pytest.mark.parametrize("runner", ["", "garbage", "host:notapid::"])
def test_a_runner_this_process_cannot_read_is_not_called_dead(runner: str) -> None:
    assert processes.runner_alive(runner) is None


def test_a_process_proc_hides_is_not_called_dead(monkeypatch: pytest.MonkeyPatch) -> None:
    """With /proc mounted ``hidepid`` another user's process has no readable stat: the
    kernel still knows it, so "cannot tell" (None), not dead (a reap by another user
    would have failed a job that still runs); a pid the kernel does not know is dead."""
    host, pid, namespace, start = processes.this_runner().split(":")
    if not start:
        pytest.skip("no /proc here")
    monkeypatch.setattr(processes, "_stat", lambda pid: None)
    assert processes.runner_alive(f"{host}:{pid}:{namespace}:{start}") is None
    ended = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"],
        capture_output=True,
        text=True,
        check=True,
    )
    assert processes.runner_alive(f"{host}:{int(ended.stdout)}:{namespace}:{start}") is False


def test_a_forked_child_runs_the_jobs_it_submits(settings: Settings) -> None:
    """gunicorn --preload, or multiprocessing's fork, after the parent ran a job: the
    child inherited a thread pool whose thread it does not have, and its jobs stayed
    queued for an hour."""
    import multiprocessing

    from worker.pipeline.samples import chair, sample_surface, write_ply

    client = Client(settings)
    cloud = client.upload_prompt(
        write_ply(sample_surface(chair(0), 2048, seed=0)), filename="c.ply"
    )
    first = client.wait(client.submit(GenerateRequest(prompt=cloud, segmenter="whole")), 120)
    assert first.state is JobState.succeeded

    def child(queue: Any) -> None:
        job = client.submit(GenerateRequest(prompt=cloud, segmenter="whole", seed=1))
        queue.put(client.wait(job, timeout=60).state.value)

    ctx = multiprocessing.get_context("fork")
    queue = ctx.Queue()
    proc = ctx.Process(target=child, args=(queue,))
    proc.start()
    proc.join(90)
    assert proc.exitcode == 0 and queue.get(timeout=5) == "succeeded"
