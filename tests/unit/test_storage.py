"""Schema migrations, version numbering and head compare-and-swap, on SQLite."""

from __future__ import annotations

import uuid
from pathlib import Path

import pytest
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext

from schemas import BlobRef, Conflict, ErrorCode, ErrorInfo, JobState
from storage import repo
from storage.db import Database
from storage.models import Base


def _ref(n: int) -> BlobRef:
    return BlobRef(key=f"{n:064x}", size=n)


@pytest.fixture
def db(tmp_path: Path) -> Database:
    d = Database(f"sqlite:///{tmp_path / 'x.db'}")
    d.migrate()
    return d


def test_migrations_match_models_and_are_idempotent(db: Database) -> None:
    db.migrate()
    with db.engine.connect() as conn:
        assert compare_metadata(MigrationContext.configure(conn), Base.metadata) == []


def _commit(db: Database, asset_id: uuid.UUID, n: int, expected: object = "any"):  # type: ignore[no-untyped-def]
    with db.session() as s:
        return repo.commit_version(
            s,
            asset_id=asset_id,
            job_id=None,
            write_blobs=lambda number, parent: (_ref(2 * n), _ref(2 * n + 1)),
            stats={"parts": n},
            message=None,
            expected_head=expected,  # type: ignore[arg-type]
        )


def test_versions_are_numbered_and_parented(db: Database) -> None:
    with db.session() as s:
        asset_id = repo.create_asset(s, "a").id
    v1 = _commit(db, asset_id, 1)
    v2 = _commit(db, asset_id, 2)
    v3 = _commit(db, asset_id, 3, expected=v2.id)
    assert (v1.number, v2.number, v3.number) == (1, 2, 3)
    assert (v1.parent_id, v2.parent_id, v3.parent_id) == (None, v1.id, v2.id)
    with db.session() as s:
        assert repo.get_version(s, asset_id, None).id == v3.id
        assert [v.number for v in repo.versions(s, asset_id)] == [1, 2, 3]


def test_stale_base_is_a_conflict_and_writes_nothing(db: Database) -> None:
    with db.session() as s:
        asset_id = repo.create_asset(s, "a").id
    v1 = _commit(db, asset_id, 1)
    _commit(db, asset_id, 2)
    stale = r"base version 1 is no longer the head of asset .* \(the head is version 2\)"
    with pytest.raises(Conflict, match=stale):
        _commit(db, asset_id, 3, expected=v1.id)
    with db.session() as s:
        assert [v.number for v in repo.versions(s, asset_id)] == [1, 2]


def test_failed_never_overrides_succeeded(db: Database) -> None:
    with db.session() as s:
        job, created = repo.create_job(
            s, request={}, request_hash="h", asset_id=None, idempotency_key=None, priority=5
        )
        assert created
        jid = job.id
    with db.session() as s:
        repo.finish_job(s, jid, {"ok": True})
    with db.session() as s:
        assert not repo.fail_job(s, jid, ErrorInfo(code=ErrorCode.internal, message="late"))
        assert repo.get_job(s, jid).status == JobState.succeeded
        assert not repo.start_stage(s, jid, "generate")


def test_a_job_loaded_before_an_update_reads_what_the_update_wrote(db: Database) -> None:
    """Job UPDATEs go to the table (no ORM evaluation); a Job the session already holds
    is expired by them, so the same session never reads stale columns."""
    with db.session() as s:
        job, _ = repo.create_job(
            s, request={}, request_hash="h", asset_id=None, idempotency_key=None, priority=5
        )
        jid = job.id
    with db.session() as s:
        job = repo.get_job(s, jid)
        assert job.status == JobState.queued and job.attempts == 0
        assert repo.start_stage(s, jid, "load", new_attempt=True)
        assert (job.status, job.stage, job.attempts) == (JobState.running, "load", 1)
        assert job.started_at is not None
        repo.add_seconds(s, jid, stages={"load": 0.5}, tasks={"plan": 1.0})
        assert job.stage_seconds == {"load": 0.5} and job.task_seconds == {"plan": 1.0}
        repo.request_cancel(s, jid)
        assert job.cancel_requested
        assert repo.cancel_job(s, jid)
        assert job.status == JobState.canceled and job.finished_at is not None
