"""Thin Celery tasks: ids in, small dicts out; the work is in ``worker.service``.

plan (queue ``front``) → chord(header = generate_parts per batch on ``gpu``,
body = finalize on ``finalize``) with an error callback that marks the job failed (or,
when every part is done and only the chord's bookkeeping failed, finalizes it).
"""

from __future__ import annotations

import logging
import time
import uuid
from collections.abc import Callable
from typing import Any, TypeVar

from celery import chord
from celery.signals import after_setup_logger, worker_process_init, worker_process_shutdown

from schemas.errors import ErrorCode, ErrorInfo, MeshragError, NotFound
from schemas.jobs import JobState
from worker import service
from worker.app import TASK_FINALIZE, TASK_GENERATE, TASK_ON_ERROR, TASK_PLAN, app, task_id
from worker.service import Runtime

log = logging.getLogger("meshrag.tasks")
T = TypeVar("T")
_runtime: Runtime | None = None

#: retries of a task that met a transient error (database, broker or network down)
MAX_RETRIES = 8


def transient_errors() -> tuple[type[BaseException], ...]:
    """Errors that mean "try again soon", not "this job is bad": the database, the broker
    or the network was unavailable."""
    import redis.exceptions
    import sqlalchemy.exc

    return (
        service.PartsStillOpen,
        sqlalchemy.exc.OperationalError,
        sqlalchemy.exc.InterfaceError,
        sqlalchemy.exc.TimeoutError,
        redis.exceptions.ConnectionError,
        redis.exceptions.TimeoutError,
        ConnectionError,
        TimeoutError,
    )


def backoff(retries: int) -> float:
    """Seconds before retry number ``retries + 1``: 0.5, 1, 2, 4, … capped at 30."""
    return float(min(30.0, 0.5 * 2**retries))


def _retry_transient(task: Any, exc: BaseException) -> None:
    """Raise Celery's Retry for a transient error while retries are left."""
    if isinstance(exc, transient_errors()) and task.request.retries < MAX_RETRIES:
        log.warning(
            "%s: transient %s, retry %d in %.1f s",
            task.name,
            type(exc).__name__,
            task.request.retries + 1,
            backoff(task.request.retries),
        )
        raise task.retry(exc=exc, countdown=backoff(task.request.retries), max_retries=MAX_RETRIES)


def runtime() -> Runtime:
    """One Runtime per worker process (engines must not cross a fork)."""
    global _runtime
    if _runtime is None:
        _runtime = Runtime.from_env()
    return _runtime


@after_setup_logger.connect
def _job_logs(logger: logging.Logger | None = None, **_: Any) -> None:
    from worker.logs import configure, json_everywhere

    configure()
    if logger is not None:
        json_everywhere(logger)


@worker_process_shutdown.connect
def _send_queued_events(**_: Any) -> None:
    """A worker process that stops (recycled, shut down) right after a task's last commit
    sends that commit's job events first."""
    from worker import events

    events.flush()


@worker_process_init.connect
def _fresh_runtime_after_fork(**_: Any) -> None:
    global _runtime
    _runtime = None
    warm_up()
    preload()


#: what the stages import on their first call (numpy, scipy, trimesh, open3d, the registries)
WARM_MODULES = (
    "worker.pipeline.io",
    "worker.pipeline.stages",
    "worker.pipeline.assemble",
    "worker.pipeline.retrieve",
    "worker.pipeline.segment",
    "worker.pipeline.generate",
    "worker.pipeline.lift",
    "worker.edits",
    "open3d",
    "trimesh",
)


def warm_up() -> float:
    """Import what the stages use and open the database (checking its migrations) in this
    worker process before its first task: a new worker (scale-out) otherwise spends its
    first task's first second importing, on the CPU its neighbours need. Returns seconds."""
    import importlib

    t0 = time.perf_counter()
    for name in WARM_MODULES:
        try:
            importlib.import_module(name)
        except Exception as exc:  # a missing optional library fails its task, not the worker
            log.warning("warm-up could not import %s: %s", name, exc)
    try:
        with runtime().db.session() as s:
            s.connection()
    except Exception as exc:  # the database may come up later; tasks retry on it
        log.warning("warm-up could not reach the database: %s", exc)
    seconds = time.perf_counter() - t0
    log.info("warmed up in %.2f s", seconds)
    return seconds


def preload(spec: str | None = None) -> list[str]:
    """Build the plugins named in ``MESHRAG_PRELOAD`` (``kind:name`` items, comma-separated,
    kind one of segmenter, generator, lifter) in this worker process, once, before the first
    task: a GPU worker loads its model here, in the child, after the fork. A plugin that
    cannot be built is logged (its tasks then fail with the same message) and skipped."""
    import os

    from worker.pipeline.generate import GENERATORS
    from worker.pipeline.lift import LIFTERS
    from worker.pipeline.segment import SEGMENTERS

    registries: dict[str, Any] = {
        "segmenter": SEGMENTERS,
        "generator": GENERATORS,
        "lifter": LIFTERS,
    }
    built = []
    for item in (spec if spec is not None else os.environ.get("MESHRAG_PRELOAD", "")).split(","):
        if not item.strip():
            continue
        kind, _, name = item.strip().partition(":")
        registry = registries.get(kind)
        if registry is None or not name:
            log.error(
                "MESHRAG_PRELOAD item %r: expected kind:name, kind one of %s",
                item,
                list(registries),
            )
            continue
        t0 = time.perf_counter()
        try:
            registry.cached(name)
        except Exception as exc:
            log.error("could not preload %s %s: %s", kind, name, exc)
            continue
        log.info("preloaded %s %s in %.1f s", kind, name, time.perf_counter() - t0)
        built.append(f"{kind}:{name}")
    return built


def _or_fail(
    task: Any, job_id: str, what: str, call: Callable[[Runtime, uuid.UUID], T]
) -> tuple[bool, T | None]:
    """Run a stage: (True, its value); on a transient error retry the task with backoff;
    on any other error (or retries spent) mark the job failed with the reason and return
    (False, None).

    Bad input (a MeshragError) is the job's failure, not the worker's: no traceback logged.
    """
    from worker.logs import job_context

    jid = uuid.UUID(job_id)
    rt = runtime()
    try:
        with job_context(job_id):
            return True, call(rt, jid)
    except Exception as exc:
        with job_context(job_id):  # the retry warning and the traceback name the job too
            _retry_transient(task, exc)
            service.fail(rt, jid, exc)
            if not isinstance(exc, MeshragError):
                log.exception("%s failed for job %s", what, job_id)
        return False, None


@app.task(name=TASK_PLAN, bind=True)
def plan(self: Any, job_id: str) -> dict[str, Any]:
    started = time.perf_counter()
    ok, batches = _or_fail(
        self, job_id, "plan", lambda rt, jid: service.plan(rt, jid, started=started)
    )
    if not ok:
        return {"job": job_id, "status": "failed"}
    if batches is None:
        return {"job": job_id, "status": "skipped"}
    priority = self.request.delivery_info.get("priority") if self.request.delivery_info else None
    options = {"priority": priority} if priority is not None else {}
    body = _finalize_signature(job_id, **options)
    if not batches:  # an edit that generates nothing (it only removes parts): finalize alone
        body.apply_async()
        return {"job": job_id, "status": "planned", "batches": 0}
    header = [
        generate_parts.si(job_id, b).set(task_id=task_id(job_id, f"generate{b}"), **options)
        for b in batches
    ]
    chord(header)(body)
    return {"job": job_id, "status": "planned", "batches": len(batches)}


@app.task(name=TASK_GENERATE, bind=True)
def generate_parts(self: Any, job_id: str, batch: int) -> dict[str, Any]:
    """Never raises for a bad part; a transient error retries the batch. Any other error
    (a generator that cannot be built, a bug) fails the job with its own message here,
    then fails the chord (whose error callback would only name the chord's dependency)."""
    from worker.logs import job_context

    started = time.perf_counter()
    try:
        with job_context(job_id):
            return service.generate_batch(runtime(), uuid.UUID(job_id), batch, started=started)
    except Exception as exc:
        with job_context(job_id):
            _retry_transient(self, exc)
            service.fail(runtime(), uuid.UUID(job_id), exc)
        raise


@app.task(name=TASK_FINALIZE, bind=True)
def finalize(self: Any, job_id: str) -> dict[str, Any]:
    started = time.perf_counter()
    ok, result = _or_fail(
        self, job_id, "finalize", lambda rt, jid: service.finalize(rt, jid, started=started)
    )
    if not ok:
        return {"job": job_id, "status": "failed"}
    if result is None:
        return {"job": job_id, "status": "skipped"}
    return {
        "job": job_id,
        "status": "succeeded",
        "version": result.version,
        "mesh": result.mesh.key,
        "manifest": result.manifest.key,
    }


def _finalize_instead(job_id: uuid.UUID, exc: BaseException | None) -> bool:
    """Whether the chord's failure is only its bookkeeping: a ChordError (a header task
    failed, as far as the result backend knows) while the job is unfinished and every part
    is generated or failed (the task's result could not be stored, Redis restarting). Then
    finalize is sent, counted as an attempt (so a finalize that keeps failing ends the job
    at MESHRAG_MAX_ATTEMPTS, not in a loop), and True returned. A failure of finalize
    itself (its time limit) is not bookkeeping: False, the job fails."""
    from celery.exceptions import ChordError

    from storage import repo

    rt = runtime()
    with rt.db.session() as s:
        try:
            job = repo.get_job(s, job_id)
        except NotFound:
            return True  # it finished, and was deleted with its asset: nothing to end
        if JobState(job.status).finished:
            return True  # a task already ended it, with its own message
        if not isinstance(exc, ChordError) or job.attempts >= rt.settings.max_attempts:
            return False
    if service.resume_with(rt, job_id) != "finalize":
        return False
    with rt.db.session() as s:
        repo.touch_job(s, job_id, count_attempt=True)
    log.warning("chord of job %s failed (%s) with every part settled: finalizing", job_id, exc)
    _finalize_signature(str(job_id)).apply_async()
    return True


def _finalize_signature(job_id: str, **options: Any) -> Any:
    """The job's finalize task, its error callback linked (a failure still ends the job)."""
    body = finalize.si(job_id).set(task_id=task_id(job_id, "finalize"), **options)
    return body.on_error(on_chord_error.s(job_id))


@app.task(name=TASK_ON_ERROR)
def on_chord_error(
    request: Any, exc: BaseException | None = None, traceback: Any = None, job_id: str | None = None
) -> None:
    """Called when a header task or the body raised: the job ends failed, with the reason,
    unless the work is all done and only the chord's bookkeeping failed (then finalize is
    sent: :func:`_finalize_instead`)."""
    if job_id is None:  # called old-style with (task_id, job_id)
        job_id = exc if isinstance(exc, str) else None
        exc = None
    if job_id is None:
        return
    if _finalize_instead(uuid.UUID(job_id), exc):
        return
    message = f"{type(exc).__name__}: {exc}" if exc is not None else "a chord task failed"
    service.fail(
        runtime(),
        uuid.UUID(job_id),
        ErrorInfo(code=ErrorCode.internal, message=message, stage="generate"),
    )
