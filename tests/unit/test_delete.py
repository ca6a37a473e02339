"""Deleting an asset: its versions, jobs and parts go in one transaction, its blobs at the
next gc (what another asset shares stays); refused while a job of it may still run."""

from __future__ import annotations

import json
import uuid
from pathlib import Path
from typing import Any

import pytest
import trimesh
from sqlalchemy import func, select

from schemas import (
    AssetDeleted,
    Conflict,
    EditRequest,
    GenerateRequest,
    InvalidRequest,
    JobState,
    NotFound,
    PartOps,
    VersionInfo,
)
from storage.blobs import LocalBlobStore
from storage.models import Asset, AssetVersion, Job, Part
from tests.unit.scenes import two_boxes_obj
from tests.unit.test_gc import DAY, _age, _version_keys
from worker.cli import main
from worker.client import Client
from worker.config import Settings


@pytest.fixture
def client(settings: Settings) -> Client:
    return Client(settings)


def _rows(client: Client, model: type, **where: object) -> int:
    with client.rt.db.session() as s:
        q = select(func.count()).select_from(model)
        for k, v in where.items():
            q = q.where(getattr(model, k) == v)
        return int(s.scalar(q) or 0)


def _needed(client: Client, asset: uuid.UUID) -> set[str]:
    """Every key the asset's versions need (test_gc's _version_keys of each)."""
    return set().union(*(_version_keys(client, asset, v.number) for v in client.history(asset)))


def test_an_asset_goes_with_its_versions_jobs_and_parts_and_gc_takes_only_its_own_blobs(
    client: Client, chair_ply: Path, tmp_path: Path
) -> None:
    prompt = client.upload_prompt(chair_ply)
    first = client.wait(client.submit(GenerateRequest(prompt=prompt, asset_name="doomed")), 120)
    assert first.state is JobState.succeeded and first.result is not None, first.error
    doomed = first.result.asset_id
    part = client.manifest(doomed, 1).parts[0].part_id
    edit = client.wait(
        client.submit(EditRequest(asset_id=doomed, guidance=PartOps(remove=[part]))), 120
    )
    assert edit.state is JobState.succeeded, edit.error  # version 2, its job based on 1
    client.revert(doomed, 1)  # version 3: no job
    # another asset from the same prompt, seed 1: the prompt blob is shared
    other = client.wait(client.submit(GenerateRequest(prompt=prompt, seed=1)), 120)
    assert other.state is JobState.succeeded and other.result is not None, other.error
    kept = other.result.asset_id
    doomed_keys, kept_keys = _needed(client, doomed), _needed(client, kept)
    assert prompt.blob.key in doomed_keys & kept_keys

    gone = client.delete_asset(str(doomed))
    assert gone == AssetDeleted(asset_id=doomed, name="doomed", versions=3, jobs=2)
    with pytest.raises(NotFound, match=f"asset {doomed} does not exist"):
        client.history(doomed)
    for job in (first.job_id, edit.job_id):
        with pytest.raises(NotFound):
            client.status(job)
    assert [a.asset_id for a in client.assets()] == [kept]
    with pytest.raises(NotFound):
        client.jobs(asset_id=doomed)
    assert _rows(client, Asset) == 1 and _rows(client, AssetVersion, asset_id=doomed) == 0
    assert _rows(client, Job, asset_id=doomed) == 0
    for job in (first.job_id, edit.job_id):
        assert _rows(client, Part, job_id=job) == 0
    assert _rows(client, Part, job_id=other.job_id) > 0  # the other asset's parts stay

    store = client.rt.blobs
    assert isinstance(store, LocalBlobStore)
    _age(store, 2 * DAY)
    deleted = set(client.collect_garbage(DAY).deleted)
    # all the deleted asset alone held goes (with what no version needed: unpruned parts)
    assert doomed_keys - kept_keys <= deleted
    assert {first.result.mesh.key, first.result.manifest.key} <= deleted
    assert not deleted & kept_keys
    assert all(store.exists(k) for k in kept_keys)
    out = client.export(kept, tmp_path / "kept.glb")
    assert len(trimesh.load(out, force="scene").geometry) == other.result.parts


def test_an_asset_with_a_job_that_may_still_run_is_not_deleted(client: Client) -> None:
    v1 = client.import_mesh(two_boxes_obj(), filename="boxes.obj")
    part = client.manifest(v1.asset_id, 1).parts[0].part_id
    # an edit submitted, its worker not there yet: queued
    job, _ = client._insert_job(
        EditRequest(asset_id=v1.asset_id, guidance=PartOps(remove=[part])), v1.version_id
    )
    with pytest.raises(Conflict, match=f"1 unfinished job.*{job}.*cancel them.*meshrag reap"):
        client.delete_asset(v1.asset_id)
    assert len(client.history(v1.asset_id)) == 1 and client.status(job).state is JobState.queued
    assert client.cancel(job).state is JobState.canceled
    assert client.delete_asset(v1.asset_id).jobs == 1
    assert _rows(client, Job) == 0 and _rows(client, AssetVersion) == 0


def test_delete_with_cancel_cancels_a_queued_job_at_once(client: Client) -> None:
    v1 = client.import_mesh(two_boxes_obj(), filename="boxes.obj")
    part = client.manifest(v1.asset_id, 1).parts[0].part_id
    jobs = [
        client._insert_job(
            EditRequest(asset_id=v1.asset_id, guidance=PartOps(remove=[part])), v1.version_id
        )[0]
        for _ in range(2)
    ]
    gone = client.delete_asset(v1.asset_id, cancel=True, timeout=0)
    assert sorted(gone.canceled) == sorted(jobs) and gone.jobs == 2 and gone.versions == 1
    assert _rows(client, Job) == 0 and _rows(client, Asset) == 0


def test_unknown_and_malformed_asset_ids(client: Client) -> None:
    missing = uuid.uuid4()
    with pytest.raises(NotFound, match=f"asset {missing} does not exist"):
        client.delete_asset(missing)
    with pytest.raises(InvalidRequest, match="asset"):
        client.delete_asset("not-an-id")


def test_a_job_onto_a_deleted_asset_is_not_found_and_leaves_nothing(
    client: Client, chair_ply: Path
) -> None:
    prompt = client.upload_prompt(chair_ply)
    asset = client.import_mesh(two_boxes_obj(), filename="boxes.obj").asset_id
    client.delete_asset(asset)
    with pytest.raises(NotFound, match=f"asset {asset} does not exist"):
        client.submit(GenerateRequest(prompt=prompt, asset_id=asset))
    # deleted after the checks, before the insert: the insert's reference to it fails
    for key in (None, "retry-1"):
        request = GenerateRequest(prompt=prompt, asset_id=asset, idempotency_key=key)
        with pytest.raises(NotFound, match="deleted meanwhile"):
            client.submit(request, validate=False)
    assert _rows(client, Job) == 0 and _rows(client, Asset) == 0


def test_cli_delete(home: Path, capsys: pytest.CaptureFixture[str]) -> None:
    client = Client(Settings.from_env())
    v1 = client.import_mesh(two_boxes_obj(), filename="boxes.obj")
    assert main(["delete", str(v1.asset_id), "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == {
        "asset_id": str(v1.asset_id), "name": "boxes", "versions": 1, "jobs": 0, "canceled": []
    }  # fmt: skip
    assert main(["delete", str(v1.asset_id)]) == 2
    assert f"asset {v1.asset_id} does not exist" in capsys.readouterr().err


def test_cli_delete_cancel(home: Path, capsys: pytest.CaptureFixture[str]) -> None:
    client = Client(Settings.from_env())
    v1 = client.import_mesh(two_boxes_obj(), filename="boxes.obj")
    part = client.manifest(v1.asset_id, 1).parts[0].part_id
    job, _ = client._insert_job(
        EditRequest(asset_id=v1.asset_id, guidance=PartOps(remove=[part])), v1.version_id
    )
    assert main(["delete", str(v1.asset_id)]) == 2
    assert "unfinished job" in capsys.readouterr().err
    assert main(["delete", str(v1.asset_id), "--cancel", "--timeout", "5"]) == 0
    out = capsys.readouterr().out
    assert f"deleted asset {v1.asset_id} (boxes): 1 version(s), 1 job(s), 1 of them" in out
    assert _rows(client, Asset) == 0 and _rows(client, Job, id=job) == 0
    assert main(["delete", str(uuid.uuid4()), "--cancel", "--timeout", "-1"]) == 2
    assert "timeout must be" in capsys.readouterr().err
    assert main(["delete", str(uuid.uuid4()), "--timeout", "5"]) == 2
    assert "--timeout is how long --cancel waits" in capsys.readouterr().err


def _generating(client: Client, job: uuid.UUID, timeout: float = 60.0) -> None:
    """Wait until the job has generated a part (its next generator call is running)."""
    import time

    deadline = time.monotonic() + timeout
    while (st := client.status(job)).stage != "generate" or st.progress == 0:
        assert not st.state.finished, st
        assert time.monotonic() < deadline, f"job {job} generated nothing: {st}"
        time.sleep(0.01)


def test_delete_with_cancel_stops_a_running_job_and_then_deletes(
    client: Client, chair_ply: Path
) -> None:
    """A job generating (one part per call, 0.3 s a call) when the delete comes: canceled,
    stopped at its next batch, then deleted with the asset; its run ends quietly."""
    prompt = client.upload_prompt(chair_ply)
    request = GenerateRequest(
        prompt=prompt,
        asset_name="busy",
        generator="standin",
        generator_config={"seconds_per_call": 0.3},
        batch_size=1,
    )
    job = client.submit(request)
    _generating(client, job)
    with pytest.raises(Conflict, match="unfinished job"):
        client.delete_asset(client.status(job).asset_id)  # type: ignore[arg-type]
    asset = client.status(job).asset_id
    assert asset is not None
    gone = client.delete_asset(asset, cancel=True, timeout=60)
    assert gone.canceled == [job] and gone.jobs == 1 and gone.versions == 0, gone
    with pytest.raises(NotFound):
        client.status(job)
    assert _rows(client, Asset) == 0 and _rows(client, Part) == 0


def test_delete_with_cancel_of_a_job_whose_worker_is_gone_deletes_nothing(
    client: Client, chair_ply: Path
) -> None:
    """Planned, then its worker vanished: the cancel is noted, nobody stops the job, so the
    delete ends at its timeout with a Conflict naming the job and `meshrag reap`, and
    nothing is deleted; once the job stops, the delete goes through."""
    from worker import service

    prompt = client.upload_prompt(chair_ply)
    job, _ = client._insert_job(GenerateRequest(prompt=prompt, segmenter="whole"))
    assert service.plan(client.rt, job) == [0]
    asset = client.status(job).asset_id
    assert asset is not None
    with pytest.raises(
        Conflict,
        match=f"job {job} of asset {asset} is still running 0.[3-9] s after it was asked to "
        "stop: nothing deleted. .*`meshrag reap`",
    ):
        client.delete_asset(asset, cancel=True, timeout=0.3)
    st = client.status(job)
    assert st.state is JobState.running and client.asset(asset).asset_id == asset
    assert _rows(client, Part, job_id=job) == 1
    # the worker comes back and honours the cancel at its batch
    assert service.generate_batch(client.rt, job, 0)["status"] == "canceled"
    assert client.delete_asset(asset, cancel=True, timeout=0).canceled == []
    assert _rows(client, Job) == 0


def test_the_tasks_of_a_job_deleted_before_they_ran_do_nothing(client: Client) -> None:
    """Queued, canceled at once and deleted with its asset before a worker took its plan:
    the plan, a batch and the finalize that still arrive find it gone and stop."""
    from worker import service

    v1 = client.import_mesh(two_boxes_obj(), filename="boxes.obj")
    part = client.manifest(v1.asset_id, 1).parts[0].part_id
    job, _ = client._insert_job(
        EditRequest(asset_id=v1.asset_id, guidance=PartOps(remove=[part])), v1.version_id
    )
    assert client.delete_asset(v1.asset_id, cancel=True).canceled == [job]
    assert service.plan(client.rt, job) is None
    assert service.generate_batch(client.rt, job, 0)["status"] == "skipped"
    assert service.finalize(client.rt, job) is None
    assert _rows(client, Job) == 0 and _rows(client, Asset) == 0


def test_delete_with_cancel_gives_up_at_its_deadline(
    client: Client, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Jobs submitted as fast as they are canceled: the delete ends, as a Conflict."""
    import time

    from storage import repo

    asset = client.import_mesh(two_boxes_obj(), filename="boxes.obj").asset_id
    tries: list[float] = []

    def busy(*_: object) -> None:
        tries.append(time.monotonic())
        raise Conflict(f"asset {asset} has 1 unfinished job(s)")

    monkeypatch.setattr(repo, "delete_asset", busy)
    with pytest.raises(Conflict, match=f"jobs of asset {asset} were still being submitted"):
        client.delete_asset(asset, cancel=True, timeout=0.2)
    assert len(tries) >= 2 and tries[-1] - tries[0] < 5


def _queued_edit(client: Client, v1: VersionInfo) -> uuid.UUID:
    """An edit of ``v1`` inserted, not dispatched: queued."""
    part = client.manifest(v1.asset_id, 1).parts[0].part_id
    request = EditRequest(asset_id=v1.asset_id, guidance=PartOps(remove=[part]))
    return client._insert_job(request, v1.version_id)[0]


def test_delete_with_cancel_also_stops_a_job_submitted_while_it_waits(
    client: Client, monkeypatch: pytest.MonkeyPatch
) -> None:
    v1 = client.import_mesh(two_boxes_obj(), filename="boxes.obj")
    first = _queued_edit(client, v1)
    late: list[uuid.UUID] = []
    wait = client.wait

    def wait_then_submit(job: uuid.UUID, timeout: float = 600.0) -> object:
        if not late:  # another request submits an edit while the delete waits
            late.append(_queued_edit(client, v1))
        return wait(job, timeout=timeout)

    monkeypatch.setattr(client, "wait", wait_then_submit)
    gone = client.delete_asset(v1.asset_id, cancel=True, timeout=10)
    assert gone.canceled == [first, *late] and gone.jobs == 2, gone
    assert _rows(client, Job) == 0


def test_delete_with_cancel_lists_only_the_jobs_that_ended_canceled(
    client: Client, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A job that ended on its own (here: failed) just before the cancel reached it is
    deleted with the asset but not reported as canceled."""
    from schemas import ErrorCode, ErrorInfo
    from storage import repo

    v1 = client.import_mesh(two_boxes_obj(), filename="boxes.obj")
    failed, stopped = _queued_edit(client, v1), _queued_edit(client, v1)
    request_cancel = repo.request_cancel

    def failed_first(s: Any, job: uuid.UUID) -> str:
        if job == failed:
            repo.fail_job(s, job, ErrorInfo(code=ErrorCode.internal, message="it broke"))
        return request_cancel(s, job)

    monkeypatch.setattr(repo, "request_cancel", failed_first)
    gone = client.delete_asset(v1.asset_id, cancel=True, timeout=10)
    assert gone.canceled == [stopped] and gone.jobs == 2, gone


def test_delete_with_cancel_ends_an_embedded_job_whose_process_ended(
    client: Client, chair_ply: Path
) -> None:
    """Running in a process on this host that has exited (an orphan): nothing would stop
    it, so the delete cancels it at once instead of waiting for its timeout."""
    import os
    import subprocess
    import sys
    import time

    from sqlalchemy import update

    from worker import processes, service

    prompt = client.upload_prompt(chair_ply)
    job, _ = client._insert_job(GenerateRequest(prompt=prompt, segmenter="whole"))
    assert service.plan(client.rt, job) == [0]
    ended = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"],
        capture_output=True,
        text=True,
        check=True,
    )
    _, _, namespace, _ = processes.this_runner().split(":")
    runner = f"{processes.this_host()}:{int(ended.stdout)}:{namespace}:"
    assert processes.runner_alive(runner) is False and int(ended.stdout) != os.getpid()
    with client.rt.db.session() as s:
        s.execute(update(Job).where(Job.id == job).values(runner=runner))
    asset = client.status(job).asset_id
    assert asset is not None
    t0 = time.monotonic()
    gone = client.delete_asset(asset, cancel=True, timeout=30)
    assert gone.canceled == [job] and time.monotonic() - t0 < 10


@pytest.mark.parametrize("timeout", [-1.0, float("nan"), float("inf")])
def test_delete_timeout_must_be_seconds(client: Client, timeout: float) -> None:
    asset = client.import_mesh(two_boxes_obj(), filename="boxes.obj").asset_id
    with pytest.raises(InvalidRequest, match="timeout must be a number of seconds"):
        client.delete_asset(asset, cancel=True, timeout=timeout)
    assert client.asset(asset).head == 1


@pytest.mark.parametrize("read", ["manifest", "export", "edit", "asset", "history"])
def test_reads_that_race_a_delete_see_the_asset_whole_or_not_found(
    client: Client, tmp_path: Path, read: str
) -> None:
    """The delete commits right after the read's first statement: the read answers as
    before the delete (one statement saw it all) or NotFound for the asset; never an
    AssertionError, an empty history or an asset without its head."""
    import threading

    from sqlalchemy import event

    asset = client.import_mesh(two_boxes_obj(), filename="boxes.obj").asset_id
    part = client.manifest(asset, 1).parts[0].part_id
    calls = {
        "manifest": lambda: client.manifest(asset),
        "export": lambda: client.export(asset, tmp_path / "x.glb"),
        "edit": lambda: client.submit(EditRequest(asset_id=asset, guidance=PartOps(remove=[part]))),
        "asset": lambda: client.asset(asset),
        "history": lambda: client.history(asset),
    }
    deleted: list[object] = []

    def after_first(*_: object) -> None:
        if not deleted:  # from another thread: its own connection, as another request
            deleted.append("started")
            worker = threading.Thread(target=lambda: deleted.append(client.delete_asset(asset)))
            worker.start()
            worker.join()

    engine = client.rt.db.engine
    event.listen(engine, "after_cursor_execute", after_first)
    try:
        try:
            out = calls[read]()
        except NotFound as exc:
            assert f"asset {asset} does not exist" in str(exc)
        else:  # answered from what it read before the delete: the whole asset
            if read == "asset":
                assert out.head == 1, out  # type: ignore[union-attr]
            if read == "history":
                assert [v.number for v in out] == [1]  # type: ignore[union-attr]
            assert read != "edit", "an edit was submitted onto an asset deleted meanwhile"
    finally:
        event.remove(engine, "after_cursor_execute", after_first)
    assert len(deleted) == 2 and isinstance(deleted[1], AssetDeleted), deleted


def test_a_generate_whose_asset_is_deleted_meanwhile_says_canceled(
    home: Path, chair_ply: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """`meshrag generate` following its job while another client deletes the asset with
    --cancel: it exits 1 with one line saying the job was canceled (no error to repeat)."""
    import threading

    client = Client(Settings.from_env())
    gone: list[AssetDeleted] = []
    done = threading.Event()

    def delete_when_generating() -> None:
        while not done.is_set():
            jobs = client.jobs()
            if jobs and jobs[0].progress > 0 and jobs[0].asset_id is not None:
                gone.append(client.delete_asset(jobs[0].asset_id, cancel=True, timeout=60))
                return
            done.wait(0.01)

    other = threading.Thread(target=delete_when_generating)
    other.start()
    argv = ["generate", str(chair_ply), "--generator", "standin", "--batch-size", "1"]
    try:
        code = main([*argv, "--quiet"])
    finally:
        done.set()
        other.join()
    assert code == 1 and len(gone) == 1 and len(gone[0].canceled) == 1, gone
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err == f"meshrag: job {gone[0].canceled[0]} canceled", err
