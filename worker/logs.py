"""Logs that carry the job id: every ``meshrag.*`` record logged while a task works on a job
has ``job`` set, so one job's lines can be found across workers.

``MESHRAG_LOG_FORMAT=json`` writes one JSON object a line (``ts``, ``level``, ``logger``,
``job``, ``msg``, and ``exc`` when there is a traceback), for log collectors; the default is
text with ``[job …]`` after the level.
"""

from __future__ import annotations

import json
import logging
import os
import re
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar

current_job: ContextVar[str | None] = ContextVar("meshrag_job", default=None)


@contextmanager
def job_context(job_id: str) -> Iterator[None]:
    """Within this block, ``meshrag.*`` log records name ``job_id``."""
    token = current_job.set(job_id)
    try:
        yield
    finally:
        current_job.reset(token)


#: a Celery task id names its job: ``<job uuid>.<step>.<random>`` (``worker.app.task_id``)
_TASK_ID = re.compile(r"\b([0-9a-f]{8}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{12})\.\w+\.")


class JobFilter(logging.Filter):
    """Sets ``record.job``: the job in hand (:func:`job_context`), else the job whose task
    id the message names (Celery's own "Task meshrag.plan[<task id>] received" lines)."""

    def filter(self, record: logging.LogRecord) -> bool:
        job = current_job.get()
        if job is None and record.name.startswith("celery"):
            try:
                found = _TASK_ID.search(record.getMessage())
            except Exception:  # arguments that do not fit the format: the handler says so
                found = None
            job = found.group(1) if found else None
        record.job = job
        return True


class JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        out = {
            "ts": self.formatTime(record, "%Y-%m-%dT%H:%M:%S") + f".{int(record.msecs):03d}Z",
            "level": record.levelname,
            "logger": record.name,
            "job": getattr(record, "job", None),
            "msg": record.getMessage(),
        }
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        return json.dumps(out)


class TextFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        job = getattr(record, "job", None)
        record.jobtag = f" [job {job}]" if job else ""
        return super().format(record)


def log_format(fmt: str | None = None) -> str:
    """``fmt``, else ``MESHRAG_LOG_FORMAT``, else text; ConfigError unless json or text."""
    from worker.config import ConfigError

    fmt = (fmt or os.environ.get("MESHRAG_LOG_FORMAT") or "text").strip().lower()
    if fmt not in ("json", "text"):
        raise ConfigError(f"MESHRAG_LOG_FORMAT must be json or text, got {fmt!r}")
    return fmt


def _formatter(fmt: str) -> logging.Formatter:
    import time

    if fmt == "json":
        formatter: logging.Formatter = JsonFormatter()
        formatter.converter = time.gmtime
        return formatter
    return TextFormatter("%(asctime)s %(levelname)s%(jobtag)s %(name)s: %(message)s")


def json_everywhere(logger: logging.Logger) -> None:
    """With ``MESHRAG_LOG_FORMAT=json``, ``logger``'s handlers (Celery's, for its own
    "Task … received/succeeded" lines) write the same JSON lines as meshrag's."""
    if log_format() != "json":
        return
    for handler in logger.handlers:
        handler.setFormatter(_formatter("json"))
        handler.addFilter(JobFilter())


def configure(fmt: str | None = None, stream: object = None) -> logging.Handler:
    """Attach one handler to the ``meshrag`` logger (idempotent: an earlier one is replaced)."""
    fmt = log_format(fmt)
    handler = logging.StreamHandler(stream or sys.stderr)  # type: ignore[arg-type]
    handler.addFilter(JobFilter())
    handler.setFormatter(_formatter(fmt))
    logger = logging.getLogger("meshrag")
    for old in [h for h in logger.handlers if getattr(h, "_meshrag", False)]:
        logger.removeHandler(old)
    handler._meshrag = True  # type: ignore[attr-defined]
    logger.addHandler(handler)
    logger.setLevel(logging.INFO)
    logger.propagate = False
    return handler
