"""Deleting an asset: its versions, jobs and parts go in one transaction, its blobs at the
next gc (what another asset shares stays); refused while a job of it may still run."""

from __future__ import annotations

import json
import uuid
from pathlib import Path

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
        "asset_id": str(v1.asset_id), "name": "boxes", "versions": 1, "jobs": 0
    }  # fmt: skip
    assert main(["delete", str(v1.asset_id)]) == 2
    assert f"asset {v1.asset_id} does not exist" in capsys.readouterr().err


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
