"""Blob garbage collection: what no version and no job that may still run refers to,
older than the grace period, is deleted; everything a version needs stays (it exports,
diffs and edits afterwards)."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import pytest

from schemas import EditRequest, GenerateRequest, JobState, NotFound, PartOps
from storage.blobs import LocalBlobStore
from storage.gc import keys_in
from worker.cli import main
from worker.client import Client
from worker.config import Settings

DAY = 86400.0


def _age(store: LocalBlobStore, seconds: float) -> None:
    """Make every blob in the store look last written ``seconds`` ago."""
    then = time.time() - seconds
    for key, _ in list(store.stored()):
        os.utime(store.path_for(key), (then, then))


def _version_keys(client: Client, asset: object, number: int) -> set[str]:
    """What a version needs: its GLB, its manifest and every key the manifest names."""
    info = next(v for v in client.history(asset) if v.number == number)  # type: ignore[arg-type]
    manifest = client.rt.blobs.get(info.manifest.key)
    return {info.mesh.key, info.manifest.key, *keys_in(json.loads(manifest))}


@pytest.fixture
def client(settings: Settings) -> Client:
    return Client(settings)


def test_garbage_goes_and_what_versions_and_waiting_jobs_need_stays(
    client: Client, chair_ply: Path, tmp_path: Path
) -> None:
    store = client.rt.blobs
    assert isinstance(store, LocalBlobStore)
    prompt = client.upload_prompt(chair_ply)
    st = client.wait(client.submit(GenerateRequest(prompt=prompt, asset_name="chair")), 120)
    assert st.state is JobState.succeeded and st.result is not None, st.error
    asset = st.result.asset_id
    # garbage: an upload never submitted, and bytes nothing names
    unsent = client.upload_prompt(chair_ply.read_bytes() + b"\n", filename="unsent.ply")
    junk = store.put(b"left by a canceled job")
    # a job that may still run: queued (its worker not there yet), its own prompt
    waiting_prompt = client.upload_prompt(chair_ply.read_bytes() + b"\n\n", filename="w.ply")
    waiting, _ = client._insert_job(GenerateRequest(prompt=waiting_prompt, seed=3))
    needed = _version_keys(client, asset, 1)
    _age(store, 2 * DAY)
    fresh = store.put(b"written a moment ago (an upload before its submit)")

    dry = client.collect_garbage(DAY, dry_run=True)
    assert dry.dry_run and unsent.blob.key in dry.deleted and store.exists(unsent.blob.key)
    found = client.collect_garbage(DAY)
    assert set(found.deleted) == set(dry.deleted)
    assert {unsent.blob.key, junk.key} <= set(found.deleted)
    gone = set(found.deleted)
    assert not gone & needed, "a blob a version needs was deleted"
    assert waiting_prompt.blob.key not in gone and prompt.blob.key not in gone
    assert store.exists(fresh.key) and found.young == 1
    assert found.scanned == found.live + found.young + len(found.deleted)
    assert not any(store.exists(k) for k in gone)

    # the version is whole: it exports, and an edit of it runs
    out = client.export(asset, tmp_path / "v1.glb")
    assert out.stat().st_size > 0
    first = client.manifest(asset, 1).parts[0].part_id
    edit = client.wait(
        client.submit(EditRequest(asset_id=asset, guidance=PartOps(remove=[first]))), 120
    )
    assert edit.state is JobState.succeeded, edit.error
    assert client.status(waiting).state is JobState.queued
    assert client.collect_garbage(DAY).deleted == []  # nothing old is garbage now


def test_a_blob_written_again_after_the_listing_is_kept(
    client: Client, chair_ply: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """An upload of bytes that were garbage, between the listing and the delete: the
    blob's time is read again before it is deleted, and it is kept."""
    store = client.rt.blobs
    assert isinstance(store, LocalBlobStore)
    old = store.put(b"garbage, then uploaded again")
    listed = list(store.stored())
    _age(store, 2 * DAY)
    monkeypatch.setattr(
        store, "stored", lambda: iter([(k, time.time() - 2 * DAY) for k, _ in listed])
    )
    store.put(b"garbage, then uploaded again")  # rewritten now: its time is now
    found = client.collect_garbage(DAY)
    assert found.deleted == [] and store.exists(old.key)


def test_a_version_whose_manifest_is_missing_stops_the_collection(
    client: Client, chair_ply: Path
) -> None:
    store = client.rt.blobs
    assert isinstance(store, LocalBlobStore)
    st = client.wait(client.submit(GenerateRequest(prompt=client.upload_prompt(chair_ply))), 120)
    assert st.state is JobState.succeeded and st.result is not None
    junk = store.put(b"junk")
    _age(store, 2 * DAY)
    store.delete(st.result.manifest.key)
    with pytest.raises(NotFound, match=f"version 1 of asset .*{st.result.manifest.key} is miss"):
        client.collect_garbage(DAY)
    assert store.exists(junk.key)  # nothing deleted: what the version named is unknown


def test_cli_gc(home: Path, capsys: pytest.CaptureFixture[str]) -> None:
    client = Client(Settings.from_env())
    store = client.rt.blobs
    assert isinstance(store, LocalBlobStore)
    store.put(b"junk")
    _age(store, 2 * DAY)
    assert main(["gc", "--dry-run", "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == {
        "scanned": 1, "live": 0, "young": 0, "deleted": 1, "dry_run": True
    }  # fmt: skip
    assert main(["gc"]) == 0
    assert capsys.readouterr().out.startswith("deleted 1 of 1 blobs")
    assert list(store.stored()) == []
    with pytest.raises(SystemExit) as usage:
        main(["gc", "--older-than", "0.5"])
    assert usage.value.code == 2
    assert "out of range (at least 1.0)" in capsys.readouterr().err


def test_a_job_that_finishes_while_the_versions_are_read_keeps_its_blobs(
    client: Client, chair_ply: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The queued job's old prompt is live while the job may run, and once it finishes,
    through the version it made: the collection reads the jobs before the versions, so a
    job finishing in between is seen in one or the other (the other order missed both)."""
    from storage import repo

    store = client.rt.blobs
    assert isinstance(store, LocalBlobStore)
    st = client.wait(client.submit(GenerateRequest(prompt=client.upload_prompt(chair_ply))), 120)
    assert st.state is JobState.succeeded and st.result is not None
    asset = st.result.asset_id
    old_prompt = client.upload_prompt(chair_ply.read_bytes() + b"\n", filename="old.ply")
    job, _ = client._insert_job(GenerateRequest(prompt=old_prompt, asset_id=asset, seed=9))
    _age(store, 2 * DAY)
    read = store.get
    finished: list[int] = []

    def get_and_finish_the_job(key: object) -> bytes:
        if not finished:  # the job commits its version while the manifests are read
            glb = store.put(b"the job's GLB")
            manifest = store.put(json.dumps({"prompt": old_prompt.blob.model_dump()}).encode())
            with client.rt.db.session() as s:
                v = repo.commit_version(
                    s, asset_id=asset, job_id=job, write_blobs=lambda n, p: (glb, manifest),
                    stats={}, message=None,
                )  # fmt: skip
                finished.append(v.number)
                repo.finish_job(s, job, {})
        return read(key)  # type: ignore[arg-type]

    monkeypatch.setattr(store, "get", get_and_finish_the_job)
    client.collect_garbage(DAY)
    assert finished == [2] and client.status(job).state is JobState.succeeded
    assert store.exists(old_prompt.blob.key)


def test_the_row_of_a_blob_a_version_took_meanwhile_is_kept(
    client: Client, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A version committed between a blob's delete and the rows' delete names the blob:
    its row stays (deleting it raised a raw IntegrityError, after the files were gone)."""
    from storage import repo

    store = client.rt.blobs
    assert isinstance(store, LocalBlobStore)
    glb, manifest = store.put(b"a GLB"), store.put(b'{"parts": []}')
    with client.rt.db.session() as s:
        asset = repo.create_asset(s, "a").id
        repo.record_blobs(s, [glb, manifest])
    _age(store, 2 * DAY)
    delete = store.delete

    def delete_then_commit(key: str) -> None:
        delete(key)
        if key == glb.key:  # the version is committed now, naming the GLB just deleted
            with client.rt.db.session() as s:
                repo.commit_version(
                    s, asset_id=asset, job_id=None, write_blobs=lambda n, p: (glb, manifest),
                    stats={}, message=None,
                )  # fmt: skip

    monkeypatch.setattr(store, "delete", delete_then_commit)
    found = client.collect_garbage(DAY)
    assert glb.key in found.deleted
    with client.rt.db.session() as s:
        assert repo.blob_ref(s, glb.key).key == glb.key  # the row the version needs


def test_the_client_refuses_a_grace_under_an_hour(client: Client) -> None:
    from schemas.errors import InvalidRequest

    with pytest.raises(InvalidRequest, match="at least 3600"):
        client.collect_garbage(0)
