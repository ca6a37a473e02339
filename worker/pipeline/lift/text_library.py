"""The CPU text lifter: deterministic retrieval over a library of procedural shape templates.

This is **not** a generative model. A text prompt is matched against a fixed library of
templates (:data:`TEMPLATES`, 30 objects: furniture, vessels, vehicles, tools, toys, a lamp)
by BM25 over each template's name, short descriptions and synonyms; the best one is built
from primitives (boxes, cylinders and cones, spheres and ellipsoids, capsules, tori, lathed
profiles, convex hulls), shaped by the few words of the text it understands, and voxelized.
The same text and seed always give the same mesh and the same structure bytes.

Ranking (:func:`rank`) lowercases, splits on anything not a letter or digit, folds plurals
(``chairs`` → ``chair``, ``shelves`` → ``shelf``, ``benches`` → ``bench``) and a few spellings
(``aeroplane`` → ``airplane``), and drops stop words and the modifier words below, so "a tall
chair" is ranked as "chair". Synonyms (sofa/couch, mug/cup, car/automobile) live in the
templates' texts. Ties are broken by name. Only numpy and pydantic are imported at module
level: the client calls :func:`rank` at submit time to refuse a text nothing matches.

Vocabulary the text can shape a template with (:func:`parse_params`; each template applies
those it declares in ``Template.reacts_to`` and ignores the rest):

- height: ``tall``, ``high`` (×1.35); ``short``, ``low``, ``squat`` (×0.7)
- width (side to side): ``wide``, ``broad`` (×1.35); ``narrow``, ``thin``, ``slim``,
  ``slender`` (×0.7)
- length (the long axis, or front to back): ``long`` (×1.4)
- size: ``big``, ``large``, ``huge``, ``giant``, ``small``, ``tiny``, ``little``, ``mini``.
  Parsed and reported, but the lifter scales every object to the grid, so it changes nothing.
- ``very``, ``extra``, ``really`` before a size word square its factor; factors multiply and
  stay in [0.4, 2.5].
- shape: ``round``, ``circular``, ``oval``, ``cylindrical`` → round; ``square`` → square;
  ``rectangular``, ``oblong`` → rectangular (a round table top, a square stool seat).
- counts: a number (``3``, ``three``, ``single``, ``twin``) up to two words before ``legs``,
  ``wheels``, ``shelves``, ``drawers``, ``seats``/``seater`` or ``fins``, hyphenated forms
  included ("four-legged", "six-wheeled", "a 3 seater sofa"). Templates clamp to what they can
  build (a stool has 1 to 8 legs).
- presence: ``arms``/``armrests``, ``back``/``backrest``, ``handle`` (True), turned False by
  ``without``, ``no``, ``not``, ``lacking`` a few words before ("without a back or arms"), or
  by ``armless``, ``backless``, ``handleless``.

Frame: Y up, front +z; the built mesh is centred on its box and scaled so its longest side
is 0.9, inside [−0.5, 0.5]³. Each primitive is one component; faces hidden inside another
primitive are dropped (as ``samples.box_union_surface`` does for boxes), so a sampler sees
what a scanner would and the parts meet at creases for the segmenter.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from functools import cache
from typing import TYPE_CHECKING, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict

from worker.pipeline.lift import ImageView, LiftResult, TextLibraryConfig
from worker.pipeline.lift.shapes import LONGEST_SIDE, normalize
from worker.pipeline.types import MeshData

if TYPE_CHECKING:
    from worker.pipeline.lift.templates import TEMPLATES, Template

__all__ = [
    "LONGEST_SIDE",
    "TEMPLATES",
    "Match",
    "Template",
    "TextLibraryLifter",
    "TextParams",
    "build",
    "normalize",
    "parse_params",
    "rank",
    "tokenize",
]

MAX_TEXT = 1000


def __getattr__(name: str) -> object:
    """``TEMPLATES`` and ``Template``, loaded on first use: ``templates.py`` imports this
    module for :class:`TextParams`, so it cannot be imported at the top."""
    if name in ("TEMPLATES", "Template"):
        from worker.pipeline.lift import templates

        return getattr(templates, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# -- text ---------------------------------------------------------------------------------

_IRREGULAR = {
    "shelves": "shelf",
    "knives": "knife",
    "leaves": "leaf",
    "axes": "axe",
    "ax": "axe",
    "feet": "foot",
    "legged": "leg",
    "wheeled": "wheel",
    "seater": "seat",
    "aeroplane": "airplane",
    "aeroplanes": "airplane",
    "colour": "color",
    "grey": "gray",
    "teddies": "teddy",
}


def _fold(token: str) -> str:
    """One lowercase token with its plural folded (``benches`` → ``bench``)."""
    if token in _IRREGULAR:
        return _IRREGULAR[token]
    if len(token) > 4 and token.endswith("ies"):
        return token[:-3] + "y"
    if token.endswith("lves"):  # shelves, bookshelves
        return token[:-3] + "f"
    if token.endswith(("ches", "shes", "sses", "xes", "zes")):
        return token[:-2]
    if len(token) > 3 and token.endswith("s") and not token.endswith(("ss", "us", "is")):
        return token[:-1]
    return token


def tokenize(text: str) -> list[str]:
    """Lowercase words of ``text`` (split on anything not a letter or digit), plurals folded."""
    return [_fold(t) for t in re.findall(r"[a-z0-9]+", text.lower())]


_SIZE_WORDS: dict[str, tuple[str, float]] = {
    "tall": ("height", 1.35),
    "high": ("height", 1.35),
    "short": ("height", 0.7),
    "low": ("height", 0.7),
    "squat": ("height", 0.7),
    "wide": ("width", 1.35),
    "broad": ("width", 1.35),
    "narrow": ("width", 0.7),
    "thin": ("width", 0.7),
    "slim": ("width", 0.7),
    "slender": ("width", 0.7),
    "long": ("length", 1.4),
    "big": ("size", 1.5),
    "large": ("size", 1.5),
    "huge": ("size", 2.0),
    "giant": ("size", 2.0),
    "small": ("size", 0.67),
    "little": ("size", 0.67),
    "mini": ("size", 0.5),
    "tiny": ("size", 0.5),
}
_INTENSIFIERS = {"very", "extra", "really", "super"}
_SHAPE_WORDS: dict[str, Literal["round", "square", "rectangular"]] = {
    "round": "round",
    "circular": "round",
    "circle": "round",
    "oval": "round",
    "cylindrical": "round",
    "square": "square",
    "rectangular": "rectangular",
    "rectangle": "rectangular",
    "oblong": "rectangular",
}
_NUMBERS = {
    "zero": 0,
    "no": 0,
    "one": 1,
    "single": 1,
    "two": 2,
    "twin": 2,
    "double": 2,
    "three": 3,
    "four": 4,
    "five": 5,
    "six": 6,
    "seven": 7,
    "eight": 8,
    "nine": 9,
    "ten": 10,
    "eleven": 11,
    "twelve": 12,
}
_COUNT_NOUNS = {
    "leg": "legs",
    "wheel": "wheels",
    "shelf": "shelves",
    "drawer": "drawers",
    "seat": "seats",
    "fin": "fins",
}
_PRESENCE_NOUNS = {
    "arm": "arms",
    "armrest": "arms",
    "back": "back",
    "backrest": "back",
    "handle": "handle",
}
_ABSENCE_WORDS = {"armless": "arms", "backless": "back", "handleless": "handle"}
_NEGATORS = {"without", "no", "not", "lacking", "minus", "sans"}
_AFFIRMERS = {"with", "has", "having", "have"}
_STOP = {
    "a",
    "an",
    "the",
    "of",
    "and",
    "or",
    "nor",
    "for",
    "in",
    "on",
    "at",
    "to",
    "that",
    "this",
    "it",
    "its",
    "is",
    "are",
    "be",
    "made",
    "some",
    "any",
    "like",
    "looking",
    "shaped",
    "style",
    "kind",
    "sort",
    "type",
    "object",
    "model",
    "3d",
    "me",
    "make",
    "i",
    "want",
    "please",
}
_NOT_RANKED = (
    _STOP
    | set(_SIZE_WORDS)
    | _INTENSIFIERS
    | set(_SHAPE_WORDS)
    | set(_NUMBERS)
    | _NEGATORS
    | _AFFIRMERS
    | set(_ABSENCE_WORDS)
    | set(_PRESENCE_NOUNS)  # "a chair without arms" must not rank the armchair first
)


class TextParams(BaseModel):
    """What :func:`parse_params` read from a text. Factors are relative to the template's
    own proportions (1.0 = as built); None means the text did not say."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    height: float = 1.0
    width: float = 1.0
    length: float = 1.0
    size: float = 1.0
    shape: Literal["round", "square", "rectangular"] | None = None
    legs: int | None = None
    wheels: int | None = None
    shelves: int | None = None
    drawers: int | None = None
    seats: int | None = None
    fins: int | None = None
    arms: bool | None = None
    back: bool | None = None
    handle: bool | None = None

    def describe(self, fields: Iterable[str]) -> str:
        """``"height=1.35 legs=3"`` for the given fields the text set; ``"default"`` if none."""
        defaults = TextParams()
        parts = [
            f"{name}={_fmt(getattr(self, name))}"
            for name in sorted(fields)
            if getattr(self, name) != getattr(defaults, name)
        ]
        return " ".join(parts) or "default"


def _fmt(value: object) -> str:
    return f"{value:.3g}" if isinstance(value, float) else str(value).lower()


def _number(token: str) -> int | None:
    if token.isdigit():
        return int(token) if len(token) <= 3 else None
    return _NUMBERS.get(token)


def parse_params(text: str) -> TextParams:
    """The size, shape, count and presence words of ``text`` (see the module docstring)."""
    tokens = tokenize(text)
    factors = {"height": 1.0, "width": 1.0, "length": 1.0, "size": 1.0}
    values: dict[str, object] = {}
    for i, tok in enumerate(tokens):
        if tok in _SIZE_WORDS:
            field, factor = _SIZE_WORDS[tok]
            if i > 0 and tokens[i - 1] in _INTENSIFIERS:
                factor *= factor
            factors[field] *= factor
        elif tok in _SHAPE_WORDS:
            values["shape"] = _SHAPE_WORDS[tok]
        elif tok in _COUNT_NOUNS:
            for back in (1, 2):
                n = _number(tokens[i - back]) if i - back >= 0 else None
                if n is not None:
                    values[_COUNT_NOUNS[tok]] = n
                    break
        if tok in _ABSENCE_WORDS:
            values[_ABSENCE_WORDS[tok]] = False
        elif tok in _PRESENCE_NOUNS:
            values[_PRESENCE_NOUNS[tok]] = _present(tokens, i)
    for field, f in factors.items():
        values[field] = float(min(2.5, max(0.4, f)))
    return TextParams.model_validate(values)


def _present(tokens: Sequence[str], i: int) -> bool:
    """Whether the presence noun at ``tokens[i]`` is affirmed ("with arms", "arms") or
    negated ("without a back", "no arms", "without a back or arms")."""
    for j in range(i - 1, max(-1, i - 6), -1):
        tok = tokens[j]
        if tok in _NEGATORS:
            return False
        if tok in _AFFIRMERS:
            return True
        if tok not in _STOP and tok not in _PRESENCE_NOUNS:
            break
    return True


# -- ranking ------------------------------------------------------------------------------


@dataclass(frozen=True)
class Match:
    """One template's BM25 score for a text (higher is better; 0 means no shared word)."""

    template: str
    score: float


_K1 = 1.2
_B = 0.75
_NAME_WEIGHT = 3  # the name counts as this many occurrences of its words


@dataclass(frozen=True)
class _Index:
    names: tuple[str, ...]
    vocab: dict[str, int]
    tf: NDArray[np.float64]  # (templates, vocab) term counts
    idf: NDArray[np.float64]  # (vocab,)
    norm: NDArray[np.float64]  # (templates,) BM25 length normalization k1·(1−b+b·len/avg)


def _document(t: Template) -> list[str]:
    words = tokenize(t.name.replace("_", " ")) * _NAME_WEIGHT
    for text in (*t.descriptions, *t.synonyms):
        words += tokenize(text)
    return [w for w in words if w not in _NOT_RANKED]


@cache
def _index() -> _Index:
    from worker.pipeline.lift.templates import TEMPLATES

    names = tuple(sorted(TEMPLATES))
    docs = [_document(TEMPLATES[n]) for n in names]
    vocab = {w: k for k, w in enumerate(sorted({w for d in docs for w in d}))}
    tf = np.zeros((len(docs), len(vocab)))
    for row, doc in enumerate(docs):
        for w in doc:
            tf[row, vocab[w]] += 1.0
    df = (tf > 0).sum(axis=0)
    n = len(docs)
    idf = np.log(1.0 + (n - df + 0.5) / (df + 0.5))
    lengths = tf.sum(axis=1)
    norm = _K1 * (1.0 - _B + _B * lengths / lengths.mean())
    return _Index(names, vocab, tf, idf, norm)


def rank(text: str) -> list[Match]:
    """Templates sharing a word with ``text``, best first (ties by name); [] if none does.

    BM25 (k1 = 1.2, b = 0.75) of the text's distinct content words over each template's
    name, descriptions and synonyms. Cheap and deterministic: no model, no randomness.
    """
    index = _index()
    terms = sorted({w for w in tokenize(text[: MAX_TEXT * 2]) if w in index.vocab})
    if not terms:
        return []
    cols = np.array([index.vocab[w] for w in terms])
    tf = index.tf[:, cols]
    scores = (index.idf[cols] * tf * (_K1 + 1.0) / (tf + index.norm[:, None])).sum(axis=1)
    order = sorted(range(len(index.names)), key=lambda k: (-round(scores[k], 9), index.names[k]))
    return [Match(index.names[k], float(scores[k])) for k in order if scores[k] > 0]


# -- geometry kit ---------------------------------------------------------------------------


# -- building and lifting -------------------------------------------------------------------


def build(name: str, params: TextParams | None = None, seed: int = 0) -> MeshData:
    """Template ``name`` built with ``params`` and seed, normalized into [−0.45, 0.45]³."""
    from worker.pipeline.lift.templates import TEMPLATES

    if name not in TEMPLATES:
        raise ValueError(f"unknown template {name!r}; known: {', '.join(sorted(TEMPLATES))}")
    rng = np.random.default_rng(seed)
    return normalize(TEMPLATES[name].builder(params or TextParams(), rng))


class TextLibraryLifter:
    """The best-matching template for a text, shaped by its words, voxelized."""

    def __init__(self, config: TextLibraryConfig) -> None:
        self.config = config

    def lift_images(self, views: list[ImageView], seed: int) -> LiftResult:
        raise ValueError("text_library lifts text prompts only")

    def lift_text(self, text: str, seed: int) -> LiftResult:
        from worker.pipeline.lift.sparse import voxelize
        from worker.pipeline.lift.templates import TEMPLATES

        stripped = text.strip()
        if not stripped:
            raise ValueError("the text prompt is empty; name an object (a chair, a mug, ...)")
        if len(text) > MAX_TEXT:
            raise ValueError(f"the text prompt has {len(text)} characters; at most {MAX_TEXT}")
        matches = rank(stripped)
        if not matches:
            raise ValueError(
                f"no template of the text library matches {stripped[:60]!r}; name an object "
                "such as a chair, table, sofa, mug, vase, car, airplane, hammer, rocket or lamp"
            )
        best = matches[0]
        template = TEMPLATES[best.template]
        params = parse_params(stripped)
        mesh = build(template.name, params, seed)
        return LiftResult(
            structure=voxelize(mesh, self.config.resolution),
            surface=mesh,
            meta={
                "template": template.name,
                "score": round(best.score, 4),
                "params": params.describe(template.reacts_to),
            },
        )
