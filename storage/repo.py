"""Data access for jobs, parts, assets and versions. Functions take an open Session.

Nothing here knows Celery or the pipeline: the worker's stage functions call these.

Lock order. A transaction that writes several of these takes their rows in this order, so
no two deadlock on PostgreSQL: jobs (by id: :func:`lock_jobs`), then the asset
(:func:`_lock_asset`), then blob rows (by key: :func:`record_blobs`), then parts and
versions. Claims take parts only, and skip the locked ones.
"""

from __future__ import annotations

import uuid
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from datetime import datetime
from typing import Any, TypeVar

from sqlalchemy import (
    Table,
    and_,
    bindparam,
    delete,
    func,
    insert,
    or_,
    select,
    true,
    tuple_,
    update,
)
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, aliased
from sqlalchemy.sql import Select

from schemas.blobs import BlobRef
from schemas.errors import Conflict, ErrorCode, ErrorInfo, InvalidRequest, NotFound
from schemas.jobs import JobState
from schemas.results import AssetDeleted
from storage.db import job_changed
from storage.models import Asset, AssetVersion, Blob, Job, Part, utcnow

T = TypeVar("T")
FINISHED = tuple(s.value for s in JobState if s.finished)
#: the jobs and parts tables, for statements that need no ORM (see _update_job)
JOBS: Table = Job.__table__  # type: ignore[assignment]
PARTS: Table = Part.__table__  # type: ignore[assignment]
ASSETS: Table = Asset.__table__  # type: ignore[assignment]


def _expire_loaded(session: Session, cls: type) -> None:
    """Expire the ``cls`` objects this session holds (a table-level UPDATE changed rows
    the ORM does not know about): reading one afterwards loads it again."""
    for obj in list(session.identity_map.values()):
        if isinstance(obj, cls):
            session.expire(obj)


#: keys per ``IN (…)`` list, below every database's limit on bound parameters
IN_CHUNK = 500


def chunked(items: Sequence[T], size: int = IN_CHUNK) -> Iterator[Sequence[T]]:
    """``items`` in consecutive slices of at most ``size`` (for ``IN (…)`` lists)."""
    for start in range(0, len(items), size):
        yield items[start : start + size]


def write_lock(session: Session, table: Table, row_id: uuid.UUID) -> None:
    """On SQLite, take the database's write lock now, before this transaction reads the
    row it is about to change: a no-op UPDATE of the row (waiting, up to the busy timeout,
    for another writer to commit). ``FOR UPDATE`` is a no-op there, and the driver runs
    reads outside any transaction until the first write, so two writers would both read
    the same state (the next version number, a job's seconds) and the second would fail on
    it. On PostgreSQL nothing is done: the reads that follow lock their rows ``FOR UPDATE``.
    """
    if session.get_bind().dialect.name == "sqlite":
        c = table.c  # updated_at set to itself: its onupdate must not move the job's clock
        session.execute(update(table).where(c.id == row_id).values(updated_at=c.updated_at))


def record_blobs(session: Session, refs: Sequence[BlobRef]) -> None:
    """Remember blobs the database refers to: one INSERT … ON CONFLICT DO NOTHING.

    One statement whatever the count (an executemany), so its compiled form is cached.
    The rows go in key order: an insert of a key another open transaction inserted waits
    for it, so two transactions writing the same new blobs (identical part meshes of
    identical jobs) in opposite orders would deadlock.
    """
    rows = {
        r.key: {"key": r.key, "size": r.size, "media_type": r.media_type}
        for r in sorted(refs, key=lambda r: r.key)
    }
    if not rows:
        return
    dialect = session.get_bind().dialect.name
    if dialect == "postgresql":
        from sqlalchemy.dialects.postgresql import insert as pg_insert

        session.execute(pg_insert(Blob).on_conflict_do_nothing(), list(rows.values()))
    elif dialect == "sqlite":
        from sqlalchemy.dialects.sqlite import insert as sqlite_insert

        session.execute(sqlite_insert(Blob).on_conflict_do_nothing(), list(rows.values()))
    else:
        for key, row in rows.items():
            if session.get(Blob, key) is None:
                session.add(Blob(**row))
        session.flush()


def record_blob(session: Session, ref: BlobRef) -> None:
    """Remember a blob the database refers to (idempotent)."""
    record_blobs(session, [ref])


def blob_ref(session: Session, key: str) -> BlobRef:
    blob = session.get(Blob, key)
    if blob is None:
        raise NotFound(f"blob {key} is not recorded in the database")
    return BlobRef(key=blob.key, size=blob.size, media_type=blob.media_type)


def blob_refs(session: Session, keys: Sequence[str]) -> dict[str, BlobRef]:
    """Refs for many keys in one query (per :data:`IN_CHUNK` keys); a key the database does
    not know is NotFound."""
    wanted = set(keys)
    if not wanted:
        return {}
    found: dict[str, BlobRef] = {}
    for chunk in chunked(sorted(wanted)):
        rows = session.execute(
            select(Blob.key, Blob.size, Blob.media_type).where(Blob.key.in_(chunk))
        ).all()
        found.update(
            {r.key: BlobRef(key=r.key, size=r.size, media_type=r.media_type) for r in rows}
        )
    missing = wanted - set(found)
    if missing:
        raise NotFound(f"blob {sorted(missing)[0]} is not recorded in the database")
    return found


# -- assets -------------------------------------------------------------------------------


def create_asset(session: Session, name: str | None) -> Asset:
    asset = Asset(name=name)
    session.add(asset)
    session.flush()
    return asset


def get_asset(session: Session, asset_id: uuid.UUID) -> Asset:
    asset = session.get(Asset, asset_id)
    if asset is None:
        raise NotFound(f"asset {asset_id} does not exist")
    return asset


def versions(session: Session, asset_id: uuid.UUID) -> Sequence[AssetVersion]:
    """The asset's versions by number. Read before the asset is looked up: an asset
    deleted in between is NotFound, not an empty history."""
    rows = session.scalars(
        select(AssetVersion).where(AssetVersion.asset_id == asset_id).order_by(AssetVersion.number)
    ).all()
    get_asset(session, asset_id)
    return rows


#: the largest version number a database column holds (a signed 64-bit integer)
MAX_VERSION_NUMBER = 2**63 - 1


def get_version(session: Session, asset_id: uuid.UUID, number: int | None) -> AssetVersion:
    """Version ``number`` of the asset, or its head when ``number`` is None. One SELECT
    finds it, the asset looked up only when it finds none (so a delete in between is
    NotFound for the asset, never a head that is not there)."""
    if number is None:
        where = and_(Asset.id == asset_id, Asset.head_version_id == AssetVersion.id)
        version = session.scalars(select(AssetVersion).join(Asset, where)).one_or_none()
    elif not 0 < number <= MAX_VERSION_NUMBER:  # no such version; and 2^63 binds nowhere
        version = None
    else:
        version = session.scalars(
            select(AssetVersion).where(
                AssetVersion.asset_id == asset_id, AssetVersion.number == number
            )
        ).one_or_none()
    if version is None:
        get_asset(session, asset_id)
        raise NotFound(
            f"asset {asset_id} has no versions yet"
            if number is None
            else f"asset {asset_id} has no version {number}"
        )
    return version


def _lock_asset(session: Session, asset_id: uuid.UUID) -> Asset:
    """The asset's row, locked for this transaction (``FOR UPDATE`` on PostgreSQL; on
    SQLite the database's write lock, :func:`write_lock`); NotFound if there is none."""
    write_lock(session, ASSETS, asset_id)
    asset = session.scalars(
        select(Asset).where(Asset.id == asset_id).with_for_update()
    ).one_or_none()
    if asset is None:
        raise NotFound(f"asset {asset_id} does not exist")
    return asset


def commit_version(
    session: Session,
    *,
    asset_id: uuid.UUID,
    job_id: uuid.UUID | None,
    write_blobs: Callable[[int, int | None], tuple[BlobRef, BlobRef]],
    stats: dict[str, Any],
    message: str | None,
    expected_head: uuid.UUID | str | None = "any",
    branch_from: uuid.UUID | None = None,
    also_record: Sequence[BlobRef] = (),
) -> AssetVersion:
    """Insert the asset's next version and move its head to it by compare-and-swap.

    ``write_blobs(number, parent_number) -> (mesh, manifest)`` is called once the number is
    known (the manifest records it). ``expected_head="any"`` takes whatever head is current
    as the parent; a version id (or None for "no versions yet") must still be the head,
    else :class:`Conflict` — unless ``branch_from`` names a version, which then becomes
    the parent of a version committed beside the head (the head does not move). The asset
    row is locked (``FOR UPDATE`` on PostgreSQL; on SQLite the database's write lock is
    taken first, :func:`write_lock`) so numbers stay
    gapless and unique. ``also_record``: more blobs the version refers to (recorded in the
    same INSERT as the mesh and manifest).
    """
    asset = _lock_asset(session, asset_id)
    head_id = asset.head_version_id
    move_head = True
    parent_id = head_id
    if expected_head != "any" and expected_head != head_id:
        if branch_from is None:
            raise Conflict(head_moved_message(session, asset_id, expected_head, head_id))
        move_head, parent_id = False, branch_from
    parent = session.get(AssetVersion, parent_id) if parent_id else None
    number = (
        session.scalar(
            select(func.coalesce(func.max(AssetVersion.number), 0)).where(
                AssetVersion.asset_id == asset_id
            )
        )
        or 0
    ) + 1
    mesh, manifest = write_blobs(number, parent.number if parent else None)
    record_blobs(session, [*also_record, mesh, manifest])
    version = AssetVersion(
        asset_id=asset_id,
        number=number,
        parent_id=parent.id if parent else None,
        job_id=job_id,
        mesh_key=mesh.key,
        manifest_key=manifest.key,
        stats=stats,
        message=message,
    )
    session.add(version)
    try:
        session.flush()
    except IntegrityError as exc:  # a concurrent writer took the number
        raise Conflict(f"version {number} of asset {asset_id} was taken concurrently") from exc
    if not move_head:
        return version
    assets = ASSETS.c
    moved = session.execute(
        update(ASSETS)
        .where(
            assets.id == asset_id,
            assets.head_version_id.is_(head_id)
            if head_id is None
            else assets.head_version_id == head_id,
        )
        .values(head_version_id=version.id, updated_at=utcnow())
    )
    session.expire(asset)  # the UPDATE went to the table: reload the head on next read
    if moved.rowcount != 1:  # type: ignore[attr-defined]
        raise Conflict(f"asset {asset_id} head moved while version {number} was written")
    return version


def delete_asset(session: Session, asset_id: uuid.UUID) -> AssetDeleted:
    """Delete the asset, its versions, its jobs and their parts, in this transaction.

    Refused (:class:`Conflict`, nothing deleted) while a job of the asset is queued or
    running: its worker would commit a version onto an asset that is gone. Its jobs' rows
    are locked (a job revived meanwhile is seen queued here, or finds itself gone), then
    the asset's row (as :func:`commit_version` locks it: a job submitted meanwhile is seen
    here, or fails its insert once this commits). A failed job kept for a retry (the
    broker was away at its submit) goes with the asset. Blob rows and files stay:
    ``storage.gc`` deletes what nothing refers to any more.
    """
    jobs = JOBS.c
    # every job row locked, not only the unfinished (a failed job a retry is reviving is
    # either queued when this reads it, or waits and is gone), and before the asset, in id
    # order, as finalize (job, then asset) and generator calls (jobs, then parts) lock
    of_asset = (
        select(jobs.id, jobs.status)
        .where(jobs.asset_id == asset_id)
        .order_by(jobs.id)
        .with_for_update()
    )
    session.execute(of_asset)
    asset = _lock_asset(session, asset_id)
    name = asset.name
    # again, with the asset held: a job submitted before its lock (SQLite: the first read
    # ran before the write lock)
    rows = session.execute(of_asset).all()
    unfinished = [job_id for job_id, status in rows if status not in FINISHED]
    if unfinished:
        shown = ", ".join(str(j) for j in unfinished[:5])
        more = f" and {len(unfinished) - 5} more" if len(unfinished) > 5 else ""
        raise Conflict(
            f"asset {asset_id} has {len(unfinished)} unfinished job(s) ({shown}{more}): "
            "cancel them (one whose worker is gone ends at `meshrag reap`) or let them "
            "finish, then delete the asset"
        )
    version_ids = select(AssetVersion.id).where(AssetVersion.asset_id == asset_id)
    job_ids = select(jobs.id).where(jobs.asset_id == asset_id)
    # the rows point at each other (head → version, version → job, job → base version,
    # version → parent): cut the links into the versions, then delete child tables first
    session.execute(update(ASSETS).where(ASSETS.c.id == asset_id).values(head_version_id=None))
    session.execute(
        update(JOBS).where(jobs.base_version_id.in_(version_ids)).values(base_version_id=None)
    )
    session.execute(delete(Part).where(Part.job_id.in_(job_ids)))
    versions = session.execute(delete(AssetVersion).where(AssetVersion.asset_id == asset_id))
    deleted_jobs = session.execute(delete(JOBS).where(jobs.asset_id == asset_id))
    session.execute(delete(ASSETS).where(ASSETS.c.id == asset_id))
    session.expunge(asset)
    return AssetDeleted(
        asset_id=asset_id,
        name=name,
        versions=int(versions.rowcount),  # type: ignore[attr-defined]
        jobs=int(deleted_jobs.rowcount),  # type: ignore[attr-defined]
    )


def rename_asset(
    session: Session, asset_id: uuid.UUID, name: str | None
) -> tuple[Asset, int | None]:
    """Give the asset ``name`` (None: no name), in this transaction; returns it with its
    head version's number. NotFound for an unknown asset. Its versions keep theirs: a
    manifest names no asset by name."""
    asset = _lock_asset(session, asset_id)
    asset.name = name
    session.flush()
    return asset_with_head(session, asset_id)


def unfinished_jobs(session: Session, asset_id: uuid.UUID) -> list[uuid.UUID]:
    """The asset's queued and running jobs' ids, in id order."""
    stmt = (
        select(JOBS.c.id)
        .where(JOBS.c.asset_id == asset_id, JOBS.c.status.not_in(FINISHED))
        .order_by(JOBS.c.id)
    )
    return list(session.scalars(stmt))


def head_moved_message(
    session: Session, asset_id: uuid.UUID, expected: uuid.UUID | str | None, head: uuid.UUID | None
) -> str:
    def number(version_id: uuid.UUID | str | None) -> str:
        if version_id is None or isinstance(version_id, str):
            return "no version"
        v = session.get(AssetVersion, version_id)
        return f"version {v.number}" if v is not None else str(version_id)

    return (
        f"the edit's base {number(expected)} is no longer the head of asset "
        f"{asset_id} (the head is {number(head)}); edit the new head or ask for a branch"
    )


# -- jobs ---------------------------------------------------------------------------------


def create_job(
    session: Session,
    *,
    request: dict[str, Any],
    request_hash: str,
    asset_id: uuid.UUID | None,
    idempotency_key: str | None,
    priority: int,
    kind: str = "generate",
    base_version_id: uuid.UUID | None = None,
    runner: str | None = None,
) -> tuple[Job, bool]:
    """Insert a queued job; with an idempotency key already used, return that job instead.

    Returns (job, created). The same key with a different request is refused. ``runner``:
    the process that runs it (embedded mode).
    """
    if idempotency_key is not None:
        existing = job_for_key(session, idempotency_key, request_hash)
        if existing is not None:
            return existing, False
    job = Job(
        kind=kind,
        status=JobState.queued.value,
        request=request,
        request_hash=request_hash,
        asset_id=asset_id,
        idempotency_key=idempotency_key,
        priority=priority,
        base_version_id=base_version_id,
        runner=runner,
        progress=0.0,
        attempts=0,
        stage_seconds={},
        task_seconds={},
    )
    session.add(job)
    session.flush()
    job_changed(session, job.id)
    return job, True


def get_job(session: Session, job_id: uuid.UUID, *, lock: bool = False) -> Job:
    stmt = select(Job).where(Job.id == job_id)
    if lock:
        write_lock(session, JOBS, job_id)
        stmt = stmt.with_for_update()
    job = session.scalars(stmt).one_or_none()
    if job is None:
        raise NotFound(f"job {job_id} does not exist")
    return job


def _update_job(session: Session, job_id: uuid.UUID, *where: Any, **values: Any) -> int:
    """``UPDATE jobs SET values WHERE id = job_id AND where``; the row count.

    Issued on the table, not the mapped class: an ORM-enabled UPDATE evaluates its
    criteria against the session's objects, and costs 0.7 ms more per statement here
    (a job makes eight). A Job this session has loaded is expired instead, so reading it
    afterwards loads what the UPDATE wrote. ``where`` and the values' expressions use
    ``JOBS.c`` columns (an ORM attribute would make the statement ORM-enabled again).
    """
    res = session.execute(update(JOBS).where(JOBS.c.id == job_id, *where).values(**values))
    loaded = session.identity_map.get(session.identity_key(Job, job_id))
    if loaded is not None:
        session.expire(loaded)
    rows = int(res.rowcount)  # type: ignore[attr-defined]
    if rows:
        job_changed(session, job_id)
    return rows


def start_stage(
    session: Session,
    job_id: uuid.UUID,
    stage: str,
    progress: float = 0.0,
    *,
    new_attempt: bool = False,
) -> bool:
    """Mark the job running in ``stage``; False if it already finished (do no more work).

    ``new_attempt`` counts one more delivery of the job's first task (a redelivery after a
    lost worker counts again)."""
    now = utcnow()
    extra = {"attempts": JOBS.c.attempts + 1} if new_attempt else {}
    moved = _update_job(
        session,
        job_id,
        JOBS.c.status.not_in(FINISHED),
        **extra,
        status=JobState.running.value,
        stage=stage,
        progress=progress,
        updated_at=now,
        started_at=func.coalesce(JOBS.c.started_at, now),
    )
    return bool(moved)


def _merged(old: dict[str, Any] | None, new: dict[str, float]) -> dict[str, float]:
    out = {k: float(v) for k, v in (old or {}).items()}
    for k, v in new.items():
        out[str(k)] = round(out.get(str(k), 0.0) + float(v), 6)
    return out


@dataclass(frozen=True)
class JobSeconds:
    """A job's seconds so far: compute per stage, wall per task."""

    stages: dict[str, float]
    tasks: dict[str, float]

    def plus(
        self, stages: dict[str, float] | None = None, tasks: dict[str, float] | None = None
    ) -> JobSeconds:
        """These seconds with more added (summed per stage and per task)."""
        return JobSeconds(_merged(self.stages, stages or {}), _merged(self.tasks, tasks or {}))


@dataclass(frozen=True)
class LockedJob:
    """What a writer of a job's seconds reads with its row locked."""

    status: str
    cancel_requested: bool
    seconds: JobSeconds


def _lock_job(session: Session, job_id: uuid.UUID) -> LockedJob:
    """Lock the job's row (``FOR UPDATE``) and read its status, cancel flag and seconds;
    NotFound for an unknown job. Every read-modify-write of a job's seconds starts here."""
    j = JOBS.c
    write_lock(session, JOBS, job_id)
    row = session.execute(
        select(j.status, j.cancel_requested, j.stage_seconds, j.task_seconds)
        .where(j.id == job_id)
        .with_for_update()
    ).one_or_none()
    if row is None:
        raise NotFound(f"job {job_id} does not exist")
    return LockedJob(
        status=row.status,
        cancel_requested=bool(row.cancel_requested),
        seconds=JobSeconds(dict(row.stage_seconds or {}), dict(row.task_seconds or {})),
    )


def add_seconds(
    session: Session,
    job_id: uuid.UUID,
    stages: dict[str, float] | None = None,
    tasks: dict[str, float] | None = None,
    *,
    base: JobSeconds | None = None,
    **values: Any,
) -> dict[str, float]:
    """Add compute seconds per stage and wall seconds per task (summed over batches), and
    set any other job columns given, in one locked read and one UPDATE. ``base``: the
    job's seconds as this transaction already read them with the row locked
    (:func:`job_parts`), which saves the read. Returns the job's stage seconds after the
    addition."""
    if base is None:
        base = _lock_job(session, job_id).seconds
    if stages:
        values["stage_seconds"] = _merged(base.stages, stages)
    if tasks:
        values["task_seconds"] = _merged(base.tasks, tasks)
    if values:
        _update_job(session, job_id, updated_at=utcnow(), **values)
    return dict(values.get("stage_seconds", base.stages))


def finish_job(session: Session, job_id: uuid.UUID, result: dict[str, Any], **values: Any) -> None:
    """Mark the job succeeded with its ``result`` (and any other columns given)."""
    now = utcnow()
    _update_job(
        session,
        job_id,
        status=JobState.succeeded.value,
        stage=None,
        progress=1.0,
        result=result,
        error=None,
        finished_at=now,
        updated_at=now,
        **values,
    )


def request_cancel(session: Session, job_id: uuid.UUID) -> str:
    """Cancel a job: a queued one at once (no worker has it), a running one cooperatively
    (its worker stops at the next stage or batch). Returns the job's state afterwards."""
    job = get_job(session, job_id, lock=True)
    if job.status in FINISHED:
        return job.status
    if job.status == JobState.queued.value:
        cancel_job(session, job_id)
        return JobState.canceled.value
    status = job.status
    # not progress: the reaper's clock (updated_at) stays, so a job whose worker is gone
    # is still found stale, and then canceled
    _update_job(session, job_id, cancel_requested=True, updated_at=JOBS.c.updated_at)
    return status


def _end_job(session: Session, job_id: uuid.UUID, state: JobState, **values: Any) -> bool:
    """Move the job to a finished ``state`` unless it already finished; whether it moved.
    A job that ends without succeeding leaves no part ``pending``: those nobody took are
    marked failed (not generated), so no listing or claim has to step over them."""
    now = utcnow()
    moved = bool(
        _update_job(
            session,
            job_id,
            JOBS.c.status.not_in(FINISHED),
            status=state.value,
            finished_at=now,
            updated_at=now,
            **values,
        )
    )
    if moved and state is not JobState.succeeded:
        p = PARTS.c
        session.execute(
            update(PARTS)
            .where(p.job_id == job_id, p.status == "pending")
            .values(
                status="failed", error=f"not generated: the job was {state.value}", updated_at=now
            )
        )
        _expire_loaded(session, Part)
    return moved


def cancel_job(session: Session, job_id: uuid.UUID) -> bool:
    """Mark the job canceled unless it already finished. Returns whether it changed."""
    return _end_job(session, job_id, JobState.canceled, stage=None)


def stale_jobs(session: Session, older_than: Any) -> list[Job]:
    """Queued or running jobs whose row has not moved since ``older_than`` (a datetime):
    their message (or their chord) may have been lost with a worker or a broker."""
    return list(
        session.scalars(
            select(Job).where(
                Job.status.in_([JobState.queued.value, JobState.running.value]),
                Job.updated_at < older_than,
            )
        ).all()
    )


def unfinished_runners(session: Session, host: str) -> list[tuple[uuid.UUID, str]]:
    """(job id, runner) of the queued or running jobs that a process on ``host`` runs
    (embedded mode records the process: ``host:pid:…``)."""
    rows = session.execute(
        select(Job.id, Job.runner).where(
            Job.status.in_([JobState.queued.value, JobState.running.value]),
            Job.runner.startswith(f"{host}:", autoescape=True),
        )
    ).all()
    return [(job_id, str(runner)) for job_id, runner in rows]


def adopt_job(session: Session, job_id: uuid.UUID, runner: str, new_runner: str) -> bool:
    """Make ``new_runner`` the unfinished job's runner if ``runner`` still is (of several
    processes adopting one orphaned job, one wins). Whether this one did."""
    return bool(
        _update_job(
            session,
            job_id,
            JOBS.c.runner == runner,
            JOBS.c.status.not_in(FINISHED),
            runner=new_runner,
            updated_at=utcnow(),
        )
    )


def lock_unfinished(session: Session, job_id: uuid.UUID) -> JobSeconds | None:
    """Lock the job's row (``FOR UPDATE``): its seconds so far while it is unfinished,
    None once it finished. Two finalizers of one job (a redelivered message, a requeue)
    commit one version between them: the second waits here, then sees it finished.

    A cancel requested meanwhile (during retrieve or assemble) is honoured here, at the
    last moment before a version would be committed: the job is canceled, None returned.
    """
    job = _lock_job(session, job_id)
    if job.status in FINISHED:
        return None
    if job.cancel_requested:
        cancel_job(session, job_id)
        return None
    return job.seconds


def planning_jobs(session: Session, since: datetime) -> int:
    """Running jobs that are still loading, lifting or segmenting (their parts are about
    to arrive) and moved after ``since``."""
    return int(
        session.scalar(
            select(func.count())
            .select_from(Job)
            .where(
                Job.status == JobState.running.value,
                Job.stage.in_(["load", "lift", "segment"]),
                Job.updated_at >= since,
            )
        )
        or 0
    )


def touch_job(session: Session, job_id: uuid.UUID, *, count_attempt: bool = False) -> None:
    """Mark the job as having moved now (a requeue restarts its clock); ``count_attempt``
    counts the requeue as one more delivery (when it does not start from plan, which
    counts its own)."""
    extra = {"attempts": JOBS.c.attempts + 1} if count_attempt else {}
    _update_job(session, job_id, updated_at=utcnow(), **extra)


def revivable(job: Job) -> bool:
    """Whether the job failed only because it could not be enqueued (code
    ``unavailable``, never started): the same request and key submitted again run it."""
    error = job.error or {}
    return (
        job.status == JobState.failed.value
        and job.started_at is None
        and error.get("code") == ErrorCode.unavailable.value
    )


def revive_undispatched(session: Session, job_id: uuid.UUID) -> bool:
    """Queue again a job that failed only because it could not be enqueued (the broker
    was down at submit: code ``unavailable``, never started). Whether it was revived; of
    several concurrent revivals, one wins. Its ``created_at`` becomes now: the submit that
    counts is this one (and the reaper's grace for a job that never started runs from it).
    """
    job = get_job(session, job_id, lock=True)
    if not revivable(job):
        return False
    now = utcnow()
    return bool(
        _update_job(
            session,
            job_id,
            JOBS.c.status == JobState.failed.value,
            status=JobState.queued.value,
            error=None,
            finished_at=None,
            created_at=now,
            updated_at=now,
        )
    )


def fail_job(session: Session, job_id: uuid.UUID, error: ErrorInfo) -> bool:
    """Mark the job failed unless it already finished. Returns whether it changed."""
    return _end_job(session, job_id, JobState.failed, error=error.model_dump(mode="json"))


# -- parts --------------------------------------------------------------------------------


def add_parts(session: Session, job_id: uuid.UUID, parts: Sequence[dict[str, Any]]) -> None:
    """Replace the job's parts (a re-run of plan rewrites the same rows): two statements."""
    session.execute(delete(Part).where(Part.job_id == job_id))
    if parts:
        now = utcnow()
        session.execute(
            insert(Part),
            [
                {"id": uuid.uuid4(), "job_id": job_id, "status": "pending", "updated_at": now, **p}
                for p in parts
            ],
        )


def update_parts(session: Session, job_id: uuid.UUID, updates: dict[int, dict[str, Any]]) -> None:
    """Set columns on the job's parts by index, in one executemany."""
    if not updates:
        return
    keys = sorted({k for u in updates.values() for k in u})
    stmt = (
        update(Part.__table__)  # type: ignore[arg-type]
        .where(Part.__table__.c.job_id == bindparam("b_job"))
        .where(Part.__table__.c.index == bindparam("b_index"))
        .values({k: bindparam(f"v_{k}") for k in [*keys, "updated_at"]})
    )
    now = utcnow()
    rows = [
        {"b_job": job_id, "b_index": i, "v_updated_at": now, **{f"v_{k}": u.get(k) for k in keys}}
        for i, u in updates.items()
    ]
    session.execute(stmt, rows)


#: a part being generated: held by one generator call (``Part.claim``) under a lease
CLAIMED = "claimed"
OPEN = ("pending", CLAIMED)


@dataclass(frozen=True)
class ClaimedPart:
    """A part a generator call holds: where its points are, its seed, its deliveries."""

    job_id: uuid.UUID
    index: int
    segment: int
    points_key: str
    seed: int | None
    attempts: int


def _takeable(lease_cutoff: datetime) -> Any:
    return or_(
        PARTS.c.status == "pending",
        and_(PARTS.c.status == CLAIMED, PARTS.c.claimed_at < lease_cutoff),
    )


def claim_parts(
    session: Session,
    *,
    job_id: uuid.UUID,
    batch: int | None,
    pool: str | None,
    limit: int,
    claim: uuid.UUID,
    worker: str,
    lease_cutoff: datetime,
    fill: bool,
) -> list[ClaimedPart]:
    """Claim parts for one generator call: the job's batch (``batch``; None: none of its
    own) that are pending or whose claim's lease ran out before ``lease_cutoff`` (their
    worker was lost), then — with ``fill`` — other unfinished, uncanceled jobs' takeable
    parts of the same ``pool`` (same generator and config), most urgent job first, up to
    ``limit`` parts in all.

    Rows another transaction has locked are skipped (``FOR UPDATE SKIP LOCKED`` on
    PostgreSQL), and the UPDATE checks again that each part is still takeable, so two
    workers never hold one part. Each claimed part's ``attempts`` goes up by one.

    The statements are on the tables, not the mapped classes (an ORM-enabled UPDATE …
    RETURNING costs 1.3 ms more here); Part objects this session holds are expired.
    One statement per source: ``WITH picked AS MATERIALIZED (SELECT … LIMIT … FOR UPDATE
    SKIP LOCKED) UPDATE … WHERE id IN (SELECT id FROM picked) RETURNING …``. The CTE must
    be materialized: as a plain ``IN (SELECT … LIMIT … SKIP LOCKED)`` PostgreSQL may rescan
    the subquery, each rescan skipping the rows the statement has just updated, and the
    limit would not hold (tests/integration/test_db.py checks it on PostgreSQL).
    """
    takeable = _takeable(lease_cutoff)
    now = utcnow()

    def take(picked: Any) -> list[ClaimedPart]:
        chosen = picked.cte("picked").prefix_with("MATERIALIZED", dialect="postgresql")
        t = PARTS.c
        rows = session.execute(
            update(PARTS)
            .where(t.id.in_(select(chosen.c.id)), takeable)
            .values(
                status=CLAIMED,
                claim=claim,
                claimed_by=worker,
                claimed_at=now,
                attempts=t.attempts + 1,
                updated_at=now,
            )
            .returning(t.job_id, t.index, t.segment, t.points_key, t.seed, t.attempts)
        ).all()
        _expire_loaded(session, Part)
        return [
            ClaimedPart(
                job_id=job,
                index=int(index),
                segment=int(segment),
                points_key=str(points_key),
                seed=None if seed is None else int(seed),
                attempts=int(attempts),
            )
            for job, index, segment, points_key, seed, attempts in rows
        ]

    out: list[ClaimedPart] = []
    p, j = PARTS.c, JOBS.c
    if batch is not None:
        out += take(
            select(p.id)
            .where(p.job_id == job_id, p.batch == batch, takeable)
            .order_by(p.index)
            .limit(limit)
            .with_for_update(skip_locked=True)
        )
    if fill and pool is not None and len(out) < limit:
        # the parts just taken are claimed now (this transaction sees it), so not takeable
        out += take(
            select(p.id)
            .join(JOBS, j.id == p.job_id)
            .where(
                p.pool == pool,
                takeable,
                j.status.not_in(FINISHED),
                j.cancel_requested.is_(False),
            )
            .order_by(j.priority, j.created_at, p.job_id, p.index)
            .limit(limit - len(out))
            .with_for_update(of=PARTS, skip_locked=True)
        )
    return sorted(out, key=lambda p: (p.job_id != job_id, str(p.job_id), p.index))


def lock_jobs(session: Session, job_ids: Iterable[uuid.UUID]) -> set[uuid.UUID]:
    """Lock these jobs' rows (``FOR UPDATE``), in id order: the order every writer takes
    jobs in, and jobs before their parts (a generator call writing results, a renewal, a
    plan writing its parts, a cancel, an asset's delete), so no two of them deadlock.
    Returns the ids that exist (a job deleted with its asset is not there)."""
    ids = sorted(set(job_ids), key=str)
    if not ids:
        return set()
    return set(
        session.scalars(
            select(JOBS.c.id).where(JOBS.c.id.in_(ids)).order_by(JOBS.c.id).with_for_update()
        ).all()
    )


def renew_claim(session: Session, claim: uuid.UUID) -> int:
    """Renew the lease of the parts ``claim`` still holds, and mark their jobs as moving
    (the reaper leaves them alone). Returns how many parts it holds."""
    now = utcnow()
    held = Part.claim == claim, Part.status == CLAIMED
    jobs = session.scalars(select(Part.job_id).where(*held).distinct()).all()
    # the jobs first, one at a time in id order (lock_jobs), then their parts
    for job in sorted(jobs, key=str):
        _update_job(session, job, updated_at=now)
    return len(
        session.execute(update(Part).where(*held).values(claimed_at=now).returning(Part.id)).all()
    )


def release_claim(session: Session, claim: uuid.UUID) -> None:
    """Give back the parts ``claim`` still holds (its call failed before writing them):
    pending again, unless their job has ended meanwhile (canceled, failed): then failed,
    not generated, as :func:`_end_job` leaves its other parts."""
    now = utcnow()
    p, j = PARTS.c, JOBS.c
    held = and_(p.claim == claim, p.status == CLAIMED)
    # the jobs first (lock_jobs), as a renewal of this claim or a delete of its jobs take them
    lock_jobs(session, session.scalars(select(p.job_id).where(held).distinct()).all())
    session.execute(
        update(PARTS)
        .where(held, p.job_id.in_(select(j.id).where(j.status.in_(FINISHED))))
        .values(status="failed", error="not generated: the job had ended", updated_at=now)
    )
    session.execute(
        update(PARTS).where(held).values(status="pending", claimed_at=None, updated_at=now)
    )
    _expire_loaded(session, Part)


def finish_claimed(
    session: Session, claim: uuid.UUID, updates: dict[tuple[uuid.UUID, int], dict[str, Any]]
) -> None:
    """Write a generator call's results onto its parts by (job, index), in one
    executemany; a part that ``claim`` no longer holds (its lease ran out and another
    worker took it over) is left to that worker."""
    if not updates:
        return
    table = Part.__table__
    keys = sorted({k for u in updates.values() for k in u})
    stmt = (
        update(table)  # type: ignore[arg-type]
        .where(table.c.job_id == bindparam("b_job"))
        .where(table.c.index == bindparam("b_index"))
        .where(table.c.claim == bindparam("b_claim"))
        .where(table.c.status == CLAIMED)
        .values({k: bindparam(f"v_{k}") for k in [*keys, "updated_at"]})
    )
    now = utcnow()
    rows = [
        {
            "b_job": job,
            "b_index": index,
            "b_claim": claim,
            "v_updated_at": now,
            **{f"v_{k}": u.get(k) for k in keys},
        }
        for (job, index), u in updates.items()
    ]
    session.execute(stmt, rows)


def parts_of(session: Session, job_id: uuid.UUID, batch: int | None = None) -> Sequence[Part]:
    stmt = select(Part).where(Part.job_id == job_id)
    if batch is not None:
        stmt = stmt.where(Part.batch == batch)
    return session.scalars(stmt.order_by(Part.index)).all()


@dataclass(frozen=True)
class PartState:
    """What a batch task needs to know of one part."""

    index: int
    batch: int
    status: str
    mesh_key: str | None
    error: str | None
    claimed_at: datetime | None


@dataclass(frozen=True)
class JobParts:
    """A job's state (read with its row locked) and its parts' states."""

    status: str
    cancel_requested: bool
    parts: list[PartState]
    seconds: JobSeconds

    @property
    def progress(self) -> float:
        """The share of the job's parts no longer open (1.0 for a job without parts)."""
        if not self.parts:
            return 1.0
        return sum(p.status not in OPEN for p in self.parts) / len(self.parts)


def job_parts(session: Session, job_id: uuid.UUID) -> JobParts:
    """The job's status, cancel flag and seconds, with its row locked (``FOR UPDATE``: the
    seconds can be added to without reading them again), then every part's state.

    Two statements, not one join: a join ``FOR UPDATE OF jobs`` that waits for another
    transaction's lock on the job returns the job row as that transaction left it but the
    parts as they were before the wait (PostgreSQL rechecks only the locked row), so a
    batch another worker just finished would look open. NotFound for an unknown job."""
    job = _lock_job(session, job_id)
    p = PARTS.c
    rows = session.execute(
        select(p.index, p.batch, p.status, p.mesh_key, p.error, p.claimed_at)
        .where(p.job_id == job_id)
        .order_by(p.index)
    ).all()
    parts = [
        PartState(
            index=int(index),
            batch=int(batch),
            status=status,
            mesh_key=mesh_key,
            error=error,
            claimed_at=claimed_at,
        )
        for index, batch, status, mesh_key, error, claimed_at in rows
    ]
    return JobParts(
        status=job.status, cancel_requested=job.cancel_requested, parts=parts, seconds=job.seconds
    )


def parts_with_refs(
    session: Session, job_id: uuid.UUID
) -> tuple[Sequence[Part], dict[str, BlobRef]]:
    """The job's parts by index, and the refs of the blobs they name (their meshes, the
    segmentation their points are in), in one SELECT (parts LEFT JOIN blobs twice)."""
    mesh, points = aliased(Blob), aliased(Blob)
    rows = session.execute(
        select(Part, mesh.size, mesh.media_type, points.size, points.media_type)
        .outerjoin(mesh, mesh.key == Part.mesh_key)
        .outerjoin(points, points.key == Part.points_key)
        .where(Part.job_id == job_id)
        .order_by(Part.index)
    ).all()
    refs: dict[str, BlobRef] = {}
    for part, mesh_size, mesh_type, points_size, points_type in rows:
        if part.mesh_key and mesh_size is not None:
            refs[part.mesh_key] = BlobRef(key=part.mesh_key, size=mesh_size, media_type=mesh_type)
        if part.points_key and points_size is not None:
            refs[part.points_key] = BlobRef(
                key=part.points_key, size=points_size, media_type=points_type
            )
    return [r[0] for r in rows], refs


def generation_progress(session: Session, job_id: uuid.UUID) -> float:
    total, done = session.execute(
        select(func.count(), func.count().filter(Part.status.not_in(OPEN))).where(
            Part.job_id == job_id
        )
    ).one()
    return float(done) / float(total) if total else 1.0


def find_job_by_key(session: Session, idempotency_key: str) -> Job | None:
    return session.scalars(select(Job).where(Job.idempotency_key == idempotency_key)).one_or_none()


def job_for_key(session: Session, idempotency_key: str, request_hash: str) -> Job | None:
    """The job an idempotency key names, None when the key is new; a key used for a
    different request (another ``request_hash``) is refused (InvalidRequest)."""
    existing = find_job_by_key(session, idempotency_key)
    if existing is not None and existing.request_hash != request_hash:
        raise InvalidRequest(
            f"idempotency key {idempotency_key!r} was used for a different request "
            f"(job {existing.id})"
        )
    return existing


# -- listings -----------------------------------------------------------------------------

#: the most rows one listing page returns
MAX_PAGE = 1000


#: where a page continues: after the row of this id, or after (created_at, id) itself
Before = uuid.UUID | tuple[datetime, uuid.UUID] | None


def _page_after(session: Session, model: type[Asset] | type[Job], before: Before, what: str) -> Any:
    """The keyset condition of a newest-first page that continues after ``before`` (the
    last row of the previous page, by id or as its (created_at, id) from a cursor): rows
    created earlier, or at the same instant with a smaller id. NotFound for the id of a
    row that does not exist (a cursor needs no row)."""
    if before is None:
        return true()
    if isinstance(before, tuple):
        created: datetime | None
        created, row_id = before
    else:
        row_id = before
        created = session.scalar(select(model.created_at).where(model.id == before))
        if created is None:
            raise NotFound(
                f"{what} {before} does not exist (the page continues after it; a page "
                "cursor goes on after its row is deleted)"
            )
    # one row comparison, which an index on (created_at, id) can start its scan at (an
    # OR of the two cases is filtered row by row, from the newest)
    return tuple_(model.created_at, model.id) < tuple_(
        bindparam(None, created, type_=model.created_at.type),
        bindparam(None, row_id, type_=model.id.type),
    )


def _with_head() -> Select[Asset, int]:
    """Assets, each with its head version's number (None: no version yet), in one SELECT."""
    head = aliased(AssetVersion)
    return select(Asset, head.number).outerjoin(head, head.id == Asset.head_version_id)


def asset_with_head(session: Session, asset_id: uuid.UUID) -> tuple[Asset, int | None]:
    """The asset and its head version's number, read together (a delete cannot come
    between them); NotFound for an unknown asset."""
    row = session.execute(_with_head().where(Asset.id == asset_id)).one_or_none()
    if row is None:
        raise NotFound(f"asset {asset_id} does not exist")
    return row[0], row[1]


def assets_page(
    session: Session,
    *,
    name: str | None = None,
    has_head: bool | None = None,
    limit: int = 50,
    before: Before = None,
) -> Select[Asset, int]:
    """The statement of :func:`list_assets`."""
    stmt = (
        _with_head()
        .where(_page_after(session, Asset, before, "asset"))
        .order_by(Asset.created_at.desc(), Asset.id.desc())
        .limit(limit)
    )
    if has_head is not None:
        head = Asset.head_version_id
        stmt = stmt.where(head.is_not(None) if has_head else head.is_(None))
    return stmt if name is None else stmt.where(Asset.name == name)


def list_assets(
    session: Session,
    *,
    name: str | None = None,
    has_head: bool | None = None,
    limit: int = 50,
    before: Before = None,
) -> list[tuple[Asset, int | None]]:
    """Assets newest first, with their head version's number (None: no version yet), up
    to ``limit``; with ``name``, only the assets of that name; with ``has_head``, only
    those with a version (True) or without one (False: a first job still running, or
    failed); after asset ``before``."""
    stmt = assets_page(session, name=name, has_head=has_head, limit=limit, before=before)
    return [(a, n) for a, n in session.execute(stmt).all()]


def jobs_page(
    session: Session,
    *,
    asset_id: uuid.UUID | None = None,
    states: Sequence[str] | None = None,
    limit: int = 50,
    before: Before = None,
) -> Select[Job]:
    """The statement of :func:`list_jobs`."""
    stmt = (
        select(Job)
        .where(_page_after(session, Job, before, "job"))
        .order_by(Job.created_at.desc(), Job.id.desc())
        .limit(limit)
    )
    if asset_id is not None:
        get_asset(session, asset_id)
        stmt = stmt.where(Job.asset_id == asset_id)
    if states is not None:
        stmt = stmt.where(Job.status.in_(list(states)))
    return stmt


def list_jobs(
    session: Session,
    *,
    asset_id: uuid.UUID | None = None,
    states: Sequence[str] | None = None,
    limit: int = 50,
    before: Before = None,
) -> Sequence[Job]:
    """Jobs newest first, up to ``limit``: of one asset (NotFound for an unknown one), in
    ``states``, after job ``before``."""
    stmt = jobs_page(session, asset_id=asset_id, states=states, limit=limit, before=before)
    return session.scalars(stmt).all()
