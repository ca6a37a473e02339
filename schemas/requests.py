"""What a web backend sends: a request to generate (a new version of) an asset."""

from __future__ import annotations

import uuid
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, model_validator

from schemas.prompts import Prompt

#: The default pipeline: convex decomposition, then per part the hull when it is nearly
#: convex and the shrink-wrapped hull otherwise (see ``worker/pipeline/generate``).
DEFAULT_SEGMENTER = "convex"
DEFAULT_GENERATOR = "auto"


class GenerateRequest(BaseModel):
    """Generate a mesh from a prompt; the result becomes the next version of an asset.

    Give ``asset_id`` to add a version to an existing asset, or ``asset_name`` (or nothing)
    to create a new one.
    """

    model_config = ConfigDict(extra="forbid")

    prompt: Prompt
    asset_id: uuid.UUID | None = None
    asset_name: str | None = Field(default=None, min_length=1, max_length=200)
    segmenter: str = Field(default=DEFAULT_SEGMENTER, min_length=1, max_length=64)
    segmenter_config: dict[str, Any] = Field(default_factory=dict)
    generator: str = Field(default=DEFAULT_GENERATOR, min_length=1, max_length=64)
    generator_config: dict[str, Any] = Field(default_factory=dict)
    lifter: str | None = Field(
        default=None,
        min_length=1,
        max_length=64,
        description="image/text prompts: the lifter (default visual_hull for images, "
        "text_library for text); not allowed for point-cloud prompts",
    )
    lifter_config: dict[str, Any] = Field(default_factory=dict)
    batch_size: int = Field(default=8, ge=1, le=64, description="parts per generation task")
    seed: int = Field(default=0, ge=0, le=2**31 - 1)
    priority: int = Field(default=5, ge=0, le=9, description="0 is most urgent")
    idempotency_key: str | None = Field(default=None, min_length=1, max_length=200)
    message: str | None = Field(default=None, max_length=1000, description="version message")

    @model_validator(mode="after")
    def _one_asset_selector(self) -> GenerateRequest:
        if self.asset_id is not None and self.asset_name is not None:
            raise ValueError("give asset_id (existing asset) or asset_name (new asset), not both")
        if self.prompt.kind == "point_cloud" and (self.lifter is not None or self.lifter_config):
            raise ValueError("a point-cloud prompt is not lifted: drop lifter/lifter_config")
        return self
