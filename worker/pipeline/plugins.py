"""Explicit plugin registries for segmenters, generators and lifters.

A registry maps a name to a :class:`PluginSpec`: a pydantic config class, what the plugin
needs, and the dotted path of its implementation. Specs are light (no heavy imports), so the
client can reject an unknown name or a bad config at submit time; the implementation module is
imported only when a worker builds the plugin. Outside packages add plugins through the
entry-point groups ``meshrag.segmenters``, ``meshrag.generators`` and ``meshrag.lifters``,
each entry point naming a ``PluginSpec``.
"""

from __future__ import annotations

import importlib
import json
import os
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any, Generic, Literal, TypeVar

from pydantic import BaseModel, ValidationError

from schemas.errors import InvalidRequest, UnknownPlugin

PluginT = TypeVar("PluginT")


def env_path(var: str) -> Path | None:
    """A path from the environment variable ``var``, or None when it is unset or blank
    (plugin configs default their local weights path this way)."""
    value = os.environ.get(var, "").strip()
    return Path(value) if value else None


@contextmanager
def hub_offline() -> Iterator[None]:
    """Hugging Face libraries may only read their local cache while upstream code runs
    (weights are never downloaded): HF_HUB_OFFLINE and TRANSFORMERS_OFFLINE set, then
    restored."""
    names = ("HF_HUB_OFFLINE", "TRANSFORMERS_OFFLINE")
    saved = {n: os.environ.get(n) for n in names}
    os.environ.update(dict.fromkeys(names, "1"))
    try:
        yield
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


class PluginNeeds(BaseModel):
    """What a plugin declares about itself."""

    device: Literal["cpu", "gpu"] = "cpu"
    normals: bool = False
    points: int | None = None
    normalization: str = "none"
    batch_size: int = 1
    #: what a lifter takes (image, text); empty for segmenters and generators
    inputs: list[Literal["image", "text"]] = []


@dataclass(frozen=True)
class PluginSpec(Generic[PluginT]):
    name: str
    config: type[BaseModel]
    needs: PluginNeeds
    target: str  # "module:callable" building the plugin from its config
    summary: str = ""

    def parse_config(self, raw: dict[str, Any] | BaseModel | None) -> BaseModel:
        """The plugin's config model from ``raw``, or InvalidRequest naming each problem.

        A config travels as JSON in the request, so it is read as JSON, strictly: ``true``
        is not the number 1 and ``"8"`` is not 8 (lax validation would take both); 800.0
        is 800, as JSON (and JSON Schema's ``integer``) has it. A config that is not JSON (a
        Python caller's Path, say) is validated as given.
        """
        if isinstance(raw, self.config):
            return raw
        try:
            try:
                text = json.dumps(_whole_numbers(raw or {}), allow_nan=False)
            except (TypeError, ValueError):
                return self.config.model_validate(raw or {})
            return self.config.model_validate_json(text, strict=True)
        except ValidationError as exc:
            problems = "; ".join(
                f"{'.'.join(str(p) for p in e['loc']) or '<root>'}: {e['msg']}"
                for e in exc.errors()
            )
            raise InvalidRequest(f"bad config for {self.name!r}: {problems}") from exc

    def build(self, raw: dict[str, Any] | BaseModel | None = None) -> PluginT:
        config = self.parse_config(raw)
        module_name, _, attr = self.target.partition(":")
        factory = getattr(importlib.import_module(module_name), attr)
        plugin: PluginT = factory(config)
        return plugin


def _whole_numbers(value: Any) -> Any:
    """``value`` with every float that is a whole number made an int (800.0 → 800)."""
    if isinstance(value, float) and value.is_integer():
        return int(value)
    if isinstance(value, dict):
        return {k: _whole_numbers(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_whole_numbers(v) for v in value]
    return value


class Registry(Generic[PluginT]):
    """Name -> spec, filled explicitly at start-up; entry points are read on first lookup."""

    #: built plugins kept per process (a GPU plugin holds its loaded model)
    MAX_BUILT = 4

    def __init__(self, kind: str, group: str) -> None:
        self.kind = kind
        self.group = group
        self._specs: dict[str, PluginSpec[PluginT]] = {}
        self._entry_points_loaded = False
        self._built: dict[tuple[str, str], PluginT] = {}
        self._lock = threading.Lock()

    def register(self, spec: PluginSpec[PluginT]) -> PluginSpec[PluginT]:
        if spec.name in self._specs:
            raise ValueError(f"{self.kind} {spec.name!r} is already registered")
        self._specs[spec.name] = spec
        return spec

    def _load_entry_points(self) -> None:
        if self._entry_points_loaded:
            return
        self._entry_points_loaded = True
        for ep in entry_points(group=self.group):
            spec = ep.load()
            if not isinstance(spec, PluginSpec):
                raise TypeError(
                    f"entry point {ep.name!r} in {self.group} must name a PluginSpec, "
                    f"got {type(spec).__name__}"
                )
            if spec.name not in self._specs:
                self._specs[spec.name] = spec

    def get(self, name: str) -> PluginSpec[PluginT]:
        self._load_entry_points()
        try:
            return self._specs[name]
        except KeyError:
            known = ", ".join(sorted(self._specs)) or "none"
            raise UnknownPlugin(f"unknown {self.kind} {name!r}; known: {known}") from None

    def cached(self, name: str, raw: dict[str, Any] | BaseModel | None = None) -> PluginT:
        """The plugin built once per process for this name and config, then reused.

        Building a GPU plugin loads its weights; a worker must do that once, not per batch.
        The last ``MAX_BUILT`` distinct (name, config) pairs are kept.
        """
        spec = self.get(name)
        config = spec.parse_config(raw)
        key = (name, config.model_dump_json())
        with self._lock:
            plugin = self._built.get(key)
            if plugin is None:
                plugin = spec.build(config)
                while len(self._built) >= self.MAX_BUILT:
                    self._built.pop(next(iter(self._built)))
                self._built[key] = plugin
            return plugin

    def names(self) -> list[str]:
        self._load_entry_points()
        return sorted(self._specs)

    def __iter__(self) -> Iterator[PluginSpec[PluginT]]:
        self._load_entry_points()
        return iter(list(self._specs.values()))
