"""`meshrag schema` says what the models accept: a payload the models refuse is refused by
the JSON Schema too (a backend in another language validates against it), and one they
accept passes it."""

from __future__ import annotations

import uuid
from typing import Any

import jsonschema
import pytest
from pydantic import BaseModel, ValidationError

from schemas import EditRequest, GenerateRequest, ImagePrompt, PartOps, TextPrompt, json_schema
from schemas.blobs import BlobRef
from schemas.prompts import ImageViewRef

KEY = "ab" * 32
BLOB = {"key": KEY, "size": 10}
CLOUD = {"kind": "point_cloud", "format": "ply", "blob": BLOB}
VIEW = {"blob": BLOB, "view": "front"}
ASSET = str(uuid.UUID(int=7))


def _validator(model: type[BaseModel]) -> jsonschema.Draft202012Validator:
    document = json_schema()
    return jsonschema.Draft202012Validator(
        {"$ref": f"#/$defs/{model.__name__}", "$defs": document["$defs"]}
    )


GOOD: list[tuple[type[BaseModel], dict[str, Any]]] = [
    (BlobRef, BLOB),
    (ImagePrompt, {"views": [VIEW] * 8}),
    (TextPrompt, {"text": "  a round table  "}),
    (TextPrompt, {"text": " " * 50 + "x" * 1000 + " " * 50}),  # stripped, then counted
    (ImageViewRef, {"blob": BLOB, "camera": {"azimuth": 30}}),
    (PartOps, {"remove": ["0"]}),
    (PartOps, {"add": CLOUD, "remove": []}),
    (GenerateRequest, {"prompt": CLOUD, "asset_name": "chair", "asset_id": None}),
    (GenerateRequest, {"prompt": {"kind": "text", "text": "a lamp"}, "lifter": "text_library"}),
    (EditRequest, {"asset_id": ASSET, "guidance": CLOUD, "base_version": 1}),
    (EditRequest, {"asset_id": ASSET, "guidance": {"kind": "image", "views": [VIEW]},
                   "lifter": "visual_hull"}),
    (GenerateRequest, {"prompt": CLOUD, "seed": 3.0, "prune": 2, "message": "v1 \u00e9"}),
]  # fmt: skip

BAD: list[tuple[type[BaseModel], dict[str, Any]]] = [
    (BlobRef, {"key": "not-a-hash", "size": 1}),
    (BlobRef, {"key": KEY.upper(), "size": 1}),
    (BlobRef, {"key": KEY + "\n", "size": 1}),
    (GenerateRequest, {"prompt": {"text": "a chair"}}),  # the union's tag is required
    (EditRequest, {"asset_id": ASSET, "guidance": {"remove": ["1"]}}),
    (ImagePrompt, {"views": []}),
    (ImagePrompt, {"views": [VIEW] * 9}),
    (TextPrompt, {"text": ""}),
    (TextPrompt, {"text": " \n\t "}),
    (TextPrompt, {"text": "x" * 1001}),
    (ImageViewRef, {"blob": BLOB, "view": "front", "camera": {"azimuth": 30}}),
    (PartOps, {"kind": "parts"}),
    (PartOps, {"remove": [], "regenerate": [], "add": None}),
    (GenerateRequest, {"prompt": CLOUD, "asset_id": ASSET, "asset_name": "chair"}),
    (GenerateRequest, {"prompt": CLOUD, "lifter": "visual_hull"}),
    (GenerateRequest, {"prompt": CLOUD, "lifter_config": {"a": 1}}),
    (EditRequest, {"asset_id": ASSET, "guidance": CLOUD, "base_version": 0}),
    (EditRequest, {"asset_id": ASSET, "guidance": CLOUD, "lifter": "visual_hull"}),
    (EditRequest, {"asset_id": ASSET, "guidance": {"kind": "parts", "remove": ["1"]},
                   "lifter_config": {"a": 1}}),
    # JSON's types, not what lax pydantic would coerce (the schema says integer/boolean)
    (GenerateRequest, {"prompt": CLOUD, "seed": "3"}),
    (GenerateRequest, {"prompt": CLOUD, "priority": True}),
    (GenerateRequest, {"prompt": CLOUD, "batch_size": "8"}),
    (GenerateRequest, {"prompt": CLOUD, "prune": "3"}),
    (GenerateRequest, {"prompt": {**CLOUD, "sample_points": "4096"}}),
    (EditRequest, {"asset_id": ASSET, "guidance": CLOUD, "base_version": "1"}),
    (EditRequest, {"asset_id": ASSET, "guidance": CLOUD, "base_version": True}),
    (EditRequest, {"asset_id": ASSET, "guidance": CLOUD, "branch": "yes"}),
    (EditRequest, {"asset_id": ASSET, "guidance": CLOUD, "branch": 1}),
    (EditRequest, {"asset_id": ASSET, "guidance": CLOUD, "explained": "0.02"}),
    (PartOps, {"remove": ["0"], "seed": "7"}),
    (ImageViewRef, {"blob": BLOB, "camera": {"azimuth": "30"}}),
    (BlobRef, {"key": KEY, "size": "10"}),
    # text a PostgreSQL column cannot hold
    (GenerateRequest, {"prompt": CLOUD, "asset_name": "a\x00b"}),
    (GenerateRequest, {"prompt": CLOUD, "idempotency_key": "k\x00"}),
    (EditRequest, {"asset_id": ASSET, "guidance": CLOUD, "message": "v\x00"}),
    (GenerateRequest, {"prompt": CLOUD, "asset_name": "x" * 201}),
]  # fmt: skip


@pytest.mark.parametrize("model, payload", GOOD, ids=lambda v: getattr(v, "__name__", ""))
def test_what_the_models_accept_the_schema_accepts(
    model: type[BaseModel], payload: dict[str, Any]
) -> None:
    model.model_validate(payload)
    _validator(model).validate(payload)


@pytest.mark.parametrize("model, payload", BAD, ids=lambda v: getattr(v, "__name__", ""))
def test_what_the_models_refuse_the_schema_refuses(
    model: type[BaseModel], payload: dict[str, Any]
) -> None:
    with pytest.raises(ValidationError):
        model.model_validate(payload)
    assert not _validator(model).is_valid(payload), payload


def test_what_the_models_write_is_in_the_schema_read_only() -> None:
    """A listed row's page cursor is in its JSON, and the schema says so (read-only, not
    required, with its pattern): a backend in another language can check what it gets and
    hand the cursor back as `before`."""
    from datetime import UTC, datetime

    from schemas import AssetInfo, JobState, JobStatus

    at = datetime(2026, 12, 13, 7, 30, 1, 250, tzinfo=UTC)
    rows: list[BaseModel] = [
        JobStatus(
            job_id=uuid.uuid4(), asset_id=None, state=JobState.queued, created_at=at, updated_at=at
        ),
        AssetInfo(asset_id=uuid.uuid4(), name="chair", head=None, created_at=at),
    ]
    for row in rows:
        dumped = row.model_dump(mode="json")
        assert dumped["cursor"].startswith("1797147001000250_")
        _validator(type(row)).validate(dumped)
        prop = json_schema()["$defs"][type(row).__name__]["properties"]["cursor"]  # type: ignore[index]
        assert prop["readOnly"] is True and prop["type"] == "string"
        assert "cursor" not in json_schema()["$defs"][type(row).__name__].get("required", [])  # type: ignore[index]
        bad = {**dumped, "cursor": "yesterday"}
        with pytest.raises(jsonschema.ValidationError):
            _validator(type(row)).validate(bad)
