"""References to content-addressed blobs."""

from __future__ import annotations

import re
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, field_validator

from schemas.fields import Number

_SHA256 = re.compile(r"^[0-9a-f]{64}$")


class BlobRef(BaseModel):
    """A pointer to bytes in the blob store: the key is the sha256 of the content."""

    model_config = ConfigDict(frozen=True)

    key: str = Field(
        description="sha256 hex digest of the content",
        # what the validator below checks; the lengths pin the end for regex engines whose
        # $ also matches before a final newline (Python's)
        json_schema_extra={"pattern": _SHA256.pattern, "minLength": 64, "maxLength": 64},
    )
    size: Annotated[int, Number] = Field(ge=0, description="content length in bytes")
    media_type: str = Field(default="application/octet-stream")

    @field_validator("key")
    @classmethod
    def _key_is_sha256(cls, v: str) -> str:
        if not _SHA256.fullmatch(v):  # match's $ would take a trailing newline
            raise ValueError(
                f"blob key must be a 64-character lowercase sha256 hex digest, got {v!r}"
            )
        return v
