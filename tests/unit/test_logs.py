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
