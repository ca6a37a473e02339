"""The bare chord plus the fewest durable writes a job of meshrag's contract needs.

Same shape, settings and queues as ``benchmarks.bare_chord`` (plan → chord(gen × batches)
→ fin), and no computation, but each step keeps what the issue's contract keeps, in the
fewest statements and commits it can be kept in, with raw psycopg (no ORM) and the
project's own local blob store (content-addressed, flushed to disk before a row names a
blob):

* submit (``submit``, in the caller): the asset row and the queued job row, one commit,
  then the first task;
* plan: the job marked running, the prompt read, the segmentation blob written, one row
  per part, one commit (status lives in the database; tasks go out after the commit);
* gen: the batch's part rows locked, the segmentation read, the part meshes written,
  the rows and the job's progress updated, one commit;
* fin: the parts and their meshes read, the GLB and the manifest written, the version
  row, the asset's head and the job's success, one commit.

Blobs have the sizes of a real job's (``sizes``, from the meshrag job run just before it)
and fresh random bytes, so no write is a re-write. What this chord costs over the bare
one is the floor that durability puts under any implementation of the contract.
"""

from __future__ import annotations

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


def dsn(database_url: str) -> str:
    """A SQLAlchemy URL (``postgresql+psycopg://…``) as a libpq one."""
    return database_url.replace("postgresql+psycopg://", "postgresql://", 1)


def create_tables(database_url: str) -> None:
    import psycopg

    with psycopg.connect(dsn(database_url), autocommit=True) as c:
        c.execute(TABLES)


def _db() -> Any:
    """One connection per worker process, opened on first use (as meshrag's pool does)."""
    global _conn
    if _conn is None or _conn.closed:
        import psycopg

        _conn = psycopg.connect(dsn(os.environ["MESHRAG_DATABASE_URL"]))
    return _conn


def _blobs() -> Any:
    global _store
    if _store is None:
        from storage.blobs import LocalBlobStore

        _store = LocalBlobStore(os.environ["MESHRAG_BLOB_URL"])
    return _store


def submit(conn: Any, run: str, request: dict[str, Any]) -> None:
    """The asset and the queued job, one commit, then the first task (the caller's step)."""
    asset = uuid.uuid4()
    with conn.transaction():
        conn.execute("INSERT INTO floor_assets (id) VALUES (%s)", (asset,))
        conn.execute(
            "INSERT INTO floor_jobs (id, asset_id, status, request) VALUES (%s, %s, 'queued', %s)",
            (uuid.UUID(run), asset, json.dumps(request)),
        )
    app.send_task("floor.plan", args=[run], queue="floor_front", ignore_result=True)


@app.task(name="floor.plan")
def plan(run: str) -> dict[str, object]:
    conn, store = _db(), _blobs()
    with conn.transaction():
        (request,) = conn.execute(
            "UPDATE floor_jobs SET status = 'running', stage = 'generate', "
            "attempts = attempts + 1 WHERE id = %s RETURNING request",
            (uuid.UUID(run),),
        ).fetchone()
        store.get(request["prompt"])
        seg = store.put(os.urandom(request["sizes"]["seg"]), "application/x-npz")
        parts = len(request["sizes"]["parts"])
        size = request["batch_size"]
        conn.execute(
            "INSERT INTO floor_parts (job_id, idx, batch, status) "
            "SELECT %s, i, i / %s, 'pending' FROM generate_series(0, %s - 1) AS i",
            (uuid.UUID(run), size, parts),
        )
        conn.execute(
            "UPDATE floor_jobs SET segmentation_key = %s WHERE id = %s", (seg.key, uuid.UUID(run))
        )
    batches = -(-parts // size)
    chord([gen.si(run, b) for b in range(batches)])(fin.si(run))
    return {"run": run, "batches": batches}


@app.task(name="floor.gen")
def gen(run: str, batch: int) -> dict[str, object]:
    conn, store = _db(), _blobs()
    job = uuid.UUID(run)
    with conn.transaction():
        request, seg_key = conn.execute(
            "SELECT request, segmentation_key FROM floor_jobs WHERE id = %s FOR UPDATE", (job,)
        ).fetchone()
        rows = conn.execute(
            "SELECT idx FROM floor_parts WHERE job_id = %s AND batch = %s ORDER BY idx FOR UPDATE",
            (job, batch),
        ).fetchall()
        store.get(seg_key)
        sizes = request["sizes"]["parts"]
        refs = store.put_many([(os.urandom(sizes[i]), "application/x-ply") for (i,) in rows])
        conn.execute(
            "UPDATE floor_parts AS p SET status = 'done', mesh_key = v.key "
            "FROM (SELECT unnest(%s::int[]) AS idx, unnest(%s::text[]) AS key) AS v "
            "WHERE p.job_id = %s AND p.idx = v.idx",
            ([i for (i,) in rows], [r.key for r in refs], job),
        )
        conn.execute(
            "UPDATE floor_jobs SET progress = (SELECT avg((status = 'done')::int) "
            "FROM floor_parts WHERE job_id = %s) WHERE id = %s",
            (job, job),
        )
    return {"run": run, "batch": batch, "status": "done", "parts": [r.key for r in refs]}


@app.task(name="floor.fin")
def fin(run: str) -> dict[str, object]:
    conn, store = _db(), _blobs()
    job = uuid.UUID(run)
    with conn.transaction():
        request, seg_key, asset = conn.execute(
            "SELECT request, segmentation_key, asset_id FROM floor_jobs WHERE id = %s FOR UPDATE",
            (job,),
        ).fetchone()
        keys = conn.execute(
            "SELECT mesh_key FROM floor_parts WHERE job_id = %s ORDER BY idx", (job,)
        ).fetchall()
        store.get(seg_key)
        for (key,) in keys:
            store.get(key)
        sizes = request["sizes"]
        glb, manifest = store.put_many(
            [
                (os.urandom(sizes["glb"]), "model/gltf-binary"),
                (os.urandom(sizes["manifest"]), "application/json"),
            ]
        )
        version = uuid.uuid4()
        conn.execute(
            "INSERT INTO floor_versions (id, asset_id, job_id, mesh_key, manifest_key) "
            "VALUES (%s, %s, %s, %s, %s)",
            (version, asset, job, glb.key, manifest.key),
        )
        conn.execute("UPDATE floor_assets SET head = %s WHERE id = %s", (version, asset))
        finished = time.time()  # as meshrag's finished_at: written in the last transaction
        conn.execute(
            "UPDATE floor_jobs SET status = 'succeeded', progress = 1, result = %s, "
            "finished_at = now() WHERE id = %s",
            (json.dumps({"mesh": glb.key, "manifest": manifest.key}), job),
        )
    app.backend.client.set(f"floor:done:{run}", repr(finished), ex=3600)
    return {"run": run, "status": "succeeded"}
