"""Cross-job batching and part claims, in-process on SQLite: one generator call takes
parts of several jobs, each result goes to its own job, a lost worker's parts are taken
over when its lease runs out, and a job is finalized into exactly one version."""

from __future__ import annotations

import time
import uuid
from datetime import timedelta
from pathlib import Path

import pytest

from schemas import GenerateRequest, JobState
from storage import repo
from storage.models import AssetVersion, Part, utcnow
from worker import service
from worker.client import Client
from worker.config import Settings
from worker.pipeline.samples import separated_spheres, write_ply
from worker.pipeline.types import PointCloud
from worker.service import Runtime


def three_spheres(seed: int) -> PointCloud:
    """Three separated spheres of 400 points (the convex segmenter makes 3 parts)."""
    return separated_spheres(seed, 3)


@pytest.fixture
def client(settings: Settings) -> Client:
    return Client(settings)


def planned_jobs(client: Client, tmp_path: Path, n: int, **kw: object) -> list[uuid.UUID]:
    """``n`` jobs of three parts each, planned (parts pending) but not generated."""
    jobs = []
    tmp_path.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        path = tmp_path / f"spheres{i}.ply"
        path.write_bytes(write_ply(three_spheres(i)))
        request = GenerateRequest(
            prompt=client.upload_prompt(path),
            segmenter="convex",
            segmenter_config={"concavity": 0.5},  # the three spheres, no finer
            generator="standin",
            generator_config={"seconds_per_call": 0.001},
            batch_size=8,
            seed=10 * i,
            **kw,  # type: ignore[arg-type]
        )
        job_id, _ = client._insert_job(request)
        assert service.plan(client.rt, job_id) == [0]
        jobs.append(job_id)
    return jobs


def claims(rt: Runtime, jobs: list[uuid.UUID]) -> dict[uuid.UUID, list[tuple[uuid.UUID, int]]]:
    """claim id -> the (job, index) parts its generator call held."""
    out: dict[uuid.UUID, list[tuple[uuid.UUID, int]]] = {}
    with rt.db.session() as s:
        for job in jobs:
            for p in repo.parts_of(s, job):
                assert p.claim is not None
                out.setdefault(p.claim, []).append((job, p.index))
    return out


def test_eight_jobs_of_three_parts_take_three_full_batches(client: Client, tmp_path: Path) -> None:
    rt = client.rt
    jobs = planned_jobs(client, tmp_path, 8)
    for job in jobs:  # as one GPU worker would take the 8 queued tasks, in order
        result = service.generate_batch(rt, job, 0, fill=True)
        assert result["status"] == "done" and len(result["parts"]) == 3
    calls = claims(rt, jobs)
    assert sorted(len(v) for v in calls.values()) == [8, 8, 8]
    for job in jobs:
        assert service.finalize(rt, job) is not None
        assert client.status(job).state is JobState.succeeded


def test_within_each_job_alone_the_same_jobs_take_eight_batches(
    client: Client, tmp_path: Path
) -> None:
    rt = client.rt
    jobs = planned_jobs(client, tmp_path, 8)
    for job in jobs:
        service.generate_batch(rt, job, 0, fill=False)
    assert sorted(len(v) for v in claims(rt, jobs).values()) == [3] * 8


def test_each_job_gets_its_own_meshes_whatever_the_batch(client: Client, tmp_path: Path) -> None:
    """The same job generated in a mixed batch and alone: the same part meshes."""
    rt = client.rt
    mixed = planned_jobs(client, tmp_path / "a", 3)
    for job in mixed:
        service.generate_batch(rt, job, 0, fill=True)
    assert len(claims(rt, mixed)) == 2  # 9 parts: a batch of 8, then 1
    alone = planned_jobs(client, tmp_path / "b", 3)
    for job in alone:
        service.generate_batch(rt, job, 0, fill=False)
    with rt.db.session() as s:
        for a, b in zip(mixed, alone, strict=True):
            keys_a = [(p.index, p.mesh_key, p.seed) for p in repo.parts_of(s, a)]
            keys_b = [(p.index, p.mesh_key, p.seed) for p in repo.parts_of(s, b)]
            assert keys_a == keys_b
        # the parts' meshes differ between jobs (each is its own spheres' boxes)
        assert len({p.mesh_key for j in mixed for p in repo.parts_of(s, j)}) > 3


def test_urgent_jobs_fill_a_batch_first(client: Client, tmp_path: Path) -> None:
    rt = client.rt
    bulk = planned_jobs(client, tmp_path / "bulk", 3, priority=9)
    urgent = planned_jobs(client, tmp_path / "urgent", 2, priority=0)
    service.generate_batch(rt, bulk[0], 0, fill=True)  # its own 3, then the urgent 6 fill 5
    with rt.db.session() as s:
        done = {j: sum(p.status == "done" for p in repo.parts_of(s, j)) for j in [*bulk, *urgent]}
    assert done[bulk[0]] == 3
    assert done[urgent[0]] + done[urgent[1]] == 5
    assert done[bulk[1]] == done[bulk[2]] == 0


def test_canceled_and_finished_jobs_parts_are_not_taken(client: Client, tmp_path: Path) -> None:
    rt = client.rt
    jobs = planned_jobs(client, tmp_path, 3)
    service.cancel(rt, jobs[1])
    with rt.db.session() as s:
        repo.fail_job(s, jobs[2], service.error_info(ValueError("gone"), "generate"))
    service.generate_batch(rt, jobs[0], 0, fill=True)
    with rt.db.session() as s:
        # asked to stop (still running until its worker sees it): left pending, not taken
        assert {p.status for p in repo.parts_of(s, jobs[1])} == {"pending"}
        # ended: its parts were marked not generated, and none was taken
        assert {(p.status, p.mesh_key, p.error) for p in repo.parts_of(s, jobs[2])} == {
            ("failed", None, "not generated: the job was failed")
        }


def _hold(rt: Runtime, job: uuid.UUID, age_s: float) -> uuid.UUID:
    """Claim the job's parts as a worker that then died ``age_s`` seconds ago."""
    claim = uuid.uuid4()
    with rt.db.session() as s:
        got = repo.claim_parts(
            s,
            job_id=job,
            batch=0,
            pool=None,
            limit=8,
            claim=claim,
            worker="dead:1",
            lease_cutoff=utcnow(),
            fill=False,
        )
        assert len(got) == 3
        s.query(Part).filter(Part.claim == claim).update(
            {"claimed_at": utcnow() - timedelta(seconds=age_s)}
        )
    return claim


def test_parts_of_a_lost_worker_are_taken_over_after_the_lease(
    client: Client, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("MESHRAG_PART_LEASE_S", "0.5")
    rt = Runtime(Settings.from_env())
    (job,) = planned_jobs(Client(rt.settings), tmp_path, 1)
    dead = _hold(rt, job, age_s=0.0)
    # the lease is fresh: the batch waits for the holder, and takes over once it lapses
    result = service.generate_batch(rt, job, 0, fill=False)
    assert result["status"] == "done"
    with rt.db.session() as s:
        parts = repo.parts_of(s, job)
        assert all(p.claim != dead and p.attempts == 2 for p in parts)
        # the dead worker's late results are not written over the new ones
        keys = [p.mesh_key for p in parts]
        repo.finish_claimed(s, dead, {(job, 0): {"status": "failed", "mesh_key": None}})
    with rt.db.session() as s:
        assert [p.mesh_key for p in repo.parts_of(s, job)] == keys


def test_a_part_that_keeps_losing_its_worker_is_given_up(
    client: Client, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("MESHRAG_MAX_ATTEMPTS", "2")
    rt = Runtime(Settings.from_env())
    (job,) = planned_jobs(Client(rt.settings), tmp_path, 1)
    for _ in range(2):
        _hold(rt, job, age_s=3600.0)
    result = service.generate_batch(rt, job, 0, fill=False)
    assert result["status"] == "failed"
    assert all("interrupted 2 times" in p["error"] for p in result["parts"])


def test_a_failed_call_gives_its_claim_back(
    client: Client, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    rt = client.rt
    (job,) = planned_jobs(client, tmp_path, 1)

    def broken(*_: object) -> None:
        raise ConnectionError("blob store down")

    monkeypatch.setattr(service, "_part_clouds", broken)
    with pytest.raises(ConnectionError):
        service.generate_batch(rt, job, 0, fill=False)
    with rt.db.session() as s:
        assert {p.status for p in repo.parts_of(s, job)} == {"pending"}


def test_two_finalizers_make_one_version(
    client: Client, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A second finalizer of the job (a redelivered message) finishes it while the first
    is assembling: the first then commits nothing."""
    import worker.pipeline.assemble as assemble

    rt = client.rt
    (job,) = planned_jobs(client, tmp_path, 1)
    service.generate_batch(rt, job, 0, fill=False)
    export = assemble.export_scene
    inner: list[object] = []

    def racing(*args: object, **kw: object) -> bytes:
        if not inner:
            inner.append(None)
            inner[0] = service.finalize(rt, job)
        return export(*args, **kw)  # type: ignore[arg-type]

    monkeypatch.setattr(assemble, "export_scene", racing)
    outer = service.finalize(rt, job)
    assert inner[0] is not None and outer is not None
    assert outer.version == inner[0].version == 1  # type: ignore[attr-defined]
    with rt.db.session() as s:
        assert s.query(AssetVersion).filter_by(job_id=job).count() == 1


def test_batching_settings_from_the_environment(tmp_path: Path) -> None:
    home = {"MESHRAG_HOME": str(tmp_path)}
    embedded = Settings.from_env(home)
    assert not embedded.cross_job_batching and embedded.part_lease_s == 60.0
    broker = Settings.from_env({**home, "MESHRAG_BROKER_URL": "redis://x"})
    assert broker.cross_job_batching and broker.batch_flush_s == 0.05
    off = Settings.from_env({**home, "MESHRAG_BROKER_URL": "redis://x", "MESHRAG_CROSS_JOB": "0"})
    assert not off.cross_job_batching
    for bad, name in (
        ({"MESHRAG_CROSS_JOB": "maybe"}, "MESHRAG_CROSS_JOB"),
        ({"MESHRAG_PART_LEASE_S": "0"}, "MESHRAG_PART_LEASE_S"),
        ({"MESHRAG_PART_LEASE_S": "soon"}, "MESHRAG_PART_LEASE_S"),
        ({"MESHRAG_BATCH_FLUSH_MS": "-1"}, "MESHRAG_BATCH_FLUSH_MS"),
    ):
        with pytest.raises(ValueError, match=name):
            Settings.from_env({**home, **bad})


def test_visibility_timeout_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    from worker.app import VISIBILITY_TIMEOUT_S, make_app, visibility_timeout_s

    monkeypatch.delenv("MESHRAG_VISIBILITY_TIMEOUT_S", raising=False)
    assert visibility_timeout_s() == VISIBILITY_TIMEOUT_S
    monkeypatch.setenv("MESHRAG_VISIBILITY_TIMEOUT_S", "6")
    options = make_app().conf.broker_transport_options
    assert options["visibility_timeout"] == 6.0 and options["unacked_restore_interval"] == 3.0
    monkeypatch.setenv("MESHRAG_VISIBILITY_TIMEOUT_S", "-3")
    with pytest.raises(ValueError, match="MESHRAG_VISIBILITY_TIMEOUT_S"):
        visibility_timeout_s()


def test_a_reaped_job_resumes_at_finalize_once_every_part_is_generated(
    client: Client, tmp_path: Path
) -> None:
    """A worker killed between its last batch and the chord's callback leaves every part
    done and no message: the reaper sends finalize, not a new plan (which would generate
    everything again)."""
    rt = client.rt
    (job,) = planned_jobs(client, tmp_path, 1)
    assert service.resume_with(rt, job) == "plan"  # parts pending
    service.generate_batch(rt, job, 0, fill=False)
    assert service.resume_with(rt, job) == "finalize"
    with rt.db.session() as s:
        before = repo.get_job(s, job).attempts
        repo.touch_job(s, job, count_attempt=True)
    with rt.db.session() as s:
        assert repo.get_job(s, job).attempts == before + 1
    (other,) = planned_jobs(client, tmp_path / "other", 1)
    with rt.db.session() as s:
        repo.add_parts(s, other, [])
    assert service.resume_with(rt, other) == "plan"  # no parts: planning was lost


def test_a_long_generator_call_keeps_its_lease(
    client: Client, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """While a call runs past its lease, the process's renewer keeps the claim fresh:
    another worker does not take the parts over, and the call's results are written."""
    monkeypatch.setenv("MESHRAG_PART_LEASE_S", "0.3")
    rt = Runtime(Settings.from_env())
    (job,) = planned_jobs(Client(rt.settings), tmp_path, 1)
    from worker.pipeline.generate import GENERATORS

    generator = GENERATORS.cached("standin", {"seconds_per_call": 0.001})
    real = generator.generate
    stolen: list[int] = []

    def slow(batch: list[PointCloud], seeds: list[int]) -> object:
        time.sleep(1.0)  # more than three lease lengths
        with rt.db.session() as s:  # a second worker, looking for takeable parts now
            stolen.extend(
                p.index
                for p in repo.claim_parts(
                    s,
                    job_id=job,
                    batch=0,
                    pool=None,
                    limit=8,
                    claim=uuid.uuid4(),
                    worker="other",
                    lease_cutoff=utcnow() - timedelta(seconds=0.3),
                    fill=False,
                )
            )
        return real(batch, seeds)

    monkeypatch.setattr(generator, "generate", slow)
    result = service.generate_batch(rt, job, 0, fill=False)
    assert stolen == []
    assert result["status"] == "done"
    with rt.db.session() as s:
        assert all(p.attempts == 1 and p.status == "done" for p in repo.parts_of(s, job))


def test_a_call_that_is_not_full_waits_once_for_a_job_being_planned(
    client: Client, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Job A's 3 parts do not fill a batch of 8 and job B is being segmented: the call
    waits ``batch_flush_s`` once, then takes B's parts too (one call, 6 parts). With no
    job being planned it does not wait at all."""
    monkeypatch.setenv("MESHRAG_CROSS_JOB", "1")
    rt = Runtime(Settings.from_env())
    c = Client(rt.settings)
    (a,) = planned_jobs(c, tmp_path / "a", 1)
    path = tmp_path / "b.ply"
    path.write_bytes(write_ply(three_spheres(7)))
    b_request = GenerateRequest(
        prompt=c.upload_prompt(path),
        segmenter="convex",
        segmenter_config={"concavity": 0.5},
        generator="standin",
        generator_config={"seconds_per_call": 0.001},
        batch_size=8,
        seed=70,
    )
    b, _ = c._insert_job(b_request)
    with rt.db.session() as s:
        repo.start_stage(s, b, "segment")
    waits: list[float] = []
    real_sleep = time.sleep

    def sleep(seconds: float) -> None:
        if seconds != rt.settings.batch_flush_s:  # the standin generator's own sleep
            real_sleep(seconds)
            return
        waits.append(seconds)
        if len(waits) == 1:  # B's plan finishes while A's call waits
            assert service.plan(rt, b) == [0]

    monkeypatch.setattr(service.time, "sleep", sleep)
    asked: list[object] = []
    planning = repo.planning_jobs
    monkeypatch.setattr(repo, "planning_jobs", lambda *a: asked.append(a) or planning(*a))
    result = service.generate_batch(rt, a, 0)
    assert waits == [rt.settings.batch_flush_s]
    assert len(asked) == 1  # asked once per task, at its first call that is not full
    assert result["status"] == "done"
    calls = claims(rt, [a, b])
    assert sorted(len(parts) for parts in calls.values()) == [6]
    # nothing being planned now: the next job's call does not wait
    (d,) = planned_jobs(c, tmp_path / "d", 1)
    waits.clear()
    assert service.generate_batch(rt, d, 0)["status"] == "done"
    assert waits == []


def test_a_forked_child_gets_its_own_lease_renewer() -> None:
    """Celery's prefork pool forks workers: the child's renewer starts afresh, even if
    the parent held the renewer's lock at the fork (the child would hang on it)."""
    import os

    renewer = service._renewer
    with renewer.lock:
        pid = os.fork()
        if pid == 0:  # the child: a fresh, free lock and no parent thread
            ok = renewer.lock.acquire(timeout=2) and renewer.pid is None and not renewer.held
            os._exit(0 if ok else 1)
    _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0


@pytest.mark.parametrize("whose", ["other", "own"])
def test_a_job_deleted_during_a_call_that_holds_its_parts_costs_the_others_nothing(
    client: Client, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, whose: str
) -> None:
    """A call holds parts of two jobs; one (the task's own, or the other) is canceled and
    its asset deleted before the results are written: the other job's results are
    written all the same, and the task ends (skipped, for its own job gone)."""
    rt = client.rt
    x, j = planned_jobs(client, tmp_path, 2)
    doomed, kept = (j, x) if whose == "other" else (x, j)  # the task is x's
    with rt.db.session() as s:
        doomed_asset = repo.get_job(s, doomed).asset_id
    from worker.pipeline.generate import GENERATORS

    generator = GENERATORS.cached("standin", {"seconds_per_call": 0.001})
    real = generator.generate

    def meanwhile(batch: list[PointCloud], seeds: list[int]) -> object:
        assert len(batch) == 6  # both jobs' parts in this one call
        with rt.db.session() as s:  # its own worker marks it canceled (as _stopped does)
            repo.request_cancel(s, doomed)
            repo.cancel_job(s, doomed)
        client.delete_asset(doomed_asset)
        return real(batch, seeds)

    monkeypatch.setattr(generator, "generate", meanwhile)
    result = service.generate_batch(rt, x, 0, fill=True)
    assert result["status"] == ("done" if x == kept else "skipped"), result
    assert client.status(kept).state is JobState.running
    with rt.db.session() as s:
        assert [p.status for p in repo.parts_of(s, kept)] == ["done"] * 3
        assert repo.parts_of(s, doomed) == []
    assert service.finalize(rt, kept) is not None
    assert client.status(kept).state is JobState.succeeded
