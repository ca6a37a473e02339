"""What a web backend calls: upload a prompt, submit, status, wait, result, history, export.

Light imports only (pydantic, SQLAlchemy, numpy, trimesh, Celery's client side): no torch,
no open3d, no scipy. In distributed mode (``MESHRAG_BROKER_URL`` set) ``submit`` sends the
plan task after the job row commits; in embedded mode a background thread runs the job.
"""

from __future__ import annotations

import errno
import functools
import hashlib
import json
import operator
import os
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar, cast

from sqlalchemy import text
from sqlalchemy.exc import IntegrityError, InterfaceError, OperationalError
from sqlalchemy.exc import TimeoutError as PoolTimeout

from schemas.blobs import BlobRef
from schemas.errors import (
    Conflict,
    ErrorCode,
    ErrorInfo,
    InvalidPrompt,
    InvalidRequest,
    MeshragError,
    NotFound,
    Orphaned,
    Unavailable,
)
from schemas.jobs import JobEvent, JobResult, JobState, JobStatus
from schemas.paging import parse_cursor
from schemas.prompts import (
    VIEW_LABELS,
    CameraSpec,
    ImagePrompt,
    ImageViewRef,
    PointCloudPrompt,
    TextPrompt,
)
from schemas.requests import EditRequest, GenerateRequest, PartOps
from schemas.results import AssetDeleted, AssetInfo, VersionDiff, VersionInfo, VersionManifest
from storage import repo
from storage.blobs import BlobStoreUnavailable
from storage.gc import Collected, collect
from storage.models import Asset, as_utc
from worker.config import DELETE_WAIT_S, ConfigError, Settings
from worker.pipeline.plugins import Registry
from worker.service import Runtime, fail, put_blob


def _request_hash(request: GenerateRequest | EditRequest) -> str:
    payload = request.model_dump(mode="json", exclude={"idempotency_key"})
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()


def _first_error(exc: ValueError) -> str:
    """A pydantic error's first message, without its URL boilerplate."""
    errors = getattr(exc, "errors", None)
    if callable(errors):
        first = errors()[0]
        return str(first.get("msg", exc)).removeprefix("Value error, ")
    return str(exc)


def parse_id(value: uuid.UUID | str, what: str) -> uuid.UUID:
    """``value`` as a UUID; InvalidRequest naming ``what`` (job, asset) when it is not one."""
    if isinstance(value, uuid.UUID):
        return value
    try:
        return uuid.UUID(str(value).strip())
    except ValueError:
        raise InvalidRequest(
            f"{what} id {str(value)[:80]!r} is not an id: expected a UUID such as "
            "3f2a9c1e-8b4d-4e1f-9a0b-2c3d4e5f6a7b"
        ) from None


#: what :meth:`Client._empty_view` says of an image not checked yet with a setting
UNCHECKED = ""


def parse_version(value: object, what: str = "version") -> int:
    """``value`` as a version number: an int (a numpy integer too), not a bool (``True``
    read as version 1), a float or a str; InvalidRequest naming ``what`` otherwise."""
    if not isinstance(value, bool):
        try:
            return operator.index(value)  # type: ignore[arg-type]
        except TypeError:
            pass
    raise InvalidRequest(
        f"{what} must be a version number (an integer), got the "
        f"{type(value).__name__} {str(value)[:80]!r}"
    )


def _version_or_head(value: object) -> int | None:
    return None if value is None else parse_version(value)


F = TypeVar("F", bound=Callable[..., Any])


def _broker_away_errors() -> tuple[type[BaseException], ...]:
    """What a broker that is down, unreachable or silent raises on publish."""
    import kombu.exceptions
    import redis.exceptions

    return (
        kombu.exceptions.OperationalError,
        redis.exceptions.ConnectionError,
        redis.exceptions.TimeoutError,
        OSError,  # refused, reset, timed out
    )


def database_away(exc: BaseException) -> bool:
    """Whether a SQLAlchemy error means the database did not answer (down, unreachable,
    busy), which passes, rather than a schema or permission problem, which does not.
    PostgreSQL's OperationalError is the former; SQLite's covers both, told by message.
    A pool with no connection free within its timeout (every one held by a statement the
    database does not answer: a lock, a migration) is away too."""
    if isinstance(exc, InterfaceError | PoolTimeout):
        return True
    if not isinstance(exc, OperationalError):
        return False
    import sqlite3

    if isinstance(exc.orig, sqlite3.Error):
        text = str(exc.orig).lower()
        return any(m in text for m in ("locked", "busy", "unable to open", "disk i/o"))
    return database_refused(exc) is None


#: what PostgreSQL says when it answered and refused us: the URL names a database or role
#: that does not exist, or credentials it does not accept (a deployment to fix, not a wait)
_REFUSALS = (
    "does not exist",
    "password authentication failed",
    "no pg_hba.conf entry",
    "authentication failed",
    "permission denied",
)


def database_refused(exc: BaseException) -> ConfigError | None:
    """The ConfigError a SQLAlchemy error means when the database server answered and
    refused the connection (:data:`_REFUSALS`): ``MESHRAG_DATABASE_URL`` must change;
    None for any other error."""
    from sqlalchemy.exc import DatabaseError

    if isinstance(exc, DatabaseError) and "file is not a database" in str(exc.orig):
        return ConfigError(
            "MESHRAG_DATABASE_URL names a file that is not a SQLite database (overwritten "
            "or corrupt); point it at another file, or restore this one"
        )
    if not isinstance(exc, OperationalError):
        return None
    text = str(exc.orig if exc.orig is not None else exc)
    if not any(r in text for r in _REFUSALS):
        return None
    first = next((line for line in text.splitlines() if "FATAL" in line), text.splitlines()[0])
    return ConfigError(f"MESHRAG_DATABASE_URL: the database refused us: {first.strip()}")


def database_unavailable(exc: BaseException) -> Unavailable | None:
    """The Unavailable a SQLAlchemy error means (:func:`database_away`), naming the
    driver's reason (first line only); None for any other error."""
    if not database_away(exc):
        return None
    orig = getattr(exc, "orig", None)
    reason = (str(orig) if orig is not None else str(exc)).strip()
    first = reason.splitlines()[0] if reason else type(exc).__name__
    return Unavailable(f"the database did not answer: {first}")


#: the shortest grace :meth:`Client.collect_garbage` takes (an hour, as ``meshrag gc``)
MIN_GC_GRACE_S = 3600.0


def _answers(method: F) -> F:
    """Decorate a Client method: when its database (:func:`database_away`) or blob store
    did not answer, it raises Unavailable (for a web backend: 503, try again) instead of
    the driver's own error. Other errors pass as they are."""

    @functools.wraps(method)
    def call(*args: Any, **kwargs: Any) -> Any:
        try:
            return method(*args, **kwargs)
        except (OperationalError, InterfaceError, PoolTimeout) as exc:
            away = database_unavailable(exc) or database_refused(exc)
            if away is None:
                raise
            raise away from exc
        except BlobStoreUnavailable as exc:
            raise Unavailable(str(exc)) from exc

    return cast(F, call)


class Client:
    def __init__(self, settings: Settings | None = None) -> None:
        self.rt = Runtime(settings or Settings.from_env())
        self._celery: Any = None
        self._celery_lock = threading.Lock()  # a web server's threads share one Client
        # (blob key, format) this client parsed and validated at upload: no need to re-read
        self._validated: set[tuple[str, str]] = set()
        #: (image blob key, alpha_threshold, background_tolerance) -> why visual_hull sees
        #: no object in it, or None: checked once per image and setting, not per submit
        self._empty_views: dict[tuple[str, int, float], str | None] = {}

    @property
    def settings(self) -> Settings:
        return self.rt.settings

    # -- prompts ---------------------------------------------------------------------------

    @_answers
    def upload_prompt(
        self, source: str | Path | bytes, *, filename: str | None = None, sample_points: int = 8192
    ) -> PointCloudPrompt:
        """Validate a point-cloud or mesh file and store it; returns the prompt to submit."""
        from worker.pipeline.io import detect_format

        data, name = self._source(source, filename, "a point-cloud or mesh file", None)
        fmt = detect_format(name)
        prompt = PointCloudPrompt(
            blob=BlobRef(key="0" * 64, size=len(data)),
            format=fmt,  # type: ignore[arg-type]
            filename=name,
            sample_points=sample_points,
        )
        self._validate_prompt_bytes(data, prompt)
        ref = put_blob(self.rt, data, "application/octet-stream")
        self._validated.add((ref.key, fmt))
        return prompt.model_copy(update={"blob": ref})

    @_answers
    def upload_image(
        self,
        source: str | Path | bytes,
        *,
        view: str | None = None,
        camera: CameraSpec | dict[str, Any] | None = None,
        filename: str | None = None,
    ) -> ImageViewRef:
        """Check an image (PNG, JPEG or WebP; decoded fully, within the limits) and store it.

        Returns one view for an :class:`ImagePrompt`: give a ``view`` label (front, back,
        left, right, top, bottom, unknown) or an explicit ``camera``; neither means unknown.
        """
        if view is not None and view not in VIEW_LABELS:
            raise InvalidPrompt(f"unknown view {view!r}; known views: {', '.join(VIEW_LABELS)}")
        data, name = self._source(source, filename, "an image", "image")
        rgba = self._check_image(data, name)
        ref = put_blob(self.rt, data, "application/octet-stream")
        self._validated.add((ref.key, "image"))
        self._empty_view(ref.key, rgba, None)  # with the default settings, while decoded
        try:
            spec = CameraSpec.model_validate(camera) if isinstance(camera, dict) else camera
            return ImageViewRef(blob=ref, view=view, camera=spec, filename=name)  # type: ignore[arg-type]
        except ValueError as exc:
            raise InvalidPrompt(f"{name}: {exc}") from exc

    def image_prompt(self, views: list[ImageViewRef], *, sample_points: int = 8192) -> ImagePrompt:
        """An image prompt from uploaded views (1 to 8), with a clear error otherwise."""
        try:
            return ImagePrompt(views=views, sample_points=sample_points)
        except ValueError as exc:
            raise InvalidPrompt(_first_error(exc)) from exc

    @staticmethod
    def text_prompt(text: str, *, sample_points: int = 8192) -> TextPrompt:
        """A text prompt (1 to 1,000 characters), with a clear error otherwise."""
        try:
            return TextPrompt(text=text, sample_points=sample_points)
        except ValueError as exc:
            raise InvalidPrompt(_first_error(exc)) from exc

    def _check_image(self, data: bytes, name: str) -> Any:
        """The image decoded, (h,w,4) uint8 RGBA; InvalidPrompt if it cannot be."""
        from worker.pipeline.lift.images import ImageLimits, read_image

        try:
            return read_image(data, ImageLimits.within(self.settings.max_prompt_bytes), name=name)
        except ValueError as exc:
            raise InvalidPrompt(str(exc)) from exc

    def _empty_view(self, key: str, rgba: Any, config: Any) -> str | None:
        """Why the image ``key`` shows visual_hull (``config``, None: the default) no
        object (:func:`~worker.pipeline.lift.visual_hull.empty_view_problem`), or None;
        remembered per image and setting. Without ``rgba`` (not decoded),
        :data:`UNCHECKED` when it has not been checked with this setting yet."""
        from worker.pipeline.lift import VisualHullConfig
        from worker.pipeline.lift.visual_hull import empty_view_problem

        config = config or VisualHullConfig()
        seen = (key, config.alpha_threshold, config.background_tolerance)
        if seen not in self._empty_views:
            if rgba is None:
                return UNCHECKED
            self._empty_views[seen] = empty_view_problem(rgba, config)
        return self._empty_views[seen]

    def _validate_edit(self, request: EditRequest) -> uuid.UUID:
        """An edit's plugins, guidance and base; returns the base version's id."""
        from worker.edits import check_edit
        from worker.pipeline.generate import GENERATORS
        from worker.pipeline.segment import SEGMENTERS

        SEGMENTERS.get(request.segmenter).parse_config(request.segmenter_config)
        GENERATORS.get(request.generator).parse_config(request.generator_config)
        guidance = request.guidance
        if isinstance(guidance, PartOps):
            if guidance.generator:
                GENERATORS.get(guidance.generator)
            if guidance.add is not None:
                self._validate_cloud_prompt(guidance.add, request.seed)
        elif isinstance(guidance, PointCloudPrompt):
            self._validate_cloud_prompt(guidance, request.seed)
        else:
            self._validate_lift(guidance, request.lifter, request.lifter_config)
        return check_edit(self.rt, request)

    def _validate_cloud_prompt(self, prompt: PointCloudPrompt, seed: int) -> None:
        if (prompt.blob.key, prompt.format) in self._validated:
            return
        try:
            data = self.rt.blobs.get(prompt.blob)
        except NotFound as exc:
            raise InvalidPrompt(
                f"prompt blob {prompt.blob.key} is not stored; upload it with upload_prompt first"
            ) from exc
        self._validate_prompt_bytes(data, prompt, seed)

    def _validate_lift(
        self, prompt: ImagePrompt | TextPrompt, lifter: str | None, lifter_config: dict[str, Any]
    ) -> None:
        """Image/text prompts: the lifter exists, takes this kind, its config parses; the
        images are stored and decode, and each shows an object the visual hull can carve;
        a text the template library cannot match is refused."""
        from worker.pipeline.lift import VisualHullConfig, lifter_for

        spec = lifter_for(prompt.kind, lifter)
        config = spec.parse_config(lifter_config)
        if isinstance(prompt, ImagePrompt):
            # silhouettes to carve: each view must show something (else an empty asset)
            hull = config if isinstance(config, VisualHullConfig) else None
            for n, view in enumerate(prompt.views):
                name, key = view.filename or f"view {n + 1}", view.blob.key
                problem = self._empty_view(key, None, hull) if hull is not None else None
                if (key, "image") not in self._validated or problem == UNCHECKED:
                    try:
                        data = self.rt.blobs.get(view.blob)
                    except NotFound as exc:
                        raise InvalidPrompt(
                            f"view {n + 1}: image blob {key} is not stored; "
                            "upload it with upload_image first"
                        ) from exc
                    rgba = self._check_image(data, name)
                    self._validated.add((key, "image"))
                    problem = self._empty_view(key, rgba, hull) if hull is not None else None
                if problem:
                    raise InvalidPrompt(
                        f"view {n + 1} ({name}) shows no object to carve: {problem}"
                    )
        elif spec.name == "text_library":
            from worker.pipeline.lift.text_library import rank

            if not any(m.score > 0 for m in rank(prompt.text)):
                raise InvalidPrompt(
                    f"no template of the text library matches {prompt.text[:60]!r}; "
                    "name an object (chair, table, mug, car, lamp, ...)"
                )

    def _source(
        self, source: str | Path | bytes, filename: str | None, what: str, unnamed: str | None
    ) -> tuple[bytes, str]:
        """(bytes, name) of an upload given as bytes or as a path. Bytes need ``filename``
        unless ``unnamed`` names them; a path is read by :meth:`_read_upload`."""
        if isinstance(source, bytes):
            name = filename or unnamed
            if name is None:
                raise InvalidPrompt(f"{what} given as bytes needs a filename (for its format)")
            return source, name
        return self._read_upload(Path(source), what), filename or Path(source).name

    def _read_upload(self, path: Path, what: str) -> bytes:
        """A prompt file's bytes, or InvalidPrompt naming why not (missing, folder, too big,
        unreadable: a name too long, a file's bytes passed as a str path)."""
        text = str(path)  # shown as given, unless it would not be one readable line
        shown = text if len(text) <= 200 and text.isprintable() else repr(text[:200])
        shown += " … (is it a path?)" if len(text) > 200 else ""
        try:
            if path.is_dir():
                raise InvalidPrompt(f"{shown} is a directory, not {what}")
            if not path.exists():
                raise InvalidPrompt(f"{shown} does not exist")
            size = path.stat().st_size
            if size > self.settings.max_prompt_bytes:
                raise InvalidPrompt(
                    f"{shown} is {size} bytes; the limit is {self.settings.max_prompt_bytes}"
                )
            return path.read_bytes()
        except OSError as exc:  # permission, a name too long, data given as a str
            raise InvalidPrompt(f"cannot read {shown}: {exc.strerror or exc}") from None

    def _validate_prompt_bytes(self, data: bytes, prompt: PointCloudPrompt, seed: int = 0) -> None:
        from worker.pipeline.io import CloudLimits, read_prompt

        limits = CloudLimits(
            max_points=self.settings.max_points, max_bytes=self.settings.max_prompt_bytes
        )
        read_prompt(
            data,
            prompt.format,
            sample_points=min(prompt.sample_points, 2048),
            seed=seed,
            limits=limits,
            check_points=prompt.sample_points,
        )

    # -- jobs ------------------------------------------------------------------------------

    @_answers
    def validate(self, request: GenerateRequest | EditRequest) -> None:
        """Everything that can be checked before a job exists; raises with the problem."""
        if isinstance(request, EditRequest):
            self._validate_edit(request)
            return
        from worker.pipeline.generate import GENERATORS
        from worker.pipeline.segment import SEGMENTERS

        registries: list[tuple[Registry[Any], str, dict[str, Any]]] = [
            (SEGMENTERS, request.segmenter, request.segmenter_config),
            (GENERATORS, request.generator, request.generator_config),
        ]
        for registry, name, config in registries:
            registry.get(name).parse_config(config)
        prompt = request.prompt
        if not isinstance(prompt, PointCloudPrompt):
            self._validate_lift(prompt, request.lifter, request.lifter_config)
        else:
            self._validate_cloud_prompt(prompt, request.seed)
        if request.asset_id is not None:
            with self.rt.db.session() as s:
                repo.get_asset(s, request.asset_id)

    @_answers
    def submit(self, request: GenerateRequest | EditRequest, *, validate: bool = True) -> uuid.UUID:
        """Create the job (and its asset) in one transaction, then dispatch it.

        An :class:`EditRequest` is checked (the asset, its base version, the guidance, the
        parts it names) and its base resolved to a version now: "head" means the head at
        submit. The same idempotency key returns the same job without dispatching it again,
        unless that job could not be enqueued (then it is dispatched now).

        Raises InvalidRequest, InvalidPrompt, UnknownPlugin or NotFound for a request that
        cannot run (nothing is created), and :class:`~schemas.errors.Unavailable` when the
        broker cannot be reached (the job is kept, failed with code ``unavailable``, until
        the same request and key are submitted again).
        """
        if self.settings.embedded:
            _check_embedded_install()
        else:
            self._app()  # a broker configuration that cannot work: refused before a job
        known = self._job_for_key(request)
        if known is not None:
            # a retry: the job exists, and checking the request again would judge it
            # against what the job itself changed (an edit's "head" is now its own version)
            job_id, created = known, False
        else:
            job_id, created = self._checked_insert(request, validate)
        if not created and self.settings.embedded:  # a retry of a job whose process ended
            from worker.service import adopt_orphan

            created = adopt_orphan(self.rt, job_id)  # this process runs it now
        elif not created:  # a retry of a submit that could not enqueue its job sends it now
            try:
                with self.rt.db.session() as s:
                    created = repo.revive_undispatched(s, job_id)
            except NotFound:
                raise NotFound(
                    f"job {job_id}, under idempotency key {request.idempotency_key!r}, was "
                    "deleted with its asset before this retry could send it"
                ) from None
        if created:
            try:
                self._dispatch(job_id, request.priority)
            except Exception as exc:
                # the row committed but no worker will hear of it: say so, do not leave it
                # queued forever. A broker that did not answer is temporary: the same
                # request and key submitted again revive the job. Anything else (a bad
                # broker URL, a bug) is not, and is raised as itself.
                message = f"could not enqueue job {job_id}: {type(exc).__name__}: {exc}"
                away = isinstance(exc, _broker_away_errors())
                code = ErrorCode.unavailable if away else ErrorCode.internal
                fail(self.rt, job_id, ErrorInfo(code=code, message=message))
                if not away:
                    raise
                if request.idempotency_key is not None:
                    message += "; submit it again with the same idempotency key to retry"
                raise Unavailable(message, job_id=job_id) from exc
        return job_id

    def _job_for_key(self, request: GenerateRequest | EditRequest) -> uuid.UUID | None:
        """The job the request's idempotency key already names (a different request under
        that key is refused), None for a new key or none."""
        if request.idempotency_key is None:
            return None
        with self.rt.db.session() as s:
            job = repo.job_for_key(s, request.idempotency_key, _request_hash(request))
            return None if job is None else job.id

    def _checked_insert(
        self, request: GenerateRequest | EditRequest, validate: bool
    ) -> tuple[uuid.UUID, bool]:
        """Check the request (an edit's base resolved), then insert its job; (id, created)."""
        base_id: uuid.UUID | None = None
        if isinstance(request, EditRequest):
            from worker.edits import check_edit

            # the checks resolve the base once; without them, resolve it all the same
            base_id = self._validate_edit(request) if validate else check_edit(self.rt, request)
        elif validate:
            self.validate(request)
        try:
            return self._insert_job(request, base_id)
        except IntegrityError:
            self._asset_still_there(request.asset_id)
            if request.idempotency_key is None:
                raise
            # a concurrent submit with the same key won the insert: that job is this one
            return self._insert_job(request, base_id)

    def _asset_still_there(self, asset_id: uuid.UUID | None) -> None:
        """After an insert broke a constraint: NotFound when the request's asset was
        deleted since it was checked (the job's reference to it failed)."""
        if asset_id is None:
            return
        try:
            with self.rt.db.session() as s:
                repo.get_asset(s, asset_id)
        except NotFound as exc:
            raise NotFound(f"{exc} (it was deleted meanwhile)") from None

    def _insert_job(
        self, request: GenerateRequest | EditRequest, base_id: uuid.UUID | None = None
    ) -> tuple[uuid.UUID, bool]:
        """Insert the job row (an edit's with its resolved ``base_id``); (id, created)."""
        if isinstance(request, EditRequest):
            assert base_id is not None, "an edit's base is resolved before its job is inserted"
            with self.rt.db.session() as s:
                job, created = repo.create_job(
                    s,
                    request=request.model_dump(mode="json"),
                    request_hash=_request_hash(request),
                    asset_id=request.asset_id,
                    idempotency_key=request.idempotency_key,
                    priority=request.priority,
                    kind="edit",
                    base_version_id=base_id,
                    runner=self._runner(),
                )
                return job.id, created
        with self.rt.db.session() as s:
            # submit looked the key up first (_job_for_key): a job under it now is a
            # concurrent submit's, which create_job returns
            asset_id = request.asset_id
            new_asset = None
            if asset_id is None:
                new_asset = repo.create_asset(s, request.asset_name)
                asset_id = new_asset.id
            job, created = repo.create_job(
                s,
                request=request.model_dump(mode="json"),
                request_hash=_request_hash(request),
                asset_id=asset_id,
                idempotency_key=request.idempotency_key,
                priority=request.priority,
                runner=self._runner(),
            )
            if not created and new_asset is not None:
                # a concurrent submit with this key committed its job (and its asset) after
                # submit's lookup: the asset made here would be left with no job
                s.delete(new_asset)
            return job.id, created

    def _runner(self) -> str | None:
        """This process, when it runs the jobs it submits (embedded mode)."""
        from worker.processes import this_runner

        return this_runner() if self.settings.embedded else None

    def _app(self) -> Any:
        """This client's Celery app, made once. A broker URL whose scheme is no transport
        (``redsi://``) or an unusable MESHRAG_VISIBILITY_TIMEOUT_S is a ConfigError here,
        before a job exists."""
        with self._celery_lock:
            return self._make_app()

    def _make_app(self) -> Any:
        if self._celery is None:
            from kombu.transport import resolve_transport

            from worker.app import make_app

            scheme = (self.settings.broker_url or "").partition("://")[0]
            try:
                resolve_transport(scheme)
            except (KeyError, ImportError) as exc:
                raise ConfigError(
                    f"MESHRAG_BROKER_URL: {scheme!r} is not a broker transport "
                    f"({exc.args[0] if exc.args else exc})"
                ) from None
            self._celery = make_app(self.settings)
        return self._celery

    def _dispatch(self, job_id: uuid.UUID, priority: int, task: str = "plan") -> None:
        """Send the job's first task (or, for a reaped job whose parts are all generated,
        its ``finalize``)."""
        if self.settings.embedded:
            from worker.embedded import EmbeddedExecutor

            EmbeddedExecutor(self.rt).submit(job_id)
            return
        from worker.app import TASK_FINALIZE, TASK_PLAN, task_id

        # Celery's Redis priority: lower number first, as in the request.
        # ignore_result: status lives in the database; a result subscription would only add
        # a round trip (and a long retry loop when Redis is down)
        name, queue = (TASK_FINALIZE, "finalize") if task == "finalize" else (TASK_PLAN, "front")
        self._app().send_task(
            name,
            args=[str(job_id)],
            queue=queue,
            priority=priority,
            ignore_result=True,
            task_id=task_id(job_id, "finalize" if task == "finalize" else "plan"),
        )

    @_answers
    def cancel(self, job_id: uuid.UUID | str) -> JobStatus:
        """Ask a job to stop. A queued job ends CANCELED at once; a running one at its
        worker's next stage or batch; a finished one is left as it is. No version is made."""
        from worker.service import cancel

        cancel(self.rt, parse_id(job_id, "job"))
        return self.status(job_id)

    @_answers
    def reap(
        self, stale_after_s: float | None = None, requeue: bool = True
    ) -> list[tuple[uuid.UUID, str]]:
        """Requeue (while attempts are left, distributed mode) or fail the running jobs
        that have not moved for ``stale_after_s`` (default MESHRAG_STALE_AFTER_S); a job
        whose queue has messages waiting (a backlog) is left alone, and a requeue the
        broker refuses is reported per job (``worker.service.reap``)."""
        from worker.service import reap

        def again(job_id: uuid.UUID) -> None:
            from worker.service import resume_with

            with self.rt.db.session() as s:
                priority = repo.get_job(s, job_id).priority
            if resume_with(self.rt, job_id) == "finalize":
                self._dispatch(job_id, priority, task="finalize")
                with self.rt.db.session() as s:  # plan counts its own attempts
                    repo.touch_job(s, job_id, count_attempt=True)
            else:
                self._dispatch(job_id, priority)

        distributed = not self.settings.embedded
        return reap(
            self.rt,
            stale_after_s,
            again if requeue and distributed else None,
            self.waiting if distributed else None,  # a backlog is not lost work, either way
        )

    @_answers
    def collect_garbage(self, older_than_s: float = 86400.0, *, dry_run: bool = False) -> Collected:
        """Delete the blobs no version and no job that may still run refers to, last
        written more than ``older_than_s`` ago (``storage.gc``); returns what was found
        (:class:`storage.gc.Collected`). Reads every version's manifest."""
        if not older_than_s >= MIN_GC_GRACE_S:
            raise InvalidRequest(
                f"older_than_s must be at least {MIN_GC_GRACE_S:.0f} (work in flight writes "
                f"its blobs before the rows that name them), got {older_than_s}"
            )
        return collect(self.rt.db.session, self.rt.blobs, older_than_s, dry_run=dry_run)

    def waiting(self, queue: str) -> int:
        """How many messages wait in ``queue`` on the broker (``worker.ops.queue_depths``)."""
        from worker.ops import queue_depths

        assert self.settings.broker_url is not None, "embedded mode has no broker"
        return queue_depths(self.settings.broker_url, (queue,))[queue]

    def status(self, job_id: uuid.UUID | str) -> JobStatus:
        return self._status(parse_id(job_id, "job"))  # _status answers Unavailable

    @_answers
    def _status(self, jid: uuid.UUID, within_s: float | None = None) -> JobStatus:
        """The job's status; with ``within_s``, on PostgreSQL, a read that waits longer
        (a lock: a migration, an ALTER) is canceled, as Unavailable."""
        with self.rt.db.session() as s:
            if within_s is not None and s.get_bind().dialect.name == "postgresql":
                ms = str(max(1, min(MAX_STATEMENT_TIMEOUT_MS, round(1000 * within_s))))
                s.execute(text("SELECT set_config('statement_timeout', :ms, true)"), {"ms": ms})
            return _job_status(repo.get_job(s, jid))

    @_answers
    def jobs(
        self,
        *,
        asset_id: uuid.UUID | str | None = None,
        states: list[JobState | str] | None = None,
        limit: int = 50,
        before: uuid.UUID | str | None = None,
    ) -> list[JobStatus]:
        """Jobs newest first, up to ``limit`` (1–1000): of one asset (an asset page's edits
        in flight, and the failed ones with their messages), in some ``states`` (an empty
        list: none). The next page: ``before`` = the last job's ``cursor`` (or its id,
        while the job exists). A job submitted again after the broker was away at its
        first submit counts as new (it moves to the top)."""
        wanted = _states(states)
        aid = parse_id(asset_id, "asset") if asset_id is not None else None
        after = _page_start(before, "job")
        if wanted == []:  # no state chosen (a form with no box ticked): no job
            return []
        with self.rt.db.session() as s:
            rows = repo.list_jobs(
                s, asset_id=aid, states=wanted, limit=_page_size(limit), before=after
            )
            return [_job_status(job) for job in rows]

    @_answers
    def assets(
        self,
        *,
        name: str | None = None,
        has_head: bool | None = None,
        limit: int = 50,
        before: uuid.UUID | str | None = None,
    ) -> list[AssetInfo]:
        """Assets newest first, up to ``limit`` (1–1000), each with its head version's
        number; with ``name``, those of that name (names need not be unique); with
        ``has_head``, only those with a version (True: a gallery) or only those without
        (False: a first job still running, or failed, which left the asset empty). The
        next page: ``before`` = the last asset's ``cursor`` (or its id, while it exists)."""
        from worker.history import checked_name

        if name is not None:
            name = checked_name(name)
        after = _page_start(before, "asset")
        with self.rt.db.session() as s:
            rows = repo.list_assets(
                s, name=name, has_head=has_head, limit=_page_size(limit), before=after
            )
            return [_asset_info(a, head) for a, head in rows]

    def wait(self, job_id: uuid.UUID | str, timeout: float = 600.0, poll: float = 0.5) -> JobStatus:
        """The job's status once it finishes; TimeoutError after ``timeout``.

        Woken by the job's events (:mod:`worker.events`), and reading the database at least
        every ``poll`` seconds. In embedded mode, a job whose process on this host has
        ended raises :class:`~schemas.errors.Orphaned` at once (nothing will run it; the
        job is left for a retry with its idempotency key to run, or ``reap`` to end). A
        database that stops answering meanwhile (a restart, a failover) is asked again
        every ``poll`` seconds (at least 0.5) until ``timeout``: the job runs on, and its
        status is read when the database is back. Unavailable if it is still away at the
        deadline.
        """
        *_, last = self._watch(job_id, timeout, poll)  # the last one is finished
        return last

    def events(
        self, job_id: uuid.UUID | str, timeout: float = 600.0, poll: float = 0.5
    ) -> Iterator[JobEvent]:
        """The job's events: first where it stands, then one per change of state, stage or
        progress as its workers commit them, the last one finished (with the error of a
        failed job, the version of a succeeded one). For a UI: a progress bar per stage,
        or server-sent events from a web backend.

        Each change wakes the watcher (with a Redis broker, through its pub/sub channel
        ``meshrag:jobs:<db>``; embedded, in this process); the database is read at
        least every ``poll`` seconds as well, so a lost wake-up only delays an event.
        TimeoutError and Unavailable as :meth:`wait`; a malformed id or a bad ``poll``
        raise at the call, not at the first event. The watchers of a process share one
        Redis subscription (:class:`worker.events.Listener`)."""
        return (JobEvent.of(st) for st in self._watch(job_id, timeout, poll))

    def _watch(self, job_id: uuid.UUID | str, timeout: float, poll: float) -> Iterator[JobStatus]:
        """:func:`worker.events.watch` on this job (the arguments checked here, at once)."""
        from worker.events import waker, watch

        jid = parse_id(job_id, "job")
        if not (poll > 0 and timeout >= 0):  # also refuses NaN
            raise InvalidRequest(f"poll must be > 0 and timeout >= 0, got {poll} and {timeout}")

        def statuses() -> Iterator[JobStatus]:
            since = time.monotonic()
            deadline = since + timeout

            def read() -> JobStatus:  # each read bounded by what is left (at least 1 s)
                st = self._status(jid, within_s=max(1.0, deadline - time.monotonic()))
                if not st.state.finished and self.settings.embedded:
                    self._check_not_orphaned(jid)
                return st

            try:  # a finished job needs no watching (and no Redis)
                first = read()
            except Unavailable:
                first = None  # watch asks again until the deadline
            if first is not None and first.state.finished:
                yield first
                return
            with waker(jid, self.settings.broker_url) as wake:
                yield from watch(jid, read, wake, timeout=timeout, poll=poll, since=since)

        return statuses()

    @_answers
    def _check_not_orphaned(self, jid: uuid.UUID) -> None:
        """:class:`~schemas.errors.Orphaned` if the job's embedded process, on this host,
        has ended before it (:func:`worker.service.orphan_runner`): nothing will run it."""
        from worker.service import orphan_runner

        runner = orphan_runner(self.rt, jid)
        if runner is None:
            return
        with self.rt.db.session() as s:
            key = repo.get_job(s, jid).idempotency_key
        retry = (
            f"submit the same request with its idempotency key ({key!r}) to run it in this "
            "process, or reap to end it"
            if key is not None
            else "it has no idempotency key, so a new submit makes a new job; reap ends this one"
        )
        raise Orphaned(
            f"job {jid} will not finish: its process ({runner}) ended before it did (an "
            f"embedded job runs in the process that submitted it); {retry}",
            job_id=jid,
        )

    @_answers
    def result(self, job_id: uuid.UUID | str) -> JobResult:
        st = self.status(job_id)
        if st.state is not JobState.succeeded or st.result is None:
            why = f": {st.error.message}" if st.error else ""
            raise InvalidRequest(f"job {job_id} has no result; it is {st.state}{why}")
        return st.result

    # -- assets ----------------------------------------------------------------------------

    @_answers
    def asset(self, asset_id: uuid.UUID | str) -> AssetInfo:
        aid = parse_id(asset_id, "asset")
        with self.rt.db.session() as s:
            return _asset_info(*repo.asset_with_head(s, aid))

    @_answers
    def delete_asset(
        self,
        asset_id: uuid.UUID | str,
        *,
        cancel: bool = False,
        timeout: float = DELETE_WAIT_S,
    ) -> AssetDeleted:
        """Delete an asset for good: the asset, its versions, its jobs and their parts,
        in one transaction. Refused (:class:`~schemas.errors.Conflict`, nothing deleted)
        while one of its jobs is queued or running: cancel it, or let it finish, first.
        Its blobs stay until :meth:`collect_garbage` (``meshrag gc``) finds nothing else
        refers to them (another asset holding the same bytes keeps them).

        With ``cancel``, the asset's queued and running jobs are asked to stop first (a
        queued one ends at once, a running one at its worker's next stage or batch, an
        embedded one whose process on this host has ended at once) and waited for, up to
        ``timeout`` seconds in all, then the asset is deleted; a job submitted meanwhile
        is asked to stop too. A job still running at the deadline (its worker is gone:
        ``meshrag reap`` ends it once it has not moved for its stale time) is a Conflict
        naming it: nothing is deleted, and the jobs asked to stop stay so (they end
        canceled). The result's ``canceled`` lists the asset's jobs that ended canceled
        while this call waited (a job that finished otherwise meanwhile is not in it)."""
        aid = parse_id(asset_id, "asset")
        if not cancel:
            with self.rt.db.session() as s:
                return repo.delete_asset(s, aid)
        if not 0 <= timeout < float("inf"):
            raise InvalidRequest(f"timeout must be a number of seconds >= 0, got {timeout}")
        from worker.service import orphaned

        start = time.monotonic()
        deadline = start + timeout
        canceled: list[uuid.UUID] = []
        rounds = 0
        while True:
            try:
                with self.rt.db.session() as s:
                    gone = repo.delete_asset(s, aid)
                return gone.model_copy(update={"canceled": canceled})
            except Conflict:
                # past the deadline, jobs submitted faster than they are stopped: give up
                if rounds > 0 and time.monotonic() > deadline:
                    raise _not_stopped(aid, None, time.monotonic() - start, canceled) from None
            rounds += 1
            with self.rt.db.session() as s:
                pending = repo.unfinished_jobs(s, aid)
                lost = orphaned(s) if pending else {}
            if not pending:  # they finished between the two reads: delete again, soon
                time.sleep(0.05)
            for job in pending:
                with self.rt.db.session() as s:
                    try:
                        repo.request_cancel(s, job)
                    except NotFound:  # it finished and went meanwhile
                        continue
                    if job in lost:  # its process has ended: nothing else would stop it
                        repo.cancel_job(s, job)
            for job in pending:
                try:
                    st = self.wait(job, timeout=max(0.0, deadline - time.monotonic()))
                except NotFound:
                    continue
                except Orphaned:  # its process ended while this call waited: stop it here
                    with self.rt.db.session() as s:
                        if repo.cancel_job(s, job) and job not in canceled:
                            canceled.append(job)
                    continue
                except TimeoutError:
                    raise _not_stopped(aid, job, time.monotonic() - start, canceled) from None
                if st.state is JobState.canceled and job not in canceled:
                    canceled.append(job)

    @_answers
    def rename_asset(self, asset_id: uuid.UUID | str, name: str | None) -> AssetInfo:
        """Give the asset a new name (None: no name; names need not be unique), checked as
        a request's ``asset_name`` is. Its versions, jobs and blobs are unchanged."""
        from worker.history import checked_name

        aid = parse_id(asset_id, "asset")
        if name is not None:
            name = checked_name(name)
        with self.rt.db.session() as s:
            return _asset_info(*repo.rename_asset(s, aid, name))

    @_answers
    def history(self, asset_id: uuid.UUID | str) -> list[VersionInfo]:
        """Every version by number: parent, job, time, message, parts, faces, blobs."""
        from worker import history

        return history.history(self.rt, parse_id(asset_id, "asset"))

    @_answers
    def import_mesh(
        self, source: str | Path | bytes, *, filename: str | None = None, name: str | None = None
    ) -> VersionInfo:
        """Make a mesh file (GLB/glTF, OBJ, PLY, STL, OFF) version 1 of a new asset.

        Parts: a GLB's mesh nodes, else the mesh's connected components
        (``worker.pipeline.importer``). ``name`` defaults to the file's stem.
        """
        from worker import history

        data, fname = self._source(source, filename, "a mesh file", None)
        return history.import_mesh(self.rt, data, fname, name)

    @_answers
    def diff(self, asset_id: uuid.UUID | str, a: int, b: int) -> VersionDiff:
        """Parts of version ``b`` against version ``a``: added, removed, kept, moved."""
        from worker import history

        aid = parse_id(asset_id, "asset")
        return history.diff(self.rt, aid, parse_version(a, "a"), parse_version(b, "b"))

    @_answers
    def revert(
        self, asset_id: uuid.UUID | str, version: int, message: str | None = None
    ) -> VersionInfo:
        """A new head version equal to ``version`` (same GLB and parts), parent the old head."""
        from worker import history

        aid = parse_id(asset_id, "asset")
        return history.revert(self.rt, aid, parse_version(version), message)

    @_answers
    def manifest(self, asset_id: uuid.UUID | str, version: int | None = None) -> VersionManifest:
        aid, number = parse_id(asset_id, "asset"), _version_or_head(version)
        with self.rt.db.session() as s:
            key = repo.get_version(s, aid, number).manifest_key
        return VersionManifest.model_validate_json(self.rt.blobs.get(key))

    @_answers
    def export(
        self,
        asset_id: uuid.UUID | str,
        out: str | Path,
        version: int | None = None,
        fmt: str | None = None,
    ) -> Path:
        """Write a version (head by default) as GLB, OBJ or PLY, chosen by ``out``'s suffix."""
        out = Path(out)
        fmt = export_format(out, fmt)
        aid, number = parse_id(asset_id, "asset"), _version_or_head(version)
        with self.rt.db.session() as s:
            mesh_key = repo.get_version(s, aid, number).mesh_key
        glb = self.rt.blobs.get(mesh_key)
        data = glb if fmt == "glb" else _convert_glb(glb, fmt)
        tmp = out.with_name(out.name + ".part")
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            tmp.write_bytes(data)
            tmp.replace(out)
        except OSError as exc:  # permission, a file where a directory is, a name too long
            tmp.unlink(missing_ok=True)
            said = f"cannot write {str(out)!r}: {exc.strerror or exc}"
            if exc.errno in _MACHINE_ERRNOS:  # not the caller's path: the machine's trouble
                raise MeshragError(said) from exc
            raise InvalidRequest(said) from None
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        return out


EXPORT_FORMATS = ("glb", "obj", "ply")

#: write errors that are the machine's (disk full, quota, I/O, read-only), not the path's:
#: an internal error (a web backend's 500), where a bad path is a 400
_MACHINE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EIO, errno.EROFS})


#: what running a job in this process needs beyond the light install (the `worker` extra)
EMBEDDED_NEEDS = ("open3d", "scipy")


def _job_status(job: Any) -> JobStatus:
    """A Job row as the wire says it."""
    return JobStatus(
        job_id=job.id,
        asset_id=job.asset_id,
        kind=job.kind,
        state=JobState(job.status),
        stage=job.stage,
        progress=min(max(job.progress or 0.0, 0.0), 1.0),
        attempts=job.attempts,
        error=ErrorInfo.model_validate(job.error) if job.error else None,
        result=JobResult.model_validate(job.result) if job.result else None,
        stage_seconds=job.stage_seconds or {},
        task_seconds=job.task_seconds or {},
        created_at=as_utc(job.created_at),
        updated_at=as_utc(job.updated_at),
        finished_at=as_utc(job.finished_at) if job.finished_at else None,
    )


#: PostgreSQL's largest statement_timeout (an int of milliseconds, about 24.8 days)
MAX_STATEMENT_TIMEOUT_MS = 2**31 - 1


def _not_stopped(
    asset_id: uuid.UUID, job: uuid.UUID | None, waited: float, canceled: list[uuid.UUID]
) -> Conflict:
    """Why ``delete_asset(cancel=True)`` deleted nothing: ``job`` still runs (None: jobs
    kept being submitted) ``waited`` seconds on; ``canceled``: the jobs that ended."""
    if job is not None:
        what = f"job {job} of asset {asset_id} is still running {waited:.1f} s after it was asked"
    else:
        what = (
            f"jobs of asset {asset_id} were still being submitted {waited:.1f} s after the "
            "first was asked"
        )
    ended = ""
    if canceled:
        shown = ", ".join(str(j) for j in canceled[:5]) + (" …" if len(canceled) > 5 else "")
        ended = f"; {len(canceled)} of its jobs ended canceled meanwhile ({shown})"
    return Conflict(
        f"{what} to stop: nothing deleted{ended}. A running job stops at its worker's next "
        "stage or batch and then ends canceled; one whose worker is gone is ended by "
        "`meshrag reap` once it has not moved for MESHRAG_STALE_AFTER_S (sooner with "
        "--stale-after). Then delete again"
    )


def _asset_info(asset: Asset, head: int | None) -> AssetInfo:
    return AssetInfo(
        asset_id=asset.id, name=asset.name, head=head, created_at=as_utc(asset.created_at)
    )


def _page_start(before: uuid.UUID | str | None, what: str) -> repo.Before:
    """Where a listing's page starts: after a cursor (:mod:`schemas.paging`), or after
    the row of an id; InvalidRequest for anything else."""
    if before is None:
        return None
    if isinstance(before, str) and (cursor := parse_cursor(before)) is not None:
        return cursor
    try:
        return parse_id(before, what)
    except InvalidRequest:
        article = "an" if what[0] in "aeiou" else "a"
        raise InvalidRequest(
            f"before={before!r} is neither {article} {what} id nor a page cursor (a listed "
            "row's cursor: <microseconds since 1970>_<32 hex digits>)"
        ) from None


def _page_size(limit: int) -> int:
    if isinstance(limit, bool) or not isinstance(limit, int) or not 1 <= limit <= repo.MAX_PAGE:
        raise InvalidRequest(
            f"limit must be a whole number from 1 to {repo.MAX_PAGE}, got {limit!r}"
        )
    return limit


def _states(states: list[JobState | str] | None) -> list[str] | None:
    """Job state names, checked (InvalidRequest naming the unknown one and the known)."""
    if states is None:
        return None
    if isinstance(states, str | JobState):  # one state given bare: a str is a list of letters
        states = [states]
    out = []
    for state in states:
        try:
            out.append(JobState(state).value)
        except ValueError:
            known = ", ".join(s.value for s in JobState)
            raise InvalidRequest(f"unknown job state {state!r} (known: {known})") from None
    return out


def _check_embedded_install() -> None:
    """Embedded mode runs the job in this process: refuse it before a job exists when the
    worker's libraries are not installed (a light install meant to submit to workers)."""
    missing = [m for m in EMBEDDED_NEEDS if not _installed(m)]
    if missing:
        raise ConfigError(
            "MESHRAG_BROKER_URL is unset, so jobs run in this process (embedded), which "
            f"needs the worker extra: pip install 'meshrag[worker]' (missing: "
            f"{', '.join(missing)}); or set MESHRAG_BROKER_URL to submit to workers"
        )


_FOUND: set[str] = set()


def _installed(module: str) -> bool:
    """Whether ``module`` can be imported, without importing it (found ones are cached)."""
    import importlib.util

    if module not in _FOUND:
        try:
            found = importlib.util.find_spec(module) is not None
        except (ImportError, ValueError, AttributeError):  # sys.modules[module] is None
            found = False
        if not found:
            return False
        _FOUND.add(module)
    return True


def export_format(out: Path, fmt: str | None = None) -> str:
    """The format an export to ``out`` writes (``fmt``, else its suffix, else glb);
    InvalidRequest for another format or a directory."""
    fmt = (fmt or out.suffix.lstrip(".") or "glb").lower()
    if fmt not in EXPORT_FORMATS:
        raise InvalidRequest(f"cannot export as {fmt!r}; use {', '.join(EXPORT_FORMATS)}")
    try:
        problem = _out_problem(out)
    except OSError as exc:  # a name too long to look up, a loop of links
        problem = exc.strerror or str(exc)
    if problem:
        raise InvalidRequest(f"cannot export to {str(out)!r}: {problem}")
    return fmt


def _out_problem(out: Path) -> str | None:
    """Why a file cannot be written at ``out`` (checked before a job runs), or None."""
    if out.is_dir():
        return "it is a directory; name a file"
    if out.exists() and not out.is_file():  # a device or a pipe would be replaced
        return "it is not a regular file"
    parent = out.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        return f"{str(parent)!r} is not a directory"
    if not os.access(parent, os.W_OK | os.X_OK):
        return f"{str(parent)!r} is not writable"
    return None


def _part_order(node: str) -> tuple[int, str]:
    """``part_7`` before ``part_012`` before ``part_1000`` (by index), other names after."""
    stem, _, number = node.rpartition("_")
    return (int(number), node) if stem == "part" and number.isdigit() else (2**63, node)


def _convert_glb(glb: bytes, fmt: str) -> bytes:
    """A version's GLB as OBJ (one ``o`` object per part node, ``part_000``, … in order,
    placed) or PLY (one mesh: the format has no objects)."""
    import io

    import numpy as np
    import trimesh

    from worker.pipeline.assemble import export_scene
    from worker.pipeline.types import MeshData

    scene: Any = trimesh.load(io.BytesIO(glb), file_type="glb")
    nodes = sorted(scene.graph.nodes_geometry, key=_part_order)
    parts = []
    for node in nodes:  # world vertices in doubles: the node matrix holds the offset
        transform, geometry = scene.graph[node]
        mesh = scene.geometry[geometry]
        vertices = trimesh.transform_points(np.asarray(mesh.vertices, np.float64), transform)
        parts.append(MeshData(vertices, np.asarray(mesh.faces, np.int64)))
    return export_scene(parts, fmt, names=nodes)
