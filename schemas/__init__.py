"""The wire contract of meshrag: pydantic models only, nothing heavy.

A web backend imports this package (and ``worker.client``) to submit jobs and read results.
"""

from schemas.blobs import BlobRef
from schemas.errors import (
    Conflict,
    ErrorCode,
    ErrorInfo,
    GenerationFailed,
    InvalidPrompt,
    InvalidRequest,
    MeshragError,
    NotFound,
    Orphaned,
    Unavailable,
    UnknownPlugin,
)
from schemas.jobs import JobEvent, JobResult, JobState, JobStatus, Stage
from schemas.prompts import (
    CameraSpec,
    ImagePrompt,
    ImageViewRef,
    PointCloudPrompt,
    Prompt,
    TextPrompt,
)
from schemas.requests import EditRequest, GenerateRequest, PartOps
from schemas.results import (
    AssetDeleted,
    AssetInfo,
    PartManifest,
    VersionDiff,
    VersionInfo,
    VersionManifest,
)

__all__ = [
    "AssetDeleted",
    "AssetInfo",
    "BlobRef",
    "CameraSpec",
    "Conflict",
    "EditRequest",
    "ErrorCode",
    "ErrorInfo",
    "GenerateRequest",
    "GenerationFailed",
    "ImagePrompt",
    "ImageViewRef",
    "InvalidPrompt",
    "InvalidRequest",
    "JobEvent",
    "JobResult",
    "JobState",
    "JobStatus",
    "MeshragError",
    "NotFound",
    "Orphaned",
    "PartManifest",
    "PartOps",
    "PointCloudPrompt",
    "Prompt",
    "Stage",
    "TextPrompt",
    "Unavailable",
    "UnknownPlugin",
    "VersionDiff",
    "VersionInfo",
    "VersionManifest",
    "json_schema",
]


def json_schema() -> dict[str, object]:
    """JSON Schema of every wire model, keyed by model name (for other languages)."""
    from pydantic import BaseModel
    from pydantic.json_schema import models_json_schema

    models: list[type[BaseModel]] = [
        GenerateRequest,
        EditRequest,
        JobStatus,
        JobResult,
        JobEvent,
        ErrorInfo,
        VersionInfo,
        VersionManifest,
        VersionDiff,
        AssetInfo,
        AssetDeleted,
    ]
    _, defs = models_json_schema([(m, "validation") for m in models], title="meshrag wire contract")
    # what the models also write (computed fields, such as a listing row's page cursor):
    # in their JSON, never read back, so readOnly and not required
    for model in models:
        if not model.model_computed_fields:
            continue
        written = model.model_json_schema(mode="serialization")["properties"]
        target = defs["$defs"][model.__name__]["properties"]
        for name in model.model_computed_fields:
            target[name] = {**written[name], "readOnly": True}
    return defs
