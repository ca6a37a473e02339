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
