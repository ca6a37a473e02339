"""Listings for a web backend's pages: assets and jobs newest first, paged by keyset."""

from __future__ import annotations

import json
import re
import uuid
from datetime import UTC, datetime, timedelta, timezone
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import text, update

from schemas import GenerateRequest, JobState, PointCloudPrompt
from schemas.errors import InvalidRequest, NotFound
from storage import repo
from storage.models import Asset, Job
from worker import cli
from worker.client import Client
from worker.config import Settings


@pytest.fixture
def client(settings: Settings) -> Client:
    return Client(settings)


def _rows(client: Client, n_assets: int, jobs_each: int) -> list[uuid.UUID]:
    """Assets (named a0, a1, …, every third "chair") with queued jobs; several rows share
    one creation instant, as rows written in one millisecond do. Returns the assets' ids."""
    same = datetime(2026, 1, 1, tzinfo=UTC)
    ids = []
    with client.rt.db.session() as s:
        for i in range(n_assets):
            asset = repo.create_asset(s, "chair" if i % 3 == 0 else f"a{i}")
            for _ in range(jobs_each):
                repo.create_job(
                    s,
                    request={},
                    request_hash="h",
                    asset_id=asset.id,
                    idempotency_key=None,
                    priority=5,
                )
            ids.append(asset.id)
        # half the rows at one instant, the rest a second apart
        for k, aid in enumerate(ids):
            t = same if k % 2 else same + timedelta(seconds=k)
            s.execute(update(Asset).where(Asset.id == aid).values(created_at=t))
            s.execute(update(Job).where(Job.asset_id == aid).values(created_at=t))
    return ids


def _pages(fetch, limit: int) -> list[list[uuid.UUID]]:  # type: ignore[no-untyped-def]
    pages, before = [], None
    while True:
        page = fetch(limit=limit, before=before)
        if not page:
            return pages
        pages.append(page)
        before = page[-1]


def test_assets_page_newest_first_without_gaps_or_repeats(client: Client) -> None:
    ids = _rows(client, 23, 0)
    newest = client.assets(limit=1000)
    assert sorted(a.asset_id for a in newest) == sorted(ids)
    keys = [(a.created_at, str(a.asset_id)) for a in newest]
    assert keys == sorted(keys, reverse=True)  # newest first; ties by id

    pages = _pages(lambda **kw: [a.asset_id for a in client.assets(**kw)], limit=5)
    assert [len(p) for p in pages] == [5, 5, 5, 5, 3]
    assert [a for p in pages for a in p] == [a.asset_id for a in newest]

    chairs = client.assets(name="chair")
    assert {a.asset_id for a in chairs} == {ids[i] for i in range(0, 23, 3)}
    assert all(a.name == "chair" and a.head is None for a in chairs)
    assert client.assets(name="nothing so named") == []


def test_jobs_of_an_asset_and_in_states(client: Client) -> None:
    ids = _rows(client, 4, 3)
    jobs = client.jobs(asset_id=ids[1])
    assert len(jobs) == 3 and {j.asset_id for j in jobs} == {ids[1]}
    everything = client.jobs(limit=1000)
    assert len(everything) == 12
    pages = _pages(lambda **kw: [j.job_id for j in client.jobs(**kw)], limit=5)
    assert [j for p in pages for j in p] == [j.job_id for j in everything]

    with client.rt.db.session() as s:
        repo.cancel_job(s, jobs[0].job_id)
    assert [j.job_id for j in client.jobs(states=["canceled"])] == [jobs[0].job_id]
    assert len(client.jobs(states=[JobState.queued, "canceled"])) == 12
    assert len(client.jobs(states="queued")) == 11  # one state, bare
    assert client.jobs(asset_id=ids[1], states=["running"]) == []
    assert client.jobs(states=[]) == []  # no state chosen: no job, not every job
    assert {j.kind for j in everything} == {"generate"}


def _plan(s: Any, stmt: Any) -> str:
    """SQLite's plan for ``stmt`` (its details, one string)."""
    sql = stmt.compile(s.get_bind(), compile_kwargs={"literal_binds": True})
    return " | ".join(str(row[-1]) for row in s.execute(text(f"EXPLAIN QUERY PLAN {sql}")))


def test_deep_pages_start_at_their_cursor_in_the_index(client: Client) -> None:
    """A page after row N is a range search in a (…, created_at, id) index, not a walk
    over the N newer rows: a page's cost must not grow with its depth."""
    ids = _rows(client, 3, 2)
    job = client.jobs(limit=3)[-1].job_id
    asset = client.assets(limit=2)[-1].asset_id
    with client.rt.db.session() as s:
        plans = {
            "ix_jobs_page": _plan(s, repo.jobs_page(s, before=job)),
            "ix_jobs_asset_page": _plan(s, repo.jobs_page(s, before=job, asset_id=ids[0])),
            "ix_jobs_status_page": _plan(s, repo.jobs_page(s, before=job, states=["queued"])),
            "ix_assets_page": _plan(s, repo.assets_page(s, before=asset)),
            "ix_assets_name_page": _plan(s, repo.assets_page(s, before=asset, name="chair")),
        }
    for index, plan in plans.items():
        assert re.search(rf"SEARCH \w+ USING INDEX {index} \(.*\(created_at,id\)<", plan), plan


def test_an_asset_page_shows_its_versions_head_and_failed_jobs(
    client: Client, chair_ply: Path
) -> None:
    prompt = client.upload_prompt(chair_ply)
    ok = client.wait(client.submit(GenerateRequest(prompt=prompt, asset_name="chair")), 120)
    assert ok.result is not None
    aid = ok.result.asset_id
    bad = PointCloudPrompt(blob=client.rt.blobs.put(b"ply\nformat nonsense\n"), format="ply")
    failed = client.wait(
        client.submit(GenerateRequest(prompt=bad, asset_id=aid), validate=False), 60
    )
    assert failed.state is JobState.failed
    [asset] = client.assets(name="chair")
    assert (asset.asset_id, asset.head) == (aid, 1)
    listed = client.jobs(asset_id=aid)
    assert [j.job_id for j in listed] == [failed.job_id, ok.job_id]
    assert listed[0].error is not None and listed[0].error.message == failed.error.message  # type: ignore[union-attr]
    assert listed[1].result == ok.result


def test_listings_refuse_bad_arguments(client: Client) -> None:
    _rows(client, 1, 1)
    for limit in (0, 1001, 2.5, True):
        with pytest.raises(InvalidRequest, match="limit must be a whole number from 1 to 1000"):
            client.jobs(limit=limit)  # type: ignore[arg-type]
    with pytest.raises(InvalidRequest, match=r"unknown job state 'done'.*succeeded"):
        client.jobs(states=["done"])
    with pytest.raises(NotFound, match=r"asset .* does not exist"):
        client.jobs(asset_id=uuid.uuid4())
    with pytest.raises(NotFound, match=r"job .* does not exist \(the page continues after it"):
        client.jobs(before=uuid.uuid4())
    with pytest.raises(NotFound, match=r"asset .* does not exist"):
        client.assets(before=uuid.uuid4())
    with pytest.raises(InvalidRequest, match="before='x' is neither an asset id nor a page cursor"):
        client.assets(before="x")
    with pytest.raises(InvalidRequest, match="NUL"):
        client.assets(name="a\x00b")
    with pytest.raises(InvalidRequest, match="200"):
        client.assets(name="n" * 201)


def test_cli_jobs_and_assets(
    client: Client, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    ids = _rows(client, 3, 2)
    assert cli.main(["assets", "--json", "--limit", "2"]) == 0
    page = json.loads(capsys.readouterr().out)
    assert len(page) == 2
    assert cli.main(["assets", "--json", "--before", page[-1]["asset_id"]]) == 0
    rest = json.loads(capsys.readouterr().out)
    assert {a["asset_id"] for a in page + rest} == {str(a) for a in ids}
    assert cli.main(["jobs", "--asset", str(ids[0]), "--state", "queued", "--json"]) == 0
    jobs = json.loads(capsys.readouterr().out)
    assert len(jobs) == 2 and {j["asset_id"] for j in jobs} == {str(ids[0])}
    assert cli.main(["jobs"]) == 0
    text = capsys.readouterr().out.splitlines()
    assert text[0].split()[:3] == ["job", "state", "stage"] and len(text) == 1 + 6
    assert cli.main(["jobs", "--limit", "0"]) == 2
    assert "limit must be a whole number" in capsys.readouterr().err


def test_timestamps_come_back_in_utc_whatever_the_session_zone() -> None:
    from datetime import timezone

    from storage.models import as_utc

    kolkata = datetime(2026, 12, 13, 10, 43, tzinfo=timezone(timedelta(hours=5, minutes=30)))
    assert as_utc(kolkata) == kolkata and as_utc(kolkata).utcoffset() == timedelta(0)
    assert as_utc(datetime(2026, 12, 13, 5, 13)) == datetime(2026, 12, 13, 5, 13, tzinfo=UTC)


def test_a_multi_line_error_keeps_the_jobs_table_one_row_per_job(
    client: Client, capsys: pytest.CaptureFixture[str]
) -> None:
    from schemas.errors import ErrorCode, ErrorInfo

    _rows(client, 1, 1)
    [job] = client.jobs()
    with client.rt.db.session() as s:
        info = ErrorInfo(code=ErrorCode.invalid_prompt, message="PLY header:\nline 2: nonsense")
        repo.fail_job(s, job.job_id, info)
    assert cli.main(["jobs"]) == 0
    _header, row = capsys.readouterr().out.splitlines()
    assert row.endswith("PLY header: …")
    assert cli.main(["jobs", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)[0]["error"]["message"] == info.message


def _delete(client: Client, asset_id: uuid.UUID | str) -> None:
    """Delete the asset, its (queued) jobs canceled first."""
    for job in client.jobs(asset_id=asset_id):
        client.cancel(job.job_id)
    client.delete_asset(asset_id)


def test_cursors_page_as_ids_do_and_go_on_after_their_row_is_deleted(client: Client) -> None:
    """Pages by cursor are the pages by id (ties at one instant included); a page whose
    last row was deleted meanwhile goes on from its cursor (by id it cannot)."""
    ids = _rows(client, 13, 2)
    by_id = _pages(lambda **kw: [a.asset_id for a in client.assets(**kw)], limit=4)
    pages, before = [], None
    while page := client.assets(limit=4, before=before):
        pages.append([a.asset_id for a in page])
        before = page[-1].cursor
    assert pages == by_id and sorted(a for p in pages for a in p) == sorted(ids)
    jobs = [j.job_id for j in client.jobs(limit=1000)]
    first = client.jobs(limit=5)
    assert [j.job_id for j in client.jobs(before=first[-1].cursor, limit=1000)] == jobs[5:]

    page = client.assets(limit=4)
    last = page[-1]
    rest = [a.asset_id for a in client.assets(before=last.cursor, limit=1000)]
    job_page = client.jobs(asset_id=None, limit=2 * 4)  # the first four assets' jobs
    assert {j.asset_id for j in job_page} == {a.asset_id for a in page}
    _delete(client, last.asset_id)
    assert [a.asset_id for a in client.assets(before=last.cursor, limit=1000)] == rest
    with pytest.raises(NotFound, match="a page cursor goes on after its row is deleted"):
        client.assets(before=last.asset_id)
    after_jobs = client.jobs(before=job_page[-1].cursor, limit=1000)
    assert [j.job_id for j in after_jobs] == jobs[8:]  # the deleted asset's jobs were above


def test_a_cursor_holds_the_instant_and_the_id_exactly() -> None:
    from schemas.paging import page_cursor, parse_cursor

    row = uuid.uuid4()
    for at in (
        datetime(2026, 12, 13, 7, 30, 1, 123456, tzinfo=UTC),
        datetime(1970, 1, 1, tzinfo=UTC),
        datetime(9999, 12, 31, 23, 59, 59, 999999, tzinfo=UTC),
    ):
        cursor = page_cursor(at, row)
        assert re.fullmatch(r"[0-9]+_[0-9a-f]{32}", cursor)  # URL-safe as it is
        assert parse_cursor(cursor) == (at, row)
    naive = datetime(2026, 12, 13, 7, 30, 1, 5)  # as SQLite hands it back: UTC
    assert parse_cursor(page_cursor(naive, row)) == (naive.replace(tzinfo=UTC), row)
    other_zone = datetime(2026, 12, 13, 8, 30, tzinfo=UTC).astimezone(timezone(timedelta(hours=1)))
    assert parse_cursor(page_cursor(other_zone, row))[0] == other_zone  # type: ignore[index]
    for bad in ("", str(row), f"12_{row.hex[:-1]}", f"-5_{row.hex}", f"{'9' * 18}_{row.hex}"):
        assert parse_cursor(bad) is None, bad


def test_a_malformed_cursor_is_refused_naming_both_forms(client: Client) -> None:
    with pytest.raises(InvalidRequest, match="before='12_zz' is neither a job id nor a page cur"):
        client.jobs(before="12_zz")
    with pytest.raises(InvalidRequest, match="neither an asset id nor a page cursor"):
        client.assets(before=f"{'9' * 18}_{uuid.uuid4().hex}")  # past the year 9999
    _rows(client, 3, 1)
    first, *rest = client.jobs()
    pasted = f"  {first.cursor}\n"  # as a shell's $(…) or a form hands it over
    assert [j.job_id for j in client.jobs(before=pasted)] == [j.job_id for j in rest]
    assert client.jobs(limit=1)[0].model_dump(mode="json")["cursor"] == first.cursor


def test_cli_listings_print_each_rows_cursor(
    client: Client, capsys: pytest.CaptureFixture[str]
) -> None:
    ids = _rows(client, 3, 1)
    assert cli.main(["assets", "--json", "--limit", "2"]) == 0
    page = json.loads(capsys.readouterr().out)
    assert all(set(a) == {"asset_id", "name", "head", "created_at", "cursor"} for a in page)
    _delete(client, page[-1]["asset_id"])
    assert cli.main(["assets", "--json", "--before", page[-1]["cursor"]]) == 0
    rest = json.loads(capsys.readouterr().out)
    assert {a["asset_id"] for a in page + rest} == {str(a) for a in ids}
    assert cli.main(["jobs", "--json", "--limit", "1"]) == 0
    (job,) = json.loads(capsys.readouterr().out)
    assert cli.main(["jobs", "--json", "--before", job["cursor"]]) == 0
    assert len(json.loads(capsys.readouterr().out)) == 1  # 3 jobs, less the deleted asset's


def test_rename_an_asset(client: Client, capsys: pytest.CaptureFixture[str]) -> None:
    """A new name (checked as a request's), found by it in the listing; its versions and
    their manifests are unchanged; None clears it; an unknown asset is NotFound."""
    from tests.unit.scenes import two_boxes_obj

    v1 = client.import_mesh(two_boxes_obj(), filename="boxes.obj")
    before = client.manifest(v1.asset_id, 1)
    info = client.rename_asset(str(v1.asset_id), "crate")
    assert (info.asset_id, info.name, info.head) == (v1.asset_id, "crate", 1)
    assert [a.asset_id for a in client.assets(name="crate")] == [v1.asset_id]
    assert client.assets(name="boxes") == []
    assert client.manifest(v1.asset_id, 1) == before
    assert [v.number for v in client.history(v1.asset_id)] == [1]
    for bad in ("", "x" * 10_000, "a\x00b"):
        with pytest.raises(InvalidRequest, match="the asset name"):
            client.rename_asset(v1.asset_id, bad)
    assert client.asset(v1.asset_id).name == "crate"
    assert client.rename_asset(v1.asset_id, None).name is None
    missing = uuid.uuid4()
    with pytest.raises(NotFound, match=f"asset {missing} does not exist"):
        client.rename_asset(missing, "x")

    assert cli.main(["rename", str(v1.asset_id), "chair", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert (out["name"], out["head"]) == ("chair", 1)
    assert cli.main(["rename", str(v1.asset_id), "--no-name"]) == 0
    assert capsys.readouterr().out.strip() == f"asset {v1.asset_id} is now unnamed"
    for argv in (["rename", str(v1.asset_id)], ["rename", str(v1.asset_id), "x", "--no-name"]):
        assert cli.main(argv) == 2
        assert "either the new name or --no-name" in capsys.readouterr().err
    assert client.asset(v1.asset_id).name is None


def test_assets_with_or_without_a_head(client: Client, capsys: pytest.CaptureFixture[str]) -> None:
    """A gallery lists the assets that have a version; the empty ones (a first job queued,
    running or failed) are listed apart; pages, by id or cursor, keep the filter."""
    from tests.unit.scenes import two_boxes_obj

    ids = _rows(client, 7, 1)  # queued first jobs: no version yet
    made = [client.import_mesh(two_boxes_obj(), filename=f"b{i}.obj").asset_id for i in range(5)]
    assert {a.asset_id for a in client.assets(limit=1000)} == {*ids, *made}

    def ids_of(has_head: bool) -> Any:
        return lambda **k: [a.asset_id for a in client.assets(has_head=has_head, **k)]

    assert _pages(ids_of(True), 2) == [made[::-1][:2], made[::-1][2:4], made[::-1][4:]]
    first = client.assets(has_head=True, limit=2)
    after = client.assets(has_head=True, limit=2, before=first[-1].cursor)
    assert [a.asset_id for a in after] == made[::-1][2:4]
    empty = [a for page in _pages(ids_of(False), 3) for a in page]
    assert sorted(empty) == sorted(ids) and len(empty) == len(ids)
    assert [a.asset_id for a in client.assets(name="chair", has_head=False)] == [
        a.asset_id for a in client.assets(name="chair")
    ]
    assert client.assets(name="chair", has_head=True) == []

    assert cli.main(["assets", "--has-head", "--json"]) == 0
    assert [a["asset_id"] for a in json.loads(capsys.readouterr().out)] == [
        str(a) for a in made[::-1]
    ]
    assert cli.main(["assets", "--no-head", "--json"]) == 0
    assert {a["head"] for a in json.loads(capsys.readouterr().out)} == {None}
    with pytest.raises(SystemExit):
        cli.main(["assets", "--has-head", "--no-head"])
    assert "not allowed with argument" in capsys.readouterr().err
