"""Logs carry the job id; JSON lines parse."""

from __future__ import annotations

import io
import json
import logging

import pytest

from worker.logs import configure, job_context


@pytest.fixture(autouse=True)
def _restore() -> object:
    logger = logging.getLogger("meshrag")
    handlers, level, propagate = list(logger.handlers), logger.level, logger.propagate
    yield
    logger.handlers, logger.level, logger.propagate = handlers, level, propagate


def test_json_lines_name_the_job() -> None:
    out = io.StringIO()
    configure("json", out)
    log = logging.getLogger("meshrag.service")
    with job_context("1234"):
        log.warning("job failed in %s", "lift")
    log.info("outside")
    first, second = (json.loads(line) for line in out.getvalue().splitlines())
    assert (first["job"], first["level"], first["msg"]) == ("1234", "WARNING", "job failed in lift")
    assert first["logger"] == "meshrag.service" and first["ts"].endswith("Z")
    assert second["job"] is None


def test_text_lines_tag_the_job_and_bad_formats_are_refused() -> None:
    out = io.StringIO()
    configure("text", out)
    with job_context("abcd"):
        logging.getLogger("meshrag.tasks").info("hello")
    assert "[job abcd] meshrag.tasks: hello" in out.getvalue()
    with pytest.raises(ValueError, match="json or text"):
        configure("xml")


def test_a_bad_format_stops_the_worker_command(monkeypatch: pytest.MonkeyPatch) -> None:
    """Celery's logging hook swallowed the error: the worker ran with text logs."""
    from worker.cli import main

    monkeypatch.setenv("MESHRAG_BROKER_URL", "redis://127.0.0.1:9/0")
    monkeypatch.setenv("MESHRAG_LOG_FORMAT", "xml")
    assert main(["worker", "--queues", "front"]) == 2


def test_celery_handlers_write_json_too(monkeypatch: pytest.MonkeyPatch) -> None:
    from worker.tasks import _job_logs

    out = io.StringIO()
    celery_root = logging.Logger("celery-root-for-test")
    celery_root.addHandler(logging.StreamHandler(out))
    monkeypatch.setenv("MESHRAG_LOG_FORMAT", "json")
    _job_logs(logger=celery_root)
    celery_root.warning("Task meshrag.plan[abc] received")
    line = json.loads(out.getvalue())
    assert line["msg"] == "Task meshrag.plan[abc] received" and line["level"] == "WARNING"
    monkeypatch.setenv("MESHRAG_LOG_FORMAT", "text")
    plain = logging.Logger("other")
    plain.addHandler(logging.StreamHandler(io.StringIO()))
    before = plain.handlers[0].formatter
    _job_logs(logger=plain)
    assert plain.handlers[0].formatter is before  # text: Celery's own format is kept


def test_celerys_task_lines_and_retry_warnings_name_the_job(
    monkeypatch: pytest.MonkeyPatch, home: object
) -> None:
    """Celery's "Task …[<task id>] received" lines carry the job its task id names (ids are
    ``<job>.<step>.<random>``), and a task's retry warning carries its job: both had
    ``"job": null``, so a collector filtering on the field missed them."""
    import uuid

    from sqlalchemy.exc import OperationalError

    from worker import tasks
    from worker.app import task_id

    job = str(uuid.uuid4())
    out = io.StringIO()
    celery_root = logging.Logger("root-for-test")
    celery_root.addHandler(logging.StreamHandler(out))
    monkeypatch.setenv("MESHRAG_LOG_FORMAT", "json")
    tasks._job_logs(logger=celery_root)
    celery_root.handle(
        logging.LogRecord(
            "celery.worker.strategy", logging.INFO, __file__, 1,
            "Task %s[%s] received", ("meshrag.plan", task_id(uuid.UUID(job), "plan")), None,
        )
    )  # fmt: skip
    celery_root.handle(
        logging.LogRecord("celery.app.trace", logging.INFO, __file__, 1, "no id", None, None)
    )
    received, other = (json.loads(line) for line in out.getvalue().splitlines())
    assert received["job"] == job and other["job"] is None

    mine = io.StringIO()
    configure("json", mine)

    class Task:
        name = "meshrag.plan"

        class request:  # Celery's attribute name
            retries = 0

        @staticmethod
        def retry(**_: object) -> Exception:
            return RuntimeError("retry sent")

    def blip(rt: object, jid: object) -> None:
        raise OperationalError("SELECT 1", {}, OSError("connection refused"))

    with pytest.raises(RuntimeError, match="retry sent"):
        tasks._or_fail(Task(), job, "plan", blip)
    warning = json.loads(mine.getvalue().splitlines()[0])
    assert "transient OperationalError, retry 1" in warning["msg"] and warning["job"] == job
