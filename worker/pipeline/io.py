"""Reading and validating point-cloud prompts from bytes.

The service stores prompts as blobs, so everything here works on ``bytes`` and never on
paths. Clouds arrive as PLY, XYZ/TXT, NPY or NPZ; meshes (OBJ, STL, OFF, GLB, GLTF, and
PLY files with faces) are sampled to a cloud on their surface.

This module is imported by the light web client to validate prompts at submit time, so
it depends on numpy and trimesh only (no scipy, no open3d). trimesh is imported only when
a mesh is read: importing it pulls in scipy wherever scipy happens to be installed.

Every problem with the input is reported as :class:`schemas.errors.InvalidPrompt` with a
message that names it; no parser exception escapes for bad input.

Shapes: ``points`` (n,3) float64, ``normals`` (n,3) float64 unit vectors or None.
"""

from __future__ import annotations

import io
import json
import math
import re
import struct
import zipfile
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from schemas.errors import InvalidPrompt
from schemas.prompts import PROMPT_FORMATS
from worker.config import MIN_PROMPT_POINTS
from worker.pipeline.types import FloatArray, IntArray, PointCloud

if TYPE_CHECKING:
    import trimesh

__all__ = [
    "CloudLimits",
    "beyond_bound",
    "detect_format",
    "gltf_accessor_problem",
    "merge_frame",
    "mesh_file_problem",
    "read_ply_mesh",
    "read_prompt",
    "validate_cloud",
]

_SUPPORTED = ", ".join(PROMPT_FORMATS)
#: Normals shorter than this are "zero length".
_ZERO_NORMAL = 1e-12
#: the largest |coordinate| a prompt may have: parts are stored as 32-bit floats (GLB), and
#: the stages square distances in 64-bit ones; far below both limits
MAX_ABS_COORDINATE = 1e12
#: a bounding box smaller than this × max(1, largest |coordinate|) is degenerate
MIN_RELATIVE_EXTENT = 1e-12
#: a cloud whose points all lie within this × its bounding box of one line is collinear
MIN_RELATIVE_WIDTH = 1e-9
#: trimesh merges vertices by rounding coordinates × 1e8 to int64, which overflows beyond
#: |coordinate| ≈ 9.2e10; merges run in a frame where no |coordinate| exceeds this
_MERGE_SAFE = 1e9
#: below this distance of every vertex from the box centre, a mesh is merged scaled up
_MERGE_TINY = 1e-4


@dataclass(frozen=True)
class CloudLimits:
    """Bounds a prompt must respect: point count and raw size in bytes."""

    min_points: int = MIN_PROMPT_POINTS
    max_points: int = 2_000_000
    max_bytes: int = 512 * 2**20


# --------------------------------------------------------------------------- public API


def detect_format(filename: str) -> str:
    """Return the prompt format (``"ply"``, ``"obj"``, …) from ``filename``'s extension.

    Raises InvalidPrompt for a name without an extension or with an unsupported one.
    """
    base = filename.replace("\\", "/").rsplit("/", 1)[-1]
    if "." not in base.strip("."):
        raise InvalidPrompt(
            f"cannot tell the format of {filename!r}: it has no extension "
            f"(supported formats: {_SUPPORTED})"
        )
    ext = base.rsplit(".", 1)[-1].lower()
    if ext not in PROMPT_FORMATS:
        raise InvalidPrompt(
            f"unsupported prompt format {ext!r} for {filename!r} (supported formats: {_SUPPORTED})"
        )
    return ext


def read_prompt(
    data: bytes,
    fmt: str,
    *,
    sample_points: int = 8192,
    seed: int = 0,
    limits: CloudLimits = CloudLimits(),
    check_points: int | None = None,
) -> PointCloud:
    """Parse a prompt blob into a validated :class:`PointCloud`.

    data : the file's bytes. fmt : one of ``schemas.prompts.PROMPT_FORMATS`` (a leading dot
    and upper case are accepted). sample_points : points sampled on a mesh prompt's surface
    (seeded by ``seed``, so the same bytes and seed give the same points). A cloud prompt is
    returned with all its points, not subsampled. check_points : the sample count checked
    against ``limits`` for a mesh prompt, when it is not ``sample_points`` (submit checks
    the count the worker will sample, and samples fewer to be quick).

    Returns points (n,3) float64 C-contiguous and normals (n,3) unit float64 or None.
    Raises InvalidPrompt for anything wrong with the input.
    """
    fmt = fmt.strip().lstrip(".").lower()
    if fmt not in PROMPT_FORMATS:
        raise InvalidPrompt(f"unsupported prompt format {fmt!r} (supported formats: {_SUPPORTED})")
    if len(data) == 0:
        raise InvalidPrompt(f"empty file: the {fmt} prompt has 0 bytes")
    if len(data) > limits.max_bytes:
        raise InvalidPrompt(
            f"prompt is too large: {len(data)} bytes; the limit is {limits.max_bytes} bytes"
        )
    if _is_gzip(data, fmt):
        raise InvalidPrompt(_gzip_message(fmt))
    if fmt == "ply":
        cloud = _read_ply(
            data, sample_points=sample_points, seed=seed, limits=limits, check=check_points
        )
    elif fmt in ("xyz", "txt"):
        cloud = _read_xyz(data, fmt, limits)
    elif fmt in ("npy", "npz"):
        cloud = _read_numpy(data, fmt)
    else:
        _check_sample_points(sample_points if check_points is None else check_points, limits)
        cloud = _sample_mesh(_load_trimesh(data, fmt), sample_points, seed, fmt)
    return validate_cloud(cloud, limits)


def beyond_bound(values: FloatArray, largest: float) -> str:
    """What is wrong with ``values`` whose largest |coordinate| ``largest`` is beyond
    ``MAX_ABS_COORDINATE``: ``"N coordinates beyond ±1e+12 (largest …); …"``."""
    count = int(np.count_nonzero(np.abs(values) > MAX_ABS_COORDINATE))
    return (
        f"{count} coordinates beyond ±{MAX_ABS_COORDINATE:.0e} (largest {largest:.3g}); "
        "meshes are stored as 32-bit floats: recenter or rescale it"
    )


def validate_cloud(cloud: PointCloud, limits: CloudLimits) -> PointCloud:
    """Check ``cloud`` against ``limits`` and return a clean copy.

    Rejects NaN/inf in points or normals, coordinates beyond ±``MAX_ABS_COORDINATE``,
    too few or too many points, a degenerate (zero-size) bounding box, collinear points
    (fewer than 3 distinct points off one line; planar clouds are fine) and zero-length
    normals. Normals are rescaled to unit length.
    Returns points (n,3) float64 C-contiguous, normals (n,3) float64 C-contiguous or None.
    """
    points = np.ascontiguousarray(cloud.points, dtype=np.float64)
    n = int(points.shape[0])

    largest = _check_coordinates(points, "prompt", "coordinates")
    if n < max(limits.min_points, 1):
        raise InvalidPrompt(
            f"prompt has {n} points; at least {max(limits.min_points, 1)} are needed"
        )
    if n > limits.max_points:
        raise InvalidPrompt(f"prompt has {n} points; at most {limits.max_points} are accepted")

    extent = float(np.max(points.max(axis=0) - points.min(axis=0)))
    scale = max(1.0, largest)
    if extent == 0.0:
        raise InvalidPrompt(f"degenerate prompt: all {n} points coincide (zero-size bounding box)")
    if extent <= MIN_RELATIVE_EXTENT * scale:
        raise InvalidPrompt(
            f"degenerate prompt: its bounding box is {extent:.3g} across; at least "
            f"{MIN_RELATIVE_EXTENT * scale:.3g} is needed ({MIN_RELATIVE_EXTENT:.0e} × the "
            "largest |coordinate|, or × 1 for smaller ones): rescale the cloud"
        )
    _check_not_collinear(points, extent, MIN_RELATIVE_EXTENT * scale)

    normals: FloatArray | None = None
    if cloud.normals is not None:
        normals = np.ascontiguousarray(cloud.normals, dtype=np.float64)
        bad = int(np.count_nonzero(~np.isfinite(normals)))
        if bad:
            raise InvalidPrompt(f"prompt has {bad} NaN/inf normal components")
        # each normal scaled by its largest component first: 1e300 normals do not
        # overflow the norm (and come out as zeros), tiny ones do not underflow it
        peak = np.abs(normals).max(axis=1, keepdims=True)
        scaled = np.divide(normals, peak, out=np.zeros_like(normals), where=peak > 0)
        scaled_length = np.linalg.norm(scaled, axis=1)
        zero = int(np.count_nonzero(scaled_length * peak[:, 0] < _ZERO_NORMAL))
        if zero:
            raise InvalidPrompt(f"prompt has {zero} zero-length normals")
        normals = np.ascontiguousarray(scaled / scaled_length[:, None])
    return PointCloud(points, normals)


def _check_not_collinear(points: FloatArray, extent: float, least: float) -> None:
    """Refuse points (n,3) that all lie on one line: the stages need 3 points off a line.

    O(n): the line is the principal axis of the centred points (eigenvector of their 3×3
    scatter with the largest eigenvalue); the cloud is collinear when its farthest point
    from that line is within ``least`` (the smallest accepted bounding box) or within
    ``MIN_RELATIVE_WIDTH`` × ``extent`` (its bounding box's largest side). Two distinct
    points, repeated any number of times, are collinear.
    """
    centred = points - points.mean(axis=0)
    _, vecs = np.linalg.eigh(centred.T @ centred)
    axis = vecs[:, 2]  # ascending eigenvalues: the last is the line's direction
    off_line = centred - np.outer(centred @ axis, axis)
    width = float(np.sqrt(np.max(np.einsum("ij,ij->i", off_line, off_line))))
    needed = max(least, MIN_RELATIVE_WIDTH * extent)
    if width <= needed:
        raise InvalidPrompt(
            f"degenerate prompt: its {len(points)} points lie on one line (the farthest is "
            f"{width:.3g} from it; at least {needed:.3g} is needed): a cloud needs at least "
            "3 distinct points that are not collinear"
        )


def merge_frame(vertices: FloatArray) -> tuple[FloatArray, float]:
    """A frame in which trimesh's vertex merge is safe: ``(centre (3,), scale)``.

    trimesh merges vertices (``merge_vertices``, ``process``) by rounding coordinates × 1e8
    to int64, which overflows beyond |coordinate| ≈ 9.2e10 and merges every vertex into
    one. ``(vertices - centre) / scale`` has no |coordinate| above ``_MERGE_SAFE`` (1e9).
    Its tolerance is absolute (1e-8), so it also merges every vertex of a mesh a few 1e-8
    across: one under ``_MERGE_TINY`` (1e-4) from its box centre is scaled up to about 1.
    vertices : (v,3) finite float. The identity (zeros, 1.0) when they already fit, so
    ordinary meshes merge exactly as before; else the bounding box's centre and a power of
    two (dividing and multiplying by it is exact).
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    if vertices.size == 0:
        return np.zeros(3), 1.0
    centre = (vertices.min(axis=0) + vertices.max(axis=0)) / 2.0
    largest = float(np.max(np.abs(vertices - centre)))
    if 0.0 < largest < _MERGE_TINY:  # a tiny mesh: its size about 1 (a power of two)
        return centre, 2.0 ** math.floor(math.log2(largest))
    if float(np.max(np.abs(vertices))) <= _MERGE_SAFE:
        return np.zeros(3), 1.0
    scale = 2.0 ** math.ceil(math.log2(largest / _MERGE_SAFE)) if largest > _MERGE_SAFE else 1.0
    return centre, scale


# --------------------------------------------------------------------------- PLY

_PLY_TYPES: dict[str, str] = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}
_PLY_FORMATS = {"ascii": "", "binary_little_endian": "<", "binary_big_endian": ">"}


@dataclass(frozen=True)
class _PlyProperty:
    name: str
    dtype: str  # numpy type code without byte order, e.g. "f4"
    count_dtype: str | None = None  # set for list properties: the type of the length


@dataclass
class _PlyElement:
    name: str
    count: int
    properties: list[_PlyProperty]

    @property
    def has_lists(self) -> bool:
        return any(p.count_dtype is not None for p in self.properties)


def _ply_type(name: str, line: str) -> str:
    try:
        return _PLY_TYPES[name]
    except KeyError:
        raise InvalidPrompt(f"PLY header has unknown property type {name!r} in {line!r}") from None


#: the line that ends a PLY header (not the words inside a comment line)
_END_HEADER = re.compile(rb"^[ \t]*end_header[ \t\r]*$", re.MULTILINE)


def _parse_ply_header(data: bytes) -> tuple[str, list[_PlyElement], int]:
    """Return (byte-order prefix or "" for ascii, elements, offset of the body)."""
    if data.split(b"\n", 1)[0].strip() != b"ply":
        raise InvalidPrompt("not a PLY file: it does not start with 'ply'")
    found = _END_HEADER.search(data)
    if found is None:
        raise InvalidPrompt("invalid PLY header: no 'end_header' line")
    end = found.start()
    newline = data.find(b"\n", end)
    body = len(data) if newline < 0 else newline + 1
    lines = data[:end].decode("latin-1").splitlines()[1:]

    fmt: str | None = None
    elements: list[_PlyElement] = []
    for raw in lines:
        line = raw.strip()
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        key = words[0]
        if key == "format":
            if len(words) < 2 or words[1] not in _PLY_FORMATS:
                raise InvalidPrompt(f"invalid PLY header: unknown format line {line!r}")
            fmt = _PLY_FORMATS[words[1]]
        elif key == "element":
            if len(words) != 3 or not words[2].isdigit():
                raise InvalidPrompt(f"invalid PLY header: bad element line {line!r}")
            elements.append(_PlyElement(words[1], int(words[2]), []))
        elif key == "property":
            if not elements:
                raise InvalidPrompt(f"invalid PLY header: property before any element {line!r}")
            if len(words) == 5 and words[1] == "list":
                prop = _PlyProperty(words[4], _ply_type(words[3], line), _ply_type(words[2], line))
            elif len(words) == 3:
                prop = _PlyProperty(words[2], _ply_type(words[1], line))
            else:
                raise InvalidPrompt(f"invalid PLY header: bad property line {line!r}")
            if any(p.name == prop.name for p in elements[-1].properties):
                raise InvalidPrompt(f"invalid PLY header: duplicate property {prop.name!r}")
            elements[-1].properties.append(prop)
        else:
            raise InvalidPrompt(f"invalid PLY header: unexpected line {line!r}")
    if fmt is None:
        raise InvalidPrompt("invalid PLY header: no 'format' line")
    return fmt, elements, body


_STRUCT = {"i1": "b", "u1": "B", "i2": "h", "u2": "H", "i4": "i", "u4": "I", "f4": "f", "f8": "d"}
#: Names under which a face element keeps its vertex indices.
_FACE_LISTS = ("vertex_indices", "vertex_index")
_WANTED = ("x", "y", "z", "nx", "ny", "nz")

#: Polygons grouped by size: a list of (f_k, k) int64 index arrays.
Polygons = list[IntArray]


def _face_list_name(element: _PlyElement) -> str:
    lists = [p.name for p in element.properties if p.count_dtype is not None]
    named = [name for name in lists if name in _FACE_LISTS]
    if named:
        return named[0]
    if len(lists) == 1:
        return lists[0]
    raise InvalidPrompt(
        f"PLY face element has no vertex index list (expected one of {', '.join(_FACE_LISTS)})"
    )


def _read_ply(
    data: bytes, *, sample_points: int, seed: int, limits: CloudLimits, check: int | None
) -> PointCloud:
    fmt, elements, body = _parse_ply_header(data)
    vertex, face = _ply_elements(elements)
    if face is None and vertex.count > limits.max_points:
        raise InvalidPrompt(
            f"prompt has {vertex.count} points; at most {limits.max_points} are accepted"
        )
    if face is not None:
        _check_sample_points(sample_points if check is None else check, limits)
    columns, polygons = _ply_body(data, fmt, elements, body, vertex, face)
    points = np.stack([columns["x"], columns["y"], columns["z"]], axis=1)
    if face is not None:
        triangles = _triangulate(polygons, len(points))
        _check_mesh_vertices(points, "ply")
        return _sample_mesh(_make_trimesh(points, triangles), sample_points, seed, "ply")
    normals = None
    if all(c in columns for c in ("nx", "ny", "nz")):
        normals = np.stack([columns["nx"], columns["ny"], columns["nz"]], axis=1)
    return PointCloud(points, normals)


def read_ply_mesh(data: bytes) -> tuple[FloatArray, IntArray]:
    """A PLY mesh's vertices (v,3) float64 and its faces fan-triangulated (f,3) int64,
    read by this module's reader, which checks what trimesh lets through: the element
    counts against the rows, each row against the header, each index against the
    vertices. InvalidPrompt for anything wrong, and for a PLY with no faces."""
    fmt, elements, body = _parse_ply_header(data)
    vertex, face = _ply_elements(elements)
    if face is None:
        raise InvalidPrompt("the PLY file holds no faces (it is a point cloud)")
    columns, polygons = _ply_body(data, fmt, elements, body, vertex, face)
    points = np.stack([columns["x"], columns["y"], columns["z"]], axis=1)
    return np.ascontiguousarray(points, np.float64), _triangulate(polygons, len(points))


def _ply_elements(elements: list[_PlyElement]) -> tuple[_PlyElement, _PlyElement | None]:
    """The vertex element (with x, y, z) and the face element (None if absent or empty)."""
    vertex = next((e for e in elements if e.name == "vertex"), None)
    if vertex is None:
        raise InvalidPrompt("PLY has no 'vertex' element")
    names = [p.name for p in vertex.properties]
    missing = [c for c in ("x", "y", "z") if c not in names]
    if missing:
        raise InvalidPrompt(f"PLY vertex element lacks properties {', '.join(missing)}")
    return vertex, next((e for e in elements if e.name == "face" and e.count > 0), None)


def _ply_body(
    data: bytes,
    fmt: str,
    elements: list[_PlyElement],
    body: int,
    vertex: _PlyElement,
    face: _PlyElement | None,
) -> tuple[dict[str, FloatArray], Polygons]:
    if fmt == "":
        return _read_ply_ascii(data[body:], elements, vertex, face)
    return _read_ply_binary(data, body, fmt, elements, vertex, face)


def _triangulate(polygons: Polygons, n_vertices: int) -> IntArray:
    """Fan-triangulate polygons grouped by size; returns (t,3) int64. Checks the indices."""
    triangles = []
    for group in polygons:
        if group.size == 0:
            continue
        low, high = int(group.min()), int(group.max())
        if low < 0 or high >= n_vertices:
            bad = low if low < 0 else high
            raise InvalidPrompt(
                f"PLY face refers to vertex {bad}, but the mesh has {n_vertices} vertices"
            )
        for j in range(1, group.shape[1] - 1):
            triangles.append(group[:, [0, j, j + 1]])
    if not triangles:
        raise InvalidPrompt("PLY mesh has no faces with 3 or more vertices")
    return np.ascontiguousarray(np.concatenate(triangles), dtype=np.int64)


def _group_polygons(polygons: list[list[int]]) -> Polygons:
    by_size: dict[int, list[list[int]]] = {}
    for polygon in polygons:
        by_size.setdefault(len(polygon), []).append(polygon)
    return [
        np.array(group, dtype=np.int64).reshape(len(group), size)
        for size, group in sorted(by_size.items())
    ]


def _truncated(element: _PlyElement, found: int) -> InvalidPrompt:
    what = {"vertex": "vertices", "face": "faces"}.get(element.name, f"'{element.name}' entries")
    return InvalidPrompt(f"truncated PLY: header declares {element.count} {what}, found {found}")


def _malformed(element: _PlyElement, index: int, row: str) -> InvalidPrompt:
    return InvalidPrompt(
        f"PLY {element.name} {index} is malformed: {row.strip()[:80]!r} does not match the "
        f"header's properties ({', '.join(p.name for p in element.properties)})"
    )


# -- ascii


def _read_ply_ascii(
    body: bytes, elements: list[_PlyElement], vertex: _PlyElement, face: _PlyElement | None
) -> tuple[dict[str, FloatArray], Polygons]:
    """Vertex columns and face polygons of an ascii PLY body (one entry per line)."""
    try:
        text = body.decode("ascii")
    except UnicodeDecodeError as exc:
        raise InvalidPrompt(f"ascii PLY body is not text: {exc}") from None
    lines = [line for line in text.splitlines() if line.strip(" \t\x00\x1a")]
    if "_" in text:  # float() reads "1_0" as 10: PLY numbers have no digit separators
        token = next(t for t in text.split() if "_" in t)
        raise InvalidPrompt(f"ascii PLY body: {token!r} is not a number")
    cursor = 0
    columns: dict[str, FloatArray] = {}
    polygons: Polygons = []
    for element in elements:
        rows = lines[cursor : cursor + element.count]
        cursor += element.count
        if len(rows) < element.count:
            raise _truncated(element, len(rows))
        at_end = cursor >= len(lines)  # a short last row here means the file was cut
        if element is vertex:
            columns = _ascii_vertex_columns(rows, element, at_end)
        elif element is face:
            polygons = _ascii_polygons(rows, element, at_end)
    if cursor < len(lines):
        raise _trailing(elements, f"{len(lines) - cursor} more lines")
    return columns, polygons


def _trailing(elements: list[_PlyElement], what: str) -> InvalidPrompt:
    """Data after the last element: the header's counts are wrong, and a reader that
    stopped at them would silently lose what follows."""
    counts = ", ".join(f"{e.count} {e.name}" for e in elements)
    return InvalidPrompt(
        f"PLY holds {what} after the elements its header declares ({counts}): "
        "the header's counts do not match the data"
    )


def _ascii_vertex_columns(
    rows: list[str], element: _PlyElement, at_end: bool
) -> dict[str, FloatArray]:
    props = element.properties
    if not element.has_lists:
        split = [row.split() for row in rows]
        # every row must have the width, not just the total: a row with one value too many
        # next to one with one too few would shift values between vertices
        if all(len(tokens) == len(props) for tokens in split):
            try:
                flat = np.array([t for tokens in split for t in tokens], dtype=np.float64)
            except ValueError:
                flat = None
            if flat is not None:
                table = flat.reshape(len(rows), len(props))
                return {p.name: table[:, i] for i, p in enumerate(props) if p.name in _WANTED}
    table, _ = _ascii_walk(rows, element, None, at_end)  # finds the bad row, or handles lists
    scalars = [p.name for p in props if p.count_dtype is None]
    return {name: table[:, i] for i, name in enumerate(scalars) if name in _WANTED}


def _ascii_polygons(rows: list[str], element: _PlyElement, at_end: bool) -> Polygons:
    keep = _face_list_name(element)
    if len(element.properties) == 1 and rows:
        split = [row.split() for row in rows]
        width = len(split[0])
        if all(len(tokens) == width for tokens in split):  # per row, as for vertices
            try:
                flat = np.array([t for tokens in split for t in tokens], dtype=np.int64)
            except ValueError:
                flat = None
            if flat is not None and flat.size:
                table = flat.reshape(len(rows), width)
                if (table[:, 0] == width - 1).all():
                    return [np.ascontiguousarray(table[:, 1:])]
    _, kept = _ascii_walk(rows, element, keep, at_end)
    return _group_polygons(kept)


def _ascii_walk(
    rows: list[str], element: _PlyElement, keep: str | None, at_end: bool
) -> tuple[FloatArray, list[list[int]]]:
    """Parse rows token by token: scalars (n, s) float64 and the ``keep`` list per row.

    at_end : the last row is the file's last line, so too few values there is a truncation.
    """
    values: list[list[float]] = []
    kept: list[list[int]] = []
    for index, row in enumerate(rows):
        tokens = row.split()
        scalars: list[float] = []
        pos = 0
        try:
            for prop in element.properties:
                if prop.count_dtype is None:
                    scalars.append(float(tokens[pos]))
                    pos += 1
                    continue
                length = int(tokens[pos])
                items = tokens[pos + 1 : pos + 1 + length]
                if length < 0 or len(items) < length:
                    raise IndexError(prop.name)
                if prop.name == keep:
                    kept.append([int(t) for t in items])
                pos += 1 + length
        except IndexError:
            if at_end and index == len(rows) - 1:
                raise _truncated(element, index) from None
            raise _malformed(element, index, row) from None
        except ValueError:
            raise _malformed(element, index, row) from None
        if pos != len(tokens):
            raise _malformed(element, index, row)
        values.append(scalars)
    width = sum(p.count_dtype is None for p in element.properties)
    return np.array(values, dtype=np.float64).reshape(len(rows), width), kept


# -- binary


def _read_ply_binary(
    data: bytes,
    offset: int,
    order: str,
    elements: list[_PlyElement],
    vertex: _PlyElement,
    face: _PlyElement | None,
) -> tuple[dict[str, FloatArray], Polygons]:
    """Vertex columns and face polygons of a binary PLY; every element must fit the bytes."""
    columns: dict[str, FloatArray] = {}
    polygons: Polygons = []
    for element in elements:
        if element is vertex and not element.has_lists:
            dtype = np.dtype([(p.name, order + p.dtype) for p in element.properties])
            available = (len(data) - offset) // dtype.itemsize
            if available < element.count:
                raise _truncated(element, available)
            table = np.frombuffer(data, dtype=dtype, count=element.count, offset=offset)
            columns = {
                name: table[name].astype(np.float64)
                for name in dtype.names or ()
                if name in _WANTED
            }
            offset += dtype.itemsize * element.count
        elif element is vertex:
            offset, scalars, _ = _binary_walk(data, offset, order, element, None)
            columns = {name: col for name, col in scalars.items() if name in _WANTED}
        elif element is face:
            offset, polygons = _binary_polygons(data, offset, order, element)
        else:
            offset = _skip_binary_element(data, offset, order, element)
    if data[offset:].strip(b" \t\r\n\x00\x1a"):  # a final newline, padding, DOS EOF
        raise _trailing(elements, f"{len(data) - offset} more bytes")
    return columns, polygons


def _skip_binary_element(data: bytes, offset: int, order: str, element: _PlyElement) -> int:
    """Return the offset after ``element``; raise if the data ends inside it."""
    if not element.has_lists:
        size = sum(np.dtype(p.dtype).itemsize for p in element.properties)
        available = (len(data) - offset) // size if size else element.count
        if available < element.count:
            raise _truncated(element, available)
        return offset + size * element.count
    if len(element.properties) == 1:
        return _binary_polygons(data, offset, order, element)[0]
    return _binary_walk(data, offset, order, element, None)[0]


def _binary_polygons(
    data: bytes, offset: int, order: str, element: _PlyElement
) -> tuple[int, Polygons]:
    """Read the index list of a face-like element: (end offset, polygons by size).

    Fast path: one list property (the indices; scalars beside it, such as a face's colour,
    are allowed) whose entries all have the same length (triangles or quads), read as one
    structured array. Anything else is walked entry by entry.
    """
    keep = _face_list_name(element)
    lists = [p for p in element.properties if p.count_dtype is not None]
    if len(lists) == 1 and lists[0].name == keep and element.count > 0:
        entry = _fixed_entry(data, offset, order, element)
        if entry is not None:
            size = entry["v"].shape[0]
            fit = min(element.count, (len(data) - offset) // entry.itemsize)
            table = np.frombuffer(data, dtype=entry, count=fit, offset=offset)
            if (table["n"] == size).all():
                if fit < element.count:
                    raise _truncated(element, fit)
                indices = table["v"].astype(np.int64).reshape(element.count, size)
                return offset + entry.itemsize * element.count, [indices]
    offset, _, kept = _binary_walk(data, offset, order, element, keep)
    return offset, _group_polygons(kept)


def _fixed_entry(data: bytes, offset: int, order: str, element: _PlyElement) -> np.dtype | None:
    """The structured dtype of ``element``'s entries if each list holds as many items as
    the first entry's (its list field ``n``, its items ``v``; scalars ``s<k>``), or None
    (a negative first count). Raises if the data ends before the first entry's count."""
    fields: list[tuple[Any, ...]] = []
    before = 0  # bytes of the scalars before the list, in the first entry
    size: int | None = None
    for k, prop in enumerate(element.properties):
        if prop.count_dtype is None:
            fields.append((f"s{k}", order + prop.dtype))
            if size is None:
                before += np.dtype(prop.dtype).itemsize
            continue
        count_code = np.dtype(order + prop.count_dtype)
        if offset + before + count_code.itemsize > len(data):
            raise _truncated(element, 0)
        size = int(np.frombuffer(data, count_code, 1, offset + before)[0])
        if size < 0:
            return None
        fields += [("n", count_code), ("v", order + prop.dtype, (size,))]
    return np.dtype(fields)


def _binary_walk(
    data: bytes, offset: int, order: str, element: _PlyElement, keep: str | None
) -> tuple[int, dict[str, FloatArray], list[list[int]]]:
    """Walk an element entry by entry: (end offset, scalar columns, the ``keep`` lists)."""
    scalar_names = [p.name for p in element.properties if p.count_dtype is None]
    rows: list[tuple[float, ...]] = []
    kept: list[list[int]] = []
    end = len(data)
    for index in range(element.count):
        row: list[float] = []
        for prop in element.properties:
            item = struct.Struct(order + _STRUCT[prop.dtype])
            if prop.count_dtype is None:
                if offset + item.size > end:
                    raise _truncated(element, index)
                row.append(item.unpack_from(data, offset)[0])
                offset += item.size
                continue
            counter = struct.Struct(order + _STRUCT[prop.count_dtype])
            if offset + counter.size > end:
                raise _truncated(element, index)
            length = int(counter.unpack_from(data, offset)[0])
            offset += counter.size
            if length < 0 or offset + length * item.size > end:
                raise _truncated(element, index)
            if prop.name == keep:
                items = struct.unpack_from(f"{order}{length}{_STRUCT[prop.dtype]}", data, offset)
                kept.append([int(v) for v in items])
            offset += length * item.size
        rows.append(tuple(row))
    table = np.array(rows, dtype=np.float64).reshape(element.count, len(scalar_names))
    return offset, {name: table[:, i] for i, name in enumerate(scalar_names)}, kept


# --------------------------------------------------------------------------- XYZ / TXT

_SEPARATORS = re.compile(r"[,\s]+")
#: a comma with nothing but blanks before it since the line's start or the last comma
_EMPTY_FIELD = re.compile(r"(?:^|,)\s*,")


def _read_xyz(data: bytes, fmt: str, limits: CloudLimits) -> PointCloud:
    """Rows of ``x y z`` or ``x y z nx ny nz``, separated by whitespace or commas.

    An empty field (``1,,2,3`` or a leading comma) is refused: dropping it would shift the
    values after it. Trailing commas (``1,2,3,``) are ignored: nothing follows them.
    """
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise InvalidPrompt(f"{fmt} prompt is not UTF-8 text: {exc}") from None
    width = 0
    tokens: list[str] = []
    line_numbers: list[int] = []
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        if "," in line and _EMPTY_FIELD.search(line.rstrip(", \t")):
            raise InvalidPrompt(
                f"{fmt} line {number} has an empty field: {line[:80]!r}; every value "
                "between commas must be a number"
            )
        row = _SEPARATORS.split(line.strip(","))
        if not line.isascii() or "_" in line:  # float() reads "1_0" and "١" as numbers
            bad = [t for t in row if not t.isascii() or "_" in t]
            if bad:
                raise InvalidPrompt(f"{fmt} line {number}: {bad[0]!r} is not a number")
        if width == 0:
            if len(row) not in (3, 6):
                raise InvalidPrompt(
                    f"{fmt} line {number}: expected 3 values (x y z) or 6 (x y z nx ny nz), "
                    f"got {len(row)}"
                )
            width = len(row)
        elif len(row) != width:
            raise InvalidPrompt(
                f"ragged {fmt} rows: line {number} has {len(row)} values, "
                f"earlier lines have {width}"
            )
        tokens.extend(row)
        line_numbers.append(number)
        if len(line_numbers) > limits.max_points:
            raise InvalidPrompt(
                f"prompt has more than {limits.max_points} points; "
                f"at most {limits.max_points} are accepted"
            )
    if width == 0:
        raise InvalidPrompt(f"{fmt} prompt has no data rows")
    try:
        flat = np.array(tokens, dtype=np.float64)
    except ValueError:
        for row_index, number in enumerate(line_numbers):
            for token in tokens[row_index * width : (row_index + 1) * width]:
                try:
                    float(token)
                except ValueError:
                    raise InvalidPrompt(f"{fmt} line {number}: {token!r} is not a number") from None
        raise  # pragma: no cover - np.array and float() agree on what parses
    table = flat.reshape(-1, width)
    normals = table[:, 3:6] if width == 6 else None
    return PointCloud(table[:, :3], normals)


# --------------------------------------------------------------------------- NPY / NPZ

_NPY_MAGIC = b"\x93NUMPY"
#: names under which a lone npz array is read as the points ("arr_0" is what
#: ``np.savez(f, array)`` calls it); any other lone array is refused, not guessed at
_NPZ_POINT_NAMES = (
    "points",
    "arr_0",
    "xyz",
    "pts",
    "cloud",
    "point_cloud",
    "pointcloud",
    "pc",
    "vertices",
    "verts",
    "positions",
    "pos",
    "coords",
    "coordinates",
)
_ZIP_MAGIC = (b"PK\x03\x04", b"PK\x05\x06")


def _read_numpy(data: bytes, fmt: str) -> PointCloud:
    if data.startswith(_ZIP_MAGIC):
        return _read_npz(data)
    if not data.startswith(_NPY_MAGIC):
        if data[:1] == b"\x80":
            raise InvalidPrompt(f"{fmt} prompt holds pickled data, which is not accepted")
        raise InvalidPrompt(f"not a valid {fmt} file: it has neither the .npy nor the .npz header")
    try:
        array = np.load(io.BytesIO(data), allow_pickle=False)
    except ValueError as exc:
        if "pickle" in str(exc).lower() or "object" in str(exc).lower():
            raise InvalidPrompt(
                f"{fmt} prompt holds pickled Python objects, which are not accepted"
            ) from None
        raise InvalidPrompt(f"could not read {fmt} array: {exc}") from None
    except (OSError, EOFError) as exc:
        raise InvalidPrompt(f"could not read {fmt} array: {exc}") from None
    return _cloud_from_array(np.asarray(array), "npy array")


def _read_npz(data: bytes) -> PointCloud:
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as archive:
            keys = list(archive.keys())
            if "points" in keys:
                points = _numeric(archive["points"], "npz 'points'")
                if points.ndim != 2 or points.shape[1] != 3:
                    raise InvalidPrompt(f"npz 'points' must be (n,3), got {points.shape}")
                normals = None
                if "normals" in keys:
                    normals = _numeric(archive["normals"], "npz 'normals'")
                    if normals.shape != points.shape:
                        raise InvalidPrompt(
                            f"npz 'normals' must match 'points' {points.shape}, got {normals.shape}"
                        )
                return PointCloud(points.astype(np.float64), _as_float(normals))
            if len(keys) == 1 and keys[0].lower() in _NPZ_POINT_NAMES:
                return _cloud_from_array(archive[keys[0]], f"npz array {keys[0]!r}")
            raise InvalidPrompt(
                f"npz prompt needs a 'points' array (and optionally 'normals'), got keys {keys}"
                f"; a lone (n,3) or (n,6) array may instead be named one of "
                f"{', '.join(_NPZ_POINT_NAMES[1:])}"
            )
    except ValueError as exc:
        if "pickle" in str(exc).lower() or "object" in str(exc).lower():
            raise InvalidPrompt(
                "npz prompt holds pickled Python objects, which are not accepted"
            ) from None
        raise InvalidPrompt(f"could not read npz archive: {exc}") from None
    except (OSError, EOFError, zipfile.BadZipFile, KeyError) as exc:
        raise InvalidPrompt(f"could not read npz archive: {exc}") from None


def _numeric(array: Any, what: str) -> np.ndarray:
    array = np.asarray(array)
    if array.dtype.kind not in "fiu":
        raise InvalidPrompt(f"{what} must hold real numbers, got dtype {array.dtype}")
    return array


def _as_float(array: np.ndarray | None) -> FloatArray | None:
    return None if array is None else array.astype(np.float64)


def _cloud_from_array(array: Any, what: str) -> PointCloud:
    array = _numeric(array, what)
    if array.ndim != 2 or array.shape[1] not in (3, 6):
        raise InvalidPrompt(f"{what} must be (n,3) or (n,6), got shape {array.shape}")
    table = array.astype(np.float64)
    return PointCloud(table[:, :3], table[:, 3:6] if table.shape[1] == 6 else None)


# --------------------------------------------------------------------------- meshes


def _check_sample_points(sample_points: int, limits: CloudLimits) -> None:
    if not limits.min_points <= sample_points <= limits.max_points:
        raise InvalidPrompt(
            f"sample_points={sample_points} is out of range: it must be between "
            f"{limits.min_points} and {limits.max_points}"
        )


def _make_trimesh(vertices: FloatArray, triangles: IntArray) -> trimesh.Trimesh:
    """A trimesh from vertices (v,3) and triangles (t,3), kept as given (no processing)."""
    import trimesh

    return trimesh.Trimesh(vertices=vertices, faces=triangles, process=False, validate=False)


def _is_gzip(data: bytes, fmt: str) -> bool:
    """``data`` starts with gzip's magic bytes (and, for STL, whose 80-byte header may
    hold anything, is not a binary STL of the right length)."""
    return data[:2] == b"\x1f\x8b" and not (fmt == "stl" and _stl_problem(data) is None)


def _gzip_message(fmt: str) -> str:
    return (
        f"the {fmt} file is gzip-compressed: decompress it (gunzip) and upload the "
        f"{fmt} file itself"
    )


def _stl_problem(data: bytes) -> str | None:
    """What is wrong with a binary STL whose length does not match its header's triangle
    count, or None (a binary STL of the right length, or an ASCII one)."""
    head = data[:4096]
    if data.lstrip()[:5].lower() == b"solid" and head.isascii() and b"\x00" not in head:
        return None  # ASCII STL
    if len(data) < 84:
        return f"a binary STL needs an 84-byte header, but the file holds {len(data)} bytes"
    declared = int.from_bytes(data[80:84], "little")
    expected = 84 + 50 * declared
    if len(data) == expected:
        return None
    whole, spare = divmod(len(data) - 84, 50)
    tail = f" and {spare} more bytes" if spare else ""
    return (
        f"binary STL header declares {declared} triangles ({expected} bytes), but the file "
        f"holds {len(data)} bytes ({whole} triangles{tail}): it is truncated or its "
        "triangle count is wrong"
    )


def _external_buffers(data: bytes) -> list[str]:
    """The external files (``uri`` not a ``data:`` URI) a .gltf's buffers refer to."""
    try:
        document = json.loads(data)
    except (ValueError, UnicodeDecodeError, RecursionError):  # nested past the stack
        return []  # not JSON: trimesh reports it
    buffers = document.get("buffers") if isinstance(document, dict) else None
    uris = [b.get("uri") for b in buffers or [] if isinstance(b, dict)]
    return [u for u in uris if isinstance(u, str) and not u.startswith("data:")]


#: glTF accessor component types by code (the spec's names)
_GLTF_COMPONENTS = {
    5120: "BYTE",
    5121: "UNSIGNED_BYTE",
    5122: "SHORT",
    5123: "UNSIGNED_SHORT",
    5125: "UNSIGNED_INT",
    5126: "FLOAT",
}
#: what a triangle primitive's accessors may be: (attribute, type, component types)
_GLTF_INDICES = ("indices", "SCALAR", (5121, 5123, 5125))
_GLTF_POSITION = ("POSITION", "VEC3", (5126,))
#: POSITION component types KHR_mesh_quantization adds
_GLTF_QUANTIZED = (5120, 5121, 5122, 5123)
#: primitive modes with triangles (TRIANGLES, TRIANGLE_STRIP, TRIANGLE_FAN); 4 is default
_GLTF_TRIANGLE_MODES = (4, 5, 6)


def _gltf_document(data: bytes, fmt: str) -> dict[str, Any] | None:
    """The JSON of a .gltf, or of a .glb's first chunk; None when it cannot be read (the
    loader then reports it)."""
    raw = data
    if fmt == "glb":
        if len(data) < 20 or data[:4] != b"glTF" or data[16:20] != b"JSON":
            return None
        (length,) = struct.unpack_from("<I", data, 12)
        raw = data[20 : 20 + length]
    try:
        document = json.loads(raw)
    except (ValueError, UnicodeDecodeError, RecursionError):
        return None
    return document if isinstance(document, dict) else None


def gltf_accessor_problem(data: bytes, fmt: str) -> str | None:
    """What is wrong with a GLB/glTF triangle primitive whose index or position accessor
    is missing, or of a type or component type the spec does not allow (trimesh reads an
    index buffer declared FLOAT as floats and truncates them to vertex 0: every face
    collapses), or None."""
    document = _gltf_document(data, fmt) if fmt in ("glb", "gltf") else None
    if document is None:
        return None
    accessors = document.get("accessors")
    accessors = accessors if isinstance(accessors, list) else []
    quantized = "KHR_mesh_quantization" in (document.get("extensionsUsed") or [])
    meshes = document.get("meshes")
    for m, mesh in enumerate(meshes if isinstance(meshes, list) else []):
        primitives = mesh.get("primitives") if isinstance(mesh, dict) else None
        for p, primitive in enumerate(primitives if isinstance(primitives, list) else []):
            if not isinstance(primitive, dict):
                continue
            if primitive.get("mode", 4) not in _GLTF_TRIANGLE_MODES:
                continue  # points and lines: not read as faces
            attributes = primitive.get("attributes")
            attributes = attributes if isinstance(attributes, dict) else {}
            for name, kind, allowed in (_GLTF_INDICES, _GLTF_POSITION):
                index = primitive.get(name) if name == "indices" else attributes.get(name)
                if index is None and name == "indices":
                    continue  # non-indexed: vertices in order
                where = f"mesh {m} primitive {p}"
                if not isinstance(index, int) or not 0 <= index < len(accessors):
                    return (
                        f"{where}: its {name} accessor {index!r} is not one of the file's "
                        f"{len(accessors)} accessors"
                    )
                accessor = accessors[index] if isinstance(accessors[index], dict) else {}
                component, shape = accessor.get("componentType"), accessor.get("type")
                ok = allowed + (_GLTF_QUANTIZED if quantized and name == "POSITION" else ())
                if shape != kind or component not in ok:
                    named = _GLTF_COMPONENTS.get(component) if isinstance(component, int) else None
                    got = named or repr(component)
                    *rest, last = (_GLTF_COMPONENTS[c] for c in ok)
                    want = f"{', '.join(rest)} or {last}" if rest else last
                    return (
                        f"{where}: its {name} accessor {index} is {shape} {got}; {name} "
                        f"must be {kind} with component type {want}"
                    )
    return None


def mesh_file_problem(data: bytes, fmt: str) -> str | None:
    """Why a ``fmt`` mesh file cannot be read, for files trimesh misreports (it says "no
    faces" or raises a TypeError), or None: gzip-compressed bytes, a .gltf whose buffers
    are separate files, a binary STL whose length does not match its triangle count."""
    if _is_gzip(data, fmt):
        return _gzip_message(fmt)
    if fmt == "gltf":
        external = _external_buffers(data)
        if external:
            return (
                f"the gltf file keeps its data in external buffer files "
                f"({', '.join(external[:3])}), which are not supported: upload a .glb "
                "(binary glTF), or a .gltf with its buffers embedded as data: URIs"
            )
    if fmt == "stl":
        return _stl_problem(data)
    return None


def _check_coordinates(values: FloatArray, what: str, noun: str) -> float:
    """Refuse NaN/inf ``values`` (n,3) and any beyond ±``MAX_ABS_COORDINATE``; the message
    starts with ``what`` (the prompt, an OBJ mesh) and counts ``noun``. Returns the
    largest |value|."""
    bad = int(np.count_nonzero(~np.isfinite(values)))
    if bad:
        raise InvalidPrompt(f"{what} has {bad} NaN/inf {noun}")
    largest = float(np.max(np.abs(values))) if values.size else 0.0
    if largest > MAX_ABS_COORDINATE:
        raise InvalidPrompt(f"{what} has {beyond_bound(values, largest)}")
    return largest


def _check_mesh_vertices(vertices: FloatArray, fmt: str) -> None:
    """Refuse NaN/inf vertex coordinates and any beyond ±``MAX_ABS_COORDINATE``."""
    _check_coordinates(vertices, f"{fmt} mesh", "vertex coordinates")


def _load_trimesh(data: bytes, fmt: str) -> trimesh.Trimesh:
    """Load a mesh from bytes with trimesh, flattening scenes; requires > 0 faces and
    finite vertices within ±``MAX_ABS_COORDINATE`` (checked before trimesh's processing,
    which would drop NaN/inf vertices and their faces silently). The processing (a vertex
    merge) runs in :func:`merge_frame`, where huge coordinates do not overflow it."""
    import trimesh

    if problem := gltf_accessor_problem(data, fmt):
        raise InvalidPrompt(f"could not read {fmt} mesh: {problem}")
    try:
        loaded = trimesh.load(io.BytesIO(data), file_type=fmt, force="mesh", process=False)
    except Exception as exc:  # trimesh raises many kinds for bad bytes, some cryptic
        why = mesh_file_problem(data, fmt) or (
            f"the file is malformed or truncated ({type(exc).__name__}: {exc})"
        )
        raise InvalidPrompt(f"could not read {fmt} mesh: {why}") from None
    if not isinstance(loaded, trimesh.Trimesh):
        raise InvalidPrompt(f"could not read {fmt} mesh: got {type(loaded).__name__}, not a mesh")
    if len(loaded.faces) == 0:
        problem = mesh_file_problem(data, fmt)
        raise InvalidPrompt(f"could not read {fmt} mesh: {problem or 'it has no faces'}")
    vertices = np.asarray(loaded.vertices, dtype=np.float64)
    _check_mesh_vertices(vertices, fmt)
    if problem := face_index_problem(np.asarray(loaded.faces), len(vertices)):
        raise InvalidPrompt(f"could not read {fmt} mesh: {problem}")
    centre, scale = merge_frame(vertices)
    if scale == 1.0 and not centre.any():
        return loaded.process()
    loaded.vertices = (vertices - centre) / scale
    loaded.process()
    loaded.vertices = np.asarray(loaded.vertices, dtype=np.float64) * scale + centre
    return loaded


def face_index_problem(faces: IntArray, n_vertices: int) -> str | None:
    """What is wrong with ``faces`` if an index names none of the ``n_vertices`` vertices
    (a GLB's index accessor, or a PLY face row, may point past them, or below 0)."""
    if faces.size == 0:
        return None
    low, high = int(faces.min()), int(faces.max())
    if low >= 0 and high < n_vertices:
        return None
    bad = high if high >= n_vertices else low
    return f"a face refers to vertex {bad}, but the mesh has {n_vertices} vertices"


def _sample_mesh(mesh: trimesh.Trimesh, count: int, seed: int, fmt: str) -> PointCloud:
    """Area-weighted, seeded surface sample: points (count,3), face normals (count,3) of a
    mesh whose vertices were checked (:func:`_check_mesh_vertices`)."""
    import trimesh

    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    area = float(mesh.area)
    if not area > 0.0:
        raise InvalidPrompt(f"degenerate {fmt} mesh: its surface area is zero")
    points, face_index = trimesh.sample.sample_surface(mesh, count, seed=seed)
    # normals from the sampled triangles themselves: a face is only sampled if its area is
    # positive, so its cross product is nonzero (trimesh zeroes normals of tiny faces)
    corners = vertices[np.asarray(mesh.faces, dtype=np.int64)[face_index]]
    normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    normals /= np.linalg.norm(normals, axis=1)[:, None]
    return PointCloud(np.asarray(points, dtype=np.float64), normals)
