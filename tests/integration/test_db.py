"""The engine's liveness check on real PostgreSQL: a pooled connection idle past
``PING_AFTER_IDLE_S`` whose server side was killed is replaced before use, and one used a
moment ago is not pinged (a round trip per transaction saved)."""

from __future__ import annotations

import time
from typing import Any

import pytest
from sqlalchemy import create_engine, text

from storage import db as dbmod
from storage.db import Database
from tests.integration.conftest import PG_ADMIN

pytestmark = pytest.mark.integration


def _terminate(pid: int) -> None:
    """Kill one server backend, as a PostgreSQL restart or a dropped connection would."""
    admin = create_engine(PG_ADMIN, isolation_level="AUTOCOMMIT")
    try:
        with admin.connect() as c:
            c.execute(text("SELECT pg_terminate_backend(:p)"), {"p": pid})
    finally:
        admin.dispose()


def _backend_pid(database: Database) -> int:
    with database.session() as s:
        return int(s.execute(text("SELECT pg_backend_pid()")).scalar_one())


def test_recently_used_connection_is_not_pinged(
    pg_url: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    pings: list[Any] = []
    real = dbmod._ping

    def counting(conn: Any) -> None:
        pings.append(conn)
        real(conn)

    monkeypatch.setattr(dbmod, "_ping", counting)
    monkeypatch.setattr(dbmod, "PING_AFTER_IDLE_S", 0.3)
    database = Database(pg_url)
    try:
        first = _backend_pid(database)
        for _ in range(5):
            assert _backend_pid(database) == first  # the same pooled connection each time
        assert pings == []
        time.sleep(dbmod.PING_AFTER_IDLE_S + 0.1)
        assert _backend_pid(database) == first
        assert len(pings) == 1  # idle past the threshold: pinged once, found alive
    finally:
        database.dispose()


def test_idle_connection_killed_server_side_is_replaced(
    pg_url: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(dbmod, "PING_AFTER_IDLE_S", 0.2)
    database = Database(pg_url)
    try:
        first = _backend_pid(database)
        _terminate(first)
        time.sleep(0.4)  # idle past the threshold: the next checkout pings, finds it dead
        second = _backend_pid(database)  # no error reaches the caller
        assert second != first
    finally:
        database.dispose()


def test_killed_connection_used_at_once_fails_transiently_then_recovers(pg_url: str) -> None:
    """Within the trust window the dead connection is handed out: the statement fails with
    OperationalError (a transient error the tasks retry), and the next transaction works."""
    import sqlalchemy.exc

    from worker.tasks import transient_errors

    database = Database(pg_url)
    try:
        first = _backend_pid(database)
        _terminate(first)
        with pytest.raises(sqlalchemy.exc.OperationalError) as info:
            _backend_pid(database)
        assert isinstance(info.value, transient_errors())
        assert _backend_pid(database) != first
    finally:
        database.dispose()


def _job_with_parts(database: Database, n: int, pool: str) -> Any:
    from storage import repo

    with database.session() as s:
        job, _ = repo.create_job(
            s, request={}, request_hash="h", asset_id=None, idempotency_key=None, priority=5
        )
        repo.start_stage(s, job.id, "generate")
        repo.add_parts(
            s,
            job.id,
            [
                {
                    "index": i,
                    "batch": i // 4,
                    "segment": i,
                    "point_count": 10,
                    "points_key": "k",
                    "pool": pool,
                    "seed": i,
                }
                for i in range(n)
            ],
        )
        return job.id


def test_claims_on_postgres_respect_the_limit_and_skip_locked_rows(own_pg_url: str) -> None:
    """Two transactions claim at once: each gets at most ``limit`` parts, own batch
    first, and no part is held by both (the second skips the rows the first locked)."""
    import uuid
    from datetime import timedelta

    from storage import repo
    from storage.models import utcnow

    database = Database(own_pg_url)
    database.migrate()
    try:
        a = _job_with_parts(database, 8, "p")
        b = _job_with_parts(database, 8, "p")
        cutoff = utcnow() - timedelta(seconds=60)

        def claim(s: Any, job: Any, batch: int, limit: int) -> list[Any]:
            return repo.claim_parts(
                s,
                job_id=job,
                batch=batch,
                pool="p",
                limit=limit,
                claim=uuid.uuid4(),
                worker="w",
                lease_cutoff=cutoff,
                fill=True,
            )

        with database.session() as s1:
            first = claim(s1, a, 0, 6)  # batch 0 of a (4 parts), then 2 more of the pool
            assert [(p.job_id, p.index) for p in first[:4]] == [(a, i) for i in range(4)]
            assert len(first) == 6
            with database.session() as s2:  # while s1 still holds its row locks
                second = claim(s2, b, 0, 6)
        held1 = {(p.job_id, p.index) for p in first}
        held2 = {(p.job_id, p.index) for p in second}
        assert len(second) == 6 and not held1 & held2
        assert {(b, i) for i in range(4)} <= held2
        with database.session() as s:
            rows = s.execute(
                text("SELECT count(*) FROM parts WHERE status = 'claimed'")
            ).scalar_one()
            assert rows == 12
            assert all(p.attempts == 1 for p in [*first, *second])
    finally:
        database.dispose()


def test_a_ping_interrupted_by_something_else_is_not_taken_for_a_dead_connection(
    pg_url: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Only the driver's errors mean "gone": a time limit raised during the ping (Celery's
    SoftTimeLimitExceeded, here a stand-in) reaches the task instead of a silent reconnect."""

    class TimeLimit(Exception):
        pass

    database = Database(pg_url)
    try:
        _backend_pid(database)
        monkeypatch.setattr(dbmod, "PING_AFTER_IDLE_S", 0.0)

        def interrupted(conn: Any) -> None:
            raise TimeLimit("soft time limit")

        monkeypatch.setattr(dbmod, "_ping", interrupted)
        time.sleep(0.01)
        with pytest.raises(TimeLimit):
            _backend_pid(database)
    finally:
        database.dispose()


def test_a_batch_that_waited_for_its_job_lock_sees_the_parts_as_they_are_now(
    own_pg_url: str,
) -> None:
    """Another worker finishes the batch's last parts and holds the job row until it
    commits; the settle that waited for that lock must then see the parts done (a single
    join FOR UPDATE would return them as they were before the wait)."""
    import threading

    from storage import repo

    database = Database(own_pg_url)
    database.migrate()
    try:
        job = _job_with_parts(database, 4, "p")
        seen: list[str] = []
        with database.session() as other:
            other.execute(text("UPDATE parts SET status = 'done' WHERE job_id = :j"), {"j": job})
            repo.job_parts(other, job)  # locks the job row until this block commits

            def settle() -> None:
                with database.session() as s:
                    seen.extend(p.status for p in repo.job_parts(s, job).parts)

            waiting = threading.Thread(target=settle)
            waiting.start()
            time.sleep(0.5)  # the settle is now blocked on the job's lock
            assert waiting.is_alive() and seen == []
        waiting.join(timeout=10)
        assert seen == ["done"] * 4
    finally:
        database.dispose()


def test_a_database_that_does_not_exist_is_a_configuration_error_not_unavailable(
    pg_url: str, tmp_path: Any, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """PostgreSQL answered and refused (no such database): exit 2 naming
    MESHRAG_DATABASE_URL, not 75 ("try again later", which never helps), and the client
    raises a MeshragError a web backend maps to a 500."""
    import json
    import uuid

    from schemas.errors import MeshragError
    from worker.cli import main
    from worker.client import Client
    from worker.config import ConfigError, Settings

    missing = pg_url.rsplit("/", 1)[0] + f"/meshrag_missing_{uuid.uuid4().hex[:8]}"
    monkeypatch.delenv("MESHRAG_BROKER_URL", raising=False)
    monkeypatch.setenv("MESHRAG_HOME", str(tmp_path))
    monkeypatch.setenv("MESHRAG_DATABASE_URL", missing)
    assert main(["history", str(uuid.uuid4()), "--json"]) == 2
    out, err = capsys.readouterr()
    assert err.startswith("meshrag: configuration: MESHRAG_DATABASE_URL: the database refused")
    assert "does not exist" in json.loads(out)["error"]["message"]
    with pytest.raises(ConfigError, match="does not exist") as refused:
        Client(Settings.from_env()).history(uuid.uuid4())
    assert isinstance(refused.value, MeshragError)


def _client_with_a_job(own_pg_url: str, tmp_path: Any) -> tuple[Any, Any]:
    """A client on the test's own PostgreSQL database, and a queued job with no asset."""
    from storage import repo
    from worker.client import Client
    from worker.config import Settings

    client = Client(
        Settings.from_env({"MESHRAG_HOME": str(tmp_path), "MESHRAG_DATABASE_URL": own_pg_url})
    )
    with client.rt.db.session() as s:
        job, _ = repo.create_job(
            s, request={}, request_hash="h", asset_id=None, idempotency_key=None, priority=0
        )
        return client, job.id


def test_a_wait_keeps_its_timeout_while_the_jobs_table_is_locked(
    own_pg_url: str, tmp_path: Any
) -> None:
    """A migration (ALTER TABLE jobs) holds the table: a web request's `wait` or
    `events` still ends at its timeout, as TimeoutError or Unavailable (503), instead of
    blocking until the lock goes."""
    import threading

    from schemas import Unavailable
    from storage import repo

    client, jid = _client_with_a_job(own_pg_url, tmp_path)
    with client.rt.db.session() as s:
        repo.start_stage(s, jid, "segment")
    locker = create_engine(own_pg_url)
    conn = locker.connect()
    conn.execute(text("LOCK TABLE jobs IN ACCESS EXCLUSIVE MODE"))  # in its transaction
    release = threading.Timer(20.0, conn.rollback)  # the old code waited for this
    release.start()
    try:
        t0 = time.monotonic()
        with pytest.raises((TimeoutError, Unavailable)):
            client.wait(jid, timeout=2.0, poll=0.2)
        assert time.monotonic() - t0 < 5.0
    finally:
        release.cancel()
        conn.rollback()
        conn.close()
        locker.dispose()
        client.rt.db.dispose()
    assert client.status(jid).stage == "segment"  # and it reads again once the lock goes


def test_a_wait_of_weeks_is_read_within_postgres_statement_timeout(
    own_pg_url: str, tmp_path: Any
) -> None:
    """A read bounded by what is left of a very long wait (a delete with --timeout 1e7)
    sets a statement_timeout PostgreSQL takes (at most 2^31-1 ms), not a DataError."""
    client, jid = _client_with_a_job(own_pg_url, tmp_path)
    try:
        assert client._status(jid, within_s=1e7).state.value == "queued"
    finally:
        client.rt.db.dispose()


def test_an_asset_is_deleted_on_postgres_and_a_submit_racing_the_delete_is_not_found(
    own_pg_url: str, tmp_path: Any, chair_ply: Any
) -> None:
    """The rows point at each other (head → version → job → base version, version →
    parent): all go in one transaction. A job submitted onto the asset while the delete
    holds its row waits for it, then is refused as NotFound (not a constraint error), and
    nothing of it is left."""
    import threading

    from sqlalchemy import func, select

    from schemas import EditRequest, GenerateRequest, JobState, NotFound, PartOps
    from storage import repo
    from storage.models import Asset, AssetVersion, Job, Part
    from worker.client import Client
    from worker.config import Settings

    client = Client(
        Settings.from_env({"MESHRAG_HOME": str(tmp_path), "MESHRAG_DATABASE_URL": own_pg_url})
    )
    try:
        prompt = client.upload_prompt(chair_ply)
        first = client.wait(client.submit(GenerateRequest(prompt=prompt)), 120)
        assert first.state is JobState.succeeded and first.result is not None, first.error
        asset = first.result.asset_id
        part = client.manifest(asset, 1).parts[0].part_id
        edit = client.wait(
            client.submit(EditRequest(asset_id=asset, guidance=PartOps(remove=[part]))), 120
        )
        assert edit.state is JobState.succeeded, edit.error
        client.revert(asset, 1)

        outcome: list[BaseException | None] = []

        def submit() -> None:
            try:
                client.submit(GenerateRequest(prompt=prompt, asset_id=asset, seed=2))
                outcome.append(None)
            except BaseException as exc:
                outcome.append(exc)

        racer = threading.Thread(target=submit)
        with client.rt.db.session() as s:
            gone = repo.delete_asset(s, asset)
            racer.start()
            time.sleep(1.0)
            assert racer.is_alive(), f"the submit did not wait for the delete: {outcome}"
        racer.join(30)
        assert (gone.versions, gone.jobs) == (3, 2)
        assert len(outcome) == 1 and isinstance(outcome[0], NotFound), outcome
        assert "deleted meanwhile" in str(outcome[0])
        with client.rt.db.session() as s:
            for model in (Asset, AssetVersion, Job, Part):
                assert s.scalar(select(func.count()).select_from(model)) == 0, model
    finally:
        client.rt.db.dispose()


@pytest.mark.parametrize("first", ["delete", "revive"])
def test_a_job_revived_while_its_asset_is_deleted_is_never_queued_and_gone(
    own_pg_url: str, first: str
) -> None:
    """A failed job kept for a retry (the broker was away at its submit) is revived while
    its asset is deleted: the delete first, the revival finds the job gone (NotFound);
    the revival first, the delete sees the job queued and refuses (Conflict). Never a
    queued job deleted under a retry that was told it runs."""
    import threading

    from schemas import Conflict, ErrorCode, ErrorInfo, NotFound
    from storage import repo
    from storage.models import Job

    database = Database(own_pg_url)
    database.migrate()
    try:
        with database.session() as s:
            asset = repo.create_asset(s, "kept for a retry").id
            job, _ = repo.create_job(
                s, request={}, request_hash="h", asset_id=asset, idempotency_key="k", priority=0
            )
            jid = job.id
            repo.fail_job(s, jid, ErrorInfo(code=ErrorCode.unavailable, message="broker away"))
        holder, racer = (
            (lambda s: repo.delete_asset(s, asset), lambda s: repo.revive_undispatched(s, jid))
            if first == "delete"
            else (lambda s: repo.revive_undispatched(s, jid), lambda s: repo.delete_asset(s, asset))
        )
        outcome: list[object] = []

        def race() -> None:
            try:
                with database.session() as s:
                    outcome.append(racer(s))
            except Exception as exc:
                outcome.append(exc)

        thread = threading.Thread(target=race)
        with database.session() as s:
            assert holder(s)
            thread.start()
            time.sleep(1.0)
            assert thread.is_alive(), f"the second did not wait for the first: {outcome}"
        thread.join(30)
        assert len(outcome) == 1
        with database.session() as s:
            left = s.get(Job, jid)
            if first == "delete":
                assert isinstance(outcome[0], NotFound) and left is None, outcome
            else:
                assert isinstance(outcome[0], Conflict), outcome
                assert left is not None and left.status == "queued"
    finally:
        database.dispose()


def _two_planned_jobs(own_pg_url: str, tmp_path: Any) -> tuple[Any, Any, Any, Any]:
    """(client, x, doomed, doomed's asset): two planned jobs of three parts each on
    PostgreSQL, generated by the standin generator."""
    from storage import repo
    from tests.unit.test_cross_job import planned_jobs
    from worker.client import Client
    from worker.config import Settings

    client = Client(
        Settings.from_env({"MESHRAG_HOME": str(tmp_path), "MESHRAG_DATABASE_URL": own_pg_url})
    )
    x, doomed = planned_jobs(client, tmp_path / "prompts", 2)
    with client.rt.db.session() as s:
        return client, x, doomed, repo.get_job(s, doomed).asset_id


def _claim_both(rt: Any, x: Any) -> Any:
    """One claim on both planned jobs' six parts (x's batch, filled with the other's), as
    a generator call of x's task takes them; its id."""
    import uuid

    from storage import repo
    from storage.models import utcnow
    from worker.service import pool_key

    claim = uuid.uuid4()
    with rt.db.session() as s:
        held = repo.claim_parts(
            s,
            job_id=x,
            batch=0,
            pool=pool_key("standin", {"seconds_per_call": 0.001}),
            limit=8,
            claim=claim,
            worker="w",
            lease_cutoff=utcnow(),
            fill=True,
        )
    assert len(held) == 6 and len({p.job_id for p in held}) == 2
    return claim


def _in_thread(call: Any, out: dict[str, Any]) -> Any:
    import threading

    def run() -> None:
        try:
            out["value"] = call()
        except Exception as exc:
            out["value"] = exc

    thread = threading.Thread(target=run)
    thread.start()
    return thread


def test_a_delete_while_a_generator_call_writes_its_parts_waits_for_it(
    own_pg_url: str, tmp_path: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A call holds parts of two jobs; one is canceled, and its asset deleted while the
    call writes its results. Both take the jobs' rows before the parts, so the delete waits
    for the call and then goes through; nothing deadlocks (PostgreSQL would abort one after
    its deadlock_timeout, 1 s, well inside the 1.5 s the call holds its transaction)."""
    from schemas import AssetDeleted
    from storage import repo
    from worker import service
    from worker.pipeline.generate import GENERATORS

    client, x, doomed, doomed_asset = _two_planned_jobs(own_pg_url, tmp_path)
    rt = client.rt
    generator = GENERATORS.cached("standin", {"seconds_per_call": 0.001})
    real_generate, real_progress = generator.generate, repo.generation_progress
    deleting: dict[str, Any] = {}

    def meanwhile(batch: Any, seeds: Any) -> Any:
        with rt.db.session() as s:  # its own worker marks it canceled
            repo.request_cancel(s, doomed)
            repo.cancel_job(s, doomed)
        return real_generate(batch, seeds)

    def writing(s: Any, job: Any) -> float:  # inside the call's results transaction
        if job == doomed and "thread" not in deleting:
            deleting["thread"] = _in_thread(lambda: client.delete_asset(doomed_asset), deleting)
            time.sleep(1.5)
        return real_progress(s, job)

    monkeypatch.setattr(generator, "generate", meanwhile)
    monkeypatch.setattr(repo, "generation_progress", writing)
    try:
        result = service.generate_batch(rt, x, 0, fill=True)
        deleting["thread"].join(30)
        assert result["status"] == "done", result
        assert isinstance(deleting["value"], AssetDeleted), deleting["value"]
        with rt.db.session() as s:
            assert [p.status for p in repo.parts_of(s, x)] == ["done"] * 3
            assert repo.parts_of(s, doomed) == []
    finally:
        rt.db.dispose()


def test_a_delete_while_a_lease_is_renewed_waits_or_goes_first(
    own_pg_url: str, tmp_path: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A renewal of a claim holding parts of two jobs, paused in its transaction while
    one job's asset is deleted: the renewal takes the jobs before the parts, as the delete
    does, so neither deadlocks; the renewal holds the other job's parts still."""

    from schemas import AssetDeleted
    from storage import repo

    client, x, doomed, doomed_asset = _two_planned_jobs(own_pg_url, tmp_path)
    rt = client.rt
    claim = _claim_both(rt, x)
    with rt.db.session() as s:
        repo.request_cancel(s, doomed)
        repo.cancel_job(s, doomed)
    deleting: dict[str, Any] = {}
    real = repo._update_job

    def renewing(session: Any, job_id: Any, *where: Any, **values: Any) -> int:
        if "thread" not in deleting:  # the renewal's first job, in its transaction
            deleting["thread"] = _in_thread(lambda: client.delete_asset(doomed_asset), deleting)
            time.sleep(1.5)
        return real(session, job_id, *where, **values)

    monkeypatch.setattr(repo, "_update_job", renewing)
    try:
        with rt.db.session() as s:
            renewed = repo.renew_claim(s, claim)
        deleting["thread"].join(30)
        assert isinstance(deleting["value"], AssetDeleted), deleting["value"]
        assert renewed in (3, 6)  # the delete went first (its parts gone), or waited
        with rt.db.session() as s:
            assert [p.claim for p in repo.parts_of(s, x)] == [claim] * 3
            assert repo.parts_of(s, doomed) == []
    finally:
        rt.db.dispose()


def test_a_plan_delivered_again_while_a_call_writes_the_jobs_parts_waits_for_it(
    own_pg_url: str, tmp_path: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    """plan delivered a second time (its worker was lost) rewrites the job's parts while a
    generator call, started on the first plan's parts, writes its results. Both take the
    job's row before its parts, so the plan waits for the call instead of deadlocking
    (PostgreSQL would abort one after 1 s, inside the 1.5 s the call holds its lock)."""
    import threading

    from storage import repo
    from worker import service

    client, x, _, _ = _two_planned_jobs(own_pg_url, tmp_path)
    rt = client.rt
    locked = threading.Event()
    calling: dict[str, Any] = {}
    real_record, real_segment = repo.record_blobs, service._segment

    def record(s: Any, refs: Any) -> None:  # the call's results transaction, its job locked
        if threading.current_thread() is calling.get("thread"):
            locked.set()
            time.sleep(1.5)
        real_record(s, refs)

    def segment(*args: Any) -> Any:  # the second plan, before its last transaction
        calling["thread"] = _in_thread(lambda: service.generate_batch(rt, x, 0), calling)
        assert locked.wait(30)
        return real_segment(*args)

    monkeypatch.setattr(repo, "record_blobs", record)
    monkeypatch.setattr(service, "_segment", segment)
    try:
        assert service.plan(rt, x) == [0]
        calling["thread"].join(30)
        assert isinstance(calling["value"], dict), calling["value"]
        with rt.db.session() as s:  # the plan came last: its parts, to generate again
            assert [p.status for p in repo.parts_of(s, x)] == ["pending"] * 3
        assert client.status(x).stage == "generate"
    finally:
        rt.db.dispose()


def test_a_failed_call_giving_its_claim_back_while_it_is_renewed_does_not_deadlock(
    own_pg_url: str, tmp_path: Any
) -> None:
    """A call that failed gives its claim back (two statements on its parts: a canceled
    job's fail, the rest go pending) while the lease renewer renews the same claim. Both
    take the claim's jobs first, so the renewal waits, then finds nothing held."""
    import threading

    from sqlalchemy import event

    from storage import repo

    client, x, d, _ = _two_planned_jobs(own_pg_url, tmp_path)
    rt = client.rt
    claim = _claim_both(rt, x)
    with rt.db.session() as s:
        # the job whose parts lie last on disk is the canceled one: the renewal's scan then
        # takes the other job's parts before it meets one the release holds
        last = s.execute(text("SELECT job_id FROM parts ORDER BY ctid DESC LIMIT 1")).scalar()
    x, d = (d, x) if last == x else (x, d)
    with rt.db.session() as s:
        repo.request_cancel(s, d)
        repo.cancel_job(s, d)
    renewing: dict[str, Any] = {}
    releaser = threading.current_thread()

    def renew() -> int:
        with rt.db.session() as s:
            return repo.renew_claim(s, claim)

    def between(conn: Any, cur: Any, statement: str, *_: Any) -> None:
        second = statement.startswith("UPDATE parts") and "error" not in statement
        if threading.current_thread() is releaser and second and "thread" not in renewing:
            renewing["thread"] = _in_thread(renew, renewing)
            time.sleep(0.5)  # the renewal under way while the release is half done

    event.listen(rt.db.engine, "before_cursor_execute", between)
    try:
        with rt.db.session() as s:
            repo.release_claim(s, claim)
        renewing["thread"].join(30)
        assert renewing["value"] == 0, renewing["value"]  # waited, then held nothing
        with rt.db.session() as s:
            assert [p.status for p in repo.parts_of(s, x)] == ["pending"] * 3
            assert [p.status for p in repo.parts_of(s, d)] == ["failed"] * 3
    finally:
        event.remove(rt.db.engine, "before_cursor_execute", between)
        rt.db.dispose()
