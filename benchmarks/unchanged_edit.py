"""Image-guided edits of an unchanged object: how many parts they add (ideally none).

For each mesh (normalized: box centre at 0, longest side 1): version 1 is generated from
8,192 points sampled on it; front, top and left shaded 256² renders of the same mesh are
uploaded twice, as named views and with their explicit cameras; each set guides an edit of
version 1 (a branch beside it), once as meshrag runs it (the guidance also explained by
the base's own visual hull: ``worker.pipeline.edit.base_hull``) and once with the base's
surface alone, side by side in one run. Printed per mesh and view kind: parts added with
the hull / without it, and the residual points of each.

    .venv/bin/python benchmarks/unchanged_edit.py [--meshes ../shared/data/meshes]
        [--names finegrained__Table4.obj finegrained__ChairNoArms1.obj common__teapot.obj]

Without the shared meshes it edits the project's procedural table and chair.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

NAMES = ["finegrained__Table4.obj", "finegrained__ChairNoArms1.obj", "common__teapot.obj"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--meshes", type=Path, default=ROOT.parent / "shared" / "data" / "meshes")
    ap.add_argument("--names", nargs="*", default=NAMES)
    args = ap.parse_args()

    os.environ["MESHRAG_HOME"] = tempfile.mkdtemp(prefix="meshrag-unchanged-")
    for name in ("MESHRAG_BROKER_URL", "MESHRAG_DATABASE_URL", "MESHRAG_BLOB_URL"):
        os.environ.pop(name, None)
    import numpy as np

    from schemas import EditRequest, GenerateRequest, JobState
    from worker import edits
    from worker.client import Client
    from worker.pipeline.render import normalize_mesh, render_views, to_png
    from worker.pipeline.samples import chair, sample_surface, table, write_ply
    from worker.pipeline.types import MeshData

    objects: list[tuple[str, MeshData]] = []
    if args.meshes.is_dir():
        import trimesh

        for name in args.names:
            tm = trimesh.load(args.meshes / name, force="mesh", process=False)
            mesh = MeshData(np.asarray(tm.vertices, np.float64), np.asarray(tm.faces, np.int64))
            objects.append((name, mesh))
    else:
        print(f"no {args.meshes}: the procedural table and chair", file=sys.stderr)
        objects = [("procedural table", table(0)), ("procedural chair", chair(0))]

    client = Client()
    with_hull = edits._base_hull

    def edit(asset: Any, views: list[Any], hull: bool) -> tuple[int, int]:
        """(parts of the edit's version, its residual points)."""
        edits._base_hull = with_hull if hull else (lambda *_: None)  # type: ignore[assignment]
        try:
            request = EditRequest(
                asset_id=asset, base_version=1, branch=True, guidance=client.image_prompt(views)
            )
            st = client.wait(client.submit(request), 600)
        finally:
            edits._base_hull = with_hull  # type: ignore[assignment]
        if st.state is not JobState.succeeded or st.result is None:
            raise SystemExit(f"edit failed: {st.error}")
        summary = client.manifest(asset, st.result.version).edit or {}
        return st.result.parts, int(summary.get("residual_points", 0))

    print(f"{'mesh':<34} {'views':<7} {'v1 parts':>8} {'added with hull / without':>26}")
    total = {True: 0, False: 0}
    for name, raw in objects:
        mesh = normalize_mesh(raw)
        cloud = client.upload_prompt(
            write_ply(sample_surface(mesh, 8192, seed=0)), filename="p.ply"
        )
        first = client.wait(client.submit(GenerateRequest(prompt=cloud)), 600)
        if first.state is not JobState.succeeded or first.result is None:
            raise SystemExit(f"{name}: version 1 failed: {first.error}")
        asset, parts = first.result.asset_id, first.result.parts
        renders = render_views(mesh, ("front", "top", "left"), 256)
        for kind in ("named", "camera"):
            views = []
            for label, (image, cam) in renders.items():
                camera = {
                    "azimuth": cam.azimuth,
                    "elevation": cam.elevation,
                    "ortho_scale": cam.ortho_scale,
                }
                views.append(
                    client.upload_image(
                        to_png(image),
                        view=label if kind == "named" else None,
                        camera=None if kind == "named" else camera,
                        filename=f"{label}.png",
                    )
                )
            (p_with, r_with), (p_without, r_without) = (
                edit(asset, views, h) for h in (True, False)
            )
            total[True] += p_with - parts
            total[False] += p_without - parts
            print(
                f"{name:<34} {kind:<7} {parts:>8} {p_with - parts:>12} / {p_without - parts:<6}"
                f"  (residual points {r_with} / {r_without})"
            )
    print(f"parts added over all edits: {total[True]} with the base's hull, {total[False]} without")
    return 0


if __name__ == "__main__":
    sys.exit(main())
