"""Seconds to lift a prompt at 64³: image bytes (or text) in, the 8,192-point prompt cloud out.

What is timed is the front stage's compute, as a job runs it: decoding the PNGs, the lifter
(visual hull or text library), surface extraction, and sampling the cloud with normals
(``worker.pipeline.lift.views.lift`` + ``samples.sample_surface``). Not timed: rendering
the views (they stand in for a user's uploads and are made before the clock starts) and
storing blobs. Each prompt is lifted ``--rounds`` times in this process; the median per
prompt is reported, then the median over prompts.

    .venv/bin/python benchmarks/lift.py [--meshes ../shared/data/meshes] [--limit 12]

Without the shared meshes it lifts the project's procedural samples (chair, table, mug).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

TEXTS = [
    "a wooden chair",
    "a tall chair with arms",
    "a round table",
    "a desk with three drawers",
    "a coffee mug",
    "a red sports car",
    "a truck with six wheels",
    "a small rocket",
    "a teddy bear",
    "a bookshelf with five shelves",
    "a floor lamp",
    "a hammer",
]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--meshes", type=Path, default=ROOT.parent / "shared" / "data" / "meshes")
    ap.add_argument("--limit", type=int, default=12, help="meshes to render views from")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--resolution", type=int, default=64)
    ap.add_argument("--points", type=int, default=8192)
    args = ap.parse_args()

    import numpy as np

    from schemas.blobs import BlobRef
    from schemas.prompts import ImagePrompt, ImageViewRef, TextPrompt
    from worker.evaluate import meshes_or_samples
    from worker.pipeline.lift.views import lift
    from worker.pipeline.render import render_views, to_png
    from worker.pipeline.samples import sample_surface

    meshes = meshes_or_samples(args.meshes, args.limit)
    config = {"resolution": args.resolution}
    ref = BlobRef(key="0" * 64, size=1)

    def front_stage(prompt: ImagePrompt | TextPrompt, images: list[bytes] | None) -> float:
        t0 = time.perf_counter()
        result = lift(prompt, None, config, 0, images=images)
        sample_surface(result.surface, args.points, seed=0)
        return time.perf_counter() - t0

    rows: dict[str, list[float]] = {"three views": [], "front view": [], "text": []}
    # warm-up: imports and first-call costs are not per-prompt costs
    warm = render_views(next(iter(meshes.values())), ("front",), size=64)["front"][0]
    front_stage(ImagePrompt(views=[ImageViewRef(blob=ref, view="front")]), [to_png(warm)])
    front_stage(TextPrompt(text="a chair"), None)
    for name, mesh in meshes.items():
        views = {k: to_png(img) for k, (img, _) in render_views(mesh, size=256).items()}
        for row, labels in (("three views", ("front", "top", "left")), ("front view", ("front",))):
            prompt = ImagePrompt(views=[ImageViewRef(blob=ref, view=v) for v in labels])  # type: ignore[arg-type]
            images = [views[v] for v in labels]
            rows[row].append(
                statistics.median(front_stage(prompt, images) for _ in range(args.rounds))
            )
        print(
            f"  {name:<40} {rows['three views'][-1]:.3f} s  {rows['front view'][-1]:.3f} s",
            file=sys.stderr,
        )
    for text in TEXTS:
        rows["text"].append(
            statistics.median(front_stage(TextPrompt(text=text), None) for _ in range(args.rounds))
        )
    print(
        f"\nlift at {args.resolution}³ to a {args.points}-point cloud, "
        f"median of {args.rounds} rounds per prompt (256 px views)"
    )
    print(f"  {'prompt':<14} {'prompts':>7} {'median s':>9} {'max s':>7}")
    for row, values in rows.items():
        print(f"  {row:<14} {len(values):>7} {np.median(values):9.3f} {max(values):7.3f}")
    print("  target: median ≤ 1 s per prompt")
    return 0


if __name__ == "__main__":
    sys.exit(main())
