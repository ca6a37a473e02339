"""How a listing page's time grows with its depth, on PostgreSQL.

Fills a fresh database with ``--jobs`` jobs (10 per asset, 3% failed, the newest few in
flight) by SQL, then times ``Client.jobs`` and ``Client.assets`` pages of 50 at the top,
half way down and near the end (``before`` = the row just above), side by side in one run,
and prints each one's median and its ratio to the top page. Keyset pages should stay flat.

    .venv/bin/python benchmarks/listing.py [--jobs 200000] [--repeat 15]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

FILL = [
    """insert into assets (id, name, created_at, updated_at)
       select gen_random_uuid(), case when g % 10 = 0 then 'chair' else 'asset' || g end,
              timestamptz '2026-01-01' + g * interval '15 minutes', now()
       from generate_series(1, :assets) g""",
    """insert into jobs (id, kind, status, progress, priority, request, attempts, request_hash,
                         stage_seconds, task_seconds, asset_id, created_at, updated_at,
                         cancel_requested)
       select gen_random_uuid(), case when k = 1 then 'generate' else 'edit' end,
              case when random() < 0.03 then 'failed' else 'succeeded' end, 1, 5, '{}', 1,
              'h', '{}', '{}', a.id, a.created_at + k * interval '1 minute', now(), false
       from assets a, generate_series(1, 10) k""",
    """update jobs set status = case when random() < .5 then 'queued' else 'running' end
       where id in (select id from jobs order by created_at desc limit 300)""",
    "analyze",
]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=200_000)
    ap.add_argument("--repeat", type=int, default=15)
    args = ap.parse_args()

    from sqlalchemy import text

    from benchmarks.services import bench_env
    from schemas.paging import page_cursor
    from storage.models import as_utc
    from worker.client import Client
    from worker.config import Settings

    tmp = Path(tempfile.mkdtemp(prefix="meshrag-listing-"))
    with bench_env(tmp, None, "listing") as env:
        client = Client(Settings.from_env(env))
        db = client.rt.db
        t0 = time.perf_counter()
        with db.engine.begin() as c:
            for sql in FILL:
                c.execute(text(sql), {"assets": max(1, args.jobs // 10)})
        print(f"filled {args.jobs} jobs in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
        with db.engine.connect() as c:
            newest = c.execute(
                text("select id, created_at from jobs order by created_at desc, id desc")
            ).all()
            ids = [r[0] for r in newest]
            cursors = [page_cursor(as_utc(r[1]), r[0]) for r in newest]
            failed = [
                r[0]
                for r in c.execute(
                    text(
                        "select id from jobs where status = 'failed' "
                        "order by created_at desc, id desc"
                    )
                )
            ]
            assets = [
                r[0]
                for r in c.execute(text("select id from assets order by created_at desc, id desc"))
            ]
            # the asset whose jobs are the oldest: its page is deep in the all-jobs order
            old = c.execute(text("select asset_id from jobs order by created_at limit 1")).scalar()

        def timed(call: Any) -> float:
            call()  # warm
            runs = []
            for _ in range(args.repeat):
                t = time.perf_counter()
                call()
                runs.append(time.perf_counter() - t)
            return 1000 * statistics.median(runs)

        def depths(rows: list[Any]) -> list[tuple[str, Any]]:
            return [("top", None), ("half", rows[len(rows) // 2]), ("end", rows[-60])]

        cases: list[tuple[str, list[tuple[str, float]]]] = []
        cases.append(
            (
                "jobs",
                [(d, timed(lambda b=b: client.jobs(limit=50, before=b))) for d, b in depths(ids)],
            )
        )
        cases.append(
            (
                "jobs, by cursor",
                [
                    (d, timed(lambda b=b: client.jobs(limit=50, before=b)))
                    for d, b in depths(cursors)
                ],
            )
        )
        cases.append(
            (
                "jobs failed",
                [
                    (d, timed(lambda b=b: client.jobs(states=["failed"], limit=50, before=b)))
                    for d, b in depths(failed)
                ],
            )
        )
        cases.append(
            (
                "assets",
                [
                    (d, timed(lambda b=b: client.assets(limit=50, before=b)))
                    for d, b in depths(assets)
                ],
            )
        )
        cases.append(
            ("jobs of the oldest asset", [("top", timed(lambda: client.jobs(asset_id=old)))])
        )
        print(
            f"\n{args.jobs} jobs; page of 50; median of {args.repeat}, ms (ratio to the top page)"
        )
        for label, rows in cases:
            top = rows[0][1]
            cells = "   ".join(f"{d} {ms:7.2f} ({ms / top:4.2f}x)" for d, ms in rows)
            print(f"  {label:<26} {cells}")
        db.dispose()
    return 0


if __name__ == "__main__":
    sys.exit(main())
