"""What a web backend sends: generate (a new version of) an asset, or edit one."""

from __future__ import annotations

import math
import uuid
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, model_validator

from schemas.fields import AssetName, IdempotencyKey, Message, Number
from schemas.prompts import TAG_REQUIRED, ImagePrompt, PointCloudPrompt, Prompt, all_given

#: The default pipeline: convex decomposition, then per part the hull when it is nearly
#: convex and the shrink-wrapped hull otherwise (see ``worker/pipeline/generate``).
DEFAULT_SEGMENTER = "convex"
DEFAULT_GENERATOR = "auto"
#: faces farther than this many prompt point spacings from the prompt are dropped
DEFAULT_PRUNE = 3.0
Prune = Annotated[
    float,
    Number,
    Field(
        ge=0.0,
        le=100.0,
        description="drop a generated face whose centre is farther than this many prompt "
        "point spacings from every prompt point (caps where parts meet); 0 keeps every face",
    ),
]


def _finite_numbers(config: dict[str, Any]) -> dict[str, Any]:
    """Refuse NaN and ±inf anywhere in a plugin config: the job stores its request as
    JSON, which has no such numbers (they would reach the worker as null)."""

    def walk(value: Any, where: str) -> None:
        if isinstance(value, float) and not math.isfinite(value):
            raise ValueError(f"{where} is {value}: a config holds finite numbers only")
        if isinstance(value, dict):
            for k, v in value.items():
                walk(v, f"{where}.{k}" if where else str(k))
        elif isinstance(value, list | tuple):
            for i, v in enumerate(value):
                walk(v, f"{where}[{i}]")

    walk(config, "")
    return config


#: a plugin's settings, checked by the plugin's own model in the worker (and at submit)
PluginConfig = Annotated[dict[str, Any], AfterValidator(_finite_numbers)]


#: JSON Schema pieces for the validators' rules
_CLOUD = {"properties": {"kind": {"const": "point_cloud"}}, "required": ["kind"]}
_NOT_IMAGE = {"properties": {"kind": {"enum": ["point_cloud", "parts"]}}, "required": ["kind"]}


def _base_from_one(schema: dict[str, Any]) -> None:
    """``base_version``'s number starts at 1 (the validator says so; the schema too)."""
    for option in schema.get("anyOf", []):
        if option.get("type") == "integer":
            option["minimum"] = 1


class GenerateRequest(BaseModel):
    """Generate a mesh from a prompt; the result becomes the next version of an asset.

    Give ``asset_id`` to add a version to an existing asset, or ``asset_name`` (or nothing)
    to create a new one.
    """

    # the validator's rules, for the JSON Schema: one asset selector; no lifter for a cloud
    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "allOf": [
                {
                    "not": all_given(
                        {"asset_id": {"type": "string"}, "asset_name": {"type": "string"}}
                    )
                },
                {"not": all_given({"prompt": _CLOUD, "lifter": {"type": "string"}})},
                {"not": all_given({"prompt": _CLOUD, "lifter_config": {"minProperties": 1}})},
            ]
        },
    )

    prompt: Prompt
    asset_id: uuid.UUID | None = None
    asset_name: AssetName | None = None
    segmenter: str = Field(default=DEFAULT_SEGMENTER, min_length=1, max_length=64)
    segmenter_config: PluginConfig = Field(default_factory=dict)
    generator: str = Field(default=DEFAULT_GENERATOR, min_length=1, max_length=64)
    generator_config: PluginConfig = Field(default_factory=dict)
    lifter: str | None = Field(
        default=None,
        min_length=1,
        max_length=64,
        description="image/text prompts: the lifter (default visual_hull for images, "
        "text_library for text); not allowed for point-cloud prompts",
    )
    lifter_config: PluginConfig = Field(default_factory=dict)
    batch_size: Annotated[int, Number] = Field(
        default=8, ge=1, le=64, description="parts per generation task"
    )
    prune: Prune = DEFAULT_PRUNE
    seed: Annotated[int, Number] = Field(default=0, ge=0, le=2**31 - 1)
    priority: Annotated[int, Number] = Field(default=5, ge=0, le=9, description="0 is most urgent")
    idempotency_key: IdempotencyKey | None = None
    message: Message | None = None

    @model_validator(mode="after")
    def _one_asset_selector(self) -> GenerateRequest:
        if self.asset_id is not None and self.asset_name is not None:
            raise ValueError("give asset_id (existing asset) or asset_name (new asset), not both")
        if self.prompt.kind == "point_cloud" and (self.lifter is not None or self.lifter_config):
            raise ValueError("a point-cloud prompt is not lifted: drop lifter/lifter_config")
        return self


class PartOps(BaseModel):
    """Edit guidance as operations on parts (by part id, or by index within the base).

    ``remove`` drops parts; ``regenerate`` makes named parts again from their own points
    (with ``generator``/``seed`` when given, else the request's); ``add`` generates a new
    region given as points, in the asset's frame. Nothing else is generated.
    """

    model_config = ConfigDict(  # JSON Schema: at least one operation, as the validator says
        extra="forbid",
        json_schema_extra={
            "anyOf": [
                all_given({"remove": {"minItems": 1}}),
                all_given({"regenerate": {"minItems": 1}}),
                all_given({"add": {"type": "object"}}),
            ]
        },
    )

    kind: Literal["parts"] = "parts"
    remove: list[str] = Field(default_factory=list, max_length=1000)
    regenerate: list[str] = Field(default_factory=list, max_length=1000)
    generator: str | None = Field(default=None, min_length=1, max_length=64)
    seed: Annotated[int, Number] | None = Field(default=None, ge=0, le=2**31 - 1)
    add: PointCloudPrompt | None = None

    @model_validator(mode="after")
    def _something(self) -> PartOps:
        if not (self.remove or self.regenerate or self.add):
            raise ValueError("part operations need at least one of remove, regenerate, add")
        both = set(self.remove) & set(self.regenerate)
        if both:
            raise ValueError(f"part {sorted(both)[0]} is both removed and regenerated")
        return self


Guidance = Annotated[
    ImagePrompt | PointCloudPrompt | PartOps,
    Field(discriminator="kind", json_schema_extra=TAG_REQUIRED),
]


class EditRequest(BaseModel):
    """Edit an asset: the result is a new version whose parent is ``base_version``.

    Image or point-cloud guidance runs the paper's flow: the base mesh is aligned to the
    guidance cloud, the guidance points it explains (nearer than ``explained`` × the
    guidance's box diagonal) are removed, specks under ``min_residual_points`` dropped, and
    only the residual is segmented and generated. Kept parts keep their mesh blobs.

    The base must still be the asset's head when the version is committed, else the edit
    fails with a conflict; ``branch=True`` then commits it beside the head instead (the
    head stays where it is).
    """

    model_config = ConfigDict(  # JSON Schema: only image guidance is lifted
        extra="forbid",
        json_schema_extra={
            "allOf": [
                {"not": all_given({"guidance": _NOT_IMAGE, "lifter": {"type": "string"}})},
                {"not": all_given({"guidance": _NOT_IMAGE, "lifter_config": {"minProperties": 1}})},
            ]
        },
    )

    asset_id: uuid.UUID
    base_version: Annotated[int, Number] | Literal["head"] = Field(
        default="head", description="a number or head", json_schema_extra=_base_from_one
    )
    guidance: Guidance
    branch: bool = Field(default=False, strict=True)
    explained: Annotated[float, Number] = Field(
        default=0.02,
        gt=0.0,
        le=0.5,
        description="guidance points nearer the aligned base than this fraction of the "
        "guidance's box diagonal are explained by it",
    )
    min_residual_points: Annotated[int, Number] = Field(default=48, ge=1, le=100_000)
    segmenter: str = Field(default=DEFAULT_SEGMENTER, min_length=1, max_length=64)
    segmenter_config: PluginConfig = Field(default_factory=dict)
    generator: str = Field(default=DEFAULT_GENERATOR, min_length=1, max_length=64)
    generator_config: PluginConfig = Field(default_factory=dict)
    lifter: str | None = Field(default=None, min_length=1, max_length=64)
    lifter_config: PluginConfig = Field(default_factory=dict)
    batch_size: Annotated[int, Number] = Field(default=8, ge=1, le=64)
    prune: Prune = DEFAULT_PRUNE
    seed: Annotated[int, Number] = Field(default=0, ge=0, le=2**31 - 1)
    priority: Annotated[int, Number] = Field(default=5, ge=0, le=9, description="0 is most urgent")
    idempotency_key: IdempotencyKey | None = None
    message: Message | None = None

    @model_validator(mode="after")
    def _base(self) -> EditRequest:
        if isinstance(self.base_version, int) and self.base_version < 1:
            raise ValueError(f"base_version must be >= 1 or 'head', got {self.base_version}")
        if self.guidance.kind != "image" and (self.lifter is not None or self.lifter_config):
            raise ValueError("only image guidance is lifted: drop lifter/lifter_config")
        return self
