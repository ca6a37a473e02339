"""`meshrag` — the command line. Configuration comes from the environment (worker.config)."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import signal
import sys
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, cast

import sqlalchemy.exc
from pydantic import ValidationError

from schemas.errors import InvalidRequest, MeshragError, Unavailable
from schemas.jobs import JobState, JobStatus, Stage
from schemas.requests import DEFAULT_GENERATOR, DEFAULT_PRUNE, DEFAULT_SEGMENTER
from worker.config import DELETE_WAIT_S, ConfigError, Settings

STAGES = [s.value for s in Stage]
#: exit code of a command that met an unreachable service (sysexits' EX_TEMPFAIL): retry it
EXIT_TEMPFAIL = 75
#: the largest image `render` and `eval-edit` draw (a side, pixels): what image prompts take
MAX_RENDER_PX = 8192


def _client(settings: Settings) -> Any:
    from worker.client import Client

    return Client(settings)


def _image_arg(spec: str) -> tuple[str, str | None]:
    """``PATH[:VIEW]`` -> (path, view or None). A path that itself has a colon keeps it
    unless what follows the last colon is a view label."""
    from schemas.prompts import VIEW_LABELS

    path, sep, view = spec.rpartition(":")
    if sep and view in VIEW_LABELS:
        return path, view
    if sep and "/" not in view and "." not in view:
        raise InvalidRequest(
            f"--image {spec}: unknown view {view!r}; known views: {', '.join(VIEW_LABELS)}"
        )
    return spec, None


def _prompt(args: argparse.Namespace, client: Any) -> tuple[Any, str]:
    """(the prompt to submit, a default asset name) from PROMPT, --image … or --text."""
    given = [bool(args.prompt), bool(args.image), args.text is not None]
    if sum(given) != 1:
        raise InvalidRequest("give one prompt: a PROMPT file, --image PATH[:VIEW] …, or --text")
    if args.image:
        views = []
        for spec in args.image:
            path, view = _image_arg(spec)
            views.append(client.upload_image(path, view=view))
        return client.image_prompt(views, sample_points=args.points), Path(views[0].filename).stem
    if args.text is not None:
        prompt = client.text_prompt(args.text, sample_points=args.points)
        return prompt, " ".join(prompt.text.split()[:6])[:200]
    return client.upload_prompt(args.prompt, sample_points=args.points), Path(args.prompt).stem


@contextlib.contextmanager
def _options_checked() -> Iterator[None]:
    """Building a request from options: the schema's range errors are the user's
    (InvalidRequest, exit 2); pydantic errors elsewhere stay internal."""
    try:
        yield
    except ValidationError as exc:
        raise InvalidRequest(_validation_message(exc)) from None


def _request(args: argparse.Namespace, client: Any) -> Any:
    with _options_checked():
        return _generate_request(args, client)


def _generate_request(args: argparse.Namespace, client: Any) -> Any:
    from schemas.requests import GenerateRequest
    from worker.client import parse_id

    prompt, default_name = _prompt(args, client)
    lifter_config = _json_option(args.lifter_config, "--lifter-config") or {}
    return GenerateRequest(
        prompt=prompt,
        asset_id=parse_id(args.asset, "asset") if args.asset else None,
        asset_name=None if args.asset else (args.name or default_name),
        lifter=args.lifter,
        lifter_config=lifter_config,
        segmenter=args.segmenter,
        generator=args.generator,
        batch_size=args.batch_size,
        seed=args.seed,
        prune=args.prune,
        priority=args.priority,
        idempotency_key=args.idempotency_key,
        message=args.message,
    )


def _follow(client: Any, job_id: uuid.UUID, show: bool) -> JobStatus:
    """Wait for the job, showing progress on stderr: a bar per stage on a terminal, one line
    per stage otherwise (logs, CI). Driven by the job's events (``Client.events``)."""
    bars: dict[str, Any] = {}
    tty = show and sys.stderr.isatty()
    last_stage: str | None = None
    for ev in client.events(job_id, timeout=float("inf")):
        if show and ev.stage in STAGES and ev.stage != last_stage:
            if last_stage in bars:
                bars[last_stage].n = 100
                bars[last_stage].close()
            if tty:
                from tqdm import tqdm

                bars[ev.stage] = tqdm(
                    total=100,
                    desc=f"{ev.stage:>8}",
                    unit="%",
                    bar_format="{desc} |{bar}| {n:3.0f}%",
                    file=sys.stderr,
                )
            else:
                print(f"meshrag: {ev.stage}", file=sys.stderr)
            last_stage = ev.stage
        if tty and ev.stage in bars:
            bars[ev.stage].n = round(100 * ev.progress)
            bars[ev.stage].refresh()
        if ev.state.finished:
            for bar in bars.values():
                if ev.state is JobState.succeeded:
                    bar.n = 100
                bar.close()
    return cast(JobStatus, client.status(job_id))


def _summary(st: JobStatus, out: Path | None) -> dict[str, Any]:
    r = st.result
    assert r is not None
    return {
        "job": str(st.job_id),
        "asset": str(r.asset_id),
        "version": r.version,
        "parent": r.parent_version,
        "parts": r.parts,
        "faces": r.faces,
        "vertices": r.vertices,
        "stage_seconds": {k: round(v, 4) for k, v in r.stage_seconds.items()},
        "mesh": r.mesh.key,
        "out": str(out) if out else None,
    }


#: handled like Ctrl-C while an embedded job runs: ``kill``, and a closed terminal
_STOP_SIGNALS = tuple(getattr(signal, n) for n in ("SIGTERM", "SIGHUP") if hasattr(signal, n))


@contextlib.contextmanager
def _stop_signals_interrupt() -> Iterator[None]:
    """SIGTERM and SIGHUP raise KeyboardInterrupt inside the block, as Ctrl-C does."""

    def interrupt(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    previous: dict[int, Any] = {}
    try:
        for sig in _STOP_SIGNALS:
            previous[sig] = signal.signal(sig, interrupt)
    except ValueError:  # not the main thread: signals stay as they are
        pass
    try:
        yield
    finally:
        for sig, handler in previous.items():
            # None: a handler not set from Python, which cannot be put back; use the default
            signal.signal(sig, handler if handler is not None else signal.SIG_DFL)


def _job_of(client: Any, request: Any) -> uuid.UUID | None:
    """The job an interrupted ``submit`` of ``request`` created, if it got that far: the
    newest job with this request's hash (the one submit stores)."""
    from sqlalchemy import select

    from storage.models import Job
    from worker.client import _request_hash

    with client.rt.db.session() as s:
        return s.scalar(
            select(Job.id)
            .where(Job.request_hash == _request_hash(request))
            .order_by(Job.created_at.desc())
            .limit(1)
        )


def _stop_job(client: Any, job_id: uuid.UUID, noun: str) -> int:
    """Ctrl-C or SIGTERM while an embedded job runs: cancel it and wait until its thread
    stops (at its next stage or batch), so it is not left running nor finished behind the
    user's back. A second interrupt exits at once; ``meshrag reap`` then fails the job."""
    print(f"meshrag: interrupted: stopping {noun} {job_id} …", file=sys.stderr)
    try:
        with _stop_signals_interrupt():
            client.cancel(job_id)
            st = client.wait(job_id, timeout=3600)
    except KeyboardInterrupt:
        print(f"meshrag: {noun} {job_id} left running", file=sys.stderr)
        os._exit(130)
    done = f" as version {st.result.version}" if st.result else ""
    print(f"meshrag: {noun} {job_id} {st.state.value}{done}", file=sys.stderr)
    return 130


def _run_here(
    args: argparse.Namespace,
    make_request: Callable[[argparse.Namespace, Any], Any],
    noun: str,
    line: Callable[[dict[str, Any]], str],
    extra: Callable[[Any, JobStatus], dict[str, Any]] | None = None,
) -> int:
    """Submit a job in-process (embedded, against the configured database and blobs),
    follow it, export ``--out``, and print the summary (``--json``: one line)."""
    settings = dataclasses.replace(Settings.from_env(), broker_url=None, result_backend=None)
    client = _client(settings)
    from worker.client import export_format

    out = Path(args.out) if args.out else None
    if out is not None:
        export_format(out)  # a bad --out is refused before the job runs, not after
    request = make_request(args, client)
    job_id = None
    with _stop_signals_interrupt():
        try:
            job_id = client.submit(request)
            st = _follow(client, job_id, show=not args.quiet)
        except KeyboardInterrupt:
            if job_id is None:  # interrupted inside submit: a job may have been created
                job_id = _job_of(client, request)
            if job_id is None:
                print("meshrag: interrupted before the job was created", file=sys.stderr)
                return 130
            return _stop_job(client, job_id, noun)
    if st.state is not JobState.succeeded or st.result is None:
        # a canceled job has no error: its state says it all (another client asked it to
        # stop, or deleted its asset with --cancel)
        msg = f": {st.error.message}" if st.error else ""
        print(f"meshrag: {noun} {job_id} {st.state.value}{msg}", file=sys.stderr)
        if args.json:  # the error as `status --json` gives it: code, message, stage
            error = st.error.model_dump(mode="json") if st.error else None
            print(json.dumps({"job": str(job_id), "state": st.state.value, "error": error}))
        return 1
    if out is not None:
        try:
            client.export(st.result.asset_id, out, version=st.result.version)
        except MeshragError as exc:  # the version is made: say which, and how to get it
            r = st.result
            print(
                f"meshrag: {noun} {job_id} made version {r.version} of asset {r.asset_id}, "
                f"but {exc}; `meshrag export {r.asset_id} --version {r.version} --out FILE` "
                "writes it",
                file=sys.stderr,
            )
            return 2
    summary = _summary(st, out)
    if extra is not None:
        summary.update(extra(client, st))
    if args.json:
        print(json.dumps(summary))
    else:
        print(line(summary))
        if out:
            print(f"wrote {out.resolve()}")
    return 0


def cmd_generate(args: argparse.Namespace) -> int:
    return _run_here(
        args,
        _request,
        "job",
        lambda s: (
            f"asset {s['asset']} version {s['version']}: {s['parts']} parts, {s['faces']} faces"
        ),
    )


def cmd_demo(args: argparse.Namespace) -> int:
    from worker.pipeline.samples import SAMPLES, sample_surface, write_ply

    settings = Settings.from_env()
    mesh = SAMPLES[args.sample](args.seed)
    prompt = settings.home / "samples" / f"{args.sample}-{args.seed}.ply"
    prompt.parent.mkdir(parents=True, exist_ok=True)
    prompt.write_bytes(write_ply(sample_surface(mesh, args.points, seed=args.seed)))
    print(f"sample prompt: {prompt}", file=sys.stderr)
    args.prompt = str(prompt)
    args.out = args.out or "meshrag-demo.glb"
    args.name = args.name or f"demo-{args.sample}"
    return cmd_generate(args)


def _version_number(text: str) -> int:
    """``--base N``: a version number (>= 1)."""
    try:
        number = int(text)
    except ValueError:
        raise InvalidRequest(
            f"--base {text!r} is not a version number (1, 2, …) or 'head'"
        ) from None
    if number < 1:
        raise InvalidRequest(f"--base {number}: version numbers start at 1")
    return number


def _edit_request(args: argparse.Namespace, client: Any) -> Any:
    with _options_checked():
        return _build_edit_request(args, client)


def _build_edit_request(args: argparse.Namespace, client: Any) -> Any:
    from schemas.requests import EditRequest, PartOps
    from worker.client import parse_id

    kinds = [
        bool(args.image),
        bool(args.points_file),
        bool(args.remove_part or args.regenerate_part or args.add_points),
    ]
    if sum(kinds) != 1:
        raise InvalidRequest(
            "give one kind of guidance: --image PATH[:VIEW] …, --points FILE, or part "
            "operations (--remove-part, --regenerate-part, --add-points)"
        )
    guidance: Any
    if args.image:
        views = [client.upload_image(path, view=view) for path, view in map(_image_arg, args.image)]
        guidance = client.image_prompt(views)
    elif args.points_file:
        guidance = client.upload_prompt(args.points_file)
    else:
        guidance = PartOps(
            remove=args.remove_part or [],
            regenerate=args.regenerate_part or [],
            generator=args.part_generator,
            seed=args.part_seed,
            add=client.upload_prompt(args.add_points) if args.add_points else None,
        )
    base: int | str = "head" if args.base in (None, "head") else _version_number(args.base)
    return EditRequest(
        asset_id=parse_id(args.asset, "asset"),
        base_version=base,  # type: ignore[arg-type]
        guidance=guidance,
        branch=args.branch,
        explained=args.explained,
        segmenter=args.segmenter,
        generator=args.generator,
        lifter=args.lifter,
        batch_size=args.batch_size,
        seed=args.seed,
        prune=args.prune,
        message=args.message,
        idempotency_key=args.idempotency_key,
    )


def cmd_edit(args: argparse.Namespace) -> int:
    def kept_and_new(client: Any, st: JobStatus) -> dict[str, Any]:
        assert st.result is not None
        edit = client.manifest(st.result.asset_id, st.result.version).edit or {}
        return {"kept": len(edit.get("kept", [])), "new_parts": edit.get("new_parts", 0)}

    return _run_here(
        args,
        _edit_request,
        "edit",
        lambda s: (
            f"asset {s['asset']} version {s['version']} (parent {s['parent']}): "
            f"{s['kept']} parts kept, {s['new_parts']} new, {s['faces']} faces"
        ),
        kept_and_new,
    )


def cmd_cancel(args: argparse.Namespace) -> int:
    st = _client(Settings.from_env()).cancel(args.job)
    print(st.model_dump_json() if args.json else f"{st.job_id} {st.state.value}")
    return 0


def cmd_reap(args: argparse.Namespace) -> int:
    found = _client(Settings.from_env()).reap(args.stale_after, requeue=not args.no_requeue)
    if args.json:
        print(json.dumps([{"job": str(j), "action": a} for j, a in found]))
    else:
        for job, action in found:
            print(f"{job} {action}")
    # a job that could not be requeued (the broker is down): a cron job should hear of it
    return 1 if any(a.startswith("error") for _, a in found) else 0


def cmd_gc(args: argparse.Namespace) -> int:
    found = _client(Settings.from_env()).collect_garbage(
        args.older_than * 3600.0, dry_run=args.dry_run
    )
    if args.json:
        print(json.dumps(found.summary()))
    else:
        verb = "would delete" if found.dry_run else "deleted"
        print(
            f"{verb} {len(found.deleted)} of {found.scanned} blobs; kept {found.live} in use "
            f"and {found.young} written in the last {args.older_than:g} h"
        )
    return 0


def cmd_health(args: argparse.Namespace) -> int:
    from worker.ops import health

    report = health(_client(Settings.from_env()).rt, timeout=args.timeout)
    if args.json:
        print(json.dumps(report))
    else:
        for c in report["checks"]:
            state = "ok" if c["ok"] else "FAIL"
            print(f"{c['name']:<9} {state:<4} {c.get('detail') if c['ok'] else c['error']}")
    return 0 if report["ok"] else 1


def cmd_metrics(args: argparse.Namespace) -> int:
    from worker.ops import metrics_server, metrics_text

    rt = _client(Settings.from_env()).rt
    if args.serve is not None:
        if not 0 <= args.serve <= 65535:
            raise InvalidRequest(f"--serve {args.serve}: a port is 0 to 65535 (0: any free one)")
        try:
            server = metrics_server(rt, args.serve)
        except OSError as exc:
            raise InvalidRequest(f"--serve {args.serve}: cannot listen there: {exc}") from None
        port = server.server_address[1]
        print(f"serving Prometheus metrics on :{port}/metrics", file=sys.stderr)
        server.serve_forever()
        return 0
    sys.stdout.write(metrics_text(rt))
    return 0


def cmd_submit(args: argparse.Namespace) -> int:
    settings = Settings.from_env()
    if settings.embedded:
        print(
            "meshrag: submit needs MESHRAG_BROKER_URL (distributed mode); "
            "use `meshrag generate` to run in-process",
            file=sys.stderr,
        )
        return 2
    client = _client(settings)
    job_id = client.submit(_request(args, client))
    print(json.dumps({"job": str(job_id)}) if args.json else job_id)
    return 0


def _stage_text(state: JobState, stage: str | None, progress: float) -> str:
    """``"segment 40%"`` while a job runs in a stage, else empty."""
    return f"{stage} {100 * progress:.0f}%" if stage and not state.finished else ""


def _status_line(job_id: object, state: JobState, stage: str | None, progress: float) -> str:
    text = _stage_text(state, stage, progress)
    return f"{job_id} {state.value}" + (f" {text}" if text else "")


def cmd_status(args: argparse.Namespace) -> int:
    client = _client(Settings.from_env())
    if args.follow:  # one line per event, then the final status as without --follow
        for ev in client.events(args.job, timeout=args.timeout):
            if ev.state.finished:
                break
            if args.json:
                print(ev.model_dump_json(), flush=True)
            else:
                print(_status_line(ev.job_id, ev.state, ev.stage, ev.progress), flush=True)
    waited = args.wait or args.follow
    st = client.wait(args.job, timeout=args.timeout) if waited else client.status(args.job)
    if args.json:
        print(st.model_dump_json())
    else:
        line = _status_line(st.job_id, st.state, st.stage, st.progress)
        if st.error:
            line += f": {st.error.message}"
        if st.result:
            line += f" -> asset {st.result.asset_id} version {st.result.version}"
        print(line)
    return 0 if st.state is not JobState.failed else 1


def _version_summary(r: Any) -> dict[str, Any]:
    """A new version as one JSON line, with the keys ``generate --json`` uses."""
    return {
        "asset": str(r.asset_id),
        "version": r.number,
        "parent": r.parent,
        "job": str(r.job_id) if r.job_id else None,
        "created_at": r.created_at.isoformat(timespec="seconds"),
        "message": r.message,
        "parts": r.parts,
        "faces": r.faces,
        "mesh": r.mesh.key,
    }


def _listing(rows: list[Any], as_json: bool, header: str, line: Callable[[Any], str]) -> int:
    """Print rows (pydantic models) as one JSON array, or as a header and a line each."""
    if as_json:
        print(json.dumps([r.model_dump(mode="json") for r in rows]))
    else:
        print(header)
        for r in rows:
            print(line(r))
    return 0


def _first_line(text: str) -> str:
    """A message's first line, for a table row (the rest: ``--json``)."""
    lines = text.splitlines()
    return lines[0] + (" …" if len(lines) > 1 else "") if lines else ""


def _when(t: Any) -> str:
    return f"{t.isoformat(timespec='seconds'):<25}"


def cmd_history(args: argparse.Namespace) -> int:
    client = _client(Settings.from_env())

    def line(r: Any) -> str:
        parent = "-" if r.parent is None else str(r.parent)
        job = str(r.job_id) if r.job_id else "-"
        return (
            f"{r.number:>7} {parent:>6}  {job:<36}  {_when(r.created_at)} {r.parts:>5} "
            f"{r.faces:>7}" + (f"  {r.message}" if r.message else "")
        )

    header = (
        f"{'version':>7} {'parent':>6}  {'job':<36}  {'created':<25} {'parts':>5} "
        f"{'faces':>7}  message"
    )
    return _listing(client.history(args.asset), args.json, header, line)


def cmd_jobs(args: argparse.Namespace) -> int:
    client = _client(Settings.from_env())
    rows = client.jobs(asset_id=args.asset, states=args.state, limit=args.limit, before=args.before)

    def line(r: Any) -> str:
        stage = _stage_text(r.state, r.stage, r.progress)
        asset = str(r.asset_id) if r.asset_id else "-"
        return (
            f"{r.job_id!s:<36}  {r.state.value:<9} {stage:<14} {asset:<36}  "
            f"{_when(r.created_at)}" + (f" {_first_line(r.error.message)}" if r.error else "")
        )

    header = f"{'job':<36}  {'state':<9} {'stage':<14} {'asset':<36}  {'created':<25} error"
    return _listing(rows, args.json, header, line)


def cmd_assets(args: argparse.Namespace) -> int:
    client = _client(Settings.from_env())
    rows = client.assets(
        name=args.name, has_head=args.has_head, limit=args.limit, before=args.before
    )

    def line(r: Any) -> str:
        head = "-" if r.head is None else str(r.head)
        return f"{r.asset_id!s:<36}  {head:>4}  {_when(r.created_at)}" + (
            f" {r.name}" if r.name is not None else ""
        )

    header = f"{'asset':<36}  {'head':>4}  {'created':<25} name"
    return _listing(rows, args.json, header, line)


def _print_version(r: Any, as_json: bool, verb: str) -> None:
    if as_json:
        print(json.dumps(_version_summary(r)))
    else:
        print(
            f"{verb} asset {r.asset_id} version {r.number} (parent {r.parent or '-'}): "
            f"{r.parts} parts, {r.faces} faces"
        )


def cmd_import(args: argparse.Namespace) -> int:
    client = _client(Settings.from_env())
    _print_version(client.import_mesh(args.mesh, name=args.name), args.json, "imported:")
    return 0


def cmd_revert(args: argparse.Namespace) -> int:
    client = _client(Settings.from_env())
    r = client.revert(args.asset, args.version, message=args.message)
    _print_version(r, args.json, "reverted:")
    return 0


def cmd_delete(args: argparse.Namespace) -> int:
    if args.timeout is not None and not args.cancel:
        raise InvalidRequest("--timeout is how long --cancel waits: give both, or neither")
    client = _client(Settings.from_env())
    timeout = DELETE_WAIT_S if args.timeout is None else args.timeout
    gone = client.delete_asset(args.asset, cancel=args.cancel, timeout=timeout)
    if args.json:
        print(gone.model_dump_json())
    else:
        name = f" ({gone.name})" if gone.name is not None else ""
        canceled = f", {len(gone.canceled)} of them canceled first" if gone.canceled else ""
        print(
            f"deleted asset {gone.asset_id}{name}: {gone.versions} version(s), "
            f"{gone.jobs} job(s){canceled}; `meshrag gc` deletes its blobs once past its grace"
        )
    return 0


def cmd_rename(args: argparse.Namespace) -> int:
    if args.no_name == (args.name is not None):
        raise InvalidRequest("give either the new name or --no-name (to clear it)")
    info = _client(Settings.from_env()).rename_asset(args.asset, args.name)
    if args.json:
        print(info.model_dump_json())
    else:
        print(f"asset {info.asset_id} is now " + (repr(info.name) if info.name else "unnamed"))
    return 0


def cmd_diff(args: argparse.Namespace) -> int:
    client = _client(Settings.from_env())
    d = client.diff(args.asset, args.a, args.b)
    if args.json:
        print(d.model_dump_json())
        return 0
    print(f"asset {d.asset_id}: version {d.b} against version {d.a}")
    for label, ids in (
        ("added", d.added),
        ("removed", d.removed),
        ("kept", d.kept),
        ("moved", d.moved),
    ):
        print(f"{label:>8} {len(ids):>4}  {' '.join(ids)}".rstrip())
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    client = _client(Settings.from_env())
    out = client.export(args.asset, args.out, version=args.version)
    print(out.resolve())
    return 0


def cmd_worker(args: argparse.Namespace) -> int:
    settings = Settings.from_env()
    if settings.embedded:
        print("meshrag: a worker needs MESHRAG_BROKER_URL", file=sys.stderr)
        return 2
    from worker.app import QUEUES
    from worker.logs import log_format
    from worker.tasks import app

    log_format()  # a bad MESHRAG_LOG_FORMAT stops here, not silently in Celery's logging hook
    queues = [q.strip() for q in args.queues.split(",") if q.strip()]
    unknown = sorted(set(queues) - set(QUEUES))
    if unknown:
        print(
            f"meshrag: unknown queue(s) {', '.join(unknown)}; known: {', '.join(QUEUES)}",
            file=sys.stderr,
        )
        return 2
    if args.gpus:
        from worker.gpus import parse_gpus, run_gpu_workers

        try:
            gpus = parse_gpus(args.gpus)
        except ValueError as exc:
            print(f"meshrag: {exc}", file=sys.stderr)
            return 2
        child = [sys.executable, "-m", "worker.cli", "worker", "--queues", ",".join(queues)]
        child += ["--pool", args.pool, "--loglevel", args.loglevel]
        if args.events:
            child.append("--events")
        return run_gpu_workers(gpus, child)
    argv = [
        "worker",
        "-Q",
        ",".join(queues),
        "--concurrency",
        str(args.concurrency),
        "--pool",
        args.pool,
        "--loglevel",
        args.loglevel,
        "--without-gossip",
        "--without-mingle",
    ]
    # Celery names every worker celery@host unless told: two on one host would answer
    # `health` (and Flower) as one. The default is unique per process.
    argv += ["--hostname", args.hostname or default_hostname(queues)]
    if args.events:
        argv.append("--task-events")
    app.worker_main(argv)
    return 0


def default_hostname(queues: list[str]) -> str:
    """A worker's node name when ``--hostname`` is not given: its queues and process id
    at this host (``front-4242@%h``; Celery fills in ``%h``)."""
    return f"{'+'.join(queues)}-{os.getpid()}@%h"


def _json_option(text: str | None, flag: str) -> dict[str, Any] | None:
    if not text:
        return None
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InvalidRequest(f"{flag} must be a JSON object: {exc}") from None
    if not isinstance(value, dict):
        raise InvalidRequest(f"{flag} must be a JSON object, got {type(value).__name__}")
    return value


def _sweep_sizes(text: str) -> list[int]:
    """``--sweep 1,4,8``: batch sizes, each >= 1."""
    try:
        sizes = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise InvalidRequest(f"--sweep {text!r}: give batch sizes as numbers, e.g. 1,4,8") from None
    if any(n < 1 for n in sizes):
        raise InvalidRequest(f"--sweep {text!r}: batch sizes are >= 1")
    return sizes


def cmd_eval(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from worker.evaluate import (
        EvalReport,
        batch_sweep,
        evaluate_object,
        find_meshes,
        plot_sweep,
    )

    folder = Path(args.folder)
    paths = find_meshes(folder)[: args.limit or None]
    if not paths:
        print(f"meshrag: no meshes in {folder}", file=sys.stderr)
        return 2
    sizes = _sweep_sizes(args.sweep)  # a bad --sweep is refused before the evaluation
    if not 0.0 <= args.prune <= 100.0:  # what a request takes (schemas.requests.Prune)
        raise InvalidRequest(f"--prune {args.prune}: it is 0 to 100 point spacings")
    from worker.pipeline.generate import GENERATORS
    from worker.pipeline.segment import SEGMENTERS

    seg_config = _json_option(args.segmenter_config, "--segmenter-config")
    gen_config = _json_option(args.generator_config, "--generator-config")
    SEGMENTERS.get(args.segmenter).parse_config(seg_config)  # refuse a bad name/config now
    GENERATORS.get(args.generator).parse_config(gen_config)
    labels = Path(args.labels) if args.labels else folder.parent / "part-labels"
    report = EvalReport(
        objects=[],
        settings={
            "folder": str(folder),
            "points": args.points,
            "seed": args.seed,
            "segmenter": args.segmenter,
            "segmenter_config": seg_config,
            "generator": args.generator,
            "generator_config": gen_config,
            "batch_size": args.batch_size,
            "prune": args.prune,
            "samples": args.samples,
        },
    )
    for path in tqdm(paths, desc="eval", unit="mesh", file=sys.stderr, disable=args.quiet):
        try:
            report.objects.append(
                evaluate_object(
                    path,
                    points=args.points,
                    seed=args.seed,
                    segmenter=args.segmenter,
                    generator=args.generator,
                    batch_size=args.batch_size,
                    samples=args.samples,
                    labels_dir=labels if labels.is_dir() else None,
                    segmenter_config=seg_config,
                    generator_config=gen_config,
                    lift=not args.no_lift,
                    prune=args.prune,
                )
            )
        except (ValueError, MeshragError) as exc:
            print(f"meshrag: skipped {path.name}: {exc}", file=sys.stderr)
    swept = paths[: args.sweep_objects] if args.sweep_objects > 0 else paths
    if sizes:
        report.sweep = batch_sweep(
            swept,
            sizes,
            points=args.points,
            seed=args.seed,
            segmenter=args.segmenter,
            generator=args.generator,
        )
    if args.plot and report.sweep:
        plot_sweep(report.sweep, Path(args.plot), title=f"{args.generator}: {len(swept)} objects")
    if args.json:
        Path(args.json).write_text(report.to_json())
    markdown = report.to_markdown()
    if args.markdown:
        Path(args.markdown).write_text(markdown)
    print(markdown)
    return 0


def cmd_eval_edit(args: argparse.Namespace) -> int:
    import tempfile

    from tqdm import tqdm

    from worker.client import Client
    from worker.edit_eval import EditEvalReport, evaluate_edit_object
    from worker.evaluate import find_meshes

    folder = Path(args.folder)
    paths = find_meshes(folder)[: args.limit or None]
    if not paths:
        print(f"meshrag: no meshes in {folder}", file=sys.stderr)
        return 2
    if args.size < 16:
        print(f"meshrag: --size must be at least 16, got {args.size}", file=sys.stderr)
        return 2
    report = EditEvalReport(
        objects=[],
        settings={
            "folder": str(folder),
            "seed": args.seed,
            "size": args.size,
            "samples": args.samples,
        },
    )
    with tempfile.TemporaryDirectory(prefix="meshrag-eval-edit-") as tmp:
        # an embedded client of its own: no services, and the user's assets stay untouched
        home = Path(args.home) if args.home else Path(tmp) / "home"
        client = Client(Settings.from_env({"MESHRAG_HOME": str(home)}))
        for path in tqdm(paths, desc="eval-edit", unit="mesh", file=sys.stderr, disable=args.quiet):
            try:
                report.objects.append(
                    evaluate_edit_object(
                        client,
                        path,
                        Path(tmp),
                        seed=args.seed,
                        size=args.size,
                        samples=args.samples,
                    )
                )
            except (ValueError, MeshragError) as exc:
                print(f"meshrag: skipped {path.name}: {exc}", file=sys.stderr)
    if args.json:
        Path(args.json).write_text(report.to_json())
    markdown = report.to_markdown()
    if args.markdown:
        Path(args.markdown).write_text(markdown)
    print(markdown)
    return 0


def _render_outputs(out: str | None, stem: str, keys: list[str]) -> list[Path]:
    """One PNG path per view: ``--out`` is the file for a single view, else a folder (an
    existing one, or a path ending in ``/``) or a prefix; default ``./STEM-VIEW.png``."""
    if out and len(keys) == 1 and out.lower().endswith(".png") and not Path(out).is_dir():
        return [Path(out)]
    if out and (out.endswith(("/", "\\")) or Path(out).is_dir()):
        return [Path(out) / f"{stem}-{key}.png" for key in keys]
    prefix = (out[: -len(".png")] if out.lower().endswith(".png") else out) if out else stem
    return [Path(f"{prefix}-{key}.png") for key in keys]


def cmd_render(args: argparse.Namespace) -> int:
    from worker.evaluate import load_mesh
    from worker.pipeline.cameras import VIEWS
    from worker.pipeline.render import render_views, to_png

    views: list[str | tuple[float, float]] = list(args.view or [])
    unknown = [v for v in views if v not in VIEWS]
    if unknown:
        print(
            f"meshrag: unknown view(s) {', '.join(map(str, unknown))}; known: {', '.join(VIEWS)}",
            file=sys.stderr,
        )
        return 2
    if args.azimuth is not None or args.elevation is not None:
        views.append((args.azimuth or 0.0, args.elevation or 0.0))
    views = list(dict.fromkeys(views))  # a repeated view is written once
    if args.size < 1:
        print(f"meshrag: --size must be positive, got {args.size}", file=sys.stderr)
        return 2
    path = Path(args.mesh)
    if not path.is_file():
        print(f"meshrag: no such mesh file: {path}", file=sys.stderr)
        return 2
    try:
        mesh = load_mesh(path)
    except Exception as exc:  # trimesh raises many kinds for files it cannot read
        why = " ".join(str(exc).split()) or type(exc).__name__  # one line
        print(f"meshrag: cannot read {path} as a mesh: {why}", file=sys.stderr)
        return 2
    try:
        rendered = render_views(
            mesh,
            views or ("front", "top", "left"),
            size=args.size,
            projection=args.projection,
            mode=args.mode,
        )
    except ValueError as exc:
        print(f"meshrag: cannot render {path}: {exc}", file=sys.stderr)
        return 2
    for target, (image, _) in zip(
        _render_outputs(args.out, path.stem, list(rendered)), rendered.values(), strict=True
    ):
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(to_png(image))
        print(target.resolve())
    return 0


def cmd_schema(args: argparse.Namespace) -> int:
    from schemas import json_schema

    print(json.dumps(json_schema(), indent=2, sort_keys=True))
    return 0


def _prompt_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "prompt",
        nargs="?",
        help="point cloud (PLY/XYZ/TXT/NPY/NPZ) or mesh (OBJ/PLY/STL/OFF/GLB)",
    )
    p.add_argument(
        "--image",
        action="append",
        metavar="PATH[:VIEW]",
        help="an image view (PNG/JPEG/WebP); VIEW is front, back, left, right, top, bottom or "
        "unknown (default); repeat for up to 8 views",
    )
    p.add_argument("--text", help="a text prompt (up to 1,000 characters)")
    p.add_argument("--lifter", help="image/text lifter (default: visual_hull, text_library)")
    p.add_argument("--lifter-config", help="JSON, e.g. '{\"resolution\": 64}'")


def _prune_option(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--prune",
        type=float,
        default=DEFAULT_PRUNE,
        help="drop generated faces farther than this many prompt point spacings from every "
        "prompt point (the caps where parts meet); 0 keeps every face",
    )


def _job_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--asset", help="add a version to this asset id (default: a new asset)")
    p.add_argument("--name", help="name of the new asset (default: the file's stem)")
    p.add_argument("--segmenter", default=DEFAULT_SEGMENTER)
    p.add_argument("--generator", default=DEFAULT_GENERATOR)
    p.add_argument("--batch-size", type=int, default=8)
    _prune_option(p)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--points", type=int, default=8192, help="prompt points (meshes are sampled)")
    p.add_argument("--priority", type=int, default=5, help="0 (most urgent) to 9")
    p.add_argument("--idempotency-key")
    p.add_argument("--message", help="version message")
    p.add_argument("--json", action="store_true", help="print one JSON line")


def _bounded(kind: type, lo: float, hi: float | None = None) -> Callable[[str], Any]:
    """An argparse type: a ``kind`` (int or float) from ``lo`` to ``hi`` (None: no upper
    bound), finite; anything else is a usage error (exit 2) naming the range."""
    import math

    def parse(text: str) -> Any:
        try:
            value = kind(text)
        except ValueError:
            noun = "an integer" if kind is int else "a number"
            raise argparse.ArgumentTypeError(f"{text!r} is not {noun}") from None
        if not math.isfinite(value) or value < lo or (hi is not None and value > hi):
            span = f"{lo} to {hi}" if hi is not None else f"at least {lo}"
            raise argparse.ArgumentTypeError(f"{text} is out of range ({span})")
        return value

    parse.__name__ = kind.__name__  # argparse names the type in its messages
    return parse


def _writable(text: str) -> str:
    """An argparse type: an output file whose folder exists (checked before the work)."""
    path = Path(text).expanduser()
    if not path.parent.is_dir():
        raise argparse.ArgumentTypeError(f"{text}: the folder {path.parent} does not exist")
    return str(path)


def _page_options(p: argparse.ArgumentParser, what: str) -> None:
    """A listing's --limit, --before and --json."""
    p.add_argument("--limit", type=int, default=50, help="at most this many (1-1000)")
    p.add_argument(
        "--before",
        metavar=what.upper(),
        help=f"the page after this {what} (the last shown: its id, or its cursor from --json)",
    )
    p.add_argument("--json", action="store_true")


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="meshrag", description=__doc__)
    sub = ap.add_subparsers(dest="command", required=True)

    p = sub.add_parser("generate", help="run a job in-process and write the mesh")
    _prompt_options(p)
    p.add_argument("--out", help="write the version here (.glb, .obj or .ply)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    _job_options(p)
    p.set_defaults(func=cmd_generate)

    p = sub.add_parser("demo", help="make a procedural sample and generate it")
    p.add_argument("--sample", default="chair", choices=["chair", "table", "mug"])
    p.add_argument("--out", help="default: ./meshrag-demo.glb")
    p.add_argument("--quiet", action="store_true")
    _job_options(p)
    p.set_defaults(
        func=cmd_demo, prompt=None, image=None, text=None, lifter=None, lifter_config=None
    )

    p = sub.add_parser("submit", help="enqueue a job on the broker; prints the job id at once")
    _prompt_options(p)
    _job_options(p)
    p.set_defaults(func=cmd_submit)

    p = sub.add_parser("edit", help="edit an asset in-process: a new version of only what changed")
    p.add_argument("asset", help="the asset id")
    p.add_argument("--base", help="the version to edit (a number; default: the head)")
    p.add_argument(
        "--image",
        action="append",
        metavar="PATH[:VIEW]",
        help="a view of the edited object (repeatable)",
    )
    p.add_argument(
        "--points", dest="points_file", help="a point cloud (or mesh) of the edited object"
    )
    p.add_argument(
        "--remove-part", action="append", metavar="ID", help="a part id or index (repeatable)"
    )
    p.add_argument(
        "--regenerate-part", action="append", metavar="ID", help="make this part again (repeatable)"
    )
    p.add_argument("--part-generator", help="generator for regenerated and added parts")
    p.add_argument("--part-seed", type=int, help="seed for regenerated and added parts")
    p.add_argument("--add-points", help="a region to add, as a point cloud in the asset's frame")
    p.add_argument(
        "--branch", action="store_true", help="if the base is no longer the head, branch beside it"
    )
    p.add_argument(
        "--explained",
        type=float,
        default=0.02,
        help="guidance points nearer the aligned base than this share of the guidance's box "
        "diagonal are explained by it (not generated)",
    )
    p.add_argument("--segmenter", default=DEFAULT_SEGMENTER)
    p.add_argument("--generator", default=DEFAULT_GENERATOR)
    p.add_argument("--lifter")
    p.add_argument("--batch-size", type=int, default=8)
    _prune_option(p)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--idempotency-key")
    p.add_argument("--message", help="version message")
    p.add_argument("--out", help="write the new version here (.glb, .obj or .ply)")
    p.add_argument("--quiet", action="store_true")
    p.add_argument(
        "--json", action="store_true", help="one JSON line naming the new version and its parent"
    )
    p.set_defaults(func=cmd_edit)

    p = sub.add_parser("cancel", help="stop a job (queued: at once; running: at its next stage)")
    p.add_argument("job")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_cancel)

    p = sub.add_parser("reap", help="requeue or fail running jobs that stopped moving")
    p.add_argument("--stale-after", type=float, help="seconds (default MESHRAG_STALE_AFTER_S)")
    p.add_argument("--no-requeue", action="store_true", help="fail them instead of requeueing")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_reap)

    p = sub.add_parser("gc", help="delete blobs no version or unfinished job refers to")
    p.add_argument(
        "--older-than",
        type=_bounded(float, 1.0),
        default=24.0,
        metavar="HOURS",
        help="only blobs last written this long ago (default 24; at least 1: work in flight "
        "writes its blobs before the rows that name them)",
    )
    p.add_argument("--dry-run", action="store_true", help="count, delete nothing")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_gc)

    p = sub.add_parser("health", help="can this deployment take jobs? (exit 0 yes, 1 no)")
    p.add_argument("--timeout", type=float, default=3.0, help="seconds to wait for workers")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_health)

    p = sub.add_parser("metrics", help="Prometheus metrics: print once, or --serve PORT")
    p.add_argument("--serve", type=int, metavar="PORT")
    p.set_defaults(func=cmd_metrics)

    p = sub.add_parser("status", help="a job's state, stage and progress")
    p.add_argument("job")
    p.add_argument("--wait", action="store_true", help="until the job finishes")
    p.add_argument(
        "--follow",
        action="store_true",
        help="a line per change of state, stage or progress until the job finishes "
        "(--json: one JobEvent per line, then the final JobStatus)",
    )
    p.add_argument("--timeout", type=float, default=600.0)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_status)

    p = sub.add_parser("history", help="an asset's versions")
    p.add_argument("asset")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_history)

    p = sub.add_parser("jobs", help="jobs newest first (of an asset, in some states)")
    p.add_argument("--asset", help="only this asset's jobs")
    p.add_argument(
        "--state",
        action="append",
        choices=[s.value for s in JobState],
        help="only jobs in this state (repeat for several)",
    )
    _page_options(p, "job")
    p.set_defaults(func=cmd_jobs)

    p = sub.add_parser("assets", help="assets newest first, with their head version")
    p.add_argument("--name", help="only the assets of this name")
    heads = p.add_mutually_exclusive_group()
    heads.add_argument(
        "--has-head",
        dest="has_head",
        action="store_const",
        const=True,
        help="only assets with a version",
    )
    heads.add_argument(
        "--no-head",
        dest="has_head",
        action="store_const",
        const=False,
        help="only assets without one (a first job running, or failed)",
    )
    _page_options(p, "asset")
    p.set_defaults(func=cmd_assets)

    p = sub.add_parser("rename", help="give an asset a new name (its versions are unchanged)")
    p.add_argument("asset")
    p.add_argument("name", nargs="?", help="the new name")
    p.add_argument("--no-name", action="store_true", help="clear the name instead")
    p.add_argument("--json", action="store_true", help="print one JSON line")
    p.set_defaults(func=cmd_rename)

    p = sub.add_parser("import", help="make a mesh file version 1 of a new asset")
    p.add_argument("mesh", help="GLB/glTF (one part per mesh node), OBJ, PLY, STL or OFF")
    p.add_argument("--name", help="name of the new asset (default: the file's stem)")
    p.add_argument("--json", action="store_true", help="print one JSON line")
    p.set_defaults(func=cmd_import)

    p = sub.add_parser("diff", help="parts of version B against version A, by part id")
    p.add_argument("asset")
    p.add_argument("a", type=int)
    p.add_argument("b", type=int)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_diff)

    p = sub.add_parser("revert", help="a new head version equal to version N")
    p.add_argument("asset")
    p.add_argument("version", type=int)
    p.add_argument("--message", help='version message (default: "revert to N")')
    p.add_argument("--json", action="store_true", help="print one JSON line")
    p.set_defaults(func=cmd_revert)

    p = sub.add_parser(
        "delete",
        help="delete an asset, its versions and its jobs (refused while a job of it runs, "
        "unless --cancel)",
    )
    p.add_argument("asset")
    p.add_argument(
        "--cancel",
        action="store_true",
        help="cancel the asset's queued and running jobs first, wait for them to stop",
    )
    p.add_argument(
        "--timeout",
        type=float,
        help=f"with --cancel: seconds to wait for the jobs to stop (default {DELETE_WAIT_S:g})",
    )
    p.add_argument("--json", action="store_true", help="print one JSON line")
    p.set_defaults(func=cmd_delete)

    p = sub.add_parser("export", help="write a version as GLB, OBJ or PLY")
    p.add_argument("asset")
    p.add_argument("--version", type=int, help="default: the head")
    p.add_argument("--out", required=True)
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("worker", help="run a Celery worker for some queues")
    p.add_argument("--queues", default="front,gpu,finalize")
    p.add_argument("--concurrency", type=int, default=1)
    p.add_argument("--pool", default="prefork", choices=["prefork", "solo", "threads"])
    p.add_argument("--loglevel", default="info")
    p.add_argument("--hostname", help="the node name (default: QUEUES-PID@host, unique per worker)")
    p.add_argument("--events", action="store_true", help="send task events (for Flower)")
    p.add_argument(
        "--gpus",
        help="one child worker per device (0,1 or auto), pinned by CUDA_VISIBLE_DEVICES",
    )
    p.set_defaults(func=cmd_worker)

    p = sub.add_parser("eval", help="score the method (and the generator alone) on meshes")
    p.add_argument("folder", help="a folder of meshes (obj, ply, stl, off, glb)")
    p.add_argument("--json", type=_writable, help="write every number, per object, here")
    p.add_argument(
        "--markdown", type=_writable, help="write the tables here (they are printed too)"
    )
    p.add_argument("--plot", type=_writable, help="write the batch-size sweep as a PNG here")
    p.add_argument("--labels", help="part-label PLYs (default: FOLDER/../part-labels)")
    p.add_argument("--points", type=_bounded(int, 64, 1_000_000), default=8192)
    p.add_argument(
        "--samples",
        type=_bounded(int, 100, 10_000_000),
        default=30_000,
        help="surface samples per metric",
    )
    p.add_argument("--seed", type=_bounded(int, 0, 2**31 - 1), default=0)
    p.add_argument("--segmenter", default=DEFAULT_SEGMENTER)
    p.add_argument("--generator", default=DEFAULT_GENERATOR)
    p.add_argument("--batch-size", type=_bounded(int, 1, 64), default=8)
    _prune_option(p)
    p.add_argument("--segmenter-config", help="JSON, e.g. '{\"max_parts\": 32}'")
    p.add_argument("--generator-config", help="JSON, e.g. '{\"face_budget\": 400}'")
    p.add_argument("--sweep", default="1,2,4,8,16", help="batch sizes to time ('' to skip)")
    p.add_argument(
        "--sweep-objects",
        type=int,
        default=8,
        help="time the sweep on the parts of the first N objects (0: all; 5 sizes × 3 rounds)",
    )
    p.add_argument(
        "--limit", type=_bounded(int, 0), default=0, help="only the first N meshes (0: all)"
    )
    p.add_argument(
        "--no-lift", action="store_true", help="skip scoring the image lift (three views, one)"
    )
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser(
        "eval-edit", help="score editing a partial version against generating from scratch"
    )
    p.add_argument("folder", help="a folder of meshes (obj, ply, stl, off, glb)")
    p.add_argument("--json", type=_writable, help="write every number, per object, here")
    p.add_argument("--markdown", type=_writable, help="write the table here (it is printed too)")
    p.add_argument(
        "--limit", type=_bounded(int, 0), default=0, help="only the first N meshes (0: all)"
    )
    p.add_argument("--seed", type=_bounded(int, 0, 2**31 - 1), default=0)
    p.add_argument(
        "--size",
        type=_bounded(int, 16, MAX_RENDER_PX),
        default=256,
        help="view width and height in pixels",
    )
    p.add_argument(
        "--samples",
        type=_bounded(int, 100, 10_000_000),
        default=30_000,
        help="surface samples per metric",
    )
    p.add_argument("--home", help="keep the assets in this MESHRAG_HOME (default: a temporary one)")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_eval_edit)

    p = sub.add_parser("render", help="render a mesh file to PNGs (one per view)")
    p.add_argument("mesh", help="a mesh file (obj, ply, stl, off, glb); it is normalized first")
    p.add_argument(
        "--view",
        action="append",
        help="front, back, left, right, top or bottom (repeatable; default: front, top, left)",
    )
    p.add_argument(
        "--azimuth",
        type=_bounded(float, -360.0, 360.0),
        help="a view at these angles (degrees), with --elevation: added to the --view ones; "
        "without --view it replaces the default views",
    )
    p.add_argument("--elevation", type=_bounded(float, -90.0, 90.0), help="degrees (see --azimuth)")
    p.add_argument("--mode", default="shaded", choices=["shaded", "silhouette", "depth"])
    p.add_argument(
        "--size",
        type=_bounded(int, 16, MAX_RENDER_PX),
        default=512,
        help="image width and height in pixels",
    )
    p.add_argument("--projection", default="orthographic", choices=["orthographic", "perspective"])
    p.add_argument(
        "--out", help="the PNG for one view, else a folder or a prefix (default: ./STEM-VIEW.png)"
    )
    p.set_defaults(func=cmd_render)

    p = sub.add_parser("schema", help="print the JSON Schema of the wire contract")
    p.set_defaults(func=cmd_schema)
    return ap


def _validation_message(exc: ValidationError) -> str:
    """A schema's errors as one line: ``batch_size: Input should be greater than or equal
    to 1 (got 0); …``, without pydantic's URLs."""
    parts = []
    for error in exc.errors()[:5]:
        where = ".".join(str(p) for p in error.get("loc", ())) or exc.title
        got = error.get("input")
        shown = f" (got {got!r})" if not isinstance(got, dict | list) else ""
        parts.append(f"{where}: {str(error.get('msg', '')).removeprefix('Value error, ')}{shown}")
    return "; ".join(parts)


def _refused(args: argparse.Namespace, exc: MeshragError) -> int:
    """Say why on stderr (and, with ``--json``, as ``{"error": …}`` on stdout); the exit
    code: 75 for Unavailable (the same command may work later), else 2."""
    label = "configuration" if isinstance(exc, ConfigError) else exc.code.value
    print(f"meshrag: {label}: {exc.message}", file=sys.stderr)
    if getattr(args, "json", False):  # a script reading stdout learns why, too
        error = exc.info().model_dump(mode="json")
        if isinstance(exc, Unavailable) and exc.job_id is not None:
            error["job"] = str(exc.job_id)  # the job kept for a retry with its key
        with contextlib.suppress(BrokenPipeError):
            print(json.dumps({"error": error}))
    return EXIT_TEMPFAIL if isinstance(exc, Unavailable) else 2


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        return int(args.func(args))
    except MeshragError as exc:
        return _refused(args, exc)
    except (sqlalchemy.exc.DatabaseError, sqlalchemy.exc.InterfaceError) as exc:
        from worker.client import database_refused, database_unavailable

        # down or unreachable (temporary, not the job's failure), or refusing the URL
        said = database_unavailable(exc) or database_refused(exc)
        if said is None:  # a schema problem: as itself
            raise
        return _refused(args, said)
    except BrokenPipeError:  # `meshrag history … | head` closed the pipe: stop quietly
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # the interpreter's final flush must not fail
        return 128 + signal.SIGPIPE
    except KeyboardInterrupt:  # waiting (status --wait …): a distributed job runs on
        print("meshrag: interrupted", file=sys.stderr)
        return 130
    except (TimeoutError, FileNotFoundError, IsADirectoryError) as exc:
        print(f"meshrag: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
