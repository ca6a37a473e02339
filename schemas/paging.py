"""Page cursors: where a newest-first listing page ended, as one URL-safe string.

Listings (``Client.jobs``, ``Client.assets``) are ordered by (created_at, id), newest
first. A cursor holds both, so the next page needs no lookup of its last row and goes on
even when that row was deleted meanwhile (an asset deleted, with its jobs). The last
row's id still works as ``before`` while the row exists.
"""

from __future__ import annotations

import re
import uuid
from collections.abc import Callable
from datetime import UTC, datetime, timedelta
from typing import Any

from pydantic import computed_field

_EPOCH = datetime(1970, 1, 1, tzinfo=UTC)
#: microseconds since the epoch (UTC), then the row id's 32 hex digits
CURSOR_PATTERN = "^([0-9]{1,18})_([0-9a-f]{32})$"
_CURSOR = re.compile(CURSOR_PATTERN)


def cursor_field() -> Callable[[Any], Any]:
    """The decorator of a listed row's ``cursor`` property: a computed field, in the
    row's JSON and (read-only) in the wire schema, with what it is and its pattern."""
    return computed_field(
        description="this row's page cursor: give it as `before` for the next page of the "
        "listing (it holds the row's creation time and id, so it works after the row is "
        "deleted)",
        json_schema_extra={"pattern": CURSOR_PATTERN},
    )


def page_cursor(created_at: datetime, row_id: uuid.UUID) -> str:
    """The cursor of a row: ``<microseconds since 1970, UTC>_<id hex>``. A naive
    ``created_at`` is taken as UTC (as SQLite hands timestamps back)."""
    at = created_at if created_at.tzinfo is not None else created_at.replace(tzinfo=UTC)
    return f"{(at - _EPOCH) // timedelta(microseconds=1)}_{row_id.hex}"


def parse_cursor(value: str) -> tuple[datetime, uuid.UUID] | None:
    """(created_at in UTC, id) of a cursor (whitespace around it ignored, as around an
    id); None for a string that is not one."""
    match = _CURSOR.fullmatch(value.strip())
    if match is None:
        return None
    try:
        at = _EPOCH + timedelta(microseconds=int(match.group(1)))
    except OverflowError:  # past the year 9999
        return None
    return at, uuid.UUID(hex=match.group(2))
