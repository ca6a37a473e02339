"""Where a distributed job's overhead goes, task by task, on PostgreSQL.

Runs the job's three service steps (plan, generate each batch, finalize) in this process,
as the tasks call them, against a fresh PostgreSQL database and a local blob directory,
and attributes each step's wall time to: SQL statements (count and seconds, commits
separately), blob reads and writes, the pipeline's compute (its stage seconds) and the
rest (Python around them). No broker is involved: this is the part of the queue overhead
that is ours, not Celery's (``benchmarks/queue_overhead.py`` measures the whole).

    .venv/bin/python benchmarks/job_profile.py [--runs 7] [--statements]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


class Meter:
    """Seconds and counts per category, for the step being measured."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self.counts: Counter[str] = Counter()
        self.statements: Counter[str] = Counter()

    def add(self, what: str, seconds: float) -> None:
        self.seconds[what] += seconds
        self.counts[what] += 1

    def reset(self) -> None:
        self.seconds.clear()
        self.counts.clear()


def instrument(rt: Any, meter: Meter) -> None:
    """Time every SQL statement and commit of ``rt.db`` and every blob call of ``rt.blobs``."""
    from sqlalchemy import event

    engine = rt.db.engine

    @event.listens_for(engine, "before_cursor_execute")
    def _before(conn: Any, cursor: Any, statement: str, *_: Any) -> None:
        conn.info["t0"] = time.perf_counter()

    @event.listens_for(engine, "after_cursor_execute")
    def _after(conn: Any, cursor: Any, statement: str, *_: Any) -> None:
        meter.add("sql", time.perf_counter() - conn.info.pop("t0"))
        meter.statements[" ".join(statement.split()[:4])] += 1

    dialect = engine.dialect
    do_commit = dialect.do_commit

    def timed_commit(dbapi_conn: Any) -> None:
        t0 = time.perf_counter()
        do_commit(dbapi_conn)
        meter.add("commit", time.perf_counter() - t0)

    dialect.do_commit = timed_commit

    store = rt.blobs
    depth = [0]  # the local store's put calls its put_many: count the outer call only
    for name in ("put", "put_many", "get"):
        original = getattr(store, name)

        def timed(*args: Any, _original: Any = original, _name: str = name) -> Any:
            depth[0] += 1
            t0 = time.perf_counter()
            try:
                return _original(*args)
            finally:
                depth[0] -= 1
                if depth[0] == 0:
                    meter.add(f"blob {_name}", time.perf_counter() - t0)

        setattr(store, name, timed)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--statements", action="store_true", help="list statements per step")
    args = ap.parse_args()

    from benchmarks.services import bench_env
    from schemas import GenerateRequest, JobState
    from worker import service
    from worker.client import Client
    from worker.config import Settings
    from worker.pipeline.samples import chair, sample_surface, write_ply

    tmp = Path(tempfile.mkdtemp(prefix="meshrag-profile-"))
    prompt_path = tmp / "chair.ply"
    prompt_path.write_bytes(write_ply(sample_surface(chair(0), 8192, seed=0)))
    # no broker: submit does not dispatch, the steps run here (and no Redis is needed)
    with bench_env(tmp, None, "profile") as env:
        env["MESHRAG_CROSS_JOB"] = "1"  # as a distributed GPU worker runs
        settings = Settings.from_env(env)
        rt = service.Runtime(settings)
        rt.db.migrate()
        client = Client(settings)
        meter = Meter()
        instrument(rt, meter)
        client.rt = rt
        prompt = client.upload_prompt(prompt_path)
        rows: dict[str, list[dict[str, float]]] = defaultdict(list)
        statements: dict[str, Counter[str]] = defaultdict(Counter)

        def step(name: str, job: Any, call: Any, counted: bool) -> Any:
            """Run one step, recording its wall time, its compute (the stage seconds it
            added, "store" excepted: persistence is overhead) and what the meter saw."""
            before = _stage_seconds(rt, job) if job is not None else {}
            meter.reset()
            meter.statements.clear()
            t0 = time.perf_counter()
            out = call()
            wall = time.perf_counter() - t0
            seen = {
                **meter.seconds,
                "n sql": meter.counts["sql"],
                "n commit": meter.counts["commit"],
            }
            seen_statements = Counter(meter.statements)
            job = out if job is None else job
            after = _stage_seconds(rt, job)
            compute = sum(v - before.get(k, 0.0) for k, v in after.items() if k != "store")
            if counted:  # a job's batches add up to its one generate row
                this_job = job_rows.setdefault(name, defaultdict(float))
                for k, v in {"wall": wall, "compute": compute, **seen}.items():
                    this_job[k] += v
                statements[name] += seen_statements
            return out

        job_rows: dict[str, dict[str, float]] = {}  # the current job's steps
        for i in range(args.runs + 1):  # run 0 warms caches up and is not counted
            job_rows.clear()
            request = GenerateRequest(prompt=prompt, seed=i, batch_size=args.batch_size)
            counted = i > 0
            job = step("submit", None, lambda r=request: client._insert_job(r)[0], counted)
            batches = step(
                "plan", job, lambda j=job: service.plan(rt, j, started=time.perf_counter()), counted
            )
            for b in batches:
                step(
                    "generate",
                    job,
                    lambda j=job, b=b: service.generate_batch(
                        rt, j, b, started=time.perf_counter()
                    ),
                    counted,
                )
            step(
                "finalize",
                job,
                lambda j=job: service.finalize(rt, j, started=time.perf_counter()),
                counted,
            )
            st = client.status(job)
            if st.state is not JobState.succeeded:
                raise SystemExit(f"job failed: {st.error}")
            for name, values in job_rows.items():
                rows[name].append(values)

        cols = ["wall", "compute", "sql", "n sql", "commit", "n commit"]
        cols += ["blob get", "blob put", "blob put_many"]
        print(
            f"\nmedian over {args.runs} jobs, milliseconds (n: counts per step; generate: "
            "all of a job's batches)"
        )
        print(f"{'step':<10}" + "".join(f"{c:>14}" for c in cols) + f"{'rest':>10}")
        total: dict[str, float] = defaultdict(float)

        def line(label: str, values: dict[str, float], rest: float) -> str:
            cells = (
                f"{values[c]:>14.0f}" if c.startswith("n ") else f"{1000 * values[c]:>14.2f}"
                for c in cols
            )
            return f"{label:<10}" + "".join(cells) + f"{1000 * rest:>10.2f}"

        # rest and overhead are taken per run, then the median: a median of walls minus a
        # median of computes (from other runs) is no run's rest when compute varies by seed
        timed_cols = [c for c in cols if c not in ("wall", "n sql", "n commit")]
        for runs in rows.values():
            for r in runs:
                r["rest"] = r["wall"] - sum(r.get(c, 0.0) for c in timed_cols)
        for name, runs in rows.items():
            med = {c: statistics.median(r.get(c, 0.0) for r in runs) for c in [*cols, "rest"]}
            for c in [*cols, "rest"]:
                total[c] += med[c]
            print(line(name, med, med["rest"]))
        print(line("all", total, total["rest"]))
        overhead = statistics.median(
            sum(rows[name][i]["wall"] - rows[name][i]["compute"] for name in rows)
            for i in range(args.runs)
        )
        print(f"overhead (wall - compute), median of the jobs' sums: {1000 * overhead:.1f} ms")
        if args.statements:
            for name, counts in statements.items():
                print(f"\n{name}: statements over {args.runs} jobs")
                for stmt, n in counts.most_common():
                    print(f"  {n / args.runs:5.1f}  {stmt}")
        rt.db.dispose()
    return 0


def _stage_seconds(rt: Any, job: Any) -> dict[str, float]:
    from storage import repo

    with rt.db.session() as s:
        return dict(repo.get_job(s, job).stage_seconds or {})


if __name__ == "__main__":
    sys.exit(main())
