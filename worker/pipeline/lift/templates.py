"""The text library's templates: :class:`Template` and the :data:`TEMPLATES` registry.

A template is one procedural object: the words :func:`text_library.rank` matches a text
against, the :class:`TextParams` fields its builder applies, and the builder itself
(``templates_furniture.py``, ``templates_objects.py``). Nothing here imports trimesh or
scipy at module level: the builders import it when they run.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Literal

import numpy as np

from worker.pipeline.lift.templates_furniture import (
    build_armchair,
    build_bed,
    build_bench,
    build_bookshelf,
    build_cabinet,
    build_chair,
    build_desk,
    build_sofa,
    build_stool,
    build_table,
)
from worker.pipeline.lift.templates_objects import (
    build_airplane,
    build_axe,
    build_ball,
    build_boat,
    build_bottle,
    build_bowl,
    build_car,
    build_cup,
    build_duck,
    build_hammer,
    build_lamp,
    build_mug,
    build_robot,
    build_rocket,
    build_screwdriver,
    build_teddy_bear,
    build_train,
    build_truck,
    build_vase,
    build_wrench,
)
from worker.pipeline.lift.text_library import TextParams
from worker.pipeline.types import MeshData

__all__ = ["TEMPLATES", "Builder", "Category", "Template"]

Builder = Callable[[TextParams, np.random.Generator], MeshData]
Category = Literal["furniture", "vessel", "vehicle", "tool", "toy", "lighting"]
_HWL = frozenset({"height", "width", "length"})


@dataclass(frozen=True)
class Template:
    """One procedural object: its words (for :func:`rank`), the :class:`TextParams` fields
    it applies, and its builder ``(params, rng) -> MeshData`` (metres, Y up, on y = 0)."""

    name: str
    category: Category
    descriptions: tuple[str, ...]
    synonyms: tuple[str, ...]
    reacts_to: frozenset[str]
    builder: Builder


def _t(
    name: str,
    category: Category,
    descriptions: tuple[str, ...],
    synonyms: tuple[str, ...],
    reacts_to: Iterable[str],
    builder: Builder,
) -> Template:
    unknown = set(reacts_to) - set(TextParams.model_fields)
    if unknown:
        raise ValueError(f"template {name!r} reacts to unknown params {sorted(unknown)}")
    return Template(name, category, descriptions, synonyms, frozenset(reacts_to), builder)


TEMPLATES: dict[str, Template] = {
    t.name: t
    for t in (
        _t("chair", "furniture",
           ("a chair with four legs, a seat and a backrest", "dining chair", "kitchen chair",
            "wooden chair", "office chair", "desk chair"),
           ("seat", "seating"),
           _HWL | {"legs", "arms", "back"}, build_chair),
        _t("armchair", "furniture",
           ("an upholstered armchair with armrests", "easy chair", "lounge chair",
            "club chair", "padded seat with arms"),
           ("recliner", "wingback", "fauteuil"),
           _HWL | {"legs", "arms", "back"}, build_armchair),
        _t("stool", "furniture",
           ("a backless stool with legs", "bar stool", "kitchen stool", "step stool",
            "footstool"),
           ("barstool", "tabouret", "ottoman"),
           {"height", "width", "legs", "back", "shape"}, build_stool),
        _t("table", "furniture",
           ("a table top on legs", "dining table", "kitchen table", "coffee table",
            "side table", "picnic table"),
           ("tabletop", "worktable"),
           _HWL | {"legs", "shape"}, build_table),
        _t("desk", "furniture",
           ("a writing desk with drawers", "office desk", "computer desk", "study desk",
            "workstation"),
           ("bureau", "secretary"),
           _HWL | {"drawers"}, build_desk),
        _t("bench", "furniture",
           ("a long bench seat", "park bench", "garden bench", "wooden bench",
            "pew"),
           ("settle",),
           _HWL | {"legs", "back", "arms"}, build_bench),
        _t("bed", "furniture",
           ("a bed with a mattress, headboard and pillows", "double bed", "single bed",
            "king size bed", "queen bed", "bedroom"),
           ("cot", "bedstead", "bunk"),
           _HWL, build_bed),
        _t("bookshelf", "furniture",
           ("a bookshelf with books on its shelves", "bookcase", "shelving unit",
            "book shelf", "library shelf"),
           ("shelving", "shelf"),
           _HWL | {"shelves"}, build_bookshelf),
        _t("sofa", "furniture",
           ("a sofa with cushions", "couch", "settee", "loveseat", "living room couch"),
           ("chesterfield", "divan", "futon"),
           _HWL | {"seats", "arms", "back"}, build_sofa),
        _t("cabinet", "furniture",
           ("a cabinet with doors", "cupboard", "dresser", "chest of drawers", "sideboard",
            "wardrobe", "nightstand"),
           ("closet", "locker", "commode", "credenza"),
           _HWL | {"drawers"}, build_cabinet),
        _t("mug", "vessel",
           ("a mug with a handle", "coffee mug", "tea mug", "beer mug", "ceramic mug"),
           ("tankard", "stein", "cup"),
           {"height", "width", "handle"}, build_mug),
        _t("cup", "vessel",
           ("a tapered cup", "paper cup", "drinking cup", "teacup", "tumbler", "beaker"),
           ("glass", "tea"),
           {"height", "width", "handle"}, build_cup),
        _t("vase", "vessel",
           ("a flower vase", "ceramic vase", "urn", "amphora", "pot for flowers"),
           ("jar", "pottery", "flower"),
           {"height", "width"}, build_vase),
        _t("bottle", "vessel",
           ("a bottle with a cap", "water bottle", "wine bottle", "beer bottle",
            "soda bottle", "flask"),
           ("jug", "carafe", "decanter"),
           {"height", "width"}, build_bottle),
        _t("bowl", "vessel",
           ("a bowl", "soup bowl", "salad bowl", "cereal bowl", "fruit bowl", "dish"),
           ("basin", "porringer"),
           {"height", "width"}, build_bowl),
        _t("car", "vehicle",
           ("a car with four wheels", "sports car", "sedan", "hatchback", "race car",
            "automobile"),
           ("auto", "coupe", "taxi", "vehicle", "suv"),
           _HWL | {"wheels"}, build_car),
        _t("truck", "vehicle",
           ("a truck with a cab and a cargo box", "lorry", "delivery truck", "pickup truck",
            "semi", "van"),
           ("trailer", "dumptruck"),
           _HWL | {"wheels"}, build_truck),
        _t("airplane", "vehicle",
           ("an airplane with wings", "jet", "airliner", "plane", "aircraft",
            "passenger jet"),
           ("airship", "jetliner", "aeroplane"),
           _HWL, build_airplane),
        _t("boat", "vehicle",
           ("a sailboat with a mast and a sail", "sailing boat", "ship", "yacht",
            "fishing boat"),
           ("vessel", "sloop", "dinghy", "schooner"),
           _HWL, build_boat),
        _t("hammer", "tool",
           ("a hammer with a handle and a head", "claw hammer", "mallet", "sledgehammer"),
           ("gavel",),
           {"height", "length"}, build_hammer),
        _t("screwdriver", "tool",
           ("a screwdriver", "flathead screwdriver", "phillips screwdriver", "screw driver"),
           ("driver",),
           _HWL, build_screwdriver),
        _t("wrench", "tool",
           ("a wrench", "spanner", "open end wrench", "combination wrench"),
           ("ratchet",),
           {"width", "length"}, build_wrench),
        _t("axe", "tool",
           ("an axe", "wood axe", "hatchet", "felling axe", "tomahawk"),
           ("ax", "chopper", "battleaxe"),
           _HWL, build_axe),
        _t("rocket", "toy",
           ("a rocket with fins", "toy rocket", "spaceship", "space rocket", "missile"),
           ("spacecraft", "shuttle"),
           _HWL | {"fins"}, build_rocket),
        _t("teddy_bear", "toy",
           ("a teddy bear", "stuffed bear", "plush bear", "plush toy", "stuffed animal"),
           ("teddy", "bear", "plushie"),
           {"height", "width"}, build_teddy_bear),
        _t("robot", "toy",
           ("a toy robot", "android", "humanoid robot", "mech", "droid"),
           ("automaton", "cyborg", "bot"),
           {"height", "width"}, build_robot),
        _t("ball", "toy",
           ("a ball", "football", "soccer ball", "basketball", "beach ball", "sphere"),
           ("globe", "orb", "marble"),
           {"height", "width"}, build_ball),
        _t("duck", "toy",
           ("a rubber duck", "toy duck", "duckling", "bath duck"),
           ("ducky", "goose", "bird"),
           _HWL, build_duck),
        _t("train", "toy",
           ("a toy train", "steam locomotive", "locomotive", "engine", "railway"),
           ("choo", "tram"),
           _HWL | {"wheels"}, build_train),
        _t("lamp", "lighting",
           ("a lamp with a shade", "table lamp", "desk lamp", "floor lamp", "lampshade",
            "light", "reading lamp"),
           ("lantern", "lighting"),
           {"height", "width", "shape"}, build_lamp),
    )
}  # fmt: skip
