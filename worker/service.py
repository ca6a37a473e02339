"""The job's stages with persistence around them: plan, generate a batch, finalize.

Celery tasks (``worker.tasks``) and the embedded executor (``worker.embedded``) both call
these functions, so the two modes share one code path. Each function takes a job id, reads
what it needs from the database and blob store, calls the pure pipeline, and writes back.
Status lives in the database; Celery results only carry small dicts of refs.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, TypeVar, cast

import numpy as np

from schemas.blobs import BlobRef
from schemas.errors import (
    ErrorCode,
    ErrorInfo,
    GenerationFailed,
    InvalidPrompt,
    InvalidRequest,
    MeshragError,
    NotFound,
)
from schemas.jobs import JobResult, JobState, Stage
from schemas.prompts import ImagePrompt, PointCloudPrompt, TextPrompt
from schemas.requests import EditRequest, GenerateRequest, PartOps
from schemas.results import PartManifest, VersionManifest
from storage import repo
from storage.blobs import BlobStore, blob_store_from_url, put_many
from storage.db import Database
from storage.models import as_utc
from worker import events
from worker.config import MAX_STALE_AFTER_S, Settings, unusable_blob_store
from worker.pipeline.types import IntArray, PointCloud
from worker.processes import ProcessThread

log = logging.getLogger("meshrag.service")

ProgressFn = Callable[[str, float], None]
T = TypeVar("T")


class PartsStillOpen(RuntimeError):
    """Finalize ran while some parts were still pending or claimed (a chord counted a
    redelivered batch twice, or a requeue re-planned the job): a transient error, so the
    task retries with backoff instead of failing the job."""


#: A version is still made when the failed parts hold at most this share of the points.
MAX_FAILED_POINT_SHARE = 0.10


@dataclass
class Runtime:
    """Settings plus the database and blob store they name, opened lazily once."""

    settings: Settings
    #: one opening at a time: threads of a web server sharing a Client must get one engine,
    #: migrated once (cached_property has no lock of its own since Python 3.12)
    _opening: threading.Lock = field(default_factory=threading.Lock, repr=False, compare=False)

    @cached_property
    def db(self) -> Database:
        with self._opening:
            if "db" in self.__dict__:  # another thread opened it while this one waited
                return cast(Database, self.__dict__["db"])
            db = Database(self.settings.database_url)
            db.migrate()
            events.install(db, self.settings.broker_url)
            self.__dict__["db"] = db
            return db

    @cached_property
    def blobs(self) -> BlobStore:
        with self._opening:
            if "blobs" in self.__dict__:
                return cast(BlobStore, self.__dict__["blobs"])
            try:
                store = blob_store_from_url(self.settings.blob_url)
            except ValueError as exc:  # settings made without from_env's check
                raise unusable_blob_store(exc) from exc
            self.__dict__["blobs"] = store
            return store

    @classmethod
    def from_env(cls) -> Runtime:
        return cls(Settings.from_env())


def _progress(
    rt: Runtime, job_id: uuid.UUID, stage: str, fraction: float, on_progress: ProgressFn | None
) -> bool:
    with rt.db.session() as s:
        alive = repo.start_stage(s, job_id, stage, fraction)
    if on_progress is not None:
        on_progress(stage, fraction)
    return alive


def _request(kind: str, job_request: dict[str, Any]) -> GenerateRequest | EditRequest:
    if kind == "edit":
        return EditRequest.model_validate(job_request)
    return GenerateRequest.model_validate(job_request)


def _generation(
    request: GenerateRequest | EditRequest, edit: dict[str, Any] | None
) -> tuple[str, dict[str, Any], int]:
    """(generator, its config, seed) for the job's parts; an edit's part operations may
    name their own generator and seed."""
    if edit is not None and edit.get("generator") not in (None, request.generator):
        return str(edit["generator"]), {}, int(edit.get("seed", request.seed))
    seed = int(edit.get("seed", request.seed)) if edit is not None else request.seed
    return request.generator, request.generator_config, seed


def put_blob(rt: Runtime, data: bytes, media_type: str) -> BlobRef:
    ref = rt.blobs.put(data, media_type)
    with rt.db.session() as s:
        repo.record_blob(s, ref)
    return ref


def part_id(job_id: uuid.UUID, index: int) -> str:
    """The stable id of the part a job made at ``index`` (the same on a re-run)."""
    return uuid.uuid5(job_id, f"part-{index}").hex


# -- plan ---------------------------------------------------------------------------------


def _since(started: float | None) -> float:
    return time.perf_counter() - started if started is not None else 0.0


def plan(
    rt: Runtime,
    job_id: uuid.UUID,
    on_progress: ProgressFn | None = None,
    started: float | None = None,
) -> list[int] | None:
    """Load and validate the prompt (lift it; for an edit, decide what is kept), segment
    what must be generated, store the parts. Returns the batch numbers: ``[]`` when nothing
    is to be generated (an edit that only removes parts) and finalize comes next, None when
    the job is finished already (a redelivered message) or gone (canceled, then deleted
    with its asset) and nothing comes next.

    Re-running plan for the same job rewrites the same part rows (blobs are
    content-addressed), so a redelivered message is harmless.
    ``started`` (a perf_counter reading at task start) lets the task's wall time be recorded.
    """
    from worker.pipeline.stages import cloud_to_npz, make_batches

    with rt.db.session() as s:
        try:
            job = repo.get_job(s, job_id)
        except NotFound:  # canceled, then deleted with its asset, before its plan ran
            return None
        if JobState(job.status).finished:
            return None
        if job.cancel_requested:
            repo.cancel_job(s, job_id)
            return None
        request = _request(job.kind, job.request)
        base_id = job.base_version_id
        attempts = job.attempts + 1
        if not repo.start_stage(s, job_id, Stage.load, 0.0, new_attempt=True):
            return None
    if attempts > rt.settings.max_attempts:
        raise GenerationFailed(
            f"gave up after {attempts - 1} attempts: the job's first task was delivered "
            f"{attempts} times (each earlier delivery lost its worker or was requeued); "
            f"the limit is MESHRAG_MAX_ATTEMPTS={rt.settings.max_attempts}",
            stage=Stage.load,
        )
    if on_progress is not None:
        on_progress(Stage.load, 0.0)
    edit_record: dict[str, Any] | None = None
    presegmented: IntArray | None = None
    if isinstance(request, EditRequest):
        from worker.edits import plan_edit

        if base_id is None:
            raise MeshragError(f"edit job {job_id} has no base version")
        edit = plan_edit(rt, job_id, request, base_id)
        cloud, edit_record = edit.cloud, edit.record
        presegmented = edit.presegmented
        stage_seconds, lift_record, lift_refs = edit.stage_seconds, edit.lift_record, edit.blobs
    else:
        cloud, stage_seconds, lift_record, lift_refs = load_prompt(
            rt,
            job_id,
            request.prompt,
            request.lifter,
            request.lifter_config,
            request.seed,
            on_progress,
        )

    rows: list[dict[str, Any]] = []
    seg_ref: BlobRef | None = None
    batches: list[list[int]] = []
    if cloud is not None:
        _progress(rt, job_id, Stage.segment, 0.0, on_progress)
        t0 = time.perf_counter()
        labels = _segment(request, cloud, presegmented)
        stage_seconds[Stage.segment] = time.perf_counter() - t0
        # One blob holds the cloud and its labels; each part row names its segment in it.
        seg_ref = rt.blobs.put(cloud_to_npz(cloud, labels), "application/x-npz")
        segments, counts = np.unique(labels, return_counts=True)
        batches = make_batches(len(segments), request.batch_size)
        gen_name, gen_config, gen_seed = _generation(request, edit_record)
        pool = pool_key(gen_name, gen_config)
        rows = [
            {
                "index": i,
                "batch": b,
                "segment": int(segments[i]),
                "point_count": int(counts[i]),
                "points_key": seg_ref.key,
                "pool": pool,
                "seed": gen_seed + i,
            }
            for b, members in enumerate(batches)
            for i in members
        ]
    with rt.db.session() as s:
        # the job's row before its blobs and parts (storage.repo's lock order): a
        # redelivered plan rewriting them waits for a generator call writing the first
        # plan's, not a deadlock
        repo.add_seconds(
            s,
            job_id,
            stages=stage_seconds,
            tasks={"plan": _since(started)},
            segmentation_key=seg_ref.key if seg_ref else None,
            lift=lift_record,
            edit=edit_record,
            stage=Stage.generate.value if rows else Stage.retrieve.value,
            progress=0.0,
        )
        repo.record_blobs(s, [*([seg_ref] if seg_ref else []), *lift_refs])
        repo.add_parts(s, job_id, rows)
    if on_progress is not None:
        on_progress(Stage.segment, 1.0)
    return list(range(len(batches)))


def load_prompt(
    rt: Runtime,
    job_id: uuid.UUID,
    prompt: PointCloudPrompt | ImagePrompt | TextPrompt,
    lifter: str | None,
    lifter_config: dict[str, Any],
    seed: int,
    on_progress: ProgressFn | None = None,
) -> tuple[PointCloud, dict[str, float], dict[str, Any] | None, list[BlobRef]]:
    """A prompt's cloud: read, or lifted from images or text (a generate job's prompt, an
    edit's guidance). Returns (cloud, stage seconds, lift record, blobs written)."""
    from worker.pipeline.io import CloudLimits, read_prompt
    from worker.pipeline.stages import prepare_cloud

    t0 = time.perf_counter()
    if isinstance(prompt, PointCloudPrompt):
        limits = CloudLimits(
            max_points=rt.settings.max_points, max_bytes=rt.settings.max_prompt_bytes
        )
        cloud = read_prompt(
            rt.blobs.get(prompt.blob),
            prompt.format,
            sample_points=prompt.sample_points,
            seed=seed,
            limits=limits,
        )
        cloud = prepare_cloud(cloud, prompt.sample_points, seed)
        return cloud, {Stage.load: time.perf_counter() - t0}, None, []
    images = [rt.blobs.get(v.blob) for v in prompt.views] if prompt.kind == "image" else None
    seconds: dict[str, float] = {Stage.load: time.perf_counter() - t0}
    _progress(rt, job_id, Stage.lift, 0.0, on_progress)
    t0 = time.perf_counter()
    cloud, lift_record, lift_refs = _lift(rt, prompt, lifter, lifter_config, seed, images)
    seconds[Stage.lift] = time.perf_counter() - t0
    return cloud, seconds, lift_record, lift_refs


def _segment(
    request: GenerateRequest | EditRequest, cloud: PointCloud, presegmented: IntArray | None
) -> IntArray:
    """Labels for the cloud: the segmenter's, or the given ones where they are ≥ 0 and the
    segmenter's (shifted past them) on the points labelled −1 (an edit's added region)."""
    from worker.pipeline.segment import SEGMENTERS

    segmenter = SEGMENTERS.cached(request.segmenter, request.segmenter_config)
    if presegmented is None:
        return np.asarray(segmenter.segment(cloud, request.seed), dtype=np.int64)
    labels = np.asarray(presegmented, dtype=np.int64).copy()
    todo = labels < 0
    if todo.any():
        offset = int(labels.max()) + 1 if (~todo).any() else 0
        sub = np.asarray(segmenter.segment(cloud.subset(todo), request.seed), dtype=np.int64)
        labels[todo] = sub + offset
    return labels


def _lift(
    rt: Runtime,
    prompt: ImagePrompt | TextPrompt,
    lifter_name: str | None,
    lifter_config: dict[str, Any],
    seed: int,
    images: list[bytes] | None,
) -> tuple[PointCloud, dict[str, Any], list[BlobRef]]:
    """Lift an image or text prompt; store the prompt, the structure and the sampled cloud.

    Returns (the prompt cloud, the job's ``lift`` record, the blobs written). A bad image
    or a text the lifter cannot use is the prompt's fault: InvalidPrompt at stage lift.
    """
    from worker.pipeline.lift import lifter_for
    from worker.pipeline.lift.images import ImageLimits
    from worker.pipeline.lift.views import lift
    from worker.pipeline.samples import sample_surface, write_ply
    from worker.pipeline.stages import prepare_cloud

    lifter = lifter_for(prompt.kind, lifter_name).name
    limits = ImageLimits.within(rt.settings.max_prompt_bytes)
    try:
        lifted = lift(prompt, lifter, lifter_config, seed, images, limits)
    except ValueError as exc:
        raise InvalidPrompt(str(exc), stage=Stage.lift) from exc
    cloud = sample_surface(lifted.world_surface(), prompt.sample_points, seed)
    cloud = prepare_cloud(cloud, prompt.sample_points, seed)
    prompt_json = json.dumps(prompt.model_dump(mode="json"), sort_keys=True).encode()
    prompt_ref, structure_ref, cloud_ref = put_many(
        rt.blobs,
        [
            (prompt_json, "application/json"),
            (lifted.structure.to_npz(), "application/x-npz"),
            (write_ply(cloud), "application/x-ply"),
        ],
    )
    record = {
        "lifter": lifter,
        "prompt": prompt_ref.model_dump(mode="json"),
        "images": [v.blob.model_dump(mode="json") for v in getattr(prompt, "views", [])],
        "structure": structure_ref.model_dump(mode="json"),
        "cloud": cloud_ref.model_dump(mode="json"),
        "resolution": lifted.structure.resolution,
        "voxels": len(lifted.structure),
        "to_world": lifted.to_world,
        "meta": dict(lifted.meta),
    }
    return cloud, record, [prompt_ref, structure_ref, cloud_ref]


# -- generate -----------------------------------------------------------------------------


def _segmentation(rt: Runtime, key: str) -> tuple[PointCloud, IntArray]:
    """The cloud a job segmented and its labels, from its segmentation blob."""
    from worker.pipeline.stages import cloud_from_npz

    cloud, labels = cloud_from_npz(rt.blobs.get(key))
    if labels is None:
        raise MeshragError(f"segmentation blob {key} has no labels")
    return cloud, labels


def _part_clouds(
    rt: Runtime,
    parts: list[tuple[int, str]],
    loaded: dict[str, tuple[PointCloud, IntArray]] | None = None,
) -> list[PointCloud]:
    """(segment label, segmentation blob key) per part -> that segment's points. Each
    blob is read once, into ``loaded`` (give a dict to keep the segmentations read)."""
    loaded = {} if loaded is None else loaded
    out = []
    for segment, key in parts:
        if key not in loaded:
            loaded[key] = _segmentation(rt, key)
        cloud, labels = loaded[key]
        out.append(cloud.subset(labels == segment))
    return out


def pool_key(generator: str, config: dict[str, Any]) -> str:
    """Which parts may share a generator call: same generator, same config."""
    return json.dumps([generator, config], sort_keys=True, separators=(",", ":"))


def worker_name() -> str:
    """This process, as claims record it: ``host:pid``."""
    import socket

    return f"{socket.gethostname()}:{os.getpid()}"


def generate_batch(
    rt: Runtime,
    job_id: uuid.UUID,
    batch: int,
    on_progress: ProgressFn | None = None,
    started: float | None = None,
    *,
    fill: bool | None = None,
) -> dict[str, Any]:
    """Generate every open part of one batch of the job, returning when none is open.

    Each generator call claims its parts (:func:`storage.repo.claim_parts`): the batch's
    pending parts, and with ``fill`` (default: ``MESHRAG_CROSS_JOB``, on with a broker)
    other jobs' waiting parts of the same generator and config, up to the job's batch size
    (cross-job batching). A batch that is not full waits once, ``MESHRAG_BATCH_FLUSH_MS``,
    when other jobs are still being planned. Results go to each part's own job; a part's
    seed is its own (job seed + part index), so its mesh does not depend on the batch.
    Parts of this batch that another worker holds are waited for; when that worker stops
    renewing its lease (``MESHRAG_PART_LEASE_S``: it was killed) they are taken over.

    Never raises for a bad part: a part's failure is recorded on its row and in the
    returned ``{"batch", "status", "parts"}`` dict; the finalizer decides what it means.
    """
    from datetime import timedelta

    from storage.models import utcnow

    fill = rt.settings.cross_job_batching if fill is None else fill
    lease = timedelta(seconds=rt.settings.part_lease_s)
    worker = worker_name()

    def claim_more(
        s: Any, claim: uuid.UUID, own: bool = True, room: int | None = None
    ) -> list[repo.ClaimedPart]:
        """The batch's takeable parts (``own``), then others' with ``fill``, to ``room``."""
        return repo.claim_parts(
            s,
            job_id=job_id,
            batch=batch if own else None,
            pool=pool,
            limit=limit if room is None else room,
            claim=claim,
            worker=worker,
            lease_cutoff=utcnow() - lease,
            fill=fill or not own,
        )

    def settle(
        s: Any, stages: dict[str, float] | None = None
    ) -> tuple[dict[str, Any] | None, bool, float]:
        return _settle(s, job_id, batch, started, utcnow() - lease, stages)

    claim = uuid.uuid4()
    with rt.db.session() as s:
        try:
            job = repo.get_job(s, job_id)
        except NotFound:  # canceled, then deleted with its asset, before the batch began
            return _skipped(batch)
        stopped = _stopped(s, job_id, job.status, job.cancel_requested, batch)
        if stopped is not None:
            return stopped
        request = _request(job.kind, job.request)
        gen_name, gen_config, gen_seed = _generation(request, job.edit)
        pool = pool_key(gen_name, gen_config)
        limit = request.batch_size
        claimed = claim_more(s, claim)
        checked = fill and 0 < len(claimed) < limit
        wait = checked and _worth_waiting(rt, s)
    while True:
        if wait:  # other jobs' parts are about to arrive: wait, once per task
            wait = False
            time.sleep(rt.settings.batch_flush_s)
            with rt.db.session() as s:
                claimed += claim_more(s, claim, own=False, room=limit - len(claimed))
        if claimed:
            result, takeable, progress = _generate_claimed(
                rt, claim, claimed, gen_name, gen_config, gen_seed, own_job=job_id, settle=settle
            )
            if on_progress is not None:
                on_progress(Stage.generate, progress)
        else:
            with rt.db.session() as s:
                result, takeable, _ = settle(s)
        if result is not None:
            return result
        if not takeable:  # another worker generates them now: wait for it (or its lease)
            time.sleep(min(0.25, rt.settings.part_lease_s / 10))
        claim = uuid.uuid4()
        with rt.db.session() as s:
            claimed = claim_more(s, claim)
            if fill and not checked and 0 < len(claimed) < limit:  # asked once per task
                checked = True
                wait = _worth_waiting(rt, s)


def _skipped(batch: int) -> dict[str, Any]:
    """The batch task's result when its job finished, or no longer exists (deleted)."""
    return {"batch": batch, "status": "skipped", "parts": []}


def _stopped(
    s: Any, job_id: uuid.UUID, status: str, cancel_requested: bool, batch: int
) -> dict[str, Any] | None:
    """The batch task's result when its job finished (``skipped``) or is to stop
    (``canceled``, which this marks), else None: generate on."""
    if JobState(status).finished:
        return _skipped(batch)
    if cancel_requested:
        repo.cancel_job(s, job_id)
        return {"batch": batch, "status": "canceled", "parts": []}
    return None


def _settle(
    s: Any,
    job_id: uuid.UUID,
    batch: int,
    started: float | None,
    lease_cutoff: Any,
    stages: dict[str, float] | None = None,
) -> tuple[dict[str, Any] | None, bool, float]:
    """Where the job's batch stands, and the job's ``stages`` seconds (a generator call's
    share), its progress and — once the batch is closed — the task's seconds written in
    one UPDATE. Returns (the task's result once no part of the batch is open, or the job
    finished or was canceled, else None; whether an open part may be taken now; the job's
    generation progress). Locks the job's row, then reads its parts
    (:func:`storage.repo.job_parts`)."""
    try:
        state = repo.job_parts(s, job_id)
    except NotFound:  # canceled, then deleted with its asset, while the batch ran
        return _skipped(batch), False, 1.0
    stopped = _stopped(s, job_id, state.status, state.cancel_requested, batch)
    if stopped is not None:
        if stages:
            repo.add_seconds(s, job_id, stages=stages, base=state.seconds)
        return stopped, False, state.progress
    rows = [p for p in state.parts if p.batch == batch]
    open_parts = [p for p in rows if p.status in repo.OPEN]
    result: dict[str, Any] | None = None
    tasks: dict[str, float] | None = None
    if not open_parts:
        tasks = {"generate": _since(started)}
        result = _batch_result(
            batch,
            {p.index: {"status": p.status, "mesh_key": p.mesh_key, "error": p.error} for p in rows},
        )
    if stages or tasks:
        repo.add_seconds(
            s, job_id, stages=stages, tasks=tasks, base=state.seconds, progress=state.progress
        )
    takeable = any(
        p.status == "pending" or as_utc(p.claimed_at or lease_cutoff) < lease_cutoff
        for p in open_parts
    )
    return result, takeable, state.progress


def _worth_waiting(rt: Runtime, s: Any) -> bool:
    """Whether a call that is not full should wait ``batch_flush_s`` for more parts: when
    jobs are being planned now (their parts are about to arrive). Asked in the claim's
    own transaction, at the task's first call that is not full."""
    from datetime import timedelta

    from storage.models import utcnow

    if rt.settings.batch_flush_s <= 0:
        return False
    recent = utcnow() - timedelta(seconds=max(rt.settings.part_lease_s, 10.0))
    return repo.planning_jobs(s, recent) > 0


class _LeaseRenewer(ProcessThread):
    """Renews the leases of the claims this process holds, every third of the lease, from
    one thread (a killed worker stops renewing, and its parts are taken over). One thread
    per process, started on first use and after a fork, instead of one per generator call
    (starting and joining a thread cost 1 ms per call)."""

    name = "meshrag-lease"

    def reset(self) -> None:
        super().reset()
        self.lock = threading.Lock()
        self.wake = threading.Event()
        self.held: dict[uuid.UUID, tuple[Runtime, float]] = {}  # claim -> (rt, next due)

    @contextmanager
    def hold(self, rt: Runtime, claim: uuid.UUID) -> Iterator[None]:
        """Keep ``claim``'s lease renewed while the block runs."""
        self.start()
        with self.lock:
            self.held[claim] = (rt, time.monotonic() + rt.settings.part_lease_s / 3)
        self.wake.set()
        try:
            yield
        finally:
            with self.lock:
                self.held.pop(claim, None)

    def _run(self) -> None:
        while True:
            with self.lock:
                now = time.monotonic()
                due = [(c, rt) for c, (rt, t) in self.held.items() if t <= now]
                for claim, rt in due:
                    self.held[claim] = (rt, now + rt.settings.part_lease_s / 3)
                wait = min((t for _, t in self.held.values()), default=now + 60.0) - now
            for claim, rt in due:
                try:
                    with rt.db.session() as s:
                        repo.renew_claim(s, claim)
                except Exception:  # the next renewal tries again; the lease is 3 intervals
                    log.warning("could not renew claim %s", claim, exc_info=True)
            self.wake.wait(max(0.0, wait))
            self.wake.clear()


_renewer = _LeaseRenewer()


def _generate_claimed(
    rt: Runtime,
    claim: uuid.UUID,
    claimed: list[repo.ClaimedPart],
    gen_name: str,
    gen_config: dict[str, Any],
    gen_seed: int,
    *,
    own_job: uuid.UUID,
    settle: Callable[[Any, dict[str, float] | None], T],
) -> T:
    """One generator call on the claimed parts (of one or several jobs), results written
    to each part's row; every job in the call gets its share of the seconds and its
    progress. ``own_job`` (the task's job, in the call or not) is left to
    ``settle(session, its seconds or None)``, called in the same transaction after the
    writes; its value is returned. The jobs' rows are locked in one order (by id), so two
    workers whose calls share jobs do not deadlock. The claim is given back if this fails
    before the results are written."""
    from collections import Counter

    from worker.pipeline.assemble import mesh_to_ply
    from worker.pipeline.generate import GENERATORS

    # parts that were being generated each time a worker died: never again
    give_up = {
        (p.job_id, p.index): {
            "status": "failed",
            "mesh_key": None,
            "faces": None,
            "error": f"generation was interrupted {rt.settings.max_attempts} times (its "
            "worker was lost each time); the part is given up",
            "seconds": None,
        }
        for p in claimed
        if p.attempts > rt.settings.max_attempts
    }
    todo = [p for p in claimed if (p.job_id, p.index) not in give_up]
    try:
        updates: dict[tuple[uuid.UUID, int], dict[str, Any]] = dict(give_up)
        seconds = 0.0
        blobs: list[BlobRef] = []
        if todo:
            clouds = _part_clouds(rt, [(p.segment, p.points_key) for p in todo])
            generator = GENERATORS.cached(gen_name, gen_config)
            seeds = [p.seed if p.seed is not None else gen_seed + p.index for p in todo]
            batch_error = ""
            t0 = time.perf_counter()
            with _renewer.hold(rt, claim):
                try:
                    outcomes = generator.generate(clouds, seeds)
                except Exception as exc:  # a generator that breaks its contract
                    log.exception("generator %s raised on claim %s", gen_name, claim)
                    outcomes = None
                    batch_error = f"generator {gen_name!r} raised {type(exc).__name__}: {exc}"
            seconds = time.perf_counter() - t0
            if outcomes is not None and len(outcomes) != len(clouds):
                batch_error = (
                    f"generator {gen_name!r} returned {len(outcomes)} meshes for "
                    f"{len(clouds)} parts"
                )
                outcomes = None
            good = [
                (k, o.mesh)
                for k, o in enumerate(outcomes or [])
                if o is not None and o.mesh is not None and o.mesh.n_faces > 0
            ]
            blobs = put_many(
                rt.blobs, [(mesh_to_ply(mesh), "application/x-ply") for _, mesh in good]
            )
            mesh_refs = {k: ref for (k, _), ref in zip(good, blobs, strict=True)}
            for k, p in enumerate(todo):
                outcome = outcomes[k] if outcomes is not None else None
                if k in mesh_refs and outcome is not None and outcome.mesh is not None:
                    update: dict[str, Any] = {
                        "status": "done",
                        "mesh_key": mesh_refs[k].key,
                        "faces": outcome.mesh.n_faces,
                        "error": None,
                    }
                else:
                    err = (
                        outcome.error
                        if outcome is not None and outcome.error
                        else "generator returned an empty mesh"
                        if outcome is not None
                        else batch_error
                    )
                    update = {"status": "failed", "mesh_key": None, "faces": None, "error": err}
                update["seconds"] = seconds / len(todo)
                updates[(p.job_id, p.index)] = update
        share = Counter(p.job_id for p in todo)
        after: T | None = None
        with rt.db.session() as s:
            jobs = sorted({p.job_id for p in claimed} | {own_job}, key=str)
            present = repo.lock_jobs(s, jobs)  # the jobs before their parts
            repo.record_blobs(s, blobs)
            repo.finish_claimed(s, claim, updates)
            for job in jobs:
                stages = (
                    {Stage.generate.value: seconds * share[job] / len(todo)} if share[job] else None
                )
                if job == own_job:
                    after = settle(s, stages)
                elif job in present:
                    progress = repo.generation_progress(s, job)
                    repo.add_seconds(s, job, stages=stages, progress=progress)
                else:  # canceled, then deleted with its asset, while its parts were generated
                    log.info("job %s was deleted while parts of it were generated", job)
    except BaseException:
        try:
            with rt.db.session() as s:
                repo.release_claim(s, claim)
        except Exception:  # the lease runs out instead
            log.warning("could not release claim %s", claim, exc_info=True)
        raise
    assert after is not None
    return after


def _batch_result(batch: int, updates: dict[int, dict[str, Any]]) -> dict[str, Any]:
    """The generate task's small result: ``{"batch", "status", "parts"}`` from the batch's
    part rows (status done, partial or failed)."""
    parts = [
        {"index": i, "status": u["status"], "mesh": u["mesh_key"], "error": u["error"]}
        for i, u in updates.items()
    ]
    failed = sum(r["status"] == "failed" for r in parts)
    status = "done" if failed == 0 else ("failed" if failed == len(parts) else "partial")
    return {"batch": batch, "status": status, "parts": parts}


# -- finalize -----------------------------------------------------------------------------


def finalize(
    rt: Runtime,
    job_id: uuid.UUID,
    on_progress: ProgressFn | None = None,
    started: float | None = None,
) -> JobResult | None:
    """Place every generated part, assemble the GLB, and commit the asset's next version.

    The version row, the head move and the job's success are one transaction: a failure
    anywhere leaves no version behind. Returns the job's result, or None when it ended
    without one (canceled, failed) or is gone (canceled, then deleted with its asset).
    """
    from worker.pipeline.assemble import export_scene, mesh_from_bytes
    from worker.pipeline.stages import place_part

    with rt.db.session() as s:
        try:
            job = repo.get_job(s, job_id)
        except NotFound:  # canceled, then deleted with its asset, before its finalize ran
            return None
        if JobState(job.status).finished:
            return JobResult.model_validate(job.result) if job.result else None
        if job.cancel_requested:
            repo.cancel_job(s, job_id)
            return None
        request = _request(job.kind, job.request)
        edit = job.edit
        base_id = job.base_version_id
        gen_name, _, gen_seed = _generation(request, edit)
        asset_id = job.asset_id
        rows, refs = repo.parts_with_refs(s, job_id)
        parts = [
            (
                p.index,
                p.segment,
                p.point_count,
                p.points_key,
                p.mesh_key,
                p.status,
                p.error,
                p.faces,
            )
            for p in rows
        ]
        still_open = [p[0] for p in parts if p[5] in repo.OPEN]
        if still_open:
            raise PartsStillOpen(
                f"job {job_id}: parts {still_open[:8]} are still being generated; "
                "finalize waits for them"
            )
        seg_key = job.segmentation_key
        lift_record = job.lift
        wanted = [p[4] for p in parts if p[4]] + ([seg_key] if seg_key else [])
        # a key the join did not find (no parts, or unrecorded): asked for, or NotFound
        refs.update(repo.blob_refs(s, [k for k in wanted if k not in refs]))
        seg_ref = refs[seg_key] if seg_key else None
        if asset_id is None:
            raise MeshragError(f"job {job_id} has no asset")
        # a generation that failed fails the job before it is shown as retrieving
        kept = [PartManifest.model_validate(k) for k in (edit or {}).get("kept", [])]
        if not parts and not kept:
            raise GenerationFailed("segmentation produced no parts", stage=Stage.generate)
        ok = [p for p in parts if p[5] == "done" and p[4]]
        failed = [p for p in parts if p not in ok]
        total_points = sum(p[2] for p in parts)
        failed_points = sum(p[2] for p in failed)
        if parts and (not ok or failed_points > MAX_FAILED_POINT_SHARE * total_points):
            detail = "; ".join(f"part {p[0]}: {p[6] or p[5]}" for p in failed[:5])
            raise GenerationFailed(
                f"{len(failed)} of {len(parts)} parts failed to generate "
                f"({failed_points} of {total_points} points): {detail}",
                stage=Stage.generate,
            )
        repo.start_stage(s, job_id, Stage.retrieve, 0.0)

    if on_progress is not None:
        on_progress(Stage.retrieve, 0.0)
    placed = []
    part_meshes = []  # in the generator's frame, as the part blobs hold them
    manifests: list[PartManifest] = []
    retrieve_seconds: list[float] = []
    segmentations: dict[str, tuple[PointCloud, IntArray]] = {}
    clouds = _part_clouds(rt, [(p[1], p[3]) for p in ok], segmentations)
    for n, (index, segment, count, _, mesh_key, _, _, faces) in enumerate(ok):
        assert mesh_key is not None
        mesh = mesh_from_bytes(rt.blobs.get(mesh_key))
        cloud = clouds[n]
        t0 = time.perf_counter()
        pose, world = place_part(mesh, cloud, seed=gen_seed + index)
        retrieve_seconds.append(time.perf_counter() - t0)
        placed.append(world)
        part_meshes.append(mesh)
        manifests.append(
            PartManifest(
                part_id=part_id(job_id, index),
                index=index,
                mesh=refs[mesh_key],
                transform=pose.final.tolist(),
                segment=segment,
                points=count,
                generator=gen_name,
                seed=gen_seed + index,
                faces=int(faces or mesh.n_faces),
                icp_fitness=pose.fitness,
                icp_rmse=pose.rmse,
            )
        )
        if on_progress is not None and n % 4 == 3:
            on_progress(Stage.retrieve, (n + 1) / len(ok))

    # faces no prompt point supports (caps where parts meet) are dropped; a pruned part is
    # stored again (its blob is written with the GLB), so the manifest is what the GLB holds
    t0 = time.perf_counter()
    pruned_blobs: list[tuple[bytes, str]] = []
    if placed and seg_key and request.prune > 0:
        from storage.blobs import blob_key
        from worker.pipeline.assemble import mesh_to_ply
        from worker.pipeline.prune import keep_faces, supported_faces

        if seg_key not in segmentations:
            segmentations[seg_key] = _segmentation(rt, seg_key)
        prompt_cloud, _ = segmentations[seg_key]
        for n, keep in enumerate(supported_faces(placed, prompt_cloud.points, request.prune)):
            if keep is None:
                continue
            kept_mesh = keep_faces(part_meshes[n], keep)
            placed[n] = keep_faces(placed[n], keep)
            data = mesh_to_ply(kept_mesh)
            pruned_blobs.append((data, "application/x-ply"))
            ref = BlobRef(key=blob_key(data), size=len(data), media_type="application/x-ply")
            manifests[n] = manifests[n].model_copy(
                update={
                    "mesh": ref,
                    "faces": kept_mesh.n_faces,
                    "pruned_faces": int(np.count_nonzero(~keep)),
                }
            )
    t_prune = time.perf_counter() - t0

    if kept:  # an edit: the kept parts first, by reference, placed by their new transforms
        from worker.pipeline.assemble import place

        kept_placed = [
            place(mesh_from_bytes(rt.blobs.get(k.mesh)), np.asarray(k.transform, np.float64))
            for k in kept
        ]
        start = max(k.index for k in kept) + 1
        manifests = kept + [m.model_copy(update={"index": start + m.index}) for m in manifests]
        placed = kept_placed + placed

    # assemble and store take milliseconds: reported to the callback, not written as stages
    if on_progress is not None:
        on_progress(Stage.assemble, 0.0)
    t0 = time.perf_counter()
    glb = export_scene(placed, "glb", names=[f"part_{m.index:03d}" for m in manifests])
    t_assemble = time.perf_counter() - t0

    if on_progress is not None:
        on_progress(Stage.store, 0.0)
    t0 = time.perf_counter()
    faces_total = sum(m.n_faces for m in placed)
    vertices_total = sum(len(m.vertices) for m in placed)

    written: list[BlobRef] = []

    def write_blobs(number: int, parent: int | None) -> tuple[BlobRef, BlobRef]:
        manifest = VersionManifest(
            asset_id=asset_id,
            version=number,
            parent_version=parent,
            job_id=job_id,
            segmenter=request.segmenter,
            generator=request.generator,
            seed=request.seed,
            segmentation=seg_ref,
            **_manifest_prompt(request, lift_record),
            base_version=edit["base_version"] if edit else None,
            edit=_edit_summary(edit, len(manifests) - len(kept)) if edit else None,
            parts=manifests,
        )
        data = json.dumps(manifest.model_dump(mode="json"), sort_keys=True).encode()
        # one batch: pruned parts, the GLB and the manifest are flushed to disk together
        written[:] = put_many(
            rt.blobs,
            [*pruned_blobs, (glb, "model/gltf-binary"), (data, "application/json")],
        )[-2:]
        return written[0], written[1]

    stage_seconds: dict[str, float] = {
        Stage.retrieve: sum(retrieve_seconds),
        Stage.assemble: t_prune + t_assemble,  # pruning, then the GLB
    }
    with rt.db.session() as s:
        # a second finalizer of this job (redelivered, requeued) waits here, then stops
        so_far = repo.lock_unfinished(s, job_id)
        if so_far is None:
            done = repo.get_job(s, job_id).result
            return JobResult.model_validate(done) if done else None
        stats = {
            "parts": len(placed),
            "faces": faces_total,
            "vertices": vertices_total,
            "failed_parts": [p[0] for p in failed],
            "retrieve_ms_median": 1000 * float(np.median(retrieve_seconds))
            if retrieve_seconds
            else 0.0,
        }
        if edit is not None:
            stats.update(kept_parts=len(kept), new_parts=len(manifests) - len(kept))
        version = repo.commit_version(
            s,
            asset_id=asset_id,
            job_id=job_id,
            write_blobs=write_blobs,
            stats=stats,
            message=request.message,
            # an edit commits only onto its base (compare-and-swap), or beside it (branch)
            expected_head=base_id if isinstance(request, EditRequest) else "any",
            branch_from=base_id if isinstance(request, EditRequest) and request.branch else None,
            also_record=[m.mesh for m in manifests if m.pruned_faces],
        )
        parent = s.get(type(version), version.parent_id) if version.parent_id else None
        t_store = time.perf_counter() - t0
        seconds = so_far.plus(
            stages={**stage_seconds, Stage.store: t_store}, tasks={"finalize": _since(started)}
        )
        all_stages = seconds.stages
        result = JobResult(
            asset_id=asset_id,
            version=version.number,
            version_id=version.id,
            parent_version=parent.number if parent else None,
            mesh=written[0],
            manifest=written[1],
            parts=len(placed),
            faces=faces_total,
            vertices=vertices_total,
            stage_seconds=all_stages,
        )
        repo.finish_job(
            s,
            job_id,
            result.model_dump(mode="json"),
            stage_seconds=seconds.stages,
            task_seconds=seconds.tasks,
        )
    if on_progress is not None:
        on_progress(Stage.store, 1.0)
    return result


def _edit_summary(edit: dict[str, Any], new_parts: int) -> dict[str, Any]:
    """What a version's manifest says about the edit that made it."""
    keys = (
        "guidance",
        "alignment",
        "alignment_start",
        "alignment_residual",
        "explained",
        "guidance_points",
        "explained_points",
        "residual_points",
        "removed",
        "regenerated",
        "added_points",
        "base_hull_points",
        "base_hull_used",
    )
    return {k: edit[k] for k in keys if k in edit} | {
        "kept": [k["part_id"] for k in edit.get("kept", [])],
        "new_parts": new_parts,
    }


def _manifest_prompt(
    request: GenerateRequest | EditRequest, lift: dict[str, Any] | None
) -> dict[str, Any]:
    """The manifest's prompt fields: the cloud's blob, or what the prompt was lifted to."""
    prompt = request.prompt if isinstance(request, GenerateRequest) else request.guidance
    if isinstance(prompt, PartOps):
        return {"prompt": None, "prompt_kind": "parts"}
    if isinstance(prompt, PointCloudPrompt) or lift is None:
        return {"prompt": getattr(prompt, "blob", None), "prompt_kind": prompt.kind}
    return {
        "prompt": BlobRef.model_validate(lift["prompt"]),
        "prompt_kind": prompt.kind,
        "images": [BlobRef.model_validate(b) for b in lift.get("images", [])],
        "lifter": lift["lifter"],
        "structure": BlobRef.model_validate(lift["structure"]),
        "cloud": BlobRef.model_validate(lift["cloud"]),
    }


# -- cancellation and the reaper ---------------------------------------------------------


def cancel(rt: Runtime, job_id: uuid.UUID) -> str:
    """Ask a job to stop: queued jobs end CANCELED at once, running ones at their next
    stage or batch (no version is made). Returns the state now."""
    with rt.db.session() as s:
        return repo.request_cancel(s, job_id)


def waits_on(rt: Runtime, job_id: uuid.UUID, status: str, stage: str | None) -> str:
    """The queue a queued or running job's next message is on: ``front`` until it is
    planned, ``gpu`` while parts are left to generate, ``finalize`` once every part is
    generated or failed (its stage still reads generate until finalize starts)."""
    if status == JobState.queued.value or stage in (None, Stage.load, Stage.lift, Stage.segment):
        return "front"
    if stage == Stage.generate and resume_with(rt, job_id) == "plan":
        return "gpu"
    return "finalize"


def orphaned(session: Any) -> dict[uuid.UUID, str]:
    """Unfinished embedded jobs whose process, on this host, has ended: job id -> runner
    (``worker.processes``). Nothing will run them."""
    from worker.processes import runner_alive, this_host

    return {
        job_id: runner
        for job_id, runner in repo.unfinished_runners(session, this_host())
        if runner_alive(runner) is False
    }


def adopt_orphan(rt: Runtime, job_id: uuid.UUID) -> bool:
    """Make this process the runner of ``job_id`` if it is an orphan (its embedded process
    ended before it finished); whether it was (then this process must run it)."""
    from worker.processes import this_runner

    runner = orphan_runner(rt, job_id)
    if runner is None:
        return False
    with rt.db.session() as s:  # of several adopters, one wins
        return repo.adopt_job(s, job_id, runner, this_runner())


def orphan_runner(rt: Runtime, job_id: uuid.UUID) -> str | None:
    """The runner of ``job_id`` if the job is an orphan (unfinished, and its embedded
    process on this host has ended: nothing will run it), else None. Changes nothing."""
    from worker.processes import runner_alive

    with rt.db.session() as s:
        job = repo.get_job(s, job_id)
        runner = job.runner
        if runner is None or JobState(job.status).finished or runner_alive(runner) is not False:
            return None
        return str(runner)


def reap(
    rt: Runtime,
    stale_after_s: float | None = None,
    requeue: Callable[[uuid.UUID], None] | None = None,
    waiting: Callable[[str], int] | None = None,
) -> list[tuple[uuid.UUID, str]]:
    """Find running jobs whose row has not moved for ``stale_after_s`` (default
    MESHRAG_STALE_AFTER_S) — their worker was lost and no message is left to redeliver.
    Each is requeued with ``requeue(job_id)`` while it has attempts left, else failed with
    a message.

    ``waiting(queue)`` is how many messages wait in a queue: a stale job whose queue
    (:func:`waits_on`) has messages waiting is behind a backlog (no worker free, or none
    running), not lost, and is left alone. A requeue that fails (the broker is down) is
    reported and leaves that job as it was; the other jobs are still handled.

    A stale job that was asked to stop is canceled.

    An embedded job whose process on this host has ended (:func:`orphaned`) is handled at
    once, however recently it moved: canceled if asked to stop, else failed, saying so.
    A running one whose process on this host still runs is left to it (``"running"``).

    Returns (job id, "requeued" | "failed" | "canceled" | "waiting" | "running" |
    "error: …") per job found."""
    from datetime import timedelta

    from storage.models import utcnow
    from worker.processes import runner_alive

    limit = rt.settings.stale_after_s if stale_after_s is None else stale_after_s
    if not 0 < limit <= MAX_STALE_AFTER_S:  # also refuses NaN; a negative one reaped all
        raise InvalidRequest(
            f"stale_after_s must be a number of seconds > 0 and at most "
            f"{MAX_STALE_AFTER_S:.0e}, got {limit}"
        )
    now = utcnow()
    cutoff = now - timedelta(seconds=limit)
    # a job that never started is given as long as max_attempts requeues take
    never_started = now - timedelta(seconds=limit * rt.settings.max_attempts)
    out: list[tuple[uuid.UUID, str]] = []
    with rt.db.session() as s:
        lost = orphaned(s)
        found = repo.stale_jobs(s, cutoff)
        found += [repo.get_job(s, j) for j in lost.keys() - {j.id for j in found}]
        stale = [
            (j.id, j.attempts, j.stage, j.status, j.created_at, j.cancel_requested, j.runner)
            for j in found
        ]
    depths: dict[str, int] = {}  # messages waiting per queue, asked once per reap
    unknown: dict[str, str] = {}  # queues the broker could not count: why
    for job_id, attempts, stage, status, created, cancel_requested, runner in stale:
        queued = status == JobState.queued.value
        if cancel_requested:  # asked to stop, and nothing runs it: stopped
            with rt.db.session() as s:
                if repo.cancel_job(s, job_id):
                    out.append((job_id, "canceled"))
            continue
        if job_id in lost:
            from worker.processes import this_runner

            info = ErrorInfo(
                code=ErrorCode.internal,
                message=f"its process ({lost[job_id]}) ended before the job finished (an "
                "embedded job runs in the process that submitted it); submit it again, with "
                "a new idempotency key, to run it",
                stage=stage,
            )
            with rt.db.session() as s:  # unless a retry adopted it meanwhile
                if repo.adopt_job(s, job_id, lost[job_id], this_runner()) and repo.fail_job(
                    s, job_id, info
                ):
                    out.append((job_id, "failed"))
            continue
        if not queued and runner is not None and runner_alive(runner):
            # a running embedded job whose process, on this host, still runs it: slow, not
            # lost (no broker could requeue it; cancel it to have it stopped)
            out.append((job_id, "running"))
            continue
        if waiting is not None:
            queue = waits_on(rt, job_id, status, stage)
            if queue not in depths and queue not in unknown:
                try:
                    depths[queue] = waiting(queue)
                except Exception as exc:  # the broker is down: say so, decide nothing
                    unknown[queue] = f"error: {type(exc).__name__}: {exc}"
            if queue in unknown:
                out.append((job_id, unknown[queue]))
                continue
            if depths[queue] > 0:
                out.append((job_id, "waiting"))
                continue
        created = as_utc(created)
        left = created > never_started if queued else attempts < rt.settings.max_attempts
        if requeue is not None and left:
            try:
                requeue(job_id)
            except Exception as exc:  # not sent: the job keeps its clock for the next reap
                out.append((job_id, f"error: {type(exc).__name__}: {exc}"))
                continue
            with rt.db.session() as s:
                repo.touch_job(s, job_id)
            out.append((job_id, "requeued"))
            continue
        where = "before it started" if queued else f"in stage {stage}"
        info = ErrorInfo(
            code=ErrorCode.internal,
            message=f"no progress for more than {limit:.0f} s {where} (its worker or its "
            f"message was lost); given up after {attempts} attempts",
            stage=stage,
        )
        with rt.db.session() as s:
            if repo.fail_job(s, job_id, info):
                out.append((job_id, "failed"))
    return out


def resume_with(rt: Runtime, job_id: uuid.UUID) -> str:
    """The task a requeued job starts again from: ``finalize`` when it has parts and all
    of them are generated or failed (what was lost is its chord's callback: a worker died
    between the last batch and sending it), else ``plan``."""
    with rt.db.session() as s:
        parts = repo.parts_of(s, job_id)
        if parts and all(p.status not in repo.OPEN for p in parts):
            return "finalize"
    return "plan"


# -- failure ------------------------------------------------------------------------------


def error_info(exc: BaseException, stage: str | None = None) -> ErrorInfo:
    if isinstance(exc, MeshragError):
        info = exc.info()
        return info if info.stage or not stage else info.model_copy(update={"stage": stage})
    if isinstance(exc, (ValueError, OSError)) and stage in (Stage.load, None):
        return ErrorInfo(code=ErrorCode.invalid_prompt, message=str(exc), stage=stage)
    return ErrorInfo(code=ErrorCode.internal, message=f"{type(exc).__name__}: {exc}", stage=stage)


def fail(rt: Runtime, job_id: uuid.UUID, exc: BaseException | ErrorInfo) -> bool:
    """Mark the job failed with a message naming the problem (no-op once finished)."""
    with rt.db.session() as s:
        try:
            stage = repo.get_job(s, job_id).stage
        except MeshragError:
            return False
        info = exc if isinstance(exc, ErrorInfo) else error_info(exc, stage)
        changed = repo.fail_job(s, job_id, info)
    if changed:
        where = f" in {info.stage}" if info.stage else ""
        log.warning("job %s failed%s: %s", job_id, where, info.message)
    return changed


__all__ = ["InvalidPrompt", "Runtime", "fail", "finalize", "generate_batch", "plan"]
