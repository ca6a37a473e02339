"""The text library lifter: ranking, the words that shape a template, every template's mesh."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from scipy import ndimage

from worker.pipeline.lift import LIFTERS, LiftResult, TextLibraryConfig
from worker.pipeline.lift.sparse import voxelize
from worker.pipeline.lift.text_library import (
    TEMPLATES,
    TextLibraryLifter,
    TextParams,
    build,
    parse_params,
    rank,
)
from worker.pipeline.types import MeshData

CATEGORIES = {t.category for t in TEMPLATES.values()}


@pytest.fixture(scope="module")
def lifter() -> TextLibraryLifter:
    return TextLibraryLifter(TextLibraryConfig(resolution=64))


def _extent(mesh: MeshData) -> np.ndarray:
    return np.ptp(mesh.vertices, axis=0)


def _lift(lifter: TextLibraryLifter, text: str, seed: int = 0) -> LiftResult:
    return lifter.lift_text(text, seed)


# -- ranking --------------------------------------------------------------------------------


def test_library_covers_the_kinds() -> None:
    assert len(TEMPLATES) >= 24
    assert {"furniture", "vessel", "vehicle", "tool", "toy", "lighting"} <= CATEGORIES
    for t in TEMPLATES.values():
        assert t.descriptions and t.synonyms, t.name
        assert t.reacts_to <= set(TextParams.model_fields), t.name


@pytest.mark.parametrize("name", sorted(TEMPLATES))
def test_plain_name_picks_its_template(name: str) -> None:
    assert rank(f"a {name.replace('_', ' ')}")[0].template == name


@pytest.mark.parametrize(
    ("text", "name"),
    [
        ("a wooden chair", "chair"),
        ("chairs", "chair"),
        ("a couch", "sofa"),
        ("a three seater settee", "sofa"),
        ("a red sports car", "car"),
        ("an automobile", "car"),
        ("coffee mug", "mug"),
        ("a paper cup", "cup"),
        ("a pickup truck", "truck"),
        ("a lorry", "truck"),
        ("an aeroplane", "airplane"),
        ("a passenger jet", "airplane"),
        ("a sailboat", "boat"),
        ("bookshelves", "bookshelf"),
        ("a bookcase", "bookshelf"),
        ("a chest of drawers", "cabinet"),
        ("a park bench", "bench"),
        ("a bar stool", "stool"),
        ("an easy chair", "armchair"),
        ("a hatchet", "axe"),
        ("a spanner", "wrench"),
        ("a plush teddy", "teddy_bear"),
        ("a rubber duck", "duck"),
        ("a steam locomotive", "train"),
        ("a soccer ball", "ball"),
        ("a desk lamp", "lamp"),
        ("a wine bottle", "bottle"),
        ("a flower vase", "vase"),
        ("a soup bowl", "bowl"),
        ("a toy robot", "robot"),
        ("a space rocket", "rocket"),
        ("a claw hammer", "hammer"),
        ("a phillips screwdriver", "screwdriver"),
        ("a round dining table", "table"),
        ("a writing desk", "desk"),
        ("a double bed", "bed"),
        ("a chair without a back or arms", "chair"),
    ],
)
def test_queries_pick_the_right_template(text: str, name: str) -> None:
    assert rank(text)[0].template == name


def test_rank_is_sorted_deterministic_and_ties_break_by_name() -> None:
    matches = rank("a toy")
    assert len(matches) >= 3
    assert all(m.score > 0 for m in matches)
    keys = [(-round(m.score, 9), m.template) for m in matches]
    assert keys == sorted(keys)
    assert rank("a toy") == matches


def test_rank_of_unknown_words_is_empty() -> None:
    assert rank("quantum chromodynamics") == []
    assert rank("a very tall one") == []  # modifier words alone match nothing
    assert rank("") == []


def test_rank_imports_no_geometry_stack() -> None:
    code = (
        "import sys, json\n"
        "from worker.pipeline.lift.text_library import rank\n"
        "assert rank('a chair')[0].template == 'chair'\n"
        "print(json.dumps(sorted(m for m in ('trimesh', 'scipy', 'torch', 'open3d')"
        " if m in sys.modules)))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert json.loads(out.stdout) == []


# -- parameters -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("a tall chair", {"height": 1.35}),
        ("a very tall chair", {"height": 1.35**2}),
        ("a short wide table", {"height": 0.7, "width": 1.35}),
        ("a long slim bench", {"length": 1.4, "width": 0.7}),
        ("a big ball", {"size": 1.5}),
        ("a round table", {"shape": "round"}),
        ("a circular table", {"shape": "round"}),
        ("a square table", {"shape": "square"}),
        ("a stool with three legs", {"legs": 3}),
        ("a stool with 3 legs", {"legs": 3}),
        ("a three-legged stool", {"legs": 3}),
        ("a stool with three wooden legs", {"legs": 3}),
        ("a six-wheeled truck", {"wheels": 6}),
        ("a truck with 8 wheels", {"wheels": 8}),
        ("a 2 seater sofa", {"seats": 2}),
        ("a bookshelf with five shelves", {"shelves": 5}),
        ("a chair with arms", {"arms": True}),
        ("a chair with armrests", {"arms": True}),
        ("an armless chair", {"arms": False}),
        ("a backless chair", {"back": False}),
        ("a chair without a back", {"back": False}),
        ("a chair without a back or arms", {"back": False, "arms": False}),
        ("a bench with a back and no arms", {"back": True, "arms": False}),
        ("a mug with a handle", {"handle": True}),
        ("a mug without handle", {"handle": False}),
        ("a wooden chair", {}),
    ],
)
def test_parse_params(text: str, expected: dict[str, object]) -> None:
    params = parse_params(text)
    defaults = TextParams().model_dump()
    got = {k: v for k, v in params.model_dump().items() if v != defaults[k]}
    assert got.keys() == expected.keys()
    for key, value in expected.items():
        assert got[key] == pytest.approx(value) if isinstance(value, float) else got[key] == value


def test_size_factors_stay_in_range() -> None:
    assert parse_params("a very very very tall tall tall chair").height == 2.5
    assert parse_params("a very short short short chair").height == 0.4


def test_tall_chair_is_taller_than_short_chair(lifter: TextLibraryLifter) -> None:
    def ratio(text: str) -> float:
        ext = _extent(_lift(lifter, text).surface)
        return float(ext[1] / ext[0])

    assert ratio("a tall chair") > 1.2 * ratio("a chair") > 1.2 * ratio("a short chair")


def _top_footprint(result: LiftResult) -> int:
    """Cells of the grid's (x, z) plane covered by the top few layers of the structure."""
    c = result.structure.coords
    top = c[c[:, 1] >= c[:, 1].max() - 2]
    return len({(int(i), int(k)) for i, _, k in top})


def test_round_table_top_is_a_disc(lifter: TextLibraryLifter) -> None:
    round_ = _lift(lifter, "a round table")
    square = _lift(lifter, "a square table")
    ratio = _top_footprint(round_) / _top_footprint(square)
    assert ratio == pytest.approx(np.pi / 4, abs=0.06)
    default = _lift(lifter, "a table")
    ext = _extent(default.surface)
    assert ext[0] > 1.4 * ext[2]  # rectangular unless told


def _legs_below(result: LiftResult, at: float = 0.3) -> int:
    """Connected pieces of the structure's horizontal slice at ``at`` of its height."""
    occ = result.structure.occupancy()
    ys = np.nonzero(occ.any(axis=(0, 2)))[0]
    y = int(ys.min() + at * (ys.max() - ys.min()))
    _, n = ndimage.label(occ[:, y, :], structure=np.ones((3, 3)))  # diagonal cells touch
    return int(n)


@pytest.mark.parametrize(
    ("text", "legs"),
    [
        ("a stool", 4),
        ("a stool with three legs", 3),
        ("a three-legged stool", 3),
        ("a stool with 5 legs", 5),
        ("a chair with three legs", 3),
        ("a table with six legs", 6),
    ],
)
def test_leg_count(lifter: TextLibraryLifter, text: str, legs: int) -> None:
    assert _legs_below(_lift(lifter, text)) == legs


def test_arms_widen_a_chair(lifter: TextLibraryLifter) -> None:
    plain = _lift(lifter, "a chair")
    for text in ("a chair with arms", "an armchair"):
        armed = _lift(lifter, text)
        ext, ext0 = _extent(armed.surface), _extent(plain.surface)
        assert ext[0] / ext[1] > 1.08 * ext0[0] / ext0[1], text
    with_arms = _lift(lifter, "a chair with arms").surface.meta["components"]
    assert with_arms == plain.surface.meta["components"] + 4


def test_presence_words_change_the_mesh(lifter: TextLibraryLifter) -> None:
    def parts(text: str) -> float:
        return _lift(lifter, text).surface.meta["components"]

    assert parts("a mug") == parts("a mug without a handle") + 1
    assert parts("a cup with a handle") == parts("a cup") + 1
    assert parts("a backless chair") == parts("a chair") - 3  # two posts and the backrest
    assert parts("a stool with a back") > parts("a stool")


def test_wheel_and_seat_counts(lifter: TextLibraryLifter) -> None:
    def parts(text: str) -> float:
        return _lift(lifter, text).surface.meta["components"]

    assert parts("a car with six wheels") == parts("a car") + 2
    assert parts("a two seater sofa") == parts("a sofa") - 1


# -- the lifter -------------------------------------------------------------------------------


def test_lift_is_deterministic(lifter: TextLibraryLifter) -> None:
    a = _lift(lifter, "a tall wooden chair", seed=3)
    b = _lift(lifter, "a tall wooden chair", seed=3)
    assert a.structure.to_npz() == b.structure.to_npz()
    assert np.array_equal(a.surface.vertices, b.surface.vertices)
    assert a.meta == b.meta
    c = _lift(lifter, "a tall wooden chair", seed=4)
    assert c.structure.to_npz() != a.structure.to_npz()  # the seed varies the proportions


def test_lift_meta(lifter: TextLibraryLifter) -> None:
    result = _lift(lifter, "a stool with three legs")
    assert result.meta["template"] == "stool"
    assert isinstance(result.meta["score"], float) and result.meta["score"] > 0
    assert result.meta["params"] == "legs=3"
    assert _lift(lifter, "a chair").meta["params"] == "default"
    # words a template does not react to are not reported as applied
    assert _lift(lifter, "a mug with four legs").meta["params"] == "default"


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", "empty"),
        ("   \n\t", "empty"),
        ("chair " * 167, "at most 1000"),
        ("quantum chromodynamics", "no template"),
    ],
)
def test_bad_text_is_refused(lifter: TextLibraryLifter, text: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        lifter.lift_text(text, 0)


def test_1000_characters_are_accepted(lifter: TextLibraryLifter) -> None:
    text = ("a chair " * 125)[:1000]
    assert len(text) == 1000
    assert lifter.lift_text(text, 0).meta["template"] == "chair"
    with pytest.raises(ValueError, match="1001 characters"):
        lifter.lift_text(text + "x", 0)


def test_no_match_names_known_kinds(lifter: TextLibraryLifter) -> None:
    with pytest.raises(ValueError, match="chair"):
        lifter.lift_text("a feeling of dread", 0)


def test_images_are_refused(lifter: TextLibraryLifter) -> None:
    with pytest.raises(ValueError, match="text prompts only"):
        lifter.lift_images([], 0)


def test_registry_builds_the_lifter() -> None:
    spec = LIFTERS.get("text_library")
    built = spec.build({"resolution": 32})
    assert isinstance(built, TextLibraryLifter)
    result = built.lift_text("a mug", 0)
    assert result.structure.resolution == 32


@pytest.mark.parametrize("name", sorted(TEMPLATES))
def test_every_template_builds_and_voxelizes(name: str) -> None:
    mesh = build(name, TextParams(), seed=1)
    assert mesh.n_faces > 0
    assert np.isfinite(mesh.vertices).all()
    assert mesh.faces.min() >= 0 and mesh.faces.max() < len(mesh.vertices)
    assert np.abs(mesh.vertices).max() <= 0.5
    assert np.ptp(mesh.vertices, axis=0).max() == pytest.approx(0.9)
    assert np.abs(mesh.vertices.min(axis=0) + mesh.vertices.max(axis=0)).max() < 1e-9
    structure = voxelize(mesh, 64)
    assert len(structure) > 0


@pytest.mark.parametrize("name", sorted(TEMPLATES))
def test_every_template_takes_every_param(name: str) -> None:
    """The most demanding words still build a finite mesh in the cube."""
    params = TextParams(
        height=2.5, width=0.4, length=2.5, shape="round", legs=1, wheels=12, shelves=10,
        drawers=8, seats=6, fins=8, arms=True, back=False, handle=True,
    )  # fmt: skip
    mesh = build(name, params, seed=2)
    assert np.isfinite(mesh.vertices).all() and np.abs(mesh.vertices).max() <= 0.5


def test_unknown_template_is_refused() -> None:
    with pytest.raises(ValueError, match="unknown template"):
        build("spaceship", TextParams(), 0)
