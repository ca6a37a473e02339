"""Throughput with more workers and cross-job batching, side by side in one run.

1. The real pipeline (default segmenter and generator, the procedural chair, 8,192 points):
   jobs per second with 1, 2 and 4 worker processes, each serving every queue. On this
   2-core machine the pipeline is CPU-bound, so this shows where the cores run out.
2. A simulation of 1 to 16 GPU workers: generation is replaced by the ``standin`` generator,
   a **fixed-duration stand-in** (it sleeps ``--call-seconds`` per batch and returns a box
   per part), so what is measured is everything around generation — queues, chords, the
   database, blobs, retrieval and assembly — with many GPU workers on a machine that has
   none. Efficiency at G workers = (jobs/s) / (G / call seconds), the share of the ideal.
   Each job has one part (segmenter ``whole``), so it makes one generation call; cross-job
   batching is off here (``MESHRAG_CROSS_JOB=0``), else one call would serve several jobs
   and "one call per job" would not be the ideal to compare with.
3. Cross-job batching: 8 jobs of 3 parts each (three separated spheres, ``convex``
   segmenter), batch size 8, planned while no GPU worker runs, then one GPU worker (the
   stand-in again) takes them, with cross-job batching on and off. Printed: generator
   calls (counted from the parts' claims in the database: one claim per call), their sizes,
   and the wall time from the GPU worker's start to the last job's end.

    .venv/bin/python benchmarks/scaling.py [--jobs-per-worker 8] [--call-seconds 1.0]

Needs Redis and PostgreSQL on this machine (the integration-test services).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def run_jobs(client: Any, requests: Sequence[Any], timeout: float = 600.0) -> float:
    """Submit every request at once; seconds until the last one finished (all must succeed)."""
    from schemas import JobState

    t0 = time.monotonic()
    jobs = [client.submit(r) for r in requests]
    for job in jobs:
        st = client.wait(job, timeout=timeout, poll=0.05)
        if st.state is not JobState.succeeded:
            raise SystemExit(f"job failed: {st.error}")
    return time.monotonic() - t0


def cross_job_batches(
    env: dict[str, str], tmp: Path, call_seconds: float, cross: bool, jobs: int = 8
) -> tuple[list[int], float]:
    """Section 3: (sizes of the generator calls, wall seconds) for ``jobs`` jobs of three
    parts arriving together on one GPU worker, batch size 8, cross-job batching on or off."""
    from schemas import GenerateRequest, JobState
    from storage.models import Part
    from worker.client import Client
    from worker.config import Settings
    from worker.devcluster import Cluster
    from worker.pipeline.samples import separated_spheres, write_ply

    env = {**env, "MESHRAG_CROSS_JOB": "1" if cross else "0"}
    client = Client(Settings.from_env(env))
    prompts = []
    for i in range(jobs):
        path = tmp / f"spheres{i}.ply"
        path.write_bytes(write_ply(separated_spheres(i)))
        prompts.append(client.upload_prompt(path))
    cluster = Cluster(env=env, logs=tmp / f"logs-c{int(cross)}")
    try:
        cluster.start("front", "front", pool="solo")
        cluster.start("finalize", "finalize", pool="solo")
        cluster.wait_ready()
        ids = [
            client.submit(
                GenerateRequest(
                    prompt=prompt,
                    segmenter="convex",
                    segmenter_config={"concavity": 0.5},
                    generator="standin",
                    generator_config={"seconds_per_call": call_seconds},
                    batch_size=8,
                    seed=i,
                )
            )
            for i, prompt in enumerate(prompts)
        ]
        deadline = time.monotonic() + 120
        while True:  # every job planned: its parts wait for a GPU worker
            with client.rt.db.session() as s:
                parts = s.query(Part.job_id).filter(Part.job_id.in_(ids)).all()
            if len({p.job_id for p in parts}) == jobs:
                break
            if time.monotonic() > deadline:
                raise SystemExit("jobs were not planned in 120 s")
            time.sleep(0.05)
        if len(parts) != 3 * jobs:
            raise SystemExit(f"expected {3 * jobs} parts, the segmenter made {len(parts)}")
        cluster.start("gpu", "gpu", pool="solo")
        cluster.wait_ready(["gpu"])
        t0 = time.monotonic()
        for job in ids:
            st = client.wait(job, timeout=300, poll=0.05)
            if st.state is not JobState.succeeded:
                raise SystemExit(f"job failed: {st.error}")
        wall = time.monotonic() - t0
        with client.rt.db.session() as s:
            claims = [p.claim for p in s.query(Part.claim).filter(Part.job_id.in_(ids))]
    finally:
        cluster.stop_all()
    sizes: dict[Any, int] = {}
    for c in claims:
        sizes[c] = sizes.get(c, 0) + 1
    return sorted(sizes.values(), reverse=True), wall


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", default="1,2,4", help="real-pipeline worker counts")
    ap.add_argument("--gpus", default="1,2,4,8,16", help="simulated GPU worker counts")
    ap.add_argument("--jobs-per-worker", type=int, default=8)
    ap.add_argument("--call-seconds", type=float, default=1.0)
    ap.add_argument(
        "--no-cross-jobs", dest="cross_jobs", action="store_false", help="skip section 3"
    )
    args = ap.parse_args()

    import redis

    from benchmarks.services import bench_env
    from schemas import GenerateRequest
    from worker.client import Client
    from worker.config import Settings
    from worker.devcluster import Cluster
    from worker.pipeline.samples import chair, sample_surface, write_ply

    tmp = Path(tempfile.mkdtemp(prefix="meshrag-scaling-"))
    with bench_env(tmp, 11, "scaling") as env:
        redis_db = redis.Redis.from_url(env["MESHRAG_BROKER_URL"])
        client = Client(Settings.from_env(env))
        client.rt.db.migrate()
        full = tmp / "chair.ply"
        full.write_bytes(write_ply(sample_surface(chair(0), 8192, seed=0)))
        small = tmp / "small.ply"
        small.write_bytes(write_ply(sample_surface(chair(1), 1024, seed=1)))
        full_prompt, small_prompt = client.upload_prompt(full), client.upload_prompt(small)
        rows_a: list[tuple[int, int, float]] = []
        rows_b: list[tuple[int, int, float]] = []
        cluster: Cluster | None = None
        try:
            for w in [int(x) for x in args.workers.split(",") if x]:
                cluster = Cluster(env=env, logs=tmp / f"logs-a{w}")
                for n in range(w):
                    cluster.start(f"all{n}", "front,gpu,finalize")
                cluster.wait_ready()
                n_jobs = args.jobs_per_worker * max(w, 2)
                requests = [
                    GenerateRequest(prompt=full_prompt, seed=1000 * w + i) for i in range(n_jobs)
                ]
                run_jobs(client, requests[:1])  # warm-up (imports, first connections)
                wall = run_jobs(client, requests)
                rows_a.append((w, n_jobs, wall))
                print(
                    f"  real pipeline, {w} worker(s): {n_jobs} jobs in {wall:.2f} s",
                    file=sys.stderr,
                )
                cluster.stop_all()
                redis_db.flushdb()
            for g in [int(x) for x in args.gpus.split(",") if x]:
                cluster = Cluster(env={**env, "MESHRAG_CROSS_JOB": "0"}, logs=tmp / f"logs-b{g}")
                for n in range(2):
                    cluster.start(f"front{n}", "front", pool="solo")
                    cluster.start(f"finalize{n}", "finalize", pool="solo")
                for n in range(g):
                    cluster.start(f"gpu{n}", "gpu", pool="solo")
                cluster.wait_ready(timeout=240)
                n_jobs = args.jobs_per_worker * g

                def standin(i: int, g: int = g) -> GenerateRequest:
                    return GenerateRequest(
                        prompt=small_prompt,
                        segmenter="whole",
                        generator="standin",
                        generator_config={"seconds_per_call": args.call_seconds},
                        seed=100_000 * g + i,
                    )

                run_jobs(client, [standin(-1)])  # warm-up
                wall = run_jobs(client, [standin(i) for i in range(n_jobs)])
                rows_b.append((g, n_jobs, wall))
                print(
                    f"  stand-in, {g} GPU worker(s): {n_jobs} jobs in {wall:.2f} s", file=sys.stderr
                )
                cluster.stop_all()
                redis_db.flushdb()
            rows_c = []
            if args.cross_jobs:
                for cross in (True, False):
                    rows_c.append((cross, *cross_job_batches(env, tmp, args.call_seconds, cross)))
                    redis_db.flushdb()
        finally:
            if cluster is not None:  # a failed run must not leave workers on this broker
                cluster.stop_all()

    print("\n1. real pipeline (convex + auto, chair, 8,192 points), every queue on each worker")
    print(f"  {'workers':>7} {'jobs':>5} {'wall s':>8} {'jobs/s':>8} {'speedup':>8}")
    base = rows_a[0][1] / rows_a[0][2] if rows_a else 1.0
    for w, n, wall in rows_a:
        print(f"  {w:>7} {n:>5} {wall:8.2f} {n / wall:8.3f} {n / wall / base:7.2f}x")
    print(
        f"\n2. simulated GPU workers: generation = fixed-duration stand-in "
        f"({args.call_seconds:g} s per call, one call per job); 2 front, 2 finalize workers"
    )
    print(f"  {'gpus':>7} {'jobs':>5} {'wall s':>8} {'jobs/s':>8} {'ideal':>8} {'efficiency':>10}")
    for g, n, wall in rows_b:
        ideal = g / args.call_seconds
        print(f"  {g:>7} {n:>5} {wall:8.2f} {n / wall:8.3f} {ideal:8.3f} {n / wall / ideal:9.0%}")
    print("  target: efficiency >= 90% at 8 GPU workers")
    print(
        f"\n3. cross-job batching: 8 jobs x 3 parts arriving together on one GPU worker, "
        f"batch size 8, stand-in {args.call_seconds:g} s per call"
    )
    print(f"  {'batching':>14} {'calls':>6} {'parts per call':>24} {'wall s':>8}")
    for cross, sizes, wall in rows_c:
        name = "across jobs" if cross else "within each job"
        print(f"  {name:>14} {len(sizes):>6} {','.join(map(str, sizes)):>24} {wall:8.2f}")
    print("  target: 3 full calls across jobs, where batching within each job needs 8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
