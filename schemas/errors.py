"""Errors on the wire: a stable code and a human message that names the problem."""

from __future__ import annotations

from enum import StrEnum

from pydantic import BaseModel


class ErrorCode(StrEnum):
    invalid_prompt = "invalid_prompt"
    invalid_request = "invalid_request"
    unknown_plugin = "unknown_plugin"
    not_found = "not_found"
    conflict = "conflict"
    generation_failed = "generation_failed"
    unavailable = "unavailable"
    internal = "internal"


class ErrorInfo(BaseModel):
    code: ErrorCode
    message: str
    stage: str | None = None


class MeshragError(Exception):
    """Base of the errors meshrag raises on purpose; carries a wire code."""

    code: ErrorCode = ErrorCode.internal

    def __init__(self, message: str, *, stage: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.stage = stage

    def info(self) -> ErrorInfo:
        return ErrorInfo(code=self.code, message=self.message, stage=self.stage)


class InvalidPrompt(MeshragError):
    code = ErrorCode.invalid_prompt


class InvalidRequest(MeshragError):
    code = ErrorCode.invalid_request


class UnknownPlugin(MeshragError):
    code = ErrorCode.unknown_plugin


class NotFound(MeshragError):
    code = ErrorCode.not_found


class Conflict(MeshragError):
    code = ErrorCode.conflict


class Orphaned(Conflict):
    """An embedded job whose process (on this host) ended before the job finished:
    nothing will run it, so waiting for it would wait out the timeout. The job is left as
    it is: the same request with the same idempotency key, submitted again, runs it in the
    submitting process; ``reap`` ends it (failed)."""

    def __init__(self, message: str, *, job_id: object = None) -> None:
        super().__init__(message)
        self.job_id = job_id


class GenerationFailed(MeshragError):
    code = ErrorCode.generation_failed


class Unavailable(MeshragError):
    """A service the call needs (the broker) could not be reached. Nothing was lost: the
    same request with the same idempotency key, submitted again later, dispatches the
    same job (``job_id``); without a key it makes a new one."""

    code = ErrorCode.unavailable

    def __init__(self, message: str, *, job_id: object = None) -> None:
        super().__init__(message)
        self.job_id = job_id
