"""Embedded mode: the same stage functions as the Celery tasks, run in-process.

No broker, no services: SQLite and a local blob directory by default. Jobs run one at a
time on a background thread so ``submit`` still returns a job id at once.
"""

from __future__ import annotations

import logging
import os
import threading
import time
import uuid
from concurrent.futures import Future, ThreadPoolExecutor

from worker import service
from worker.service import ProgressFn, Runtime

log = logging.getLogger("meshrag.embedded")


def run_job(rt: Runtime, job_id: uuid.UUID, on_progress: ProgressFn | None = None) -> None:
    """plan → generate every batch → finalize, marking the job failed on any error."""
    try:
        batches = service.plan(rt, job_id, on_progress, started=time.perf_counter())
        if batches is None:  # finished already
            return
        for batch in batches:
            service.generate_batch(rt, job_id, batch, on_progress, started=time.perf_counter())
        service.finalize(rt, job_id, on_progress, started=time.perf_counter())
    except BaseException as exc:
        service.fail(rt, job_id, exc)
        if not isinstance(exc, Exception):
            raise
        log.debug("job %s failed", job_id, exc_info=True)


class EmbeddedExecutor:
    """One worker thread per process; non-daemon, so a script's jobs finish before exit."""

    _lock = threading.Lock()
    _pool: ThreadPoolExecutor | None = None

    def __init__(self, rt: Runtime) -> None:
        self.rt = rt

    @classmethod
    def _executor(cls) -> ThreadPoolExecutor:
        with cls._lock:
            if cls._pool is None:
                cls._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="meshrag-job")
            return cls._pool

    def submit(self, job_id: uuid.UUID) -> Future[None]:
        return self._executor().submit(run_job, self.rt, job_id)

    @classmethod
    def _forget_after_fork(cls) -> None:
        """In a forked child: the parent's pool is gone with its thread (a pool whose one
        thread exists never starts another, so the child's jobs would stay queued), and
        its lock may have been held at the fork. The child starts its own on first use."""
        cls._lock = threading.Lock()
        cls._pool = None


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=EmbeddedExecutor._forget_after_fork)
