"""The sparse voxel structure an image or text prompt is lifted to (TRELLIS's SLAT, CPU side).

A :class:`SparseStructure` holds the occupied cells of a ``resolution³`` grid over the cube
[−0.5, 0.5]³ in **our** frame: Y up (as glTF and the prompt meshes). TRELLIS works Z up
and exports Y up by (x, y, z) → (x, z, −y); :func:`from_trellis_coords` applies exactly
that to its ``coords [N, 4] = (batch, x, y, z)``. Cell ``(i, j, k)`` spans
``[i, i+1]/res − 0.5`` along x, and so on; its centre is ``(i + 0.5)/res − 0.5``.

From a structure, :func:`surface_mesh` extracts a closed surface with outward faces
(surface nets on the occupancy: one vertex per boundary cell, one quad per boundary face,
relaxed a few steps inside its cell) and :func:`surface_cloud` samples the prompt cloud
with outward normals from it. :func:`voxelize` goes the other way, from a mesh.
"""

from __future__ import annotations

import io
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from worker.pipeline.types import FloatArray, IntArray, MeshData, PointCloud

BoolGrid = NDArray[np.bool_]
DEFAULT_RESOLUTION = 64
FRAME = "y_up"


@dataclass(frozen=True)
class SparseStructure:
    """coords : (n,3) int64 cell indices in [0, resolution); features : (n,c) float32 or None.

    ``frame`` is always ``"y_up"`` (see the module docstring). Coordinates are unique and
    sorted (x, then y, then z), so equal structures have equal bytes.
    """

    coords: IntArray
    resolution: int = DEFAULT_RESOLUTION
    features: NDArray[np.float32] | None = None
    frame: str = FRAME

    def __post_init__(self) -> None:
        c = self.coords
        if c.ndim != 2 or c.shape[1] != 3:
            raise ValueError(f"coords must be (n,3), got {c.shape}")
        if not 2 <= self.resolution <= 1024:
            raise ValueError(f"resolution must be in [2, 1024], got {self.resolution}")
        if len(c) and (c.min() < 0 or c.max() >= self.resolution):
            raise ValueError(f"coords must lie in [0, {self.resolution}), got {c.min()}..{c.max()}")
        if self.features is not None and (self.features.ndim != 2 or len(self.features) != len(c)):
            raise ValueError(f"features must be (n,c) with n = {len(c)}, got {self.features.shape}")
        if self.frame != FRAME:
            raise ValueError(f"frame must be {FRAME!r}, got {self.frame!r}")

    def __len__(self) -> int:
        return int(self.coords.shape[0])

    @classmethod
    def from_occupancy(cls, occupancy: BoolGrid) -> SparseStructure:
        """occupancy : (r,r,r) bool -> its occupied cells."""
        occ = np.asarray(occupancy, dtype=bool)
        if occ.ndim != 3 or len(set(occ.shape)) != 1:
            raise ValueError(f"occupancy must be a cube (r,r,r), got {occ.shape}")
        return cls(np.argwhere(occ).astype(np.int64), resolution=occ.shape[0])

    def occupancy(self) -> BoolGrid:
        """(r,r,r) bool, True where a cell is occupied."""
        r = self.resolution
        grid = np.zeros((r, r, r), dtype=bool)
        grid[self.coords[:, 0], self.coords[:, 1], self.coords[:, 2]] = True
        return grid

    def centers(self) -> FloatArray:
        """(n,3) cell centres in [−0.5, 0.5]³."""
        out: FloatArray = (self.coords + 0.5) / self.resolution - 0.5
        return out

    def to_npz(self) -> bytes:
        """The structure as an .npz blob: coords (n,3) int16/int32, resolution, frame."""
        arrays: dict[str, np.ndarray] = {
            "coords": self.coords.astype(np.int32),
            "resolution": np.array(self.resolution, dtype=np.int32),
            "frame": np.array(self.frame),
        }
        if self.features is not None:
            arrays["features"] = self.features.astype(np.float32)
        buf = io.BytesIO()
        np.savez_compressed(buf, **arrays)  # type: ignore[arg-type]
        return buf.getvalue()

    @classmethod
    def from_npz(cls, data: bytes) -> SparseStructure:
        try:
            with np.load(io.BytesIO(data), allow_pickle=False) as z:
                coords = np.asarray(z["coords"], dtype=np.int64).reshape(-1, 3)
                resolution = int(z["resolution"])
                frame = str(z["frame"])
                features = np.asarray(z["features"], np.float32) if "features" in z else None
        except (OSError, KeyError, ValueError) as exc:
            raise ValueError(f"not a sparse-structure blob: {exc}") from exc
        return cls(coords, resolution, features, frame)


def canonical(
    coords: IntArray, resolution: int, features: NDArray[np.float32] | None = None
) -> SparseStructure:
    """Unique, sorted coords (features follow their cell; duplicates keep the first)."""
    coords = np.asarray(coords, dtype=np.int64).reshape(-1, 3)
    flat = (coords[:, 0] * resolution + coords[:, 1]) * resolution + coords[:, 2]
    _, first = np.unique(flat, return_index=True)
    return SparseStructure(coords[first], resolution, None if features is None else features[first])


def from_trellis_coords(
    coords: NDArray[np.integer],
    resolution: int = DEFAULT_RESOLUTION,
    batch: int = 0,
    features: NDArray[np.float32] | None = None,
) -> SparseStructure:
    """TRELLIS ``coords`` (N,4) = (batch, x, y, z), Z up -> our Y-up structure.

    (x, y, z) → (x, z, −y) on the cube [−0.5, 0.5]³ is, on cell indices,
    (i, j, k) → (i, k, r − 1 − j).
    """
    c = np.asarray(coords)
    if c.ndim != 2 or c.shape[1] != 4:
        raise ValueError(f"TRELLIS coords must be (N,4) = (batch, x, y, z), got {c.shape}")
    keep = c[:, 0] == batch
    xyz = c[keep, 1:].astype(np.int64)
    ours = np.stack([xyz[:, 0], xyz[:, 2], resolution - 1 - xyz[:, 1]], axis=1)
    feats = None if features is None else np.asarray(features, np.float32)[keep]
    return canonical(ours, resolution, feats)


def zup_to_yup(points: FloatArray) -> FloatArray:
    """(n,3) Z-up points -> Y-up: (x, y, z) → (x, z, −y)."""
    p = np.asarray(points, dtype=np.float64)
    return np.stack([p[:, 0], p[:, 2], -p[:, 1]], axis=1)


# -- mesh -> structure --------------------------------------------------------------------


def voxelize(
    mesh: MeshData, resolution: int = DEFAULT_RESOLUTION, *, fill: bool = True
) -> SparseStructure:
    """The cells of [−0.5, 0.5]³ a mesh's surface passes through, and (``fill``) their inside.

    The mesh is taken as already in the grid's frame. Surface cells come from dense
    area-weighted samples (several per cell face); the inside from a hole fill of the shell,
    so a mesh that is not watertight still fills where its shell closes at this resolution.
    """
    from worker.pipeline.samples import sample_surface

    r = resolution
    area = _mesh_area(mesh)
    n = int(min(2_000_000, max(20_000, 8 * area * r * r)))
    pts = sample_surface(mesh, n, seed=0).points
    idx = np.floor((pts + 0.5) * r).astype(np.int64)
    idx = idx[np.all((idx >= 0) & (idx < r), axis=1)]
    occ = np.zeros((r, r, r), dtype=bool)
    occ[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    if fill:
        occ = fill_holes(occ)
    return SparseStructure.from_occupancy(occ)


def fill_holes(occ: BoolGrid) -> BoolGrid:
    """A bool grid (any rank) -> the same with every empty cell filled that no path of
    empty cells, face to face, joins to the grid's border: ``scipy.ndimage.binary_fill_holes``
    by one labelling of the empty cells instead of a dilation run until nothing changes (a
    third of the time at 256³)."""
    from scipy import ndimage

    labels, count = ndimage.label(~occ)  # face-connected, as binary_fill_holes spreads
    outside = np.zeros(count + 1, dtype=bool)
    for axis in range(labels.ndim):
        outside[np.take(labels, [0, -1], axis=axis).ravel()] = True
    outside[0] = False  # label 0: the occupied cells
    out: BoolGrid = ~outside[labels]
    return out


def _mesh_area(mesh: MeshData) -> float:
    v, f = mesh.vertices, mesh.faces
    if len(f) == 0:
        return 0.0
    cross = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    return float(0.5 * np.linalg.norm(cross, axis=1).sum())


# -- structure -> surface -----------------------------------------------------------------

# For a grid edge along axis a, the four cells around it (offsets of their min corner in the
# two other axes, cyclic order), listed counter-clockwise seen from +a.
_AROUND = ((-1, -1), (0, -1), (0, 0), (-1, 0))


def surface_mesh(structure: SparseStructure, relax: int = 3) -> MeshData:
    """A closed surface around the occupied cells, faces wound outward, in [−0.5, 0.5]³.

    Surface nets on the binary occupancy: a vertex in every dual cell that straddles the
    boundary (at first the mean of its boundary edge midpoints), a quad (two triangles)
    across every boundary face, then ``relax`` Laplacian steps, each vertex clamped to its
    dual cell so thin parts survive. Vertices : (v,3); faces : (f,3).
    """
    r = structure.resolution
    occ = np.zeros((r + 2, r + 2, r + 2), dtype=bool)
    if len(structure):
        c = structure.coords + 1
        occ[c[:, 0], c[:, 1], c[:, 2]] = True
    if not occ.any():
        raise ValueError("the sparse structure is empty: no surface to extract")
    # Sample s[i,j,k] = occupancy of padded cell (i,j,k), located at its centre. A dual cell
    # (i,j,k) has the 8 samples (i..i+1, j..j+1, k..k+1) as corners.
    s = occ
    n = r + 1
    bits = [(di, dj, dk) for di in (0, 1) for dj in (0, 1) for dk in (0, 1)]
    count = np.zeros((n, n, n), dtype=np.uint8)
    for di, dj, dk in bits:
        count += s[di : di + n, dj : dj + n, dk : dk + n]
    active = (count > 0) & (count < 8)
    del count
    cell_ids = np.full((n, n, n), -1, dtype=np.int64)
    act = np.argwhere(active)
    cell_ids[act[:, 0], act[:, 1], act[:, 2]] = np.arange(len(act))
    # each active dual cell's 8 corner samples, in the order of ``bits``
    corners = [s[act[:, 0] + di, act[:, 1] + dj, act[:, 2] + dk] for di, dj, dk in bits]

    # initial vertex: mean of the midpoints of the dual cell's sign-changing edges
    sums = np.zeros((len(act), 3))
    hits = np.zeros(len(act))
    for a in range(8):
        for b in range(a + 1, 8):
            pa, pb = np.array(bits[a]), np.array(bits[b])
            if np.abs(pa - pb).sum() != 1:
                continue
            crossing = corners[a] != corners[b]
            sums[crossing] += (pa + pb) / 2.0
            hits[crossing] += 1
    local = sums / np.maximum(hits, 1)[:, None]  # in [0,1]³ within the dual cell

    faces: list[IntArray] = []
    for axis in range(3):
        u, v = (axis + 1) % 3, (axis + 2) % 3
        lo = [slice(0, r + 1)] * 3
        hi = [slice(0, r + 1)] * 3
        lo[axis] = slice(0, r + 1)
        hi[axis] = slice(1, r + 2)
        a_in = s[tuple(lo)]
        b_in = s[tuple(hi)]
        # only edges whose 4 surrounding dual cells exist: other coords in 1..r
        change = a_in != b_in
        mask = np.zeros_like(change)
        inner = [slice(None)] * 3
        inner[u] = slice(1, r + 1)
        inner[v] = slice(1, r + 1)
        mask[tuple(inner)] = change[tuple(inner)]
        edges = np.argwhere(mask)  # sample index (lower end) of each sign-changing edge
        if not len(edges):
            continue
        outward_pos = a_in[edges[:, 0], edges[:, 1], edges[:, 2]]  # inside at the low end
        quad = np.empty((len(edges), 4), dtype=np.int64)
        for q, (ou, ov) in enumerate(_AROUND):
            cell = edges.copy()
            cell[:, u] += ou
            cell[:, v] += ov
            quad[:, q] = cell_ids[cell[:, 0], cell[:, 1], cell[:, 2]]
        quad[~outward_pos] = quad[~outward_pos][:, ::-1]
        faces.append(np.concatenate([quad[:, [0, 1, 2]], quad[:, [0, 2, 3]]]))
    tri = np.concatenate(faces)
    # relax: move each vertex towards its neighbours' mean, staying inside its dual cell
    if relax > 0:
        edges_all = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
        deg = np.bincount(edges_all[:, 0], minlength=len(act)).astype(np.float64)
        pos = act + local
        for _ in range(relax):
            ends = pos[edges_all[:, 1]]
            acc = np.stack(
                [np.bincount(edges_all[:, 0], ends[:, d], minlength=len(act)) for d in range(3)],
                axis=1,
            )
            mean = acc / np.maximum(deg, 1)[:, None]
            pos = np.clip(0.5 * pos + 0.5 * mean, act, act + 1.0)
    else:
        pos = act + local
    # dual cell (i,j,k) spans padded sample centres i..i+1; padded sample i sits at grid
    # cell i−1's centre: world = (i − 1 + 0.5)/r − 0.5
    vertices = (pos - 0.5) / r - 0.5
    return MeshData(vertices.astype(np.float64), tri.astype(np.int64))


def surface_cloud(structure: SparseStructure, n: int, seed: int) -> tuple[PointCloud, MeshData]:
    """(n points with outward unit normals on :func:`surface_mesh`, that mesh)."""
    from worker.pipeline.samples import sample_surface

    mesh = surface_mesh(structure)
    return sample_surface(mesh, n, seed), mesh
