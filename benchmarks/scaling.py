"""Throughput with more workers, measured side by side in one run.

1. The real pipeline (default segmenter and generator, the procedural chair, 8,192 points):
   jobs per second with 1, 2 and 4 worker processes, each serving every queue. On this
   2-core machine the pipeline is CPU-bound, so this shows where the cores run out.
2. A simulation of 1 to 16 GPU workers: generation is replaced by the ``standin`` generator,
   a **fixed-duration stand-in** (it sleeps ``--call-seconds`` per batch and returns a box
   per part), so what is measured is everything around generation — queues, chords, the
   database, blobs, retrieval and assembly — with many GPU workers on a machine that has
   none. Efficiency at G workers = (jobs/s) / (G / call seconds), the share of the ideal.
   Each job has one part (segmenter ``whole``), so it makes one generation call.

    .venv/bin/python benchmarks/scaling.py [--jobs-per-worker 8] [--call-seconds 1.0]

Needs Redis and PostgreSQL on this machine (the integration-test services).
Cross-job batching (one GPU call filled from several jobs) is not implemented: not shown.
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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", default="1,2,4", help="real-pipeline worker counts")
    ap.add_argument("--gpus", default="1,2,4,8,16", help="simulated GPU worker counts")
    ap.add_argument("--jobs-per-worker", type=int, default=8)
    ap.add_argument("--call-seconds", type=float, default=1.0)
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
                cluster = Cluster(env=env, logs=tmp / f"logs-b{g}")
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
    print("\n3. cross-job batching: not implemented (each job's parts are batched on their own)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
