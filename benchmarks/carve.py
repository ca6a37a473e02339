"""Seconds to carve a visual hull: block by block (the default) against cell by cell.

For each mesh, three orthographic views (front, top, left) and one oblique view are
rendered at 256 px before the clock starts; their silhouettes are carved through grids of
64³, 128³ and 256³ over the cube the views frame, by ``visual_hull.carve`` with its
default blocks and with ``block=1`` (every cell tested), in alternating order, each
``--rounds`` times. Both must keep the same cells (checked on every run); the table
gives the median seconds of each and the median of the per-mesh ratios.

    .venv/bin/python benchmarks/carve.py [--meshes ../shared/data/meshes] [--limit 8]

Without the shared meshes it carves the project's procedural samples (chair, table, mug).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--meshes", type=Path, default=ROOT.parent / "shared" / "data" / "meshes")
    ap.add_argument("--limit", type=int, default=8, help="meshes to render views from")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--resolutions", default="64,128,256")
    args = ap.parse_args()

    import numpy as np

    from worker.evaluate import meshes_or_samples
    from worker.pipeline.lift.visual_hull import carve, silhouette
    from worker.pipeline.render import render_views

    meshes = meshes_or_samples(args.meshes, args.limit)
    resolutions = [int(r) for r in args.resolutions.split(",")]

    rows: dict[int, dict[str, list[float]]] = {r: {"cells": [], "blocks": []} for r in resolutions}
    kept: dict[int, list[int]] = {r: [] for r in resolutions}
    for name, mesh in meshes.items():
        views = render_views(mesh, ("front", "top", "left", (45.0, 30.0)), size=256)
        masks = [silhouette(img) for img, _ in views.values()]
        cams = [cam for _, cam in views.values()]
        center = np.asarray(cams[0].center, dtype=np.float64)
        side = 1.2  # the normalized mesh's longest side is 1: a margin around it
        for r in resolutions:
            seconds: dict[str, list[float]] = {"cells": [], "blocks": []}
            for n in range(args.rounds):
                order = ("cells", "blocks") if n % 2 == 0 else ("blocks", "cells")
                got: dict[str, np.ndarray] = {}
                for how in order:
                    options = {"block": 1} if how == "cells" else {}  # else: the default
                    t0 = time.perf_counter()
                    got[how] = carve(masks, cams, r, center, side, **options)
                    seconds[how].append(time.perf_counter() - t0)
                if not np.array_equal(got["cells"], got["blocks"]):
                    raise SystemExit(f"{name} at {r}³: the block carve kept other cells")
            for how in seconds:
                rows[r][how].append(statistics.median(seconds[how]))
            kept[r].append(int(got["blocks"].sum()))
        print(
            f"  {name:<40} "
            + "  ".join(f"{r}³ {rows[r]['cells'][-1] / rows[r]['blocks'][-1]:5.1f}x" for r in rows),
            file=sys.stderr,
        )
    print(
        f"\ncarve of 4 views (256 px), {len(meshes)} meshes, median of {args.rounds} rounds "
        "per mesh; the same cells kept every run"
    )
    print(f"  {'grid':<6} {'cells kept':>11} {'cell by cell s':>15} {'blocks s':>9} {'ratio':>7}")
    for r, row in rows.items():
        ratio = statistics.median(c / b for c, b in zip(row["cells"], row["blocks"], strict=True))
        print(
            f"  {r}³{'':<{4 - len(str(r))}} {int(np.median(kept[r])):>11} "
            f"{statistics.median(row['cells']):15.3f} {statistics.median(row['blocks']):9.3f} "
            f"{ratio:6.1f}x"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
