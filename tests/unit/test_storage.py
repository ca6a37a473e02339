"""Schema migrations, version numbering and head compare-and-swap, on SQLite."""

from __future__ import annotations

import uuid
from pathlib import Path
from typing import Any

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


def test_processes_opening_a_new_sqlite_database_at_once_all_find_it_migrated(
    tmp_path: Path,
) -> None:
    """A web server's worker processes start together on a fresh embedded home: each
    migrates, one after the other (a file lock), none fails with "table already exists"."""
    import subprocess
    import sys
    import time

    url = f"sqlite:///{tmp_path / 'fresh' / 'meshrag.db'}"
    go = tmp_path / "go"
    code = (
        "import sys, time, pathlib\n"
        "from storage.db import Database\n"
        "db = Database(sys.argv[1])\n"
        "pathlib.Path(sys.argv[3]).touch()\n"
        "while not pathlib.Path(sys.argv[2]).exists(): time.sleep(0.001)\n"
        "db.migrate()\n"
        "with db.session() as s: s.execute(__import__('sqlalchemy').text('SELECT 1 FROM jobs'))\n"
    )
    ready = [tmp_path / f"ready-{i}" for i in range(4)]
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", code, url, str(go), str(r)], stderr=subprocess.PIPE, text=True
        )
        for r in ready
    ]
    deadline = time.monotonic() + 60
    while not all(r.exists() for r in ready):  # every process imported, engine made
        assert time.monotonic() < deadline and all(p.poll() is None for p in procs)
        time.sleep(0.01)
    go.touch()  # all four start migrating at the same moment
    errors = [p.communicate(timeout=120)[1] for p in procs]
    assert [p.returncode for p in procs] == [0, 0, 0, 0], errors
    db = Database(url)
    with db.engine.connect() as conn:
        assert not compare_metadata(MigrationContext.configure(conn), Base.metadata)


def test_threads_sharing_a_runtime_get_one_database_migrated_once(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Threads of a web server share one Client: the first uses of ``rt.db`` at once must
    open one engine and migrate once. A guard for Python 3.12+, whose cached_property has
    no lock (it broke a fresh SQLite home there); on 3.11 cached_property still locks, so
    this passes there with or without Runtime's own lock."""
    import threading
    import time

    from worker.config import Settings
    from worker.service import Runtime

    migrations: list[int] = []
    real = Database.migrate

    def slow_migrate(self: Database) -> None:
        migrations.append(threading.get_ident())
        time.sleep(0.2)  # the window in which the other threads arrive
        real(self)

    monkeypatch.setattr(Database, "migrate", slow_migrate)
    rt = Runtime(Settings.from_env({"MESHRAG_HOME": str(tmp_path / "home")}))
    barrier = threading.Barrier(8)
    seen: list[Database] = []

    def first_use() -> None:
        barrier.wait()
        seen.append(rt.db)

    threads = [threading.Thread(target=first_use) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert len(seen) == 8 and len({id(d) for d in seen}) == 1
    assert len(migrations) == 1


def test_an_in_memory_sqlite_database_migrates() -> None:
    """``sqlite://`` has no file to lock: migrating it takes no file lock (it failed so)."""
    Database("sqlite://").migrate()


def test_writers_on_one_sqlite_file_at_once_take_gapless_numbers_and_lose_no_seconds(
    tmp_path: Path,
) -> None:
    """Eight writers, each with its own engine (as processes of a web server and embedded
    jobs are), commit versions of one asset with "any" head and add seconds to one job at
    the same moment: every version is made (numbers 1..8, each parented on the one
    before), no second is lost, and the lock does not move the job's clock. Before the
    write lock, SQLite's reads ran outside the writers' transactions: half the commits
    failed with "version N was taken concurrently", and concurrent additions overwrote
    each other."""
    import threading
    import time

    url = f"sqlite:///{tmp_path / 'x.db'}"
    first = Database(url)
    first.migrate()
    with first.session() as s:
        asset_id = repo.create_asset(s, "a").id
        job_id = repo.create_job(
            s, request={}, request_hash="h", asset_id=asset_id, idempotency_key=None, priority=5
        )[0].id
    dbs = [Database(url) for _ in range(8)]
    start = threading.Barrier(len(dbs))
    errors: list[BaseException] = []

    def write(db: Database) -> None:
        def slow_blobs(number: int, parent: int | None) -> tuple[BlobRef, BlobRef]:
            time.sleep(0.02)  # blob writes take time: the window the race needs
            return _ref(2 * number), _ref(2 * number + 1)

        start.wait()
        try:
            with db.session() as s:
                repo.commit_version(
                    s,
                    asset_id=asset_id,
                    job_id=None,
                    write_blobs=slow_blobs,
                    stats={},
                    message=None,
                )
            with db.session() as s:
                base = repo._lock_job(s, job_id).seconds
                time.sleep(0.02)
                repo.add_seconds(s, job_id, stages={"generate": 1.0}, base=base)
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=write, args=(db,)) for db in dbs]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    with first.session() as s:
        versions = repo.versions(s, asset_id)
        assert [v.number for v in versions] == list(range(1, 9))
        assert [v.parent_id for v in versions[1:]] == [v.id for v in versions[:-1]]
        job = repo.get_job(s, job_id)
        assert job.stage_seconds == {"generate": 8.0}
        clock = job.updated_at
    with first.session() as s:
        repo._lock_job(s, job_id)
    with first.session() as s:
        assert repo.get_job(s, job_id).updated_at == clock  # the reaper's clock stays


@pytest.mark.parametrize("end", ["cancel", "fail"])
def test_a_job_that_ends_unsucceeded_leaves_no_part_pending(db: Database, end: str) -> None:
    """Its pending parts are marked failed (not generated); a part a worker holds is left
    to that worker. They stayed pending for ever (112 rows after an hour of cancels)."""
    with db.session() as s:
        job_id = repo.create_job(
            s, request={}, request_hash="h", asset_id=None, idempotency_key=None, priority=5
        )[0].id
        repo.record_blobs(s, [_ref(1)])
        rows = [
            {"index": i, "batch": 0, "segment": i, "point_count": 10, "points_key": _ref(1).key,
             "pool": "p", "seed": i}
            for i in range(3)
        ]  # fmt: skip
        repo.add_parts(s, job_id, rows)
    with db.session() as s:
        repo.start_stage(s, job_id, "generate")
        claimed_by = uuid.uuid4()
        claimed = repo.claim_parts(
            s, job_id=job_id, batch=0, pool="p", limit=1, claim=claimed_by, worker="w",
            lease_cutoff=repo.utcnow(), fill=False,
        )  # fmt: skip
        assert [c.index for c in claimed] == [0]
    with db.session() as s:
        if end == "cancel":
            assert repo.cancel_job(s, job_id)
        else:
            assert repo.fail_job(s, job_id, ErrorInfo(code=ErrorCode.internal, message="x"))
    with db.session() as s:
        parts = {p.index: (p.status, p.error) for p in repo.parts_of(s, job_id)}
    state = "canceled" if end == "cancel" else "failed"
    assert parts == {
        0: ("claimed", None),
        1: ("failed", f"not generated: the job was {state}"),
        2: ("failed", f"not generated: the job was {state}"),
    }
    with db.session() as s:  # the worker's call then fails, and gives its claim back
        repo.release_claim(s, claimed_by)
    with db.session() as s:
        part = next(p for p in repo.parts_of(s, job_id) if p.index == 0)
        assert (part.status, part.error) == ("failed", "not generated: the job had ended")


def test_blob_rows_go_in_key_order_whatever_order_they_come_in(db: Database) -> None:
    """Two transactions recording the same new blobs (identical part meshes of identical
    jobs) in opposite orders would each wait for a key the other inserted: a deadlock on
    PostgreSQL. The rows are sent in key order, once each."""
    from sqlalchemy import event

    sent: list[list[str]] = []

    def capture(conn: Any, cur: Any, statement: str, params: Any, ctx: Any, many: bool) -> None:
        if statement.startswith("INSERT INTO blobs"):
            rows = params if many else [params]
            sent.append([r[0] if isinstance(r, tuple | list) else r["key"] for r in rows])

    event.listen(db.engine, "before_cursor_execute", capture)
    try:
        with db.session() as s:
            repo.record_blobs(s, [_ref(9), _ref(2), _ref(5), _ref(2)])
    finally:
        event.remove(db.engine, "before_cursor_execute", capture)
    assert sent == [[_ref(2).key, _ref(5).key, _ref(9).key]]
