"""Field types the request and prompt models share, so that what the models accept is
what ``meshrag schema`` says: numbers as JSON writes them, and text the database stores.

Pydantic's lax mode reads ``"3"`` as 3 and ``true`` as 1 and ``"yes"`` as True; the JSON
Schema says ``integer``, ``number`` or ``boolean``, and a backend in another language that
validates against it refuses what Python would take. These types refuse them too (a whole
float such as 3.0 is still an integer, as JSON Schema has it).
"""

from __future__ import annotations

import re
from typing import Annotated, Any

from pydantic import AfterValidator, BeforeValidator, Field

#: the longest asset name and idempotency key (the columns hold 200), and version message
MAX_NAME_CHARS = 200
MAX_MESSAGE_CHARS = 1000
#: JSON Schema for "no NUL character"
NUL_FREE = {"pattern": "^[^\\x00]*$"}


def _a_number(value: Any) -> Any:
    """A number field's input, unless it is a string or a boolean (refused)."""
    if isinstance(value, bool | str):
        raise ValueError(f"expected a number, got the {type(value).__name__} {value!r}")
    return value


def nul_free(value: str) -> str:
    """``value``, unless it holds a NUL character, which PostgreSQL's text columns refuse
    (the job would fail at its commit, after all its work)."""
    if "\x00" in value:
        raise ValueError("must not contain a NUL character (\\x00)")
    return value


#: a name a listing prints: no control character (C0, DEL, C1: a newline would forge a row,
#: an escape sequence would drive the reader's terminal) and not blank
_CONTROL = "\\x00-\\x1f\\x7f-\\x9f"
_SHOWN, _SEEN = f"[^{_CONTROL}]", f"[^{_CONTROL}\\x20]"
SHOWN_NAME = {"pattern": f"^{_SHOWN}*{_SEEN}{_SHOWN}*$"}
# Python's re reads the same escapes as JSON Schema's patterns
_SHOWN_NAME, _A_CONTROL = re.compile(SHOWN_NAME["pattern"]), re.compile(f"[{_CONTROL}]")


def shown_name(value: str) -> str:
    """``value``, unless it holds a control character or only spaces (:data:`SHOWN_NAME`:
    the JSON Schema says the same)."""
    if not _SHOWN_NAME.fullmatch(value):
        if _A_CONTROL.search(value):
            raise ValueError("must not contain control characters (newline, tab, escape, …)")
        raise ValueError("must not be blank")
    return value


#: a JSON number: ``Annotated[int, Number]``, ``Annotated[float, Number]``
Number = BeforeValidator(_a_number)

#: any text a column holds (a file name that names an asset)
Text = Annotated[str, Field(json_schema_extra=NUL_FREE), AfterValidator(nul_free)]
AssetName = Annotated[
    str,
    Field(min_length=1, max_length=MAX_NAME_CHARS, json_schema_extra=SHOWN_NAME),
    AfterValidator(nul_free),
    AfterValidator(shown_name),
]
IdempotencyKey = Annotated[
    str,
    Field(min_length=1, max_length=MAX_NAME_CHARS, json_schema_extra=NUL_FREE),
    AfterValidator(nul_free),
]
Message = Annotated[
    str,
    Field(max_length=MAX_MESSAGE_CHARS, description="version message", json_schema_extra=NUL_FREE),
    AfterValidator(nul_free),
]
