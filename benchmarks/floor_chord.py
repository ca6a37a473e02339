"""The bare chord plus the fewest durable writes a job of meshrag's contract needs.

Same shape, settings and queues as ``benchmarks.bare_chord`` (plan → chord(gen × batches)
→ fin), and no computation, but each step keeps what the issue's contract keeps, in as few
round trips as it can, with raw psycopg (autocommit: each statement its own transaction,
CTEs where one step writes several rows) and the project's own local blob store (content-
addressed, flushed to disk before a row names a blob):

* submit (``submit``, in the caller): the asset row and the queued job row, one statement,
  then the first task;
* plan: the job marked running (one statement: a UI sees it run), then the segmentation
  blob written and one row per part with the job's next stage (one statement), then the
  chord; what a step needs of the plan (blob key, part indices, asset) travels in the
  task's arguments, not re-read;
* gen: the segmentation read, the batch's part meshes written, their rows and the job's
  progress updated (one statement);
* fin: the segmentation and the meshes read (their keys from the header tasks' small
  results), the GLB and the manifest written, the version, the asset's head and the job's
  success (one statement).

With ``lean`` in the request, the *lean floor*: no segmentation blob and no part blobs at
all — each part's mesh travels in its header task's result (base64, through Redis) and
only the GLB and the manifest are stored — the least any layout that keeps a version's
blobs could write.

Reading the prompt is not here: meshrag counts it as compute (its "load" stage). Blobs have
the sizes of a real job's (``sizes``, from a meshrag job run before it), each made unique by
its first 16 bytes (no write is a re-write; the rest is one random buffer made per process,
since making bytes is not durability). What this chord costs over the bare one is the
floor that durability, with meshrag's blob sizes and store, puts under any implementation
of the contract.
"""

from __future__ import annotations

import base64
import json
import os
import time
import uuid
from typing import Any

from celery import chord

from benchmarks.bare_chord import chord_app

app = chord_app("floor")

TABLES = """
CREATE TABLE IF NOT EXISTS floor_assets (id uuid PRIMARY KEY, head uuid);
CREATE TABLE IF NOT EXISTS floor_jobs (
    id uuid PRIMARY KEY, asset_id uuid NOT NULL REFERENCES floor_assets(id),
    status text NOT NULL, stage text, progress real NOT NULL DEFAULT 0,
    attempts int NOT NULL DEFAULT 0, request jsonb NOT NULL, result jsonb,
    segmentation_key text, created_at timestamptz NOT NULL DEFAULT now(),
    finished_at timestamptz);
CREATE TABLE IF NOT EXISTS floor_parts (
    job_id uuid NOT NULL REFERENCES floor_jobs(id), idx int NOT NULL, batch int NOT NULL,
    status text NOT NULL, mesh_key text, PRIMARY KEY (job_id, idx));
CREATE TABLE IF NOT EXISTS floor_versions (
    id uuid PRIMARY KEY, asset_id uuid NOT NULL REFERENCES floor_assets(id),
    job_id uuid NOT NULL REFERENCES floor_jobs(id), mesh_key text NOT NULL,
    manifest_key text NOT NULL);
"""

_conn: Any = None
_store: Any = None
_noise: bytes = b""


def dsn(database_url: str) -> str:
    """A SQLAlchemy URL (``postgresql+psycopg://…``) as a libpq one."""
    return database_url.replace("postgresql+psycopg://", "postgresql://", 1)


def create_tables(database_url: str) -> None:
    import psycopg

    with psycopg.connect(dsn(database_url), autocommit=True) as c:
        c.execute(TABLES)


def connect(database_url: str) -> Any:
    """An autocommit connection: each statement is its own transaction (one round trip)."""
    import psycopg

    return psycopg.connect(dsn(database_url), autocommit=True)


def _db() -> Any:
    """One connection per worker process, opened on first use (as meshrag's pool does)."""
    global _conn
    if _conn is None or _conn.closed:
        _conn = connect(os.environ["MESHRAG_DATABASE_URL"])
    return _conn


def _blobs() -> Any:
    global _store
    if _store is None:
        from storage.blobs import LocalBlobStore

        _store = LocalBlobStore(os.environ["MESHRAG_BLOB_URL"])
    return _store


def fresh(size: int) -> bytes:
    """``size`` bytes no earlier blob has: 16 unique bytes, then this process's noise."""
    global _noise
    if len(_noise) < size:
        _noise = os.urandom(max(size, 1 << 20))
    return uuid.uuid4().bytes + _noise[: max(size, 16) - 16]  # copies size bytes, not 1 MiB


def submit(conn: Any, run: str, request: dict[str, Any]) -> None:
    """The asset and the queued job, one statement, then the first task (the caller's)."""
    conn.execute(
        "WITH a AS (INSERT INTO floor_assets (id) VALUES (%s) RETURNING id) "
        "INSERT INTO floor_jobs (id, asset_id, status, request) "
        "SELECT %s, a.id, 'queued', %s FROM a",
        (uuid.uuid4(), uuid.UUID(run), json.dumps(request)),
    )
    app.send_task("floor.plan", args=[run], queue="floor_front", ignore_result=True)


@app.task(name="floor.plan")
def plan(run: str) -> dict[str, object]:
    conn, store = _db(), _blobs()
    job = uuid.UUID(run)
    request, asset = conn.execute(
        "UPDATE floor_jobs SET status = 'running', stage = 'segment', "
        "attempts = attempts + 1 WHERE id = %s RETURNING request, asset_id",
        (job,),
    ).fetchone()
    sizes, lean = request["sizes"], bool(request.get("lean"))
    seg = None if lean else store.put(fresh(sizes["seg"]), "application/x-npz").key
    parts, size = len(sizes["parts"]), request["batch_size"]
    conn.execute(
        "WITH p AS (INSERT INTO floor_parts (job_id, idx, batch, status) "
        "SELECT %s, i, i / %s, 'pending' FROM generate_series(0, %s - 1) AS i) "
        "UPDATE floor_jobs SET segmentation_key = %s, stage = 'generate' WHERE id = %s",
        (job, size, parts, seg, job),
    )
    batches = [list(range(b, min(b + size, parts))) for b in range(0, parts, size)]
    header = [gen.si(run, seg, m, [sizes["parts"][i] for i in m], parts) for m in batches]
    chord(header)(fin.s(run, seg, str(asset), sizes["glb"], sizes["manifest"]))
    return {"run": run, "batches": len(batches)}


@app.task(name="floor.gen")
def gen(
    run: str, seg_key: str | None, members: list[int], sizes: list[int], parts: int
) -> dict[str, object]:
    """``seg_key`` None: the lean floor (the meshes go back in the result, not stored)."""
    conn, store = _db(), _blobs()
    job = uuid.UUID(run)
    meshes = [fresh(n) for n in sizes]
    keys: list[str | None] = [None] * len(sizes)
    if seg_key is not None:
        store.get(seg_key)
        keys = [r.key for r in store.put_many([(m, "application/x-ply") for m in meshes])]
    conn.execute(
        "WITH p AS (UPDATE floor_parts AS p SET status = 'done', mesh_key = v.key "
        "FROM (SELECT unnest(%s::int[]) AS idx, unnest(%s::text[]) AS key) AS v "
        "WHERE p.job_id = %s AND p.idx = v.idx) "
        "UPDATE floor_jobs SET progress = progress + %s WHERE id = %s",
        (members, keys, job, len(members) / parts, job),
    )
    if seg_key is None:
        return {"status": "done", "meshes": [base64.b64encode(m).decode() for m in meshes]}
    return {"status": "done", "parts": keys}


@app.task(name="floor.fin")
def fin(
    results: list[dict[str, Any]],
    run: str,
    seg_key: str | None,
    asset: str,
    glb: int,
    manifest: int,
) -> dict[str, object]:
    conn, store = _db(), _blobs()
    job = uuid.UUID(run)
    if seg_key is None:  # the lean floor: the meshes are in the results
        for result in results:
            for mesh in result["meshes"]:
                base64.b64decode(mesh)
    else:
        store.get(seg_key)
        for result in results:
            for key in result["parts"]:
                store.get(key)
    glb_ref, manifest_ref = store.put_many(
        [(fresh(glb), "model/gltf-binary"), (fresh(manifest), "application/json")]
    )
    finished = time.time()  # as meshrag's finished_at: taken before the last statement
    conn.execute(
        "WITH v AS (INSERT INTO floor_versions (id, asset_id, job_id, mesh_key, manifest_key) "
        "VALUES (%s, %s, %s, %s, %s) RETURNING id, asset_id), "
        "a AS (UPDATE floor_assets SET head = v.id FROM v WHERE floor_assets.id = v.asset_id) "
        "UPDATE floor_jobs SET status = 'succeeded', progress = 1, result = %s, "
        "finished_at = now() WHERE id = %s",
        (
            uuid.uuid4(),
            uuid.UUID(asset),
            job,
            glb_ref.key,
            manifest_ref.key,
            json.dumps({"mesh": glb_ref.key, "manifest": manifest_ref.key}),
            job,
        ),
    )
    app.backend.client.set(f"floor:done:{run}", repr(finished), ex=3600)
    return {"run": run, "status": "succeeded"}
