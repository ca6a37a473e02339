"""Blob garbage collection: delete the blobs nothing refers to any more.

Blobs are content-addressed and written before the transaction that refers to them, so a
failed or canceled job, a prompt uploaded and never submitted, or a part mesh replaced by
its pruned copy leaves blobs no version needs. :func:`collect` deletes those older than a
grace period. A blob is **live** (kept) when any of these names its key:

* a version: its GLB and manifest, and every key its manifest holds (part meshes, the
  prompt, the segmentation, a lift's structure, cloud and images);
* a job that may still run (queued, running, or failed only because the broker was away
  at submit, which the same request and key revive): its request, its lift and edit
  records, its segmentation and its parts' points and meshes.

Keys are found by walking the JSON for 64-hex strings, so a field added later is kept
without this module knowing it (keeping too much is the safe side). A version whose
manifest cannot be read stops the collection: its references are unknown.

The grace period protects work in flight: a job writes its blobs, then commits the rows
that name them; an upload comes before its submit. Every put rewrites a blob (its time is
the latest put's), and each blob's time is read again just before it is deleted.
"""

from __future__ import annotations

import json
import re
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

from sqlalchemy import and_, delete, or_, select
from sqlalchemy.orm import Session

from schemas.errors import NotFound
from schemas.jobs import JobState
from storage import repo
from storage.blobs import BlobStore
from storage.models import AssetVersion, Blob, Job, Part

_KEY = re.compile(r"[0-9a-f]{64}")


def keys_in(value: Any) -> Iterator[str]:
    """Every string in a JSON value (dicts, lists, strings) that is a blob key."""
    stack = [value]
    while stack:
        item = stack.pop()
        if isinstance(item, str):
            if _KEY.fullmatch(item):
                yield item
        elif isinstance(item, dict):
            stack.extend(item.values())
        elif isinstance(item, list | tuple):
            stack.extend(item)


def live_keys(session: Session, read: Callable[[str], bytes]) -> set[str]:
    """The keys something refers to (see the module docstring); ``read(key)`` gives a
    manifest's bytes (NotFound and CorruptBlob propagate: the collection must stop).

    The jobs that may run are read first, the versions after: a job that finishes in
    between has its version read (each SELECT sees what is committed when it runs), where
    the other order would miss it in both."""
    live: set[str] = set()
    running = Job.status.in_([JobState.queued.value, JobState.running.value])
    never_started = and_(Job.status == JobState.failed.value, Job.started_at.is_(None))
    unfinished = [  # the failed ones only when a retry would run them (repo.revivable)
        j
        for j in session.scalars(select(Job).where(or_(running, never_started))).all()
        if j.status != JobState.failed.value or repo.revivable(j)
    ]
    for job in unfinished:
        live.update(keys_in([job.request, job.lift, job.edit, job.result]))
        if job.segmentation_key:
            live.add(job.segmentation_key)
    for chunk in repo.chunked([j.id for j in unfinished]):
        rows = session.execute(
            select(Part.points_key, Part.mesh_key).where(Part.job_id.in_(chunk))
        ).all()
        live.update(k for row in rows for k in row if k)
    for asset_id, number, mesh, manifest in session.execute(
        select(
            AssetVersion.asset_id,
            AssetVersion.number,
            AssetVersion.mesh_key,
            AssetVersion.manifest_key,
        )
    ).all():
        live.update((mesh, manifest))
        try:
            data = read(manifest)
        except NotFound:
            raise NotFound(
                f"version {number} of asset {asset_id}: its manifest blob {manifest} is "
                "missing, so what the version refers to is unknown; gc deletes nothing "
                "until it is restored (or the version removed)"
            ) from None
        live.update(keys_in(json.loads(data)))
    return live


@dataclass
class Collected:
    """What a collection found. ``deleted``: the keys deleted (with ``dry_run``: that
    would be)."""

    scanned: int = 0
    live: int = 0
    young: int = 0
    deleted: list[str] = field(default_factory=list)
    dry_run: bool = False

    def summary(self) -> dict[str, Any]:
        return {
            "scanned": self.scanned,
            "live": self.live,
            "young": self.young,
            "deleted": len(self.deleted),
            "dry_run": self.dry_run,
        }


def collect(
    session_scope: Callable[[], Any],
    blobs: BlobStore,
    older_than_s: float,
    *,
    dry_run: bool = False,
    now: Callable[[], float] = time.time,
) -> Collected:
    """Delete the blobs that are not live and were last written more than
    ``older_than_s`` ago, and their rows in ``blobs``. ``session_scope()`` opens a
    transaction (``Database.session``). The store is listed before the live set is read,
    so a reference committed meanwhile is seen."""
    stored: Iterable[tuple[str, float]] = list(blobs.stored())
    with session_scope() as s:
        live = live_keys(s, blobs.get)
    out = Collected(dry_run=dry_run)
    cutoff = now() - older_than_s
    for key, written in stored:
        out.scanned += 1
        if key in live:
            out.live += 1
            continue
        if written > cutoff:
            out.young += 1
            continue
        if not dry_run:
            again = blobs.written_at(key)  # put again since the listing: in use again
            if again is None:
                continue
            if again > cutoff:
                out.young += 1
                continue
            blobs.delete(key)
        out.deleted.append(key)
    # rows of the blobs still gone (one put again meanwhile keeps its file and its row)
    gone = [k for k in out.deleted if blobs.written_at(k) is None] if not dry_run else []
    if gone:
        versions = select(AssetVersion.mesh_key).union(select(AssetVersion.manifest_key))
        with session_scope() as s:  # a version committed meanwhile keeps its rows
            for chunk in repo.chunked(gone):
                s.execute(delete(Blob).where(Blob.key.in_(chunk), Blob.key.not_in(versions)))
    return out
