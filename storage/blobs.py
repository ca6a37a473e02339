"""Content-addressed blob stores: bytes in, a :class:`~schemas.blobs.BlobRef` out.

Every backend speaks the same :class:`BlobStore` protocol and uses the same layout.
A blob's key is the lowercase sha256 hex digest (64 characters) of its bytes, and the
blob lives at ``<root>/<key[0:2]>/<key>``, for example::

    <root>/9f/9f86d081884c7d659a2feaa0c55ad015a3bf4f1b2b0b822cd15d6c15b0f00a08

One level of 256 shard folders (as git does): after the first few hundred blobs a put no
longer creates (and fsyncs) a new folder.

Because the key is derived from the content, putting the same bytes twice yields the
same key and is harmless, and ``get`` can (and does) verify that what it read still
hashes to the key it was asked for.

Backends:

* :class:`LocalBlobStore` — a directory on a local file system; writes are atomic and
  durable (temp file in the same directory, flushed, ``os.replace``, directory flushed).
* :class:`FsspecBlobStore` — any fsspec URL, meant for ``s3://bucket/prefix`` through
  s3fs (install the ``s3`` extra). ``MESHRAG_S3_ENDPOINT_URL`` points it at an
  S3-compatible server (MinIO, moto, ...); credentials come from the usual
  ``AWS_ACCESS_KEY_ID`` / ``AWS_SECRET_ACCESS_KEY`` chain that s3fs/botocore reads.

:func:`blob_store_from_url` picks a backend from a URL.

Only the bytes are stored; the media type travels in the returned ``BlobRef`` (and, on
S3, is also set as the object's ``Content-Type``), so ``get`` returns bytes only.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import re
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, Protocol, runtime_checkable
from urllib.parse import unquote, urlsplit

from schemas.blobs import BlobRef
from schemas.errors import MeshragError, NotFound

__all__ = [
    "ENDPOINT_ENV",
    "BlobStore",
    "CorruptBlob",
    "FsspecBlobStore",
    "InvalidBlobKey",
    "LocalBlobStore",
    "blob_key",
    "blob_store_from_url",
]

#: Environment variable naming an S3-compatible endpoint (e.g. ``http://127.0.0.1:9000``).
ENDPOINT_ENV = "MESHRAG_S3_ENDPOINT_URL"

DEFAULT_MEDIA_TYPE = "application/octet-stream"

_KEY_RE = re.compile(r"^[0-9a-f]{64}$")
_S3_PROTOCOLS = frozenset({"s3", "s3a"})


class CorruptBlob(ValueError):
    """The bytes stored under a key no longer hash to that key."""


class BlobStoreUnavailable(ConnectionError):
    """The blob store could not be reached (connection refused or reset, a timeout, a
    throttling or 5xx answer): a transient error, which tasks retry with backoff."""


class BlobStoreMissing(MeshragError):
    """The blob store's bucket does not exist: a deployment to fix, not a missing blob
    (NotFound) and not transient; the message names the bucket."""


class BlobStoreDenied(MeshragError):
    """The blob store refused us: no credentials, or credentials it does not accept. Not
    transient (retrying does not help): the message names the store and what to set."""


#: credential errors (class names, botocore's) and S3 error codes that mean "denied"
_DENIED = {"NoCredentialsError", "PartialCredentialsError", "CredentialRetrievalError"}
_DENIED_CODES = {"InvalidAccessKeyId", "SignatureDoesNotMatch", "AccessDenied", "ExpiredToken"}


def _causes(exc: BaseException) -> Iterator[BaseException]:
    """``exc``, then what caused it (``__cause__``, else ``__context__``), each once."""
    seen: set[int] = set()
    err: BaseException | None = exc
    while err is not None and id(err) not in seen:
        seen.add(id(err))
        yield err
        err = err.__cause__ or err.__context__


def _s3_code(err: BaseException) -> str:
    """The S3 error code of a botocore ClientError (``""`` for anything else)."""
    return str(getattr(err, "response", {}).get("Error", {}).get("Code", ""))


def _denied(exc: BaseException) -> bool:
    """Whether ``exc`` (or what caused it) says the store refused our credentials."""
    return any(
        isinstance(err, PermissionError)
        or any(c.__name__ in _DENIED for c in type(err).__mro__)
        or _s3_code(err) in _DENIED_CODES
        for err in _causes(exc)
    )


#: exception class names (anywhere in an error's MRO) that mean the store is unreachable:
#: botocore's and aiohttp's, named so that this module imports neither
_UNREACHABLE = {
    "EndpointConnectionError",
    "ConnectTimeoutError",
    "ReadTimeoutError",
    "ConnectionClosedError",
    "ClientConnectorError",
    "ServerDisconnectedError",
    "ClientOSError",
}
_RETRYABLE_CODES = {"SlowDown", "ServiceUnavailable", "InternalError", "RequestTimeout"}


def _unreachable(exc: BaseException) -> bool:
    """Whether ``exc`` (or what caused it) says the store is down rather than the request
    bad: a network error, or an S3 answer asking to come back later."""
    return any(
        isinstance(err, (ConnectionError, TimeoutError))
        or any(c.__name__ in _UNREACHABLE for c in type(err).__mro__)
        or _s3_code(err) in _RETRYABLE_CODES
        for err in _causes(exc)
    )


class InvalidBlobKey(ValueError):
    """A key that is not a 64-character lowercase sha256 hex digest."""


@runtime_checkable
class BlobStore(Protocol):
    """What every blob backend offers.

    Attributes:
        url: where the store lives, as a URL ``blob_store_from_url`` accepts
            (``file:///abs/path`` or ``s3://bucket/prefix``).
    """

    url: str

    def put(self, data: bytes, media_type: str = DEFAULT_MEDIA_TYPE) -> BlobRef:
        """Store ``data``; return its ref (key = sha256 hex, size = ``len(data)``).

        Idempotent: the same bytes always give the same key and may be put any number
        of times.
        """
        ...

    def get(self, ref_or_key: BlobRef | str) -> bytes:
        """Return the bytes stored under a ref or key.

        Raises:
            NotFound: nothing is stored under the key (the message names the key).
            CorruptBlob: what is stored no longer hashes to the key.
            InvalidBlobKey: the key is not a sha256 hex digest.
        """
        ...

    def exists(self, key: str) -> bool:
        """Whether a blob is stored under ``key`` (its content is not verified)."""
        ...

    def delete(self, key: str) -> None:
        """Remove the blob under ``key``; deleting a missing key is a no-op."""
        ...

    def stored(self) -> Iterator[tuple[str, float]]:
        """Every blob in the store: (key, when it was last written, epoch seconds). A put
        of bytes already there writes them again, so the time is the latest put's."""
        ...

    def written_at(self, key: str) -> float | None:
        """When the blob under ``key`` was last written (epoch seconds); None if absent."""
        ...


def put_many(
    store: BlobStore, items: Sequence[tuple[bytes, str]], max_workers: int = 8
) -> list[BlobRef]:
    """Put several (data, media_type) blobs, in order.

    A store with its own batch put (the local store: one file-system flush for the whole
    batch instead of two fsyncs per blob) uses it. A store with network round trips
    (``parallel_puts = True``: S3) runs the puts on a few threads so the waits overlap.
    """
    batch = getattr(store, "put_many", None)
    if batch is not None:
        return list(batch(items))
    if len(items) <= 1 or not getattr(store, "parallel_puts", False):
        return [store.put(data, media_type) for data, media_type in items]
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=min(max_workers, len(items))) as pool:
        return list(pool.map(lambda item: store.put(*item), items))


def blob_key(data: bytes) -> str:
    """The content address of ``data``: its sha256 digest as 64 lowercase hex chars."""
    return hashlib.sha256(data).hexdigest()


def _check_key(key: str) -> str:
    if not isinstance(key, str) or not _KEY_RE.match(key):
        raise InvalidBlobKey(
            f"blob key must be a 64-character lowercase sha256 hex digest, got {key!r}"
        )
    return key


def _key_of(ref_or_key: BlobRef | str) -> str:
    return _check_key(ref_or_key.key if isinstance(ref_or_key, BlobRef) else ref_or_key)


def _relative_parts(key: str) -> tuple[str, str]:
    """``(key[0:2], key)``: the sharded location of a blob under the root."""
    return key[0:2], key


def _verified(key: str, data: bytes, where: str) -> bytes:
    actual = blob_key(data)
    if actual != key:
        raise CorruptBlob(
            f"corrupt blob {key} in {where}: stored bytes ({len(data)} bytes) hash to {actual}"
        )
    return data


def _fsync_path(path: Path) -> None:
    """fsync a file or a directory entry; a no-op where a directory can't be opened."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        if path.is_dir():
            return
        raise
    try:
        os.fsync(fd)
    except OSError:
        if not path.is_dir():
            raise
    finally:
        os.close(fd)


_SYNCFS: Any = None


def _syncfs_function() -> Any:
    """libc's ``syncfs`` (Linux), or False where there is none."""
    global _SYNCFS
    if _SYNCFS is None:
        try:
            import ctypes

            fn = ctypes.CDLL(None, use_errno=True).syncfs
            fn.argtypes = [ctypes.c_int]
            _SYNCFS = fn
        except (OSError, AttributeError):
            _SYNCFS = False
    return _SYNCFS


def _make_durable(root: Path, paths: Sequence[Path]) -> None:
    """Flush ``paths`` (files, or directories whose entries changed) to disk.

    On Linux one ``syncfs`` on the store's file system flushes them all with one journal
    commit (measured here: 1 ms for nine blobs against 4 ms for nine fsyncs, and a put
    also fsyncs its directory); elsewhere, or if ``syncfs`` fails, each path is fsynced.
    """
    if not paths:
        return
    syncfs = _syncfs_function()
    if syncfs:
        fd = os.open(root, os.O_RDONLY)
        try:
            if syncfs(fd) == 0:
                return
        finally:
            os.close(fd)
    for path in dict.fromkeys(paths):
        _fsync_path(path)


class LocalBlobStore:
    """Blobs as files under ``root/ab/<key>`` on a local file system.

    ``root`` is made absolute (``~`` expanded) and created on the first ``put``.
    Writes go to a temp file (``.<key>.<random>.tmp``) in the blob's own directory,
    which is flushed to disk and then renamed over the key with ``os.replace``; a crash can
    leave such a temp file behind but never a half-written blob under its key.
    ``put`` always rewrites the blob, so putting good bytes again repairs a corrupt
    copy. Files are written with mode ``0o644``.
    """

    def __init__(self, root: Path | str) -> None:
        self.root: Path = Path(root).expanduser().resolve()
        self.url: str = self.root.as_uri()

    def __repr__(self) -> str:
        return f"LocalBlobStore({str(self.root)!r})"

    def path_for(self, key: str) -> Path:
        """Where the blob for ``key`` lives (whether or not it exists)."""
        return self.root.joinpath(*_relative_parts(_check_key(key)))

    def put(self, data: bytes, media_type: str = DEFAULT_MEDIA_TYPE) -> BlobRef:
        return self.put_many([(data, media_type)])[0]

    def put_many(self, items: Sequence[tuple[bytes, str]]) -> list[BlobRef]:
        """Put several blobs with two flushes for the batch, in order.

        Every blob goes to a temp file in its own directory; the temp files are flushed
        to disk, then renamed over their keys, then the directory entries are flushed.
        So a key never names a half-written file, and when this returns every blob is
        durable. On an error no temp file is left behind.
        """
        refs: list[BlobRef] = []
        staged: list[tuple[Path, Path]] = []
        changed_dirs: list[Path] = []
        try:
            for data, media_type in items:
                data = bytes(data)
                key = blob_key(data)
                dest = self.path_for(key)
                directory = dest.parent
                new_dirs = [d for d in (self.root, directory) if not d.is_dir()]
                directory.mkdir(parents=True, exist_ok=True)
                changed_dirs += [directory, *(d.parent for d in new_dirs)]
                fd, tmp_name = tempfile.mkstemp(prefix=f".{key}.", suffix=".tmp", dir=directory)
                staged.append((Path(tmp_name), dest))
                with os.fdopen(fd, "wb") as fh:
                    fh.write(data)
                    os.fchmod(fh.fileno(), 0o644)
                refs.append(BlobRef(key=key, size=len(data), media_type=media_type))
            _make_durable(self.root, [tmp for tmp, _ in staged])
            while staged:
                tmp, dest = staged[0]
                os.replace(tmp, dest)
                staged.pop(0)
            _make_durable(self.root, changed_dirs)
        except BaseException:
            for tmp, _ in staged:
                with contextlib.suppress(OSError):
                    tmp.unlink()
            raise
        return refs

    def get(self, ref_or_key: BlobRef | str) -> bytes:
        key = _key_of(ref_or_key)
        try:
            data = self.path_for(key).read_bytes()
        except FileNotFoundError:
            raise NotFound(f"blob {key} not found in {self.url}") from None
        return _verified(key, data, self.url)

    def exists(self, key: str) -> bool:
        return self.path_for(key).is_file()

    def delete(self, key: str) -> None:
        with contextlib.suppress(FileNotFoundError):
            self.path_for(key).unlink()

    def stored(self) -> Iterator[tuple[str, float]]:
        if not self.root.is_dir():
            return
        for shard in sorted(self.root.iterdir()):
            if not shard.is_dir() or len(shard.name) != 2:
                continue
            for path in sorted(shard.iterdir()):  # temp files (".<key>.….tmp") are skipped
                if _KEY_RE.fullmatch(path.name) and path.name.startswith(shard.name):
                    with contextlib.suppress(FileNotFoundError):  # deleted meanwhile
                        yield path.name, path.stat().st_mtime

    def written_at(self, key: str) -> float | None:
        try:
            return self.path_for(key).stat().st_mtime
        except FileNotFoundError:
            return None


class FsspecBlobStore:
    """Blobs under an fsspec URL, typically ``s3://bucket/prefix`` (needs s3fs).

    Args:
        url: ``protocol://bucket[/prefix]``; a trailing slash is ignored.
        storage_options: passed to ``fsspec.filesystem``. For S3, when
            ``MESHRAG_S3_ENDPOINT_URL`` is set and ``client_kwargs`` carries no
            ``endpoint_url`` of its own, the variable's value is used as the endpoint.
            The caller's dict is not modified.

    Objects live at ``<bucket>/<prefix>/ab/<key>``. An S3 PUT is atomic, so no
    temp-object dance is needed; ``put`` always uploads (repairing a corrupt copy)
    and sets the object's ``Content-Type`` to ``media_type``.
    """

    parallel_puts = True

    def __init__(self, url: str, storage_options: dict[str, Any] | None = None) -> None:
        import fsspec  # imported here so this module loads without fsspec/s3fs

        parts = urlsplit(url)
        protocol = parts.scheme.lower()
        if not protocol or not parts.netloc:
            raise ValueError(f"blob store URL must look like s3://bucket/prefix, got {url!r}")
        prefix = parts.path.strip("/")
        base = f"{parts.netloc}/{prefix}" if prefix else parts.netloc

        options: dict[str, Any] = dict(storage_options or {})
        if protocol in _S3_PROTOCOLS:
            client_kwargs = dict(options.get("client_kwargs") or {})
            endpoint = os.environ.get(ENDPOINT_ENV)
            if endpoint and "endpoint_url" not in client_kwargs:
                _check_endpoint(endpoint)
                client_kwargs["endpoint_url"] = endpoint
            if client_kwargs:
                options["client_kwargs"] = client_kwargs

        self.protocol: str = protocol
        self.base: str = base
        self.url: str = f"{protocol}://{base}"
        self.storage_options: dict[str, Any] = options
        self.fs: Any = fsspec.filesystem(protocol, **options)

    def __repr__(self) -> str:
        return f"FsspecBlobStore({self.url!r})"

    def path_for(self, key: str) -> str:
        """The fsspec path (no protocol) of the blob for ``key``."""
        return "/".join((self.base, *_relative_parts(_check_key(key))))

    def put(self, data: bytes, media_type: str = DEFAULT_MEDIA_TYPE) -> BlobRef:
        data = bytes(data)
        key = blob_key(data)
        extra: dict[str, Any] = {}
        if self.protocol in _S3_PROTOCOLS:
            extra["ContentType"] = media_type
        with self._reachable("put", key):
            self.fs.pipe_file(self.path_for(key), data, **extra)
        return BlobRef(key=key, size=len(data), media_type=media_type)

    def get(self, ref_or_key: BlobRef | str) -> bytes:
        key = _key_of(ref_or_key)
        try:
            with self._reachable("get", key):
                data = self.fs.cat_file(self.path_for(key))
        except FileNotFoundError:
            raise NotFound(f"blob {key} not found in {self.url}") from None
        return _verified(key, bytes(data), self.url)

    def exists(self, key: str) -> bool:
        path = self.path_for(key)
        self.fs.invalidate_cache(path)
        with self._reachable("exists", key):
            return bool(self.fs.exists(path))

    @contextlib.contextmanager
    def _reachable(self, what: str, key: str) -> Iterator[None]:
        """Turn the backend's "cannot reach the store" errors into BlobStoreUnavailable."""
        try:
            yield
        except FileNotFoundError as exc:
            if any(_s3_code(err) == "NoSuchBucket" for err in _causes(exc)):
                bucket = urlsplit(self.url).netloc
                raise BlobStoreMissing(
                    f"blob store {self.url}: the bucket {bucket!r} does not exist ({what} "
                    f"{key}); create it, or point MESHRAG_BLOB_URL at one that does"
                ) from exc
            raise  # a missing object: the caller's NotFound
        except Exception as exc:
            if _unreachable(exc):
                raise BlobStoreUnavailable(
                    f"blob store {self.url} unavailable ({what} {key}): {type(exc).__name__}: {exc}"
                ) from exc
            if _denied(exc):
                raise BlobStoreDenied(
                    f"blob store {self.url} refused {what} {key}: {type(exc).__name__}: {exc}; "
                    "set AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY (or a profile) that this "
                    "store accepts"
                ) from exc
            raise

    def delete(self, key: str) -> None:
        with contextlib.suppress(FileNotFoundError):
            self.fs.rm_file(self.path_for(key))

    def stored(self) -> Iterator[tuple[str, float]]:
        self.fs.invalidate_cache(self.base)
        with self._reachable("list", "*"):
            found = self.fs.find(self.base, detail=True)
        for path, info in sorted(found.items()):
            key = path.rsplit("/", 1)[-1]
            if _KEY_RE.fullmatch(key) and path.endswith("/".join(_relative_parts(key))):
                yield key, _modified(info)

    def written_at(self, key: str) -> float | None:
        path = self.path_for(key)
        self.fs.invalidate_cache(path)
        try:
            with self._reachable("stat", key):
                return _modified(self.fs.info(path))
        except FileNotFoundError:
            return None


def _modified(info: dict[str, Any]) -> float:
    """An fsspec entry's last-write time, epoch seconds: S3's ``LastModified``, else the
    backend's ``mtime``/``created`` (a datetime or a number)."""
    from datetime import datetime

    for name in ("LastModified", "mtime", "created"):
        value = info.get(name)
        if isinstance(value, datetime):
            return value.timestamp()
        if isinstance(value, int | float):
            return float(value)
    raise ValueError(f"the blob store gives no modification time for {info.get('name')}")


def blob_store_from_url(url: str) -> BlobStore:
    """Open the blob store a URL names.

    * ``file:///abs/path`` (or ``file://localhost/abs/path``) or a plain path such as
      ``/var/lib/meshrag/blobs`` or ``./blobs`` → :class:`LocalBlobStore`;
    * ``s3://bucket[/prefix]`` → :class:`FsspecBlobStore` (needs the ``s3`` extra).

    Raises:
        ValueError: the URL is empty, has another scheme, or is malformed; the message
            names the URL and the supported schemes.
    """
    where = _local_path(url)
    return LocalBlobStore(where) if where is not None else FsspecBlobStore(url)


def _local_path(url: str) -> Path | None:
    """The directory a local blob store URL names, None for an s3:// one; ValueError
    (naming the URL and the supported schemes) for anything else."""
    supported = "file:// (or a plain path), s3://"
    if not url or not url.strip():
        raise ValueError(f"empty blob store URL; supported: {supported}")
    if "://" not in url:
        return Path(url)
    parts = urlsplit(url)
    scheme = parts.scheme.lower()
    if scheme == "file":
        if parts.netloc not in ("", "localhost"):
            raise ValueError(
                f"file blob store URL must be file:///absolute/path (no host), got {url!r}"
            )
        if not parts.path:
            raise ValueError(f"file blob store URL has no path: {url!r}")
        return Path(unquote(parts.path))
    if scheme == "s3":
        if not parts.netloc:
            raise ValueError(f"s3 blob store URL has no bucket: {url!r}")
        return None
    raise ValueError(f"unsupported blob store URL {url!r}; supported: {supported}")


def _check_endpoint(endpoint: str) -> None:
    where = urlsplit(endpoint)
    if where.scheme not in ("http", "https") or not where.netloc:
        raise ValueError(f"{ENDPOINT_ENV} must look like http://host:port, got {endpoint!r}")


def check_blob_url(url: str, endpoint: str | None = None) -> None:
    """ValueError naming what is wrong with a blob store URL (and, for S3, the endpoint
    ``MESHRAG_S3_ENDPOINT_URL`` gives), without opening the store."""
    if _local_path(url) is None and endpoint:
        _check_endpoint(endpoint)
