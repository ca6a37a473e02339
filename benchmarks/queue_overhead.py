"""Queue overhead of a distributed meshrag job vs a bare Celery chord of the same shape.

Needs Redis and PostgreSQL on this machine (the integration-test services). Starts one
meshrag worker per queue, one bare-chord worker per queue and one floor-chord worker per
queue, runs the same prompt N times distributed, interleaved with both chords, and prints,
side by side from the same run:

* per-stage compute seconds (median over runs), retrieval ms per part (median);
* our wall time, compute time, and overhead = wall − compute;
* the bare chord's wall time (its overhead: it computes nothing), and the ratio;
* the floor chord's wall time (``benchmarks/floor_chord.py``: the bare chord plus the
  fewest durable writes the job contract needs, one commit per step, blobs of this job's
  sizes), its ratio to the bare chord, and ours to it;
* the lean floor's (the floor without segmentation or part blobs: part meshes in the
  header tasks' results, only the GLB and manifest stored) and its ratio to the bare chord.

    .venv/bin/python benchmarks/queue_overhead.py [--runs 7] [--prompt FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import random
import statistics
import sys
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


#: the stages each task computes (its wall time minus these is its own overhead)
TASK_STAGES = {
    "plan": ("load", "lift", "segment"),
    "generate": ("generate",),
    "finalize": ("retrieve", "assemble"),
}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--warmup", type=int, default=5, help="runs of each side not counted")
    ap.add_argument("--prompt", type=Path, help="default: the procedural chair, 8192 points")
    ap.add_argument("--batch-size", type=int, default=8)
    args = ap.parse_args()

    import redis

    from benchmarks.services import bench_env
    from schemas import GenerateRequest, JobState
    from worker.client import Client
    from worker.config import Settings
    from worker.devcluster import Cluster
    from worker.pipeline.samples import chair, sample_surface, write_ply

    tmp = Path(tempfile.mkdtemp(prefix="meshrag-bench-"))
    prompt_path = args.prompt
    if prompt_path is None:
        prompt_path = tmp / "chair.ply"
        prompt_path.write_bytes(write_ply(sample_surface(chair(0), 8192, seed=0)))

    with bench_env(tmp, 12, "bench") as env:
        env["BENCH_BROKER_URL"] = env["MESHRAG_BROKER_URL"]
        os.environ["BENCH_BROKER_URL"] = env["MESHRAG_BROKER_URL"]
        from benchmarks import floor_chord

        r = redis.Redis.from_url(env["MESHRAG_BROKER_URL"])
        cluster = Cluster(env=env, logs=tmp / "logs")
        try:
            client = Client(Settings.from_env(env))
            client.rt.db.migrate()
            floor_chord.create_tables(env["MESHRAG_DATABASE_URL"])
            for q in ("front", "gpu", "finalize"):
                cluster.start(q, q)
                cluster.start(f"bare-{q}", f"bench_{q}", app="benchmarks.bare_chord")
                cluster.start(f"floor-{q}", f"floor_{q}", app="benchmarks.floor_chord")
            cluster.wait_ready()
            from benchmarks.bare_chord import app as bare_app

            floor_db = floor_chord.connect(env["MESHRAG_DATABASE_URL"])

            prompt = client.upload_prompt(prompt_path)
            ours: list[dict[str, float]] = []
            bare: list[float] = []
            floor: list[float] = []
            lean: list[float] = []
            # what the chords copy from the last meshrag job: its batches, its blobs' sizes
            shape: dict[str, Any] = {}

            def end_of(key: str) -> float:
                """The end timestamp a chord's last task wrote under ``key``."""
                deadline = time.monotonic() + 300
                while (done := r.get(key)) is None:
                    if time.monotonic() > deadline:
                        raise SystemExit(f"no {key} after 300 s: see the logs in {tmp / 'logs'}")
                    time.sleep(0.05)
                return float(done)

            def run_ours(seed: int) -> dict[str, float]:
                # Every side: wall = from just before submit to the end timestamp its last
                # task wrote (job.finished_at here, a Redis key for the chords), so how fast
                # the caller polls enters no number.
                t0 = time.time()
                job = client.submit(
                    GenerateRequest(prompt=prompt, seed=seed, batch_size=args.batch_size)
                )
                submit = time.time() - t0
                st = client.wait(job, timeout=300, poll=0.1)
                if st.state is not JobState.succeeded or st.result is None or not st.finished_at:
                    raise SystemExit(f"job failed: {st.error}")
                wall = st.finished_at.timestamp() - t0
                parts = st.result.parts  # a new seed each run: no blob is a re-write of the last
                manifest = json.loads(client.rt.blobs.get(st.result.manifest))
                shape.update(
                    parts=parts,
                    batches=-(-parts // args.batch_size),
                    sizes={
                        "seg": manifest["segmentation"]["size"],
                        "parts": [p["mesh"]["size"] for p in manifest["parts"]],
                        "glb": st.result.mesh.size,
                        "manifest": st.result.manifest.size,
                    },
                )
                with client.rt.db.session() as s:
                    from storage import repo

                    stats = repo.get_version(s, st.result.asset_id, None).stats
                # compute = the pipeline's stages; "store" (blob writes, the version commit) is
                # persistence, so it counts as overhead
                compute = sum(v for k, v in st.result.stage_seconds.items() if k != "store")
                in_tasks = sum(st.task_seconds.values())
                return {
                    "wall": wall,
                    "compute": compute,
                    "overhead": wall - compute,
                    "in_tasks": in_tasks,
                    "queued": wall - in_tasks,
                    "submit": submit,
                    "between": wall - in_tasks - submit,
                    "in_tasks_not_compute": in_tasks - compute,
                    **{
                        f"{task} task": st.task_seconds.get(task, 0.0)
                        - sum(st.result.stage_seconds.get(k, 0.0) for k in stages)
                        for task, stages in TASK_STAGES.items()
                    },
                    "retrieve_ms": float(stats["retrieve_ms_median"]),
                    **st.result.stage_seconds,
                }

            def run_bare() -> float:
                run = uuid.uuid4().hex
                t0 = time.time()
                bare_app.send_task(
                    "bare.plan",
                    args=[run, shape["batches"]],
                    queue="bench_front",
                    ignore_result=True,
                )
                return end_of(f"bare:done:{run}") - t0

            def run_floor(lean: bool = False) -> float:
                request = {
                    "prompt": prompt.blob.key,
                    "sizes": shape["sizes"],
                    "batch_size": args.batch_size,
                    "lean": lean,
                }
                run = str(uuid.uuid4())
                t0 = time.time()
                floor_chord.submit(floor_db, run, request)
                return end_of(f"floor:done:{run}") - t0

            print(
                f"prompt {prompt_path.name}; {args.warmup} warm-up runs, then {args.runs} runs "
                "of each side, in a shuffled order per run",
                file=sys.stderr,
            )
            order = random.Random(0)
            for i in range(args.warmup + args.runs):
                # warm-up runs (not counted) load the workers and let psycopg prepare its
                # statements (after 5 uses); meshrag's job goes first there, for its shape
                sides = ["ours", "bare", "floor", "lean"]
                if i >= args.warmup:
                    order.shuffle(sides)
                got: dict[str, Any] = {}
                for side in sides:
                    if side == "ours":
                        got[side] = run_ours(i)
                    elif side == "bare":
                        got[side] = run_bare()
                    else:
                        got[side] = run_floor(lean=side == "lean")
                if i >= args.warmup:
                    ours.append(got["ours"])
                    bare.append(got["bare"])
                    floor.append(got["floor"])
                    lean.append(got["lean"])
            parts, batches = shape["parts"], shape["batches"]

            med = {k: statistics.median(row[k] for row in ours) for k in ours[0]}
            print(f"\nparts {parts}, batches {batches} (batch size {args.batch_size})")
            print("per-stage compute seconds (median):")
            for stage in ("load", "segment", "generate", "retrieve", "assemble", "store"):
                if stage in med:
                    print(f"  {stage:<9} {med[stage]:8.4f}")
            print(
                f"retrieval per part, median of job medians: {med['retrieve_ms']:.2f} ms "
                f"(target < 10 ms)"
            )
            bare_med = statistics.median(bare)
            print("\n                               median s")
            print(f"  meshrag wall                 {med['wall']:8.4f}")
            print(f"  meshrag compute (stages)     {med['compute']:8.4f}")
            print(f"  meshrag inside tasks         {med['in_tasks']:8.4f}")
            print(
                f"  overhead = wall - compute    {med['overhead']:8.4f}"
                f"   {med['overhead'] / bare_med:6.2f}x bare   (queue + DB + blobs + submit)"
            )
            print(
                f"    submit                     {med['submit']:8.4f}"
                "   (validate, insert the job, send its first task)"
            )
            print(
                f"    in tasks, not compute      {med['in_tasks_not_compute']:8.4f}"
                "   (DB, blobs, decoding: benchmarks/job_profile.py splits it)"
            )
            for task in TASK_STAGES:
                print(f"      {task + ' task':<24} {med[task + ' task']:8.4f}")
            print(
                f"    between tasks              {med['between']:8.4f}"
                f"   {med['between'] / bare_med:6.2f}x bare   (hops, chord bookkeeping)"
            )
            print(
                f"  queued = wall - in tasks     {med['queued']:8.4f}"
                f"   {med['queued'] / bare_med:6.2f}x bare   (submit + between tasks)"
            )
            print(f"  bare chord wall              {bare_med:8.4f}   (same shape, no work)")
            floor_med = statistics.median(floor)
            print(
                f"  floor chord wall             {floor_med:8.4f}"
                f"   {floor_med / bare_med:6.2f}x bare   (bare + the fewest durable writes)"
            )
            lean_med = statistics.median(lean)
            print(
                f"  lean floor chord wall        {lean_med:8.4f}"
                f"   {lean_med / bare_med:6.2f}x bare   (no segmentation or part blobs)"
            )
            print(f"  our overhead / floor         {med['overhead'] / floor_med:8.2f}x")
            per_run = [
                (o["overhead"] / b, f / b, o["overhead"] / f, n / b)
                for o, b, f, n in zip(ours, bare, floor, lean, strict=True)
            ]
            ob, fb, of, nb = (_spread([r[k] for r in per_run]) for k in range(4))
            print("  the same ratios per run, median [quartiles]:")
            print(f"    overhead / bare {ob}; floor / bare {fb}; overhead / floor {of}")
            print(f"    lean floor / bare {nb}")
            print("  target: overhead within 2x of the bare chord")
            floor_db.close()
            return 0
        finally:
            cluster.stop_all()


def _spread(values: list[float]) -> str:
    """``median [q1, q3]`` of ``values``."""
    q1, q2, q3 = statistics.quantiles(values, n=4) if len(values) > 1 else values * 3
    return f"{q2:.2f}x [{q1:.2f}, {q3:.2f}]"


if __name__ == "__main__":
    sys.exit(main())
