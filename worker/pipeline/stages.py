"""The job's stage functions on arrays: what plan, generate and finalize compute.

Tasks and the embedded executor call these through :mod:`worker.service`, which adds the
database and blob store around them.
"""

from __future__ import annotations

import io
from dataclasses import dataclass

import numpy as np

from worker.pipeline.assemble import place
from worker.pipeline.retrieve import Pose, retrieve_pose
from worker.pipeline.types import FloatArray, IntArray, MeshData, PointCloud


@dataclass(frozen=True)
class PartCloud:
    """One segment of the prompt: its label and its points (world frame, with normals)."""

    segment: int
    cloud: PointCloud


def prepare_cloud(cloud: PointCloud, max_points: int, seed: int) -> PointCloud:
    """Subsample to at most ``max_points`` (seeded) and make sure normals exist, outward."""
    from worker.pipeline.normals import ensure_normals

    if len(cloud) > max_points:
        keep = np.sort(np.random.default_rng(seed).choice(len(cloud), max_points, replace=False))
        cloud = cloud.subset(keep)
    return ensure_normals(cloud)


def split_parts(cloud: PointCloud, labels: IntArray) -> list[PartCloud]:
    """labels : (n,) int -> one PartCloud per distinct label, in label order."""
    if labels.shape != (len(cloud),):
        raise ValueError(f"labels must be ({len(cloud)},), got {labels.shape}")
    return [PartCloud(int(k), cloud.subset(labels == k)) for k in np.unique(labels)]


def make_batches(n_parts: int, batch_size: int) -> list[list[int]]:
    """Part indices grouped into consecutive batches of at most ``batch_size``."""
    if batch_size < 1:
        raise ValueError("batch_size must be >= 1")
    return [list(range(i, min(i + batch_size, n_parts))) for i in range(0, n_parts, batch_size)]


def place_part(mesh: MeshData, part: PointCloud, seed: int) -> tuple[Pose, MeshData]:
    """Retrieve the part's pose and bake it: (pose, placed mesh in the world frame)."""
    pose = retrieve_pose(mesh, part, seed=seed)
    return pose, place(mesh, pose.final)


def cloud_to_npz(cloud: PointCloud, labels: IntArray | None = None) -> bytes:
    """points (n,3), normals (n,3)?, labels (n,)? as an .npz blob (uncompressed: speed)."""
    arrays: dict[str, np.ndarray] = {"points": cloud.points}
    if cloud.normals is not None:
        arrays["normals"] = cloud.normals
    if labels is not None:
        arrays["labels"] = labels
    buf = io.BytesIO()
    np.savez(buf, **arrays)  # type: ignore[arg-type]
    return buf.getvalue()


def cloud_from_npz(data: bytes) -> tuple[PointCloud, IntArray | None]:
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        points: FloatArray = np.asarray(z["points"], dtype=np.float64)
        normals = np.asarray(z["normals"], dtype=np.float64) if "normals" in z else None
        labels = np.asarray(z["labels"], dtype=np.int64) if "labels" in z else None
    return PointCloud(points, normals), labels
